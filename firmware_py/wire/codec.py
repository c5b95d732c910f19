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
    cantools, abs(scale)*1e-6) raise ``ValueError`` naming the signal and the
    range, and the counter is not consumed.  Saturation is the caller's job
    (the safety layer saturates rudders, status counters saturate at the
    sender).  Enumerations must have a ``VAL_`` entry; integer signals must be
    integral.

Packing (both directions) is generated from the DBC at start-up, per message (``Layout``): each signal's shift,
mask and sign, its allowed raw range and choices, and cantools' own scaling; a message the generated codec does not
cover (a big-endian, float or multiplexed signal, a scaled enumeration) is packed by cantools. The generated codec
is proven equal to cantools on every frame of the receive fuzz corpus (``tests/unit/test_codec_generated.py``);
``Encoder(generated=False)`` and ``Decoder(generated=False)`` use cantools alone.

Decoding (``Decoder``) never raises; it returns ``Accepted`` or ``Rejected``.
    Checks in order: error / remote / extended / FD frame, unknown id, length != 8 or DLC != 8,
    CRC (E2E messages), alive counter, unpack, finiteness, range (on the raw
    integers where the codec is generated).  Any unexpected exception becomes
    ``RejectReason.MALFORMED``.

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
      counter is remembered as the jump, and the reference is kept: the next
      frame is accepted if it follows the reference (delta 1..MAX_DELTA_COUNTER,
      as above) or, failing that, if it follows the jump by exactly one (one-frame
      resynchronisation, ``lost_frames=0``: how many were lost in the jump is
      unknown mod 16; the timeout monitor covers outages); a repeat of the jump
      is ``STALE_COUNTER``.  Keeping the reference is what makes a replayed old
      frame harmless: a replay does not move it, so the genuine frame after it is
      still accepted (a replay that became the reference would make that genuine
      frame a jump of its own, and lose it).

    The reference moves only on accepted frames; a frame failing CRC, counter or
    range checks does not move it, so the next good frame reports it as lost.
"""

from __future__ import annotations

import collections
import functools
import math
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields, replace
from enum import Enum, Flag

import can
from cantools.database.can import Message as DbcMessage
from cantools.database.can import Signal
from cantools.database.conversion import LinearConversion
from e2e.p02 import e2e_p02_check, e2e_p02_protect

from firmware_py.wire import dbc
from firmware_py.wire.messages import MESSAGE_TYPES, Message, message_name

FRAME_LENGTH = 8
COUNTER_MODULO = 16
#: Largest accepted alive-counter step (AUTOSAR Profile 2 MaxDeltaCounter).
MAX_DELTA_COUNTER = 3
SignalValues = Mapping[str, float | int]


class RejectReason(Enum):
    """Why the decoder refused a frame."""

    ERROR_FRAME = "ERROR_FRAME"
    REMOTE_FRAME = "REMOTE_FRAME"
    EXTENDED_ID = "EXTENDED_ID"
    FD_FRAME = "FD_FRAME"
    UNKNOWN_ID = "UNKNOWN_ID"
    WRONG_LENGTH = "WRONG_LENGTH"
    CRC_MISMATCH = "CRC_MISMATCH"
    STALE_COUNTER = "STALE_COUNTER"
    COUNTER_JUMP = "COUNTER_JUMP"
    OUT_OF_RANGE = "OUT_OF_RANGE"
    NOT_FINITE = "NOT_FINITE"
    MALFORMED = "MALFORMED"


class Accepted(typing.NamedTuple):  # immutable like the messages, and built in C: one per frame received
    """A valid frame: the typed message, how many frames were lost before it, and its identifier."""

    message: Message
    lost_frames: int = 0
    frame_id: int = -1


class Rejected(typing.NamedTuple):
    """A refused frame (``frame_id`` is the arbitration id as received)."""

    reason: RejectReason
    frame_id: int
    detail: str


DecodeResult = Accepted | Rejected


# --- one message's mapping, prepared once from its dataclass and the DBC ------------------------------------
#
# Everything the per-frame path needs is worked out here once per message (which signals a field carries, how a
# decoded value becomes the field's type, which signals can break the contract at all), so that a frame costs the
# libraries' packing and E2E check plus a few comparisons.


def _bit_field(sig: Signal) -> tuple[int, int]:
    """The raw integers the signal's bits hold (two's complement where signed)."""
    half = 1 << (sig.length - 1)
    return (-half, half - 1) if sig.is_signed else (0, (half << 1) - 1)


def _representable(sig: Signal) -> tuple[float, float]:
    """The physical range the signal's raw bits can carry (an IEEE float signal: everything, NaN included)."""
    if sig.is_float:
        return -math.inf, math.inf
    lo, hi = _bit_field(sig)
    a, b = lo * sig.scale + sig.offset, hi * sig.scale + sig.offset
    return min(a, b), max(a, b)


