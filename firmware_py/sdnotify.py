"""systemd's service notification protocol (sd_notify(3)) for the controller task, standard library only.

Under ``Type=notify`` systemd passes ``$NOTIFY_SOCKET``: the address of an ``AF_UNIX`` datagram socket, a file
system path, or an abstract-namespace name when it starts with ``@``. A notification is one datagram of
newline-separated ``VARIABLE=value`` assignments (``READY=1``, ``STATUS=...``, ``WATCHDOG=1``, ``STOPPING=1``);
systemd learns the sender's pid from the socket credentials, so nothing else is needed. With
``WatchdogSec=`` it also passes ``$WATCHDOG_USEC`` (the timeout) and ``$WATCHDOG_PID`` (the process it
applies to, as in sd_watchdog_enabled(3)): the service must send ``WATCHDOG=1`` more often than that, and
sd_watchdog_enabled(3) advises every half of it.

Rules for the 1 kHz loop: nothing happens when ``$NOTIFY_SOCKET`` is unset (no socket is even opened);
no method raises (a send that fails is counted, logged once and dropped); nothing blocks (the socket is
non-blocking, and a full receive queue drops the datagram); and ``watchdog_due(now_s)`` is a single float
comparison, so the loop pays nothing between pings. Why not a library: see the deploy report (issue 13).
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Callable, Mapping, MutableMapping

log = logging.getLogger("duav.sdnotify")

#: systemd reads at most this many bytes of one notification (its buffer is PIPE_BUF); longer is cut.
MAX_DATAGRAM = 4096


def _address(value: str) -> str | None:
    """The ``socket.sendto`` address for a ``$NOTIFY_SOCKET`` value, or None if it is not an AF_UNIX one."""
    if value.startswith("/"):
        return value
    if value.startswith("@") and len(value) > 1:
        return "\0" + value[1:]  # Linux abstract namespace: a leading NUL byte instead of '@'
    return None  # e.g. systemd 254's "vsock:CID:PORT", which this task never runs under


def _watchdog_usec(environ: Mapping[str, str], pid: int) -> int | None:
    """sd_watchdog_enabled(3): the timeout in µs when a watchdog is configured for ``pid``, else None."""
    usec, owner = environ.get("WATCHDOG_USEC", ""), environ.get("WATCHDOG_PID")
    if not usec.isdigit() or int(usec) == 0:
        return None
    if owner is not None and (not owner.isdigit() or int(owner) != pid):
        return None  # the watchdog is another process's (e.g. we are a child that inherited the variables)
    return int(usec)


class Notifier:
    """Notifications to systemd; a do-nothing object when not started by systemd with ``Type=notify``.

    ``clock`` must be the clock whose readings the loop passes as ``now_s`` (the node's ``time.monotonic``).
    """

    def __init__(
        self, address: str | None, watchdog_usec: int | None = None, *, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.address = address
        self.clock = clock
        self.watchdog_timeout_s: float | None = watchdog_usec / 1e6 if watchdog_usec and address else None
        #: ping period: half the timeout (sd_watchdog_enabled(3)); None when no watchdog is configured
        self.watchdog_interval_s: float | None = (
            self.watchdog_timeout_s / 2 if self.watchdog_timeout_s is not None else None
        )
        self._next_ping_s = -float("inf") if self.watchdog_interval_s is not None else float("inf")
        self._last_status: str | None = None
        self.sent = 0
        self.failures = 0
        self._sock: socket.socket | None = None
        if address is not None:
            try:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            except OSError as exc:  # e.g. RestrictAddressFamilies= without AF_UNIX: run on, unsupervised
                log.warning("cannot create the systemd notification socket: %s", exc)
                self.address, self.watchdog_timeout_s, self.watchdog_interval_s = None, None, None
                self._next_ping_s = float("inf")

    @classmethod
    def from_environment(
        cls,
        environ: MutableMapping[str, str] | None = None,
        *,
        pid: int | None = None,
        unset_environment: bool = False,
        clock: Callable[[], float] = time.monotonic,
    ) -> Notifier:
        """Read ``$NOTIFY_SOCKET``, ``$WATCHDOG_USEC`` and ``$WATCHDOG_PID`` (of ``os.environ`` by default).

        ``unset_environment`` removes them afterwards, as sd_notify(3)'s flag does, so that child processes
        do not notify in this service's name.
        """
        env = os.environ if environ is None else environ
        raw = env.get("NOTIFY_SOCKET", "")
        address = _address(raw) if raw else None
        if raw and address is None:
            log.warning("NOTIFY_SOCKET=%r is not an AF_UNIX address; systemd notifications are off", raw)
        watchdog_usec = _watchdog_usec(env, os.getpid() if pid is None else pid)
        if unset_environment:
            for name in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
                env.pop(name, None)
        return cls(address, watchdog_usec, clock=clock)

    @property
    def enabled(self) -> bool:
        """True when notifications go anywhere (started by systemd with a notification socket)."""
        return self._sock is not None

    def notify(self, *assignments: str) -> bool:
        """Send ``VARIABLE=value`` assignments in one datagram; True if it was sent. Never raises or blocks."""
        if self._sock is None or not assignments:
            return False
        data = "\n".join(assignments).encode("utf-8", "replace")[:MAX_DATAGRAM]
        try:
            self._sock.sendto(data, self.address)  # type: ignore[arg-type]
        except OSError as exc:  # socket gone (ENOENT, ECONNREFUSED), queue full (EAGAIN), EPERM ...
            self.failures += 1
            if self.failures == 1:
                log.warning(
                    "systemd notification %r not delivered: %s (further failures are only counted)", assignments[0], exc
                )
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        """``READY=1``: start-up is complete (with a ``STATUS=`` in the same datagram if given)."""
        if status is not None:
            self._last_status = _one_line(status)
            return self.notify("READY=1", f"STATUS={self._last_status}")
        return self.notify("READY=1")

    def status(self, text: str) -> bool:
        """``STATUS=text`` for ``systemctl status``; repeating the current text sends nothing."""
        text = _one_line(text)
        if text == self._last_status:
            return True
        self._last_status = text
        return self.notify(f"STATUS={text}")

    def stopping(self, status: str | None = None) -> bool:
        """``STOPPING=1``: shutdown has begun (systemd then stops expecting watchdog pings)."""
        self._next_ping_s = float("inf")
        if status is not None:
            self._last_status = _one_line(status)
            return self.notify("STOPPING=1", f"STATUS={self._last_status}")
        return self.notify("STOPPING=1")

    def watchdog_due(self, now_s: float) -> bool:
        """Is a ``WATCHDOG=1`` due at ``now_s``? Always False without a watchdog; one comparison."""
        return now_s >= self._next_ping_s

    def watchdog(self, now_s: float | None = None) -> bool:
        """``WATCHDOG=1``: the loop is healthy. The next ping falls due one interval later, sent or not,
        so a vanished socket costs one failed send per interval, not one per tick."""
        if self.watchdog_interval_s is None:
            return False
        now = self.clock() if now_s is None else now_s
        self._next_ping_s = now + self.watchdog_interval_s
        return self.notify("WATCHDOG=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self._next_ping_s = float("inf")


def _one_line(text: str) -> str:
    """A newline would start a new assignment: a STATUS= value stays on one line."""
    return " ".join(text.splitlines())
