"""Encoder / decoder of the duav CAN contract: typed messages <-> 8-byte frames.

Packing uses cantools with the DBC (scaling on, strict); E2E protection uses the
``autosar-e2e`` package (Profile 2, CRC-8H2F over the full 8 bytes, ``length=8``,
DataID chosen by the alive counter).  No CRC is written by hand.

Encoding (``Encoder``)
    The encoder is the single owner of each message's alive counter (0..15, +1
    per successful encode, wraps).  It writes the counter into the frame itself
    and calls ``e2e_p02_protect(..., increment_counter=False)`` so the E2E
    library only computes the CRC.  Values are validated *before* packing: NaN,
    infinities and values outside the DBC ``[min, max]`` (same tolerance as
    cantools, |scale|*1e-6) raise ``ValueError`` naming the signal and the
    range, and the counter is not consumed.  Saturation is the caller's job
    (the safety layer saturates rudders, status counters saturate at the
    sender).  Enumerations must have a ``VAL_`` entry; integer signals must be
    integral.

Decoding (``Decoder``) never raises; it returns ``Accepted`` or ``Rejected``.
    Checks in order: error / remote / extended frame, unknown id, DLC != 8,
    CRC (E2E messages), alive counter, unpack, finiteness, range.  Any
    unexpected exception becomes ``RejectReason.MALFORMED``.

    Alive counter, AUTOSAR E2E Profile 2 receiver semantics with
    MaxDeltaCounter = ``MAX_DELTA_COUNTER`` (3), per message:
    delta = (counter - last_accepted) mod 16

    * no reference (start, or after ``resync``): accepted, becomes the reference
      (Profile 2 "INITIAL");
    * delta 0: repeated frame -> ``STALE_COUNTER`` ("REPEATED");
    * delta 1: ``Accepted(lost_frames=0)`` ("OK");
    * 2 <= delta <= MAX_DELTA_COUNTER: accepted, ``lost_frames = delta - 1``
      added to ``Decoder.lost_frames`` ("OKSOMELOST": a frame lost at 1 kHz is
      tolerable, the value is still fresh);
    * delta > MAX_DELTA_COUNTER: ``COUNTER_JUMP`` ("WRONGSEQUENCE"); the frame's
      counter becomes the new reference, so the next consecutive frame is
      accepted again (one-frame resynchronisation).  The number of lost frames
      is unknown (mod 16) and not counted; the timeout monitor covers outages.

    The reference moves only on accepted frames (and on ``COUNTER_JUMP``); a
    frame failing CRC, counter or range checks does not move it, so the next
    good frame reports it as lost.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import Enum

import can
from cantools.database.can import Signal
from e2e.p02 import e2e_p02_check, e2e_p02_protect

from firmware_py import contract
from firmware_py.messages import (
    BY_FRAME_ID,
    CtrlCmd,
    CtrlFault,
    CtrlState,
    CtrlStatus,
    FeedbackStatus,
    Law,
    Message,
    ModeReq,
    PlantFault,
    PlantStatus,
    Profile,
    RudderCmd,
    YawFeedback,
    YawSetpoint,
    kind_of,
)

FRAME_LENGTH = 8
COUNTER_MODULO = 16
SignalValues = Mapping[str, float | int]


class RejectReason(Enum):
    """Why the decoder refused a frame."""

    ERROR_FRAME = "ERROR_FRAME"
    REMOTE_FRAME = "REMOTE_FRAME"
    EXTENDED_ID = "EXTENDED_ID"
    UNKNOWN_ID = "UNKNOWN_ID"
    WRONG_LENGTH = "WRONG_LENGTH"
    CRC_MISMATCH = "CRC_MISMATCH"
    STALE_COUNTER = "STALE_COUNTER"
    COUNTER_JUMP = "COUNTER_JUMP"
    OUT_OF_RANGE = "OUT_OF_RANGE"
    NOT_FINITE = "NOT_FINITE"
    MALFORMED = "MALFORMED"


@dataclass(frozen=True, slots=True)
class Accepted:
    """A valid frame: the typed message and how many frames were lost before it."""

    message: Message
    lost_frames: int = 0


@dataclass(frozen=True, slots=True)
class Rejected:
    """A refused frame (``frame_id`` is the arbitration id as received)."""

    reason: RejectReason
    frame_id: int
    detail: str


DecodeResult = Accepted | Rejected


# --- typed message <-> signal dict (pure) -----------------------------------------------------------


def to_signals(msg: Message) -> dict[str, float | int]:
    """Application signals of ``msg`` (physical units, enums as ints), without CRC/counter."""
    match msg:
        case CtrlCmd():
            return {"MODE_REQ": int(msg.mode_req), "LAW": int(msg.law), "PROFILE": int(msg.profile)}
        case YawFeedback():
            return {
                "YAW": msg.yaw_deg,
                "YAW_RATE": msg.yaw_rate_deg_s,
                "YAW_FEEDBACK_STATUS": int(msg.status),
            }
        case RudderCmd():
            if len(msg.rudder_deg) != 4:
                raise ValueError(f"RudderCmd.rudder_deg needs 4 values, got {len(msg.rudder_deg)}")
            return {f"RUDDER_{i + 1}": v for i, v in enumerate(msg.rudder_deg)}
        case YawSetpoint():
            return {
                "YAW_REF": msg.yaw_ref_deg,
                "YAW_RATE_REF": msg.yaw_rate_ref_deg_s,
                "YAW_ACC_REF": msg.yaw_acc_ref_deg_s2,
            }
        case CtrlStatus():
            return {
                "STATE": int(msg.state),
                "FAULTS": int(msg.faults),
                "LAW": int(msg.law),
                "OVERRUNS": msg.overruns,
                "MAX_LATENESS_US": msg.max_lateness_us,
                "REJECTED_FRAMES": msg.rejected_frames,
                "YAW_ERROR": msg.yaw_error_deg,
            }
        case PlantStatus():
            return {
                "SIM_TIME": msg.sim_time_s,
                "ACTIVE_FAULTS": int(msg.active_faults),
                "LOCKSTEP": int(msg.lockstep),
                "PLANT_STEP": msg.plant_step,
            }
    raise TypeError(f"not a duav message: {msg!r}")


def _f(values: SignalValues, name: str) -> float:
    return float(values[name])


def _i(values: SignalValues, name: str) -> int:
    return int(values[name])


_FROM_SIGNALS: dict[str, Callable[[SignalValues], Message]] = {
    "CTRL_CMD": lambda v: CtrlCmd(ModeReq(_i(v, "MODE_REQ")), Law(_i(v, "LAW")), Profile(_i(v, "PROFILE"))),
    "YAW_FEEDBACK": lambda v: YawFeedback(
        _f(v, "YAW"), _f(v, "YAW_RATE"), FeedbackStatus(_i(v, "YAW_FEEDBACK_STATUS"))
    ),
    "RUDDER_CMD": lambda v: RudderCmd(
        (_f(v, "RUDDER_1"), _f(v, "RUDDER_2"), _f(v, "RUDDER_3"), _f(v, "RUDDER_4"))
    ),
    "YAW_SETPOINT": lambda v: YawSetpoint(_f(v, "YAW_REF"), _f(v, "YAW_RATE_REF"), _f(v, "YAW_ACC_REF")),
    "CTRL_STATUS": lambda v: CtrlStatus(
        CtrlState(_i(v, "STATE")),
        CtrlFault(_i(v, "FAULTS")),
        Law(_i(v, "LAW")),
        _i(v, "OVERRUNS"),
        _i(v, "MAX_LATENESS_US"),
        _i(v, "REJECTED_FRAMES"),
        _f(v, "YAW_ERROR"),
    ),
    "PLANT_STATUS": lambda v: PlantStatus(
        _f(v, "SIM_TIME"), PlantFault(_i(v, "ACTIVE_FAULTS")), bool(_i(v, "LOCKSTEP")), _i(v, "PLANT_STEP")
    ),
}


def from_signals(message_name: str, values: SignalValues) -> Message:
    """Typed message from decoded physical signal values (extra CRC/counter keys ignored)."""
    return _FROM_SIGNALS[message_name](values)


# --- validation (pure) -------------------------------------------------------------------------------


def signal_problem(message_name: str, sig: Signal, value: float | int) -> tuple[RejectReason, str] | None:
    """Why ``value`` is not a valid physical value of ``sig``, or None if it is."""
    where = f"{message_name}.{sig.name}"
    if isinstance(value, bool):
        value = int(value)
    if not isinstance(value, int | float):
        return RejectReason.MALFORMED, f"{where} = {value!r} is not a number"
    if not math.isfinite(value):
        return RejectReason.NOT_FINITE, f"{where} = {value!r} is not finite"
    lo, hi = float(sig.minimum), float(sig.maximum)  # type: ignore[arg-type]
    tol = abs(float(sig.scale)) * 1e-6  # the tolerance cantools' strict encode uses
    if not lo - tol <= value <= hi + tol:
        return (
            RejectReason.OUT_OF_RANGE,
            f"{where} = {value!r} outside [{lo:.10g}, {hi:.10g}] {sig.unit or ''}".rstrip(),
        )
    if sig.scale == 1 and sig.offset == 0 and value != int(value):
        return RejectReason.OUT_OF_RANGE, f"{where} = {value!r} is not an integer"
    if sig.choices and int(value) not in sig.choices:
        allowed = ", ".join(f"{k}={v}" for k, v in sig.choices.items())
        return RejectReason.OUT_OF_RANGE, f"{where} = {value!r} has no VAL_ entry ({allowed})"
    return None


def first_problem(message_name: str, values: SignalValues) -> tuple[RejectReason, str] | None:
    """The first invalid signal value of a message, or None."""
    msg = contract.message(message_name)
    for name, value in values.items():
        problem = signal_problem(message_name, msg.get_signal_by_name(name), value)
        if problem is not None:
            return problem
    return None


# --- frames (pure) -----------------------------------------------------------------------------------


def encode_frame(msg: Message, counter: int = 0) -> tuple[int, bytes]:
    """(frame id, 8 bytes) of ``msg``; E2E-protected with ``counter`` if the message is protected.

    Raises ``ValueError`` naming the signal and range for NaN / out-of-range values.
    """
    kind = kind_of(msg)
    values = to_signals(msg)
    problem = first_problem(kind.name, values)
    if problem is not None:
        raise ValueError(problem[1])
    protected = contract.is_e2e_protected(kind.name)
    if protected:
        if not 0 <= counter < COUNTER_MODULO:
            raise ValueError(f"E2E counter {counter} outside 0..15")
        values = {**values, contract.crc_signal(kind.name): 0, contract.counter_signal(kind.name): counter}
    data = bytearray(
        contract.load_database().encode_message(kind.frame_id, values, scaling=True, strict=True)
    )
    if protected:
        e2e_p02_protect(
            data, contract.e2e_data_ids(kind.name), length=contract.E2E_LENGTH_BYTES, increment_counter=False
        )
    return kind.frame_id, bytes(data)


def frame_counter(data: bytes) -> int:
    """Alive counter of a protected frame (low nibble of byte 1)."""
    return data[1] & 0x0F


def sequence_delta(last: int | None, counter: int) -> int | None:
    """(counter - last) mod 16, or None if there is no reference yet."""
    return None if last is None else (counter - last) % COUNTER_MODULO


def to_can_message(frame_id: int, data: bytes, timestamp: float = 0.0) -> can.Message:
    """A python-can classical 11-bit data frame."""
    return can.Message(arbitration_id=frame_id, data=data, is_extended_id=False, timestamp=timestamp)


# --- stateful shells ---------------------------------------------------------------------------------


class Encoder:
    """Encodes typed messages; owns the per-message E2E alive counter (0..15)."""

    def __init__(self) -> None:
        self._counters: dict[str, int] = {}

    def next_counter(self, message: Message | type | str) -> int:
        """Counter the next frame of ``message`` will carry."""
        return self._counters.get(kind_of(message).name, 0)

    def encode(self, msg: Message) -> tuple[int, bytes]:
        """(arbitration id, 8 bytes); the counter advances only if encoding succeeds."""
        name = kind_of(msg).name
        counter = self._counters.get(name, 0)
        frame = encode_frame(msg, counter)
        if contract.is_e2e_protected(name):
            self._counters[name] = (counter + 1) % COUNTER_MODULO
        return frame

    def encode_can(self, msg: Message, timestamp: float = 0.0) -> can.Message:
        """``encode`` wrapped in a ``can.Message``."""
        return to_can_message(*self.encode(msg), timestamp=timestamp)


class Decoder:
    """Validates and decodes frames; never raises.  See the module docstring for the policy."""

    def __init__(self, max_delta_counter: int = contract.MAX_DELTA_COUNTER) -> None:
        if not 1 <= max_delta_counter < COUNTER_MODULO:
            raise ValueError("max_delta_counter must be 1..15")
        self.max_delta_counter = max_delta_counter
        self.rejections: collections.Counter[RejectReason] = collections.Counter()
        self.lost_frames = 0
        self._last: dict[str, int] = {}

    def reset_counters(self) -> None:
        """Zero the rejection and lost-frame statistics (sequence state is kept)."""
        self.rejections.clear()
        self.lost_frames = 0

    def resync(self, message: Message | type | str | None = None) -> None:
        """Forget the counter reference of one message (or all): the next frame is the new reference."""
        if message is None:
            self._last.clear()
        else:
            self._last.pop(kind_of(message).name, None)

    def decode_can(self, frame: can.Message) -> DecodeResult:
        """``decode`` of a python-can message."""
        return self.decode(
            frame.arbitration_id,
            bytes(frame.data),
            frame.is_extended_id,
            frame.is_remote_frame,
            frame.is_error_frame,
        )

    def decode(
        self,
        arbitration_id: int,
        data: bytes,
        is_extended_id: bool = False,
        is_remote: bool = False,
        is_error: bool = False,
    ) -> DecodeResult:
        """Accepted(message, lost_frames) or Rejected(reason, frame_id, detail); counts rejections."""
        try:
            result = self._decode(arbitration_id, data, is_extended_id, is_remote, is_error)
        except Exception as exc:  # the decoder must never raise on bus input
            result = Rejected(
                RejectReason.MALFORMED, _safe_int(arbitration_id), f"{type(exc).__name__}: {exc}"
            )
        if isinstance(result, Rejected):
            self.rejections[result.reason] += 1
        else:
            self.lost_frames += result.lost_frames
        return result

    def _decode(
        self, frame_id: int, data: bytes, is_extended_id: bool, is_remote: bool, is_error: bool
    ) -> DecodeResult:
        def reject(reason: RejectReason, detail: str) -> Rejected:
            return Rejected(reason, frame_id, detail)

        if is_error:
            return reject(RejectReason.ERROR_FRAME, "CAN error frame")
        if is_remote:
            return reject(RejectReason.REMOTE_FRAME, "remote frames are not used")
        if is_extended_id:
            return reject(RejectReason.EXTENDED_ID, f"29-bit id 0x{frame_id:08X}; contract is 11-bit only")
        kind = BY_FRAME_ID.get(frame_id)
        if kind is None:
            return reject(RejectReason.UNKNOWN_ID, f"id 0x{frame_id:03X} is not in the contract")
        payload = bytes(data)
        if len(payload) != FRAME_LENGTH:
            return reject(RejectReason.WRONG_LENGTH, f"{kind.name}: {len(payload)} bytes, expected 8")
        delta: int | None = None
        protected = contract.is_e2e_protected(kind.name)
        if protected:
            if not e2e_p02_check(payload, contract.e2e_data_ids(kind.name), length=contract.E2E_LENGTH_BYTES):
                return reject(RejectReason.CRC_MISMATCH, f"{kind.name}: E2E P02 CRC mismatch")
            counter = frame_counter(payload)
            delta = sequence_delta(self._last.get(kind.name), counter)
            if delta == 0:
                return reject(RejectReason.STALE_COUNTER, f"{kind.name}: counter {counter} repeated")
            if delta is not None and delta > self.max_delta_counter:
                self._last[kind.name] = counter  # resync on the jump; next consecutive frame is accepted
                return reject(
                    RejectReason.COUNTER_JUMP,
                    f"{kind.name}: counter jumped by {delta} (max {self.max_delta_counter}); resynchronised",
                )
        values = contract.load_database().decode_message(
            frame_id, payload, decode_choices=False, scaling=True
        )
        app = {
            k: v
            for k, v in values.items()
            if k not in (contract.crc_signal(kind.name), contract.counter_signal(kind.name))
        }
        problem = first_problem(kind.name, app)  # type: ignore[arg-type]
        if problem is not None:
            return reject(*problem)
        message = from_signals(kind.name, app)  # type: ignore[arg-type]
        if protected:
            self._last[kind.name] = frame_counter(payload)
        return Accepted(message, 0 if delta is None else delta - 1)


def _safe_int(value: object) -> int:
    try:
        return int(value)  # type: ignore[call-overload]
    except Exception:
        return -1