def _converter(annotation: object, sig: Signal) -> Callable[[float | int], object]:
    """How a decoded value becomes the field's type: enumerations by a table of their valid values."""
    if annotation is float:
        return float
    if annotation is bool:
        return bool
    if isinstance(annotation, type) and issubclass(annotation, Enum):  # IntEnum, IntFlag: every valid raw value
        lo, hi = int(sig.minimum), int(sig.maximum)  # type: ignore[arg-type]
        valid = range(lo, hi + 1) if issubclass(annotation, Flag) else [v for v in sig.choices if lo <= v <= hi]
        table = {v: annotation(v) for v in valid}  # (an enumeration's table: its VAL_ entries, however wide its field)
        return table.__getitem__
    if annotation is int:
        return int
    raise TypeError(f"unsupported message field type {annotation!r}")


def _raw_interval(sig: Signal, lo: float, hi: float) -> tuple[int, int]:
    """The raw values of ``sig`` whose physical value (cantools' arithmetic, ``raw * scale + offset``) lies in
    ``[lo, hi]``: an interval, the value being monotonic in the raw value (empty: low > high)."""
    r_min, r_max = _bit_field(sig)

    def inside(raw: int) -> bool:
        return lo <= raw * sig.scale + sig.offset <= hi

    guess = round(((lo + hi) / 2 - sig.offset) / sig.scale) if math.isfinite(lo + hi) else 0
    mid = next((r for r in range(guess - 2, guess + 3) if r_min <= r <= r_max and inside(r)), None)
    if mid is None:
        mid = next((r for r in (r_min, r_max) if inside(r)), None)
    if mid is None:
        return 1, 0

    def edge(inner: int, outer: int) -> int:  # the last raw value inside from ``inner`` towards ``outer``
        if inside(outer):
            return outer
        while abs(outer - inner) > 1:
            between = (inner + outer) // 2
            inner, outer = (between, outer) if inside(between) else (inner, between)
        return inner

    return edge(mid, r_min), edge(mid, r_max)


@dataclass(frozen=True)
class Layout:
    """One message's packing, generated from the DBC at start-up (little-endian integer signals, one frame of 8
    bytes): per application signal, in field order, where its bits sit, what raw values the contract allows and how
    cantools scales them.

    ``unpack``: (signal, shift, mask, sign bit (0: unsigned), checked, raw low, raw high, raw choices or None, scale,
    offset, converter); ``checked`` is false for a signal whose raw bits cannot leave the contract.
    ``pack``: (shift, mask, scale, offset, to_raw): cantools' linear conversion ``round((value - offset) / scale)``
    written out where the signal has one (``to_raw`` None), else cantools' own ``numeric_scaled_to_raw``.
    ``counter_shift``: where the alive counter sits. ``sizes``: signals per field (all 1: the fields are the signals).
    """

    unpack: tuple[
        tuple[str, int, int, int, bool, int, int, frozenset[int] | None, float, float, Callable[[float | int], object]],
        ...,
    ]
    pack: tuple[tuple[int, int, float, float, Callable[[float], int | float] | None], ...]
    counter_shift: int
    sizes: tuple[int, ...]


