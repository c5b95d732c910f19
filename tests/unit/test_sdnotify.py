"""firmware_py.sdnotify against a real AF_UNIX datagram socket standing in for systemd's notification socket."""

from __future__ import annotations

import os
import socket
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from firmware_py import sdnotify
from firmware_py.sdnotify import Notifier


@dataclass
class Listener:
    """A datagram socket bound where ``NOTIFY_SOCKET`` points, as systemd binds its own."""

    sock: socket.socket
    notify_socket: str  # the value systemd would put in $NOTIFY_SOCKET

    def receive(self, timeout_s: float = 2.0) -> bytes:
        self.sock.settimeout(timeout_s)
        return self.sock.recv(sdnotify.MAX_DATAGRAM + 1)

    def nothing_pending(self) -> bool:
        self.sock.setblocking(False)
        try:
            self.sock.recv(sdnotify.MAX_DATAGRAM + 1)
        except BlockingIOError:
            return True
        return False


@pytest.fixture
def path_listener() -> Iterator[Listener]:
    # A short directory of our own: AF_UNIX paths are limited to 107 bytes, pytest's tmp_path can be longer.
    with tempfile.TemporaryDirectory(prefix="sdn-") as directory:
        path = str(Path(directory) / "notify")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.bind(path)
        try:
            yield Listener(sock, path)
        finally:
            sock.close()


@pytest.fixture
def abstract_listener() -> Iterator[Listener]:
    name = f"duav-test-{os.getpid()}-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    try:
        yield Listener(sock, "@" + name)
    finally:
        sock.close()


@pytest.fixture(params=["path", "abstract"])
def listener(request: pytest.FixtureRequest) -> Listener:
    return request.getfixturevalue(f"{request.param}_listener")


def notifier_for(listener: Listener, **extra: str) -> Notifier:
    return Notifier.from_environment({"NOTIFY_SOCKET": listener.notify_socket, **extra})


def test_ready_status_watchdog_stopping_arrive_as_sd_notify_datagrams(listener: Listener) -> None:
    n = notifier_for(listener, WATCHDOG_USEC="1000000")
    assert n.enabled
    assert n.ready()
    assert listener.receive() == b"READY=1"
    assert n.status("TRACKING, law tde-ismc")
    assert listener.receive() == b"STATUS=TRACKING, law tde-ismc"
    assert n.watchdog(now_s=5.0)
    assert listener.receive() == b"WATCHDOG=1"
    assert n.stopping()
    assert listener.receive() == b"STOPPING=1"
    assert (n.sent, n.failures) == (4, 0)


def test_ready_with_status_is_one_datagram_of_two_assignments(listener: Listener) -> None:
    n = notifier_for(listener)
    assert n.ready("DISARMED, waiting for CTRL_CMD")
    assert listener.receive() == b"READY=1\nSTATUS=DISARMED, waiting for CTRL_CMD"
    assert listener.nothing_pending()


def test_a_status_stays_one_assignment_and_repeats_are_not_sent(path_listener: Listener) -> None:
    n = notifier_for(path_listener)
    assert n.status("FAILSAFE\nfeedback timeout")
    assert path_listener.receive() == b"STATUS=FAILSAFE feedback timeout"
    assert n.status("FAILSAFE\nfeedback timeout")  # the same text again: already shown, nothing sent
    assert path_listener.nothing_pending()
    assert n.status("TRACKING")
    assert path_listener.receive() == b"STATUS=TRACKING"


def test_a_long_status_is_cut_to_what_systemd_reads(path_listener: Listener) -> None:
    n = notifier_for(path_listener)
    assert n.status("x" * 10_000)
    assert len(path_listener.receive()) == sdnotify.MAX_DATAGRAM


