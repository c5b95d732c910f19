"""The controller node under systemd supervision, on a real AF_UNIX datagram socket as $NOTIFY_SOCKET (issue 13):
READY=1 after the first tick, WATCHDOG=1 within the interval while the loop makes progress, STOPPING=1 on SIGTERM
before the neutral frame, STATUS= with the state."""

from __future__ import annotations

import itertools
import signal
import socket
import threading
import time
from pathlib import Path

import can

from firmware_py import config
from firmware_py.node import ControllerNode
from firmware_py.sdnotify import Notifier
from firmware_py.wire.messages import RudderCmd


def _receive_all(sock: socket.socket) -> list[tuple[float, bytes]]:
    out = []
    while True:
        try:
            out.append((time.monotonic(), sock.recv(4096)))
        except BlockingIOError:
            return out


def test_ready_watchdog_status_and_stopping_before_the_neutral_frame(tmp_path: Path) -> None:
    path = str(tmp_path / "notify")
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    listener.bind(path)
    listener.setblocking(False)
    notifier = Notifier.from_environment({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000"})
    assert notifier.watchdog_interval_s == 0.1
    node = ControllerNode(
        can.Bus(interface="virtual", channel="sdnotify-node"), config.build(), autostart=True, notifier=notifier
    )
    events: list[str] = []  # the order of what left the node: notifications and frames
    notify, send = notifier.notify, node.endpoint.send
    notifier.notify = lambda *a: (events.append(a[0]), notify(*a))[1]  # type: ignore[method-assign]
    node.endpoint.send = lambda msgs, *a, **k: (
        events.extend(type(m).__name__ for m in msgs),  # type: ignore
        send(msgs, *a, **k),
    )[1]
    runner = threading.Thread(target=node.run, args=("timer",))
    runner.start()
    received: list[tuple[float, bytes]] = []
    end = time.monotonic() + 0.8
    while time.monotonic() < end:
        received += _receive_all(listener)
        time.sleep(0.005)
    node.stop(signal.SIGTERM)  # what the SIGTERM handler does
    runner.join(timeout=10)
    received += _receive_all(listener)
    listener.close()
    texts = [d for _, d in received]
    assert texts[0].startswith(b"READY=1\nSTATUS=ARMED"), texts[:2]  # after the first tick (autostart)
    assert any(t.startswith(b"STATUS=FAILSAFE (FEEDBACK_TIMEOUT)") for t in texts), texts  # no plant here
    pings = [at for at, d in received if d == b"WATCHDOG=1"]
    assert len(pings) >= 6 and max(b - a for a, b in itertools.pairwise(pings)) < 0.2  # within the timeout
    assert texts[-1].startswith(b"STOPPING=1")
    stopping = events.index("STOPPING=1")
    assert events[stopping + 1] == RudderCmd.__name__ and events[stopping + 2] == "CtrlStatus"  # then the neutral frame


def test_a_loop_that_stopped_making_progress_is_not_healthy() -> None:
    node = ControllerNode(can.Bus(interface="virtual", channel="sdnotify-health"), config.build())
    node._ping_s, node._ping_ticks = 10.0, 0
    node.summary.ticks = 50  # 50 ticks in 0.5 s at 1 kHz: 10 % of 500, the least that still counts
    assert node.healthy(10.5)
    node.summary.ticks = 49
    assert not node.healthy(10.5)
    node.endpoint.close()


def test_no_notify_socket_means_nothing_happens() -> None:
    node = ControllerNode(can.Bus(interface="virtual", channel="sdnotify-none"), config.build())
    assert not node.notifier.enabled
    node.run("timer", duration_s=0.05)
    assert node.notifier.sent == 0 and node.notifier.failures == 0