def _layout(
    message: DbcMessage,
    fields_: tuple[tuple[str, tuple[str, ...]], ...],
    converters: tuple[Callable[[float | int], object], ...],
    checks: list[tuple[str, float, float, frozenset[int] | None]],
    counter: str,
) -> Layout | None:
    """The generated packing of ``message``, or None where cantools must pack it (see the module docstring)."""
    if message.length != FRAME_LENGTH or message.is_multiplexed() or message.is_container:
        return None
    for sig in message.signals:
        if sig.byte_order != "little_endian" or sig.is_float or (sig.choices and (sig.scale != 1 or sig.offset != 0)):
            return None
    checked = {name: (lo, hi, choices) for name, lo, hi, choices in checks}
    unpack, pack = [], []
    for (_, names), convert in zip(fields_, converters, strict=True):
        for name in names:
            sig = message.get_signal_by_name(name)
            mask = (1 << sig.length) - 1
            sign = 1 << (sig.length - 1) if sig.is_signed else 0
            lo, hi, choices = checked.get(name, (-math.inf, math.inf, None))
            raw_lo, raw_hi = _raw_interval(sig, lo, hi)
            unpack.append(
                (
                    name,
                    sig.start,
                    mask,
                    sign,
                    name in checked,
                    raw_lo,
                    raw_hi,
                    choices,
                    sig.scale,
                    sig.offset,
                    convert if len(names) == 1 else float,
                )
            )
            linear = type(sig.conversion) is LinearConversion and not sig.is_float
            to_raw = None if linear else sig.conversion.numeric_scaled_to_raw
            pack.append((sig.start, mask, sig.scale, sig.offset, to_raw))
    counter_shift = message.get_signal_by_name(counter).start if counter else 0
    return Layout(tuple(unpack), tuple(pack), counter_shift, tuple(len(names) for _, names in fields_))


