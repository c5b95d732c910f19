"""The small bus endpoint both nodes stand on: receive, drain, send-and-count, stop signals, guarded close.

A node owns one ``BusEndpoint``: its python-can bus, the E2E ``Encoder`` (which owns the alive counters of
what this node sends) and ``Decoder`` (which owns the counter references of what it receives). Neither sending
nor receiving raises into the node's loop: a failed send (ENOBUFS, a full queue, bus-off, a link that is down) or
receive (ENETDOWN when the link goes down) is counted and logged (throttled), and the node decides what it means
(``on_receive_error``; ``send`` returns how many sends failed).

A link on the DroneCAN profile (``[wire] actuators`` / ``attitude``) is a second codec behind the same endpoint
(``firmware_py.wire.profile.DroneCanLink``): ``send`` hands it each message first (it returns the 29-bit frames that
replace the message, or None: the DBC frame goes out), ``decode`` hands it each 29-bit data frame (it returns the
DBC path's ``Accepted``/``Rejected`` of the message the transfer stands for, or None: a transfer under way, or a
frame the node does not consume). The nodes above see the same typed messages on either profile.
"""

from __future__ import annotations

import logging
import signal
import time
from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING

import can

from firmware_py.config import ControllerSettings
from firmware_py.wire.codec import Decoder, DecodeResult, Encoder
from firmware_py.wire.messages import Message

if TYPE_CHECKING:  # the DroneCAN profile (and the dronecan package's DSDL) is imported only where a link uses it
    from firmware_py.wire.profile import DroneCanLink

#: Signals that stop a node cleanly: Ctrl-C, systemd/kill, and a closed terminal (an ssh session dropping).
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class Throttled:
    """A warning that may repeat every tick (a send failing while the link is down, an overrun): logged at once, then
    at most once per ``every_s`` with how many were suppressed, so a fault cannot flood the journal."""

    def __init__(self, log: logging.Logger, every_s: float = 1.0, clock: Callable[[], float] = time.monotonic) -> None:
        self.log, self.every_s, self.clock = log, every_s, clock
        self._last_s = -float("inf")
        self.suppressed = 0

    def warning(self, msg: str, *args: object) -> None:
        now = self.clock()
        if now - self._last_s < self.every_s:
            self.suppressed += 1
            return
        more = f" (and {self.suppressed} more like it since the last report)" if self.suppressed else ""
        self.log.warning(msg + more, *args)
        self._last_s, self.suppressed = now, 0


class BusEndpoint:
    """A python-can bus with the contract's encoder and decoder."""

    def __init__(
        self,
        bus: can.BusABC,
        log: logging.Logger,
        on_receive_error: Callable[[], None] | None = None,
        link: DroneCanLink | None = None,
    ) -> None:
        self.bus = bus
        self.log = log
        self.encoder = Encoder()
        self.decoder = Decoder()
        self.link = link
        self.receive_failures = 0
        self.on_receive_error = on_receive_error
        self._send_warning = Throttled(log)
        self._receive_warning = Throttled(log)
        self._closed = False

    def recv(self, timeout_s: float) -> can.Message | None:
        """The next frame within ``timeout_s``, or None (also when receiving failed: counted and logged)."""
        try:
            return self.bus.recv(timeout=timeout_s)
        except (can.CanError, OSError) as exc:
            self.receive_failures += 1
            self._receive_warning.warning("receive failed: %s", exc)
            if self.on_receive_error is not None:
                self.on_receive_error()
            return None

    def decode(self, frame: can.Message) -> DecodeResult | None:
        """The message a received frame stands for (``Decoder.decode_can``; a 29-bit data frame: the DroneCAN
        link's, None while its transfer is under way or when the node does not consume it)."""
        if (
            self.link is not None
            and frame.is_extended_id
            and not frame.is_error_frame
            and not frame.is_remote_frame
            and not frame.is_fd
        ):
            return self.link.take(frame.arbitration_id, frame.data)
        return self.decoder.decode_can(frame)

    def drain(self, take: Callable[[can.Message], object]) -> None:
        """Hand every frame already received to ``take``, without blocking."""
        while (frame := self.recv(0.0)) is not None:
            take(frame)

    def send(self, messages: Iterable[Message], timeout_s: float = 0.0) -> Sequence[Message]:
        """Encode and send each message; returns those whose send failed (each is logged, none raises; nothing is
        allocated when every send goes through)."""
        failed: list[Message] | tuple[()] = ()
        link = self.link
        for msg in messages:
            try:
                frames = None if link is None else link.frames(msg)
                if frames is None:
                    self.bus.send(self.encoder.encode_can(msg), timeout=timeout_s)
                else:
                    for can_id, data in frames:
                        self.bus.send(
                            can.Message(arbitration_id=can_id, data=data, is_extended_id=True), timeout=timeout_s
                        )
                if link is not None and (extra := link.after(msg)):  # NodeStatus, service responses
                    for can_id, data in extra:
                        self.bus.send(
                            can.Message(arbitration_id=can_id, data=data, is_extended_id=True), timeout=timeout_s
                        )
            except (can.CanError, OSError) as exc:
                failed = [*failed, msg]
                self._send_warning.warning("send of %s failed: %s", type(msg).__name__, exc)
        return failed

    def send_frames(self, frames: Iterable[tuple[int, bytes]], timeout_s: float = 0.0) -> int:
        """Send 29-bit data frames (identifier, data) as they are; returns how many sends failed (logged)."""
        failed = 0
        for can_id, data in frames:
            try:
                self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=True), timeout=timeout_s)
            except (can.CanError, OSError) as exc:
                failed += 1
                self._send_warning.warning("send of a DroneCAN frame %#x failed: %s", can_id, exc)
        return failed

    def close(self) -> None:
        """Shut the bus down once; a failure is logged, never raised (the node is stopping anyway)."""
        if self._closed:
            return
        self._closed = True
        try:
            self.bus.shutdown()
        except Exception as exc:
            self.log.warning("closing the bus failed: %s", exc)


def dronecan_link(role: str, settings: ControllerSettings) -> DroneCanLink | None:
    """The DroneCAN side of a node's endpoint (``firmware_py.wire.profile.link_for``), or None when both links are
    on the DBC (the dronecan package is then never imported)."""
    if settings.actuators == "dbc" and settings.attitude == "dbc":
        return None
    from firmware_py.wire.profile import link_for

    return link_for(role, settings)


def install_stop_handlers(stop: Callable[[signal.Signals], None]) -> None:
    """Call ``stop(signal)`` on SIGINT, SIGTERM and SIGHUP instead of dying (the node then stops cleanly)."""

    def handler(signum: int, _frame: object) -> None:
        stop(signal.Signals(signum))

    for sig in STOP_SIGNALS:
        signal.signal(sig, handler)