def test_without_notify_socket_nothing_happens(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_socket(*args: object, **kwargs: object) -> None:
        raise AssertionError("a socket was created without NOTIFY_SOCKET")

    monkeypatch.setattr(sdnotify.socket, "socket", no_socket)
    n = Notifier.from_environment({"WATCHDOG_USEC": "1000000"})  # a watchdog without a socket is no watchdog
    assert not n.enabled
    assert n.watchdog_interval_s is None and n.watchdog_timeout_s is None
    assert not n.watchdog_due(1e9)
    assert [n.ready(), n.status("x"), n.watchdog(), n.stopping()] == [False, False, False, False]
    assert (n.sent, n.failures) == (0, 0)


def test_from_environment_reads_os_environ_by_default(monkeypatch: pytest.MonkeyPatch, path_listener: Listener) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert not Notifier.from_environment().enabled
    monkeypatch.setenv("NOTIFY_SOCKET", path_listener.notify_socket)
    monkeypatch.setenv("WATCHDOG_USEC", "3000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    n = Notifier.from_environment()
    assert n.watchdog_timeout_s == 3.0
    assert n.ready()
    assert path_listener.receive() == b"READY=1"


def test_unset_environment_removes_the_variables_for_child_processes(path_listener: Listener) -> None:
    env = {
        "NOTIFY_SOCKET": path_listener.notify_socket,
        "WATCHDOG_USEC": "1000000",
        "WATCHDOG_PID": "1",
        "PATH": "/usr/bin",
    }
    n = Notifier.from_environment(env, unset_environment=True)
    assert env == {"PATH": "/usr/bin"}
    assert n.ready()  # this process still notifies
    assert path_listener.receive() == b"READY=1"


def test_watchdog_usec_gives_the_timeout_and_half_of_it_as_the_ping_interval(path_listener: Listener) -> None:
    n = notifier_for(path_listener, WATCHDOG_USEC="2500000", WATCHDOG_PID=str(os.getpid()))
    assert n.watchdog_timeout_s == 2.5
    assert n.watchdog_interval_s == 1.25


@pytest.mark.parametrize("usec", ["", "0", "-1000", "1e6", "abc", " 1000"])
def test_an_absent_zero_or_malformed_watchdog_usec_means_no_watchdog(path_listener: Listener, usec: str) -> None:
    n = notifier_for(path_listener, WATCHDOG_USEC=usec)
    assert n.enabled  # notifications still work
    assert n.watchdog_interval_s is None
    assert not n.watchdog_due(1e9)
    assert not n.watchdog(now_s=0.0)
    assert path_listener.nothing_pending()


@pytest.mark.parametrize("owner", ["our pid + 1", "1", "not-a-pid", ""])
def test_a_watchdog_pid_other_than_ours_disables_the_watchdog(path_listener: Listener, owner: str) -> None:
    owner = str(os.getpid() + 1) if owner == "our pid + 1" else owner  # named, not computed, in the id
    n = notifier_for(path_listener, WATCHDOG_USEC="1000000", WATCHDOG_PID=owner)
    assert n.watchdog_interval_s is None
    assert not n.watchdog_due(1e9)
    assert n.ready()  # READY/STATUS are not the watchdog's business
    assert path_listener.receive() == b"READY=1"


def test_the_pid_parameter_is_what_watchdog_pid_is_compared_with(path_listener: Listener) -> None:
    env = {"NOTIFY_SOCKET": path_listener.notify_socket, "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "4242"}
    assert Notifier.from_environment(dict(env), pid=4242).watchdog_interval_s == 0.5
    assert Notifier.from_environment(dict(env), pid=4243).watchdog_interval_s is None


def test_watchdog_falls_due_every_half_timeout_from_the_last_ping(path_listener: Listener) -> None:
    n = notifier_for(path_listener, WATCHDOG_USEC="1000000")
    assert n.watchdog_due(100.0), "the first healthy tick pings at once"
    assert n.watchdog(100.0)
    assert not n.watchdog_due(100.0)
    assert not n.watchdog_due(100.499)
    assert n.watchdog_due(100.5)
    n.watchdog(100.7)  # a late ping moves the next one, it does not catch up
    assert not n.watchdog_due(101.1)
    assert n.watchdog_due(101.2)
    assert [path_listener.receive(), path_listener.receive()] == [b"WATCHDOG=1", b"WATCHDOG=1"]


def test_watchdog_without_now_reads_the_given_clock(path_listener: Listener) -> None:
    clock = iter([10.0])
    n = Notifier.from_environment(
        {"NOTIFY_SOCKET": path_listener.notify_socket, "WATCHDOG_USEC": "200000"}, clock=lambda: next(clock)
    )
    assert n.watchdog()
    assert not n.watchdog_due(10.09) and n.watchdog_due(10.1)


def test_no_watchdog_is_due_after_stopping(path_listener: Listener) -> None:
    n = notifier_for(path_listener, WATCHDOG_USEC="1000000")
    n.watchdog(0.0)
    assert n.stopping("stopping: neutral rudders")
    assert path_listener.receive() == b"WATCHDOG=1"
    assert path_listener.receive() == b"STOPPING=1\nSTATUS=stopping: neutral rudders"
    assert not n.watchdog_due(1e9)


def test_a_vanished_path_socket_neither_raises_nor_retries_every_tick(path_listener: Listener) -> None:
    n = notifier_for(path_listener, WATCHDOG_USEC="1000000")
    path_listener.sock.close()
    os.unlink(path_listener.notify_socket)  # systemd gone, or the socket file removed
    assert not n.ready()
    assert not n.watchdog(0.0)
    assert not n.watchdog_due(0.4), "a failed ping still waits one interval before the next try"
    assert not n.stopping()
    assert (n.sent, n.failures) == (0, 3)


def test_a_closed_abstract_socket_does_not_raise(abstract_listener: Listener) -> None:
    n = notifier_for(abstract_listener)
    abstract_listener.sock.close()  # nobody bound to the name any more: ECONNREFUSED
    assert not n.status("TRACKING")
    assert not n.stopping()
    assert n.failures == 2


def test_a_full_receive_queue_drops_instead_of_blocking(path_listener: Listener) -> None:
    """systemd not reading (hung, or busy) must not stall the control loop: sends never block."""
    n = notifier_for(path_listener)
    results: list[bool] = []
    sender = threading.Thread(target=lambda: results.extend(n.notify(f"STATUS={i}") for i in range(5000)), daemon=True)
    started = time.monotonic()
    sender.start()
    sender.join(timeout=10)
    assert not sender.is_alive(), "a send blocked on the full queue"
    assert time.monotonic() - started < 10
    assert results.count(False) > 0 and n.failures == results.count(False)
    assert path_listener.receive() == b"STATUS=0", "what fitted in the queue was delivered in order"


@pytest.mark.parametrize("value", ["vsock:2:1234", "relative/path", "@"])
def test_an_address_that_is_not_af_unix_turns_notifications_off(value: str) -> None:
    n = Notifier.from_environment({"NOTIFY_SOCKET": value, "WATCHDOG_USEC": "1000000"})
    assert not n.enabled and n.watchdog_interval_s is None
    assert not n.ready()


def test_a_refused_af_unix_socket_turns_notifications_off(monkeypatch: pytest.MonkeyPatch) -> None:
    """Under RestrictAddressFamilies= without AF_UNIX socket() fails with EAFNOSUPPORT: run on, unsupervised."""

    def refused(*args: object, **kwargs: object) -> socket.socket:
        raise OSError(97, "Address family not supported by protocol")

    monkeypatch.setattr(sdnotify.socket, "socket", refused)
    n = Notifier.from_environment({"NOTIFY_SOCKET": "/run/systemd/notify", "WATCHDOG_USEC": "1000000"})
    assert not n.enabled and n.watchdog_interval_s is None and not n.watchdog_due(1e9)
    assert not n.ready()


def test_close_stops_everything(path_listener: Listener) -> None:
    n = notifier_for(path_listener, WATCHDOG_USEC="1000000")
    n.close()
    assert not n.enabled and not n.watchdog_due(1e9)
    assert not n.ready()
    assert path_listener.nothing_pending()


def test_watchdog_due_is_cheap_enough_for_every_tick() -> None:
    """The 1 kHz loop asks every tick; asking must cost well under a microsecond, watchdog or not."""
    for n in (Notifier(None), Notifier("/nonexistent", 1_000_000)):
        due = n.watchdog_due
        started = time.perf_counter()
        for _ in range(100_000):
            due(1.0e6)
        per_call_s = (time.perf_counter() - started) / 100_000
        assert per_call_s < 2e-6, f"{per_call_s * 1e9:.0f} ns per call"