@dataclass(frozen=True)
class MessageSpec:
    """One message of the contract: its class, DBC message, E2E DataIDs and field <-> signal mapping."""

    cls: type
    name: str
    frame_id: int
    dbc_message: DbcMessage
    data_ids: bytes | None  # None: not E2E protected
    fields: tuple[tuple[str, tuple[str, ...]], ...]  # (field, its signals)
    converters: tuple[Callable[[float | int], object], ...]  # per field (single-signal fields)
    decode_checks: tuple[tuple[str, float, float, frozenset[int] | None], ...]  # signals a frame can get wrong
    # every application signal: (signal, low, high, integral, choices, raw low, raw high: what its bits hold)
    encode_checks: tuple[tuple[str, float, float, bool, frozenset[int] | None, int | float, int | float], ...]
    crc: str = ""
    counter: str = ""
    # (signal, converter) per field when every field carries one signal, else None
    single_fields: tuple[tuple[str, Callable[[float | int], object]], ...] | None = None
    layout: Layout | None = None  # the generated packing (None: cantools packs this message)

    @property
    def protected(self) -> bool:
        return self.data_ids is not None

    def unpacked(self, payload: bytes | bytearray) -> Message | tuple[RejectReason, str]:
        """The typed message of an 8-byte payload, or the problem of the first signal outside the contract (checked
        on the raw integer; the problem names its physical value as cantools scales it). Generated codec only."""
        layout = self.layout
        x = int.from_bytes(payload, "little")
        args = []
        for name, shift, mask, sign, checked, lo, hi, choices, scale, offset, convert in layout.unpack:  # type: ignore
            raw = (x >> shift) & mask
            if raw & sign:  # two's complement
                raw -= sign << 1
            if checked and (not lo <= raw <= hi or (choices is not None and raw not in choices)):
                return signal_problem(
                    self.name,
                    self.dbc_message.get_signal_by_name(name),  # type: ignore[return-value]
                    raw * scale + offset,
                )
            args.append(convert(raw * scale + offset))
        if self.single_fields is not None:
            return self.cls(*args)  # type: ignore[no-any-return]
        grouped, k = [], 0
        for n in layout.sizes:  # type: ignore[union-attr]
            grouped.append(args[k] if n == 1 else tuple(args[k : k + n]))
            k += n
        return self.cls(*grouped)  # type: ignore[no-any-return]

    def packed(self, msg: Message, counter: int) -> bytearray:
        """The 8 bytes of ``msg`` with ``counter`` in its alive-counter bits and a zero CRC (``encode_frame``'s
        checks, in its order). Generated codec only."""
        layout = self.layout
        values: list[object] = []
        for attr, names in self.fields:
            value = getattr(msg, attr)
            if len(names) == 1:
                values.append(int(value) if isinstance(value, int) else value)
            elif len(value) != len(names):
                raise ValueError(f"{self.cls.__name__}.{attr} needs {len(names)} values, got {len(value)}")
            else:
                values.extend(value)
        x = 0
        for v, (name, lo, hi, integral, choices, raw_lo, raw_hi), (shift, mask, scale, offset, to_raw) in zip(
            values, self.encode_checks, layout.pack, strict=True
        ):  # type: ignore[union-attr]
            if type(v) is not float and (isinstance(v, bool) or not isinstance(v, (int, float))):
                raise ValueError(f"{self.name}.{name} = {v!r} is not a number")
            if not lo <= v <= hi or (integral and v != int(v)) or (choices is not None and v not in choices):
                raise ValueError(signal_problem(self.name, self.dbc_message.get_signal_by_name(name), v)[1])
            raw = round((v - offset) / scale) if to_raw is None else to_raw(v)
            if not raw_lo <= raw <= raw_hi:  # a DBC range wider than the bit field: never wrap a value
                raise ValueError(signal_problem(self.name, self.dbc_message.get_signal_by_name(name), v)[1])
            x |= (raw & mask) << shift
        if self.data_ids is not None:
            if not 0 <= counter < COUNTER_MODULO:
                raise ValueError(f"E2E counter {counter} outside 0..15")
            x |= counter << layout.counter_shift  # type: ignore[union-attr]
        return bytearray(x.to_bytes(FRAME_LENGTH, "little"))

    def to_signals(self, msg: Message) -> dict[str, float | int]:
        """The application signals of ``msg`` in physical units (enums and flags as ints)."""
        out: dict[str, float | int] = {}
        for attr, names in self.fields:
            value = getattr(msg, attr)
            if len(names) == 1:
                out[names[0]] = int(value) if isinstance(value, int) else value
            else:
                if len(value) != len(names):
                    raise ValueError(f"{self.cls.__name__}.{attr} needs {len(names)} values, got {len(value)}")
                out.update(zip(names, value, strict=True))
        return out

    def from_signals(self, values: SignalValues) -> Message:
        """The typed message of decoded physical values (CRC and counter keys are ignored)."""
        if self.single_fields is not None:  # every field one signal (all but RUDDER_CMD): one pass
            return self.cls(*[convert(values[name]) for name, convert in self.single_fields])  # type: ignore[no-any-return]
        args = [
            convert(values[names[0]]) if len(names) == 1 else tuple(float(values[s]) for s in names)
            for (_, names), convert in zip(self.fields, self.converters, strict=True)
        ]
        return self.cls(*args)  # type: ignore[no-any-return]

    def problem(self, values: SignalValues) -> tuple[RejectReason, str] | None:
        """The first invalid application signal value, or None."""
        for name, value in values.items():
            found = signal_problem(self.name, self.dbc_message.get_signal_by_name(name), value)
            if found is not None:
                return found
        return None

    def encode_problem(self, values: SignalValues) -> tuple[RejectReason, str] | None:
        """``problem`` of values about to be sent: in range (NaN is not), integral where the scale is 1, a ``VAL_``
        entry for an enumeration; the slow path only names what failed."""
        for name, lo, hi, integral, choices, raw_lo, raw_hi in self.encode_checks:
            v = values[name]
            if type(v) is not float and (isinstance(v, bool) or not isinstance(v, (int, float))):
                return RejectReason.MALFORMED, f"{self.name}.{name} = {v!r} is not a number"
            sig = self.dbc_message.get_signal_by_name(name)
            if (
                not lo <= v <= hi
                or (integral and v != int(v))
                or (choices is not None and v not in choices)
                or not raw_lo <= sig.conversion.numeric_scaled_to_raw(v) <= raw_hi
            ):
                return signal_problem(self.name, sig, v)
        return None

    def decoded_problem(self, values: SignalValues) -> tuple[RejectReason, str] | None:
        """``problem`` of a decoded frame: only the signals whose raw bits can leave the contract are checked
        (decoded values are finite, and integral where the scale is 1)."""
        for name, lo, hi, choices in self.decode_checks:
            v = values[name]
            if not lo <= v <= hi or (choices is not None and v not in choices):
                return signal_problem(self.name, self.dbc_message.get_signal_by_name(name), v)
        return None


def _spec(cls: type) -> MessageSpec:
    name = message_name(cls)
    message = dbc.message(name)
    hints = typing.get_type_hints(cls)
    fields_ = tuple((f.name, tuple(f.metadata["signals"])) for f in fields(cls))
    converters = tuple(
        _converter(hints[attr], message.get_signal_by_name(names[0])) if len(names) == 1 else float
        for attr, names in fields_
    )
    checks, encode_checks = [], []
    for _, names in fields_:
        for s in names:
            sig = message.get_signal_by_name(s)
            lo, hi = dbc.signal_range(name, s)  # (a signal without [min|max] is refused here, by name)
            tol = abs(float(sig.scale)) * 1e-6  # the tolerance cantools' strict encode uses
            raw_lo, raw_hi = _representable(sig)
            choices = frozenset(sig.choices) if sig.choices else None
            inside = range(math.ceil(lo - tol), math.floor(hi + tol) + 1)  # the integers of the range
            gaps = choices is not None and sum(v in inside for v in choices) < len(inside)  # one without VAL_
            if lo - tol > raw_lo or hi + tol < raw_hi or gaps or sig.is_float:
                checks.append((s, lo - tol, hi + tol, choices if gaps else None))
            bits = (-math.inf, math.inf) if sig.is_float else _bit_field(sig)
            encode_checks.append((s, lo - tol, hi + tol, sig.scale == 1 and sig.offset == 0, choices, *bits))
    data_ids = dbc.e2e_data_ids(name)
    crc, counter = (dbc.crc_signal(name), dbc.counter_signal(name)) if data_ids is not None else ("", "")
    single = (
        tuple((names[0], c) for (_, names), c in zip(fields_, converters, strict=True))
        if all(len(names) == 1 for _, names in fields_)
        else None
    )
    return MessageSpec(
        cls,
        name,
        message.frame_id,
        message,
        data_ids,
        fields_,
        converters,
        tuple(checks),
        tuple(encode_checks),
        crc,
        counter,
        single,
        _layout(message, fields_, converters, checks, counter),
    )


@functools.cache
def specs() -> dict[type, MessageSpec]:
    """Every message's spec, by class (built once per process from the DBC)."""
    return {cls: _spec(cls) for cls in MESSAGE_TYPES}


@functools.cache
def specs_by_id() -> dict[int, MessageSpec]:
    return {s.frame_id: s for s in specs().values()}


def spec_of(message: Message | type | str) -> MessageSpec:
    """The spec of a message instance, a message class or a DBC message name."""
    if isinstance(message, str):
        for s in specs().values():
            if s.name == message:
                return s
        raise KeyError(f"no message {message!r} in the contract")
    return specs()[message if isinstance(message, type) else type(message)]


# --- validation (pure) -------------------------------------------------------------------------------------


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
    if not sig.is_float:  # a DBC range wider than the bit field: what the bits cannot carry is not sent
        raw, (raw_lo, raw_hi) = sig.conversion.numeric_scaled_to_raw(value), _bit_field(sig)
        if not raw_lo <= raw <= raw_hi:
            return RejectReason.OUT_OF_RANGE, f"{where} = {value!r} is raw {raw}, beyond its {sig.length}-bit field"
    return None


# --- frames (pure) -----------------------------------------------------------------------------------------


def encode_frame(msg: Message, counter: int = 0) -> tuple[int, bytes]:
    """(frame id, 8 bytes) of ``msg``; E2E-protected with ``counter`` if the message is protected.

    Raises ``ValueError`` naming the signal and range for NaN / out-of-range values.
    """
    return _encode(spec_of(msg), msg, counter)


def _encode(spec: MessageSpec, msg: Message, counter: int) -> tuple[int, bytes]:
    return spec.frame_id, bytes(_frame_data(spec, msg, counter))


def _frame_data(spec: MessageSpec, msg: Message, counter: int) -> bytearray:
    """The 8 bytes of ``msg``, E2E-protected with ``counter`` if the message is protected."""
    if spec.layout is not None:  # the generated codec
        data = spec.packed(msg, counter)
        if spec.data_ids is not None:
            e2e_p02_protect(data, spec.data_ids, length=FRAME_LENGTH, increment_counter=False)
        return data
    values = spec.to_signals(msg)
    problem = spec.encode_problem(values)
    if problem is not None:
        raise ValueError(problem[1])
    if spec.data_ids is not None:
        if not 0 <= counter < COUNTER_MODULO:
            raise ValueError(f"E2E counter {counter} outside 0..15")
        values[spec.crc] = 0
        values[spec.counter] = counter
    data = bytearray(spec.dbc_message.encode(values, scaling=True, strict=False))  # checked above, more clearly
    if spec.data_ids is not None:
        e2e_p02_protect(data, spec.data_ids, length=FRAME_LENGTH, increment_counter=False)
    return data


def frame_counter(data: bytes) -> int:
    """Alive counter of a protected frame (low nibble of byte 1)."""
    return data[1] & 0x0F


def sequence_delta(last: int | None, counter: int) -> int | None:
    """(counter - last) mod 16, or None if there is no reference yet."""
    return None if last is None else (counter - last) % COUNTER_MODULO


def to_can_message(frame_id: int, data: bytes, timestamp: float = 0.0) -> can.Message:
    """A python-can classical 11-bit data frame."""
    return can.Message(arbitration_id=frame_id, data=data, is_extended_id=False, timestamp=timestamp)


# --- stateful shells ---------------------------------------------------------------------------------------


def _packing(by_key: dict[typing.Any, MessageSpec], generated: bool) -> dict[typing.Any, MessageSpec]:
    """``by_key`` (the specs by class or by id) with their generated packing, or (``generated=False``) with cantools
    packing every message."""
    return by_key if generated else {key: replace(s, layout=None) for key, s in by_key.items()}


class Encoder:
    """Encodes typed messages; owns the per-message E2E alive counter (0..15). ``generated=False``: cantools packs
    every message (the reference the generated codec is proven against)."""

    def __init__(self, generated: bool = True) -> None:
        self._counters: dict[str, int] = {}
        self._specs = _packing(specs(), generated)

    def next_counter(self, message: Message | type | str) -> int:
        """Counter the next frame of ``message`` will carry."""
        return self._counters.get(spec_of(message).name, 0)

    def _data(self, msg: Message) -> tuple[MessageSpec, bytearray]:
        """The spec and the protected bytes of ``msg``; the counter advances only if encoding succeeds."""
        spec = self._specs[type(msg)]
        counter = self._counters.get(spec.name, 0)
        data = _frame_data(spec, msg, counter)
        if spec.data_ids is not None:
            self._counters[spec.name] = (counter + 1) % COUNTER_MODULO
        return spec, data

    def encode(self, msg: Message) -> tuple[int, bytes]:
        """(arbitration id, 8 bytes); the counter advances only if encoding succeeds."""
        spec, data = self._data(msg)
        return spec.frame_id, bytes(data)

    def encode_can(self, msg: Message, timestamp: float = 0.0) -> can.Message:
        """``encode`` as a python-can classical 11-bit data frame."""
        spec, data = self._data(msg)
        return can.Message(arbitration_id=spec.frame_id, data=data, is_extended_id=False, timestamp=timestamp)


class Decoder:
    """Validates and decodes frames; never raises.  See the module docstring for the policy."""

    def __init__(self, max_delta_counter: int = MAX_DELTA_COUNTER, generated: bool = True) -> None:
        if not 1 <= max_delta_counter < COUNTER_MODULO:
            raise ValueError("max_delta_counter must be 1..15")
        self.max_delta_counter = max_delta_counter
        self.rejections: collections.Counter[RejectReason] = collections.Counter()
        self.lost_frames = 0
        self._last: dict[str, int] = {}  # the reference: the counter last accepted, per message
        self._jump: dict[str, int] = {}  # the counter of the last COUNTER_JUMP since then, per message
        self._specs = _packing(specs_by_id(), generated)

    def reset_counters(self) -> None:
        """Zero the rejection and lost-frame statistics (sequence state is kept)."""
        self.rejections.clear()
        self.lost_frames = 0

    def resync(self, message: Message | type | str | None = None) -> None:
        """Forget the counter reference of one message (or all): the next frame is the new reference."""
        if message is None:
            self._last.clear()
            self._jump.clear()
        else:
            name = spec_of(message).name
            self._last.pop(name, None)
            self._jump.pop(name, None)

    def decode_can(self, frame: can.Message) -> DecodeResult:
        """``decode`` of a python-can message."""
        try:
            result = self._decode(
                frame.arbitration_id,
                frame.data,
                frame.is_extended_id,
                frame.is_remote_frame,
                frame.is_error_frame,
                frame.is_fd,
                frame.dlc,
            )
        except Exception as exc:  # the decoder must never raise on bus input
            result = _malformed(getattr(frame, "arbitration_id", -1), exc)
        return self._count(result)

    def decode(
        self,
        arbitration_id: int,
        data: bytes,
        is_extended_id: bool = False,
        is_remote: bool = False,
        is_error: bool = False,
        is_fd: bool = False,
        dlc: int | None = None,
    ) -> DecodeResult:
        """Accepted(message, lost_frames) or Rejected(reason, frame_id, detail); counts rejections.

        ``dlc`` is the frame's DLC field as received (None: the length of ``data``).
        """
        try:
            result = self._decode(arbitration_id, data, is_extended_id, is_remote, is_error, is_fd, dlc)
        except Exception as exc:  # the decoder must never raise on bus input
            result = _malformed(arbitration_id, exc)
        return self._count(result)

    def _count(self, result: DecodeResult) -> DecodeResult:
        if isinstance(result, Rejected):
            self.rejections[result.reason] += 1
        else:
            self.lost_frames += result.lost_frames
        return result

    def _decode(
        self,
        frame_id: int,
        data: bytes,
        is_extended_id: bool,
        is_remote: bool,
        is_error: bool,
        is_fd: bool,
        dlc: int | None,
    ) -> DecodeResult:
        if is_error:
            return Rejected(RejectReason.ERROR_FRAME, frame_id, "CAN error frame")
        if is_remote:
            return Rejected(RejectReason.REMOTE_FRAME, frame_id, "remote frames are not used")
        if is_extended_id:
            return Rejected(RejectReason.EXTENDED_ID, frame_id, f"29-bit id 0x{frame_id:08X}; contract is 11-bit only")
        if is_fd:
            return Rejected(
                RejectReason.FD_FRAME, frame_id, f"CAN FD frame on id 0x{frame_id:03X}; contract is classical CAN"
            )
        spec = self._specs.get(frame_id)
        if spec is None:
            return Rejected(RejectReason.UNKNOWN_ID, frame_id, f"id 0x{frame_id:03X} is not in the contract")
        payload = data if type(data) is bytearray or type(data) is bytes else bytes(data)  # (no copy of a frame's)
        if len(payload) != FRAME_LENGTH:
            return Rejected(RejectReason.WRONG_LENGTH, frame_id, f"{spec.name}: {len(payload)} bytes, expected 8")
        if dlc is not None and dlc != FRAME_LENGTH:
            return Rejected(
                RejectReason.WRONG_LENGTH,
                frame_id,
                f"{spec.name}: DLC {dlc} with {len(payload)} data bytes, expected DLC 8",
            )
        delta: int | None = None
        if spec.data_ids is not None:
            if not e2e_p02_check(payload, spec.data_ids, length=FRAME_LENGTH):
                return Rejected(RejectReason.CRC_MISMATCH, frame_id, f"{spec.name}: E2E P02 CRC mismatch")
            counter = payload[1] & 0x0F
            last = self._last.get(spec.name)
            delta = None if last is None else (counter - last) % COUNTER_MODULO
            if delta == 0:
                return Rejected(RejectReason.STALE_COUNTER, frame_id, f"{spec.name}: counter {counter} repeated")
            if delta is not None and delta > self.max_delta_counter:
                jump = self._jump.get(spec.name)
                step = None if jump is None else (counter - jump) % COUNTER_MODULO
                if step == 0:
                    return Rejected(
                        RejectReason.STALE_COUNTER, frame_id, f"{spec.name}: counter {counter} repeated (the last jump)"
                    )
                if step != 1:  # the reference stays: a replayed old frame must not cost the genuine one after it
                    self._jump[spec.name] = counter
                    return Rejected(
                        RejectReason.COUNTER_JUMP,
                        frame_id,
                        f"{spec.name}: counter jumped by {delta} "
                        f"(max {self.max_delta_counter}); the next frame after it resynchronises",
                    )
                delta = 1  # the frame after the jump: resynchronised (frames lost in the jump unknown mod 16)
        if spec.layout is not None:  # the generated codec: checks on the raw integers
            message = spec.unpacked(payload)
            if type(message) is tuple:
                return Rejected(message[0], frame_id, message[1])
        else:
            values = spec.dbc_message.decode(payload, decode_choices=False, scaling=True)
            problem = spec.decoded_problem(values)  # type: ignore[arg-type]
            if problem is not None:
                return Rejected(problem[0], frame_id, problem[1])
            message = spec.from_signals(values)  # type: ignore[arg-type]
        if spec.data_ids is not None:
            self._last[spec.name] = counter
            if self._jump:
                self._jump.pop(spec.name, None)
        return Accepted(message, 0 if delta is None else delta - 1, frame_id)


def _malformed(arbitration_id: object, exc: Exception) -> Rejected:
    """What a frame that made the decoder raise is: MALFORMED, with its id where it has one (else -1)."""
    try:
        frame_id = int(arbitration_id)  # type: ignore[call-overload]
    except Exception:
        frame_id = -1
    return Rejected(RejectReason.MALFORMED, frame_id, f"{type(exc).__name__}: {exc}")
