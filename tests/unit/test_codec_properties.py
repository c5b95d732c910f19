"""The codec generated from the DBC (``codec._spec``, ``_layout``, ``_raw_interval``) against cantools itself, on
arbitrary signals (issue 31).

The project's one DBC never reaches the corners of the generation (a 1- or 64-bit field, a range wider than the bit
field, a negative scale, a field at bit 0 or ending at bit 63), so these tests build cantools ``Signal`` /
``Message`` / ``Database`` objects in memory, hand them to the codec exactly as the DBC would (``dbc.database``
patched for the duration of one example) and check, for every raw value drawn:

* decoding: the frame is accepted exactly when the physical value cantools decodes lies in the contract's range
  (``[minimum, maximum]`` widened by cantools' tolerance ``|scale| * 1e-6``, and a ``VAL_`` entry for an
  enumeration), with the field types the message declares; a refusal names the first signal outside, with the
  text the cantools path gives;
* encoding: a physical value is refused exactly when it lies outside that range or outside what the bit field can
  carry (cantools itself cannot pack it), integral where the scale is 1, and is packed to the bytes cantools packs;
* big-endian signals (the generated codec does not cover them) fall back to cantools with the same contract, and a
  signal without ``[min|max]`` is refused at start-up with its name;
* the E2E alive-counter checks at their edges (the wrap 15 -> 0, a jump of exactly ``max_delta_counter`` and one
  more, the first frame after a reset) on every protected message of the contract.

Every example is bounded (``max_examples``, derandomised, no deadline): the module runs in a few seconds.

Mutants of ``firmware_py/wire/codec.py`` left alive because the code they change behaves the same on every input
(found among the first codec mutants judged; the runs and their figures are in ``docs/mutation-testing.md``):

* ``Decoder.decode_can``: ``getattr(frame, "arbitration_id", -1)`` with the default ``None``: ``_malformed`` turns
  an id ``int()`` refuses into -1, the same frame id;
* ``MessageSpec.encode_problem`` (and ``packed``): ``type(v) is not float`` as ``type(None) is not float``: the type
  test only skips, for a float, the ``isinstance`` tests, which a float passes anyway;
* ``MessageSpec.packed``: ``zip(values, self.encode_checks, layout.pack, strict=True)`` with ``strict`` None, False
  or left out: ``values`` has one entry per signal (a tuple of the wrong length is refused before), as the other two;
* ``MessageSpec.to_signals``: ``zip(names, value, strict=True)`` with ``strict`` False, None or left out: the line
  before refuses a tuple of the wrong length, so the lengths are always equal;
* ``MessageSpec.from_signals``: ``zip(self.fields, self.converters, strict=True)`` with ``strict`` None, False or left
  out: ``_spec`` makes one converter per field, so the two are always of one length;
* ``Decoder.resync`` 7, ``self._jump.pop(None, None)`` for ``pop(name, None)`` (one message's reset keeps its last
  jump): the jump is consulted only when a frame is ``delta > max_delta_counter`` after the reference, which after a
  reset needs an accepted frame first, and accepting a frame drops the message's jump;
* ``_raw_interval`` 18, 28, 30, 32, 33 (the search for one raw value inside, from which ``edge`` bisects to both
  ends): the interval found does not depend on which inside value the search starts from, only on finding one.
  ``else 1`` for ``else 0`` (18): the guess is not finite only for the unchecked ``(-inf, inf)``, where every raw
  value is inside; ``range(guess - 3, ...)`` or ``range(..., guess + 4)`` (28, 30): a wider window finds an inside
  value only where the original's finds one too (the interval is centred on the guess, so if it holds an integer it
  holds the one nearest its centre, ``guess``, or else an end of the bit field, which the fallback tries);
  ``r_min < r`` or ``r < r_max`` (32, 33): the fallback tries ``r_min`` and ``r_max`` right after;
* ``_raw_interval`` 17, ``math.isfinite(lo - hi)`` for ``math.isfinite(lo + hi)``: not strictly equivalent, but
  the two differ only where ``lo + hi`` overflows a float (both ends beyond 8.9e307: the mutant then fails at
  start-up with ``OverflowError``), a range no signal of a CAN contract has; left, not tested.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import enum
import math
from collections.abc import Iterator

import pytest
from cantools.database.can import Database, Signal
from cantools.database.can import Message as DbcMessage
from cantools.database.can.formats.dbc.dbc_attribute import DbcAttribute
from cantools.database.can.formats.dbc.dbc_attribute_definition import DbcAttributeDefinition
from cantools.database.can.formats.dbc.dbc_specifics import DbcSpecifics
from cantools.database.conversion import BaseConversion
from e2e.p02 import e2e_p02_protect
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_py.wire import codec, dbc
from firmware_py.wire.codec import (
    COUNTER_MODULO,
    Accepted,
    Decoder,
    Encoder,
    MessageSpec,
    Rejected,
    RejectReason,
    specs,
)
from firmware_py.wire.messages import (
    CtrlCmd,
    FeedbackStatus,
    Law,
    ModeReq,
    Reference,
    RudderCmd,
    SysidCmd,
    SysidSignal,
    YawFeedback,
    YawSetpoint,
)

PROPERTY = settings(
    max_examples=60,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

pytestmark = pytest.mark.usefixtures("fresh_codec")  # the specs built in each test, under mutmut's mutant
NAME = "PROP_MSG"  # the DBC name of the class ``PropMsg``
FRAME_ID = 0x123
DATA_IDS = bytes((0x23 + 17 * k) % 256 for k in range(16))


# --------------------------------------------------------------------------- arbitrary signals and messages


def _bit_field(length: int, signed: bool) -> tuple[int, int]:
    """The raw integers a bit field of ``length`` bits holds (two's complement where signed)."""
    return (-(1 << (length - 1)), (1 << (length - 1)) - 1) if signed else (0, (1 << length) - 1)


def _tol(scale: float) -> float:
    return abs(float(scale)) * 1e-6  # cantools' strict encode tolerance, the codec's too


@dataclasses.dataclass(frozen=True)
class Field:
    """One application signal as drawn: its cantools signal and the Python type of the message field."""

    signal: Signal
    annotation: type


@st.composite
def _scale_offset(draw: st.DrawFn, identity: bool) -> tuple[float, float]:
    if identity:
        return 1, 0
    scale = draw(
        st.one_of(
            st.sampled_from([0.01, 0.001, 0.5, 2, 0.1, 1e-4, 3, 0.25, 1, 10]), st.floats(1e-4, 1e3, allow_nan=False)
        )
    )
    if draw(st.booleans()) and draw(st.booleans()):
        scale = -scale
    offset = draw(st.one_of(st.sampled_from([0, 0, -100, 12.5, 1000, -0.3, 7]), st.floats(-1e4, 1e4, allow_nan=False)))
    if scale == 1 and offset == 0:
        offset = 1  # a scaled signal: identity conversions are drawn on their own
    return scale, offset


@st.composite
def _range(
    draw: st.DrawFn, length: int, signed: bool, scale: float, offset: float, integral: bool
) -> tuple[float, float]:
    """A DBC ``[min|max]`` inside, at or beyond what the bit field carries, on or beside a quantum."""
    r_min, r_max = _bit_field(length, signed)
    kind = draw(st.sampled_from(["inside", "at", "beyond", "inside", "beyond_far"]))
    if kind == "inside":
        a, b = sorted((draw(st.integers(r_min, r_max)), draw(st.integers(r_min, r_max))))
    elif kind == "at":
        a, b = r_min, r_max
    elif kind == "beyond":
        a, b = r_min - draw(st.integers(0, 3)), r_max + draw(st.integers(0, 3))
    else:
        a, b = r_min * 4 - 5, r_max * 4 + 5
    lo, hi = sorted((a * scale + offset, b * scale + offset))
    if integral:
        return float(lo), float(hi)
    jitter = st.sampled_from([0.0, 0.0, 0.4, -0.4, 2.0, -2.0, 5e5, -5e5])  # in tolerances (5e5: half a quantum)
    return lo + draw(jitter) * _tol(scale), hi + draw(jitter) * _tol(scale)


@st.composite
def _field(draw: st.DrawFn, name: str, start: int, length: int, byte_order: str = "little_endian") -> Field:
    signed = draw(st.booleans()) if length > 1 else False
    kind = draw(
        st.sampled_from(
            ["scaled", "scaled", "int", "enum", "bool"]
            if length == 1 and not signed
            else ["scaled", "scaled", "int", "enum", "float_identity"]
        )
    )
    scale, offset = draw(_scale_offset(identity=kind != "scaled"))
    choices = None
    if kind == "bool":
        lo, hi, annotation = 0.0, 1.0, bool
    else:
        lo, hi = draw(_range(length, signed, scale, offset, integral=kind != "scaled"))
        annotation = {"scaled": float, "int": int, "float_identity": float}.get(kind, int)
    if kind == "enum":  # a VAL_ table: some raw values of the field, maybe with gaps, maybe beyond the range
        r_min, r_max = _bit_field(length, signed)
        lo, hi = max(lo, r_min), min(hi, r_max)
        centre = int(lo) if draw(st.booleans()) else int(hi)
        values = draw(st.sets(st.integers(max(r_min, centre - 6), min(r_max, centre + 6)), min_size=1, max_size=8))
        choices = {v: f"V{v - r_min}" for v in sorted(values)}
        annotation = enum.IntEnum("Choice", {label: v for v, label in choices.items()})  # type: ignore[assignment]
        if draw(st.booleans()):
            lo, hi = float(min(values)), float(max(values))
    sig = Signal(
        name,
        start=start,
        length=length,
        byte_order=byte_order,
        is_signed=signed,  # type: ignore[arg-type]
        conversion=BaseConversion.factory(scale, offset, choices),
        minimum=lo,
        maximum=hi,
    )
    return Field(sig, annotation)


@dataclasses.dataclass(frozen=True)
class Contract:
    """A one-message contract drawn at random: the database, the message class, its spec as the codec makes it."""

    database: Database
    fields: tuple[Field, ...]
    protected: bool
    cls: type
    spec: MessageSpec

    @property
    def message(self) -> DbcMessage:
        return self.database.get_message_by_name(NAME)


@contextlib.contextmanager
def _contract_loaded(database: Database) -> Iterator[None]:
    """``dbc.database`` answering ``database`` (the codec asks ``dbc`` for every fact of the contract) while one spec
    is made; the contract's own specs are made first, so that nothing cached is built from the drawn one."""
    specs()
    saved = dbc.database
    dbc.database = lambda: database  # type: ignore[assignment]
    try:
        yield
    finally:
        dbc.database = saved  # type: ignore[assignment]


def _database(signals: list[Signal], protected: bool) -> Database:
    attributes: collections.OrderedDict[str, DbcAttribute] = collections.OrderedDict()
    if protected:
        definition = DbcAttributeDefinition(dbc.E2E_ATTRIBUTE, kind="BO_", type_name="STRING")
        attributes[dbc.E2E_ATTRIBUTE] = DbcAttribute(",".join(str(b) for b in DATA_IDS), definition)
        signals = [
            Signal(
                dbc.crc_signal(NAME), start=0, length=8, conversion=BaseConversion.factory(1, 0), minimum=0, maximum=255
            ),
            Signal(
                dbc.counter_signal(NAME),
                start=8,
                length=4,
                conversion=BaseConversion.factory(1, 0),
                minimum=0,
                maximum=15,
            ),
            *signals,
        ]
    message = DbcMessage(
        frame_id=FRAME_ID,
        name=NAME,
        length=8,
        signals=signals,
        strict=True,
        dbc_specifics=DbcSpecifics(attributes=attributes),
    )
    return Database(messages=[message])


def _class(fields_: tuple[Field, ...], scalars: int | None = None) -> type:
    """``PropMsg``: one field per signal, or the first ``scalars`` so and one tuple field of the rest (floats), as
    RUDDER_CMD carries its four rudders."""
    n = len(fields_) if scalars is None else scalars
    spec = [
        (f"f{k}", f.annotation, dataclasses.field(metadata={"signals": (f.signal.name,)}))
        for k, f in enumerate(fields_[:n])
    ]
    if n < len(fields_):
        names = tuple(f.signal.name for f in fields_[n:])
        spec.append(("values", tuple, dataclasses.field(metadata={"signals": names})))
    return dataclasses.make_dataclass("PropMsg", spec, frozen=True)


def _message(c: Contract, values: list[object]) -> object:
    """The message of ``c`` carrying one value per signal (the grouped ones as a tuple)."""
    n = len(c.spec.fields) - 1 if len(c.spec.fields) < len(c.fields) else len(c.fields)
    return c.cls(*values[:n], *([tuple(values[n:])] if n < len(c.fields) else []))


@st.composite
def contracts(draw: st.DrawFn, big_endian: bool = False) -> Contract:
    """A message of 8 bytes with one to three application signals anywhere in it (after the CRC and counter when
    E2E-protected), of any length 1..64 that fits."""
    protected = draw(st.booleans())
    first = 12 if protected else 0
    fields_: list[Field] = []
    if big_endian:  # Motorola numbering: start = the most significant bit, here bit 7 of a byte
        byte = draw(st.integers(2 if protected else 0, 7))
        length = draw(st.integers(1, 64 - 8 * byte))
        fields_.append(draw(_field("S0", 8 * byte + 7, length, "big_endian")))
    else:
        count = draw(st.integers(1, 3))
        cuts = sorted(draw(st.lists(st.integers(first, 64), min_size=2 * count, max_size=2 * count)))
        for k in range(count):
            start, end = cuts[2 * k], cuts[2 * k + 1]
            if end > start:
                fields_.append(draw(_field(f"S{k}", start, end - start)))
        if not fields_:
            length = draw(st.sampled_from([1, 64 - first, draw(st.integers(1, 64 - first))]))
            fields_.append(draw(_field("S0", first + draw(st.integers(0, 64 - first - length)), length)))
    scalars = None
    if len(fields_) > 1 and draw(st.booleans()):  # the float signals at the end grouped into one tuple field
        scalars = next((k for k in range(len(fields_)) if all(f.annotation is float for f in fields_[k:])), None)
        scalars = None if scalars is None or scalars > len(fields_) - 2 else scalars  # a tuple of two or more
    database = _database([f.signal for f in fields_], protected)
    cls = _class(tuple(fields_), scalars)
    with _contract_loaded(database):
        spec = codec._spec(cls)
    return Contract(database, tuple(fields_), protected, cls, spec)


# --------------------------------------------------------------------------- what the contract says (the oracle)


def _allowed(c: Contract, sig: Signal, value: float) -> bool:
    """Whether a physical value of ``sig`` lies in the contract: the DBC range with cantools' tolerance, and a
    VAL_ entry for an enumeration."""
    tol = _tol(sig.scale)
    inside = float(sig.minimum) - tol <= value <= float(sig.maximum) + tol  # type: ignore[arg-type]
    return inside and (not sig.choices or value in sig.choices)


def _physical(sig: Signal, raw: int) -> float | int:
    return sig.conversion.raw_to_scaled(raw, decode_choices=False)  # type: ignore[return-value]


def _payload(c: Contract, raws: list[int], noise: int, counter: int = 0) -> bytes:
    """The 8 bytes with ``raws`` in the application signals, the other bits from ``noise`` (cantools' packing
    where the signals are big-endian), CRC and counter set when protected."""
    if c.fields[0].signal.byte_order == "big_endian":
        values = {f.signal.name: r for f, r in zip(c.fields, raws, strict=True)}
        if c.protected:
            values |= {dbc.crc_signal(NAME): 0, dbc.counter_signal(NAME): counter}
        data = bytearray(c.message.encode(values, scaling=False, strict=False))
    else:
        x = noise
        for f, raw in zip(c.fields, raws, strict=True):
            mask = (1 << f.signal.length) - 1
            x = (x & ~(mask << f.signal.start)) | ((raw & mask) << f.signal.start)
        if c.protected:
            x = (x & ~0xFFF) | (counter << 8)  # CRC 0 (protect writes it), counter
        data = bytearray(x.to_bytes(8, "little"))
        assert c.message.decode(bytes(data), scaling=False)  # cantools reads what was written
    if c.protected:
        e2e_p02_protect(data, DATA_IDS, length=8, increment_counter=False)
    return bytes(data)


@st.composite
def _raws(draw: st.DrawFn, c: Contract) -> list[int]:
    """A raw value per signal: anywhere in its bit field, at the field's ends, or next to the raw values of the
    range's ends (where the mutants of the interval search live)."""
    out = []
    for f in c.fields:
        sig = f.signal
        r_min, r_max = _bit_field(sig.length, sig.is_signed)
        near = []
        for edge in (float(sig.minimum), float(sig.maximum)):  # type: ignore[arg-type]
            guess = (edge - sig.offset) / sig.scale
            if math.isfinite(guess) and abs(guess) < 2.0**66:
                near += [round(guess) + d for d in range(-2, 3)]
        near += [r_min, r_max, r_min + 1, r_max - 1, 0, -1, 1, *(sig.choices or ())]
        near = [r for r in near if r_min <= r <= r_max]
        out.append(draw(st.one_of(st.sampled_from(near), st.integers(r_min, r_max))))
    return out


# --------------------------------------------------------------------------- decoding


def _decoders(c: Contract) -> tuple[Decoder, Decoder]:
    generated, reference = Decoder(), Decoder(generated=False)
    generated._specs = {FRAME_ID: c.spec}
    reference._specs = {FRAME_ID: dataclasses.replace(c.spec, layout=None)}
    return generated, reference


def _field_types_match(got: object, want: object) -> bool:
    return all(type(getattr(got, f.name)) is type(getattr(want, f.name)) for f in dataclasses.fields(got))  # type: ignore[arg-type]


def _check_decode(c: Contract, raws: list[int], noise: int) -> None:
    payload = _payload(c, raws, noise, counter=5)
    physical = [_physical(f.signal, r) for f, r in zip(c.fields, raws, strict=True)]
    decoded = c.message.decode(payload, decode_choices=False, scaling=True)
    assert [decoded[f.signal.name] for f in c.fields] == physical  # the oracle's arithmetic is cantools'
    bad = next((f for f, v in zip(c.fields, physical, strict=True) if not _allowed(c, f.signal, v)), None)
    for decoder in _decoders(c):
        result = decoder.decode(FRAME_ID, payload)
        if bad is None:
            assert isinstance(result, Accepted), (result, raws, physical)
            n = len(c.spec.fields) - 1 if len(c.spec.fields) < len(c.fields) else len(c.fields)
            want = _message(
                c,
                [
                    f.annotation(v) if k < n else float(v)
                    for k, (f, v) in enumerate(zip(c.fields, physical, strict=True))
                ],
            )
            assert result.message == want and _field_types_match(result.message, want)
        else:
            v = physical[c.fields.index(bad)]
            assert result == Rejected(
                RejectReason.OUT_OF_RANGE, FRAME_ID, codec.signal_problem(NAME, bad.signal, v)[1]
            ), (result, raws)  # type: ignore[index]


@PROPERTY
@given(st.data())
def test_a_frame_is_accepted_exactly_when_cantools_physical_values_lie_in_the_contract(data: st.DataObject) -> None:
    c = data.draw(contracts())
    assert c.spec.layout is not None  # little-endian integer signals: the generated codec packs them
    for _ in range(6):
        _check_decode(c, data.draw(_raws(c)), data.draw(st.integers(0, (1 << 64) - 1)))


@PROPERTY
@given(st.data())
def test_the_raw_interval_is_exactly_the_raw_values_inside(data: st.DataObject) -> None:
    """``_raw_interval`` on its own, with arbitrary (also infinite, empty and reversed) bounds: every raw value of
    the field drawn lies in the interval exactly when its physical value lies in ``[lo, hi]``."""
    c = data.draw(contracts())
    sig = c.fields[0].signal
    r_min, r_max = _bit_field(sig.length, sig.is_signed)
    lo, hi = sorted(
        (
            _physical(sig, data.draw(st.integers(r_min - 4, r_max + 4))),
            _physical(sig, data.draw(st.integers(r_min - 4, r_max + 4))),
        )
    )
    lo += data.draw(st.sampled_from([0.0, 0.3, -0.3, -math.inf])) * abs(sig.scale)
    hi += data.draw(st.sampled_from([0.0, 0.3, -0.3, math.inf])) * abs(sig.scale)
    if data.draw(st.booleans()) and data.draw(st.booleans()):
        lo, hi = hi, lo  # empty
    first, last = codec._raw_interval(sig, lo, hi)
    assert (r_min <= first and last <= r_max) or first > last
    for raw in [first - 1, first, first + 1, last - 1, last, last + 1, r_min, r_max, *data.draw(_raws(c))]:
        if r_min <= raw <= r_max:
            assert (first <= raw <= last) == (lo <= raw * sig.scale + sig.offset <= hi), (raw, first, last, lo, hi)
    if first > last:
        assert (first, last) == (1, 0)


def test_every_raw_value_of_narrow_fields_is_judged_as_cantools_would() -> None:
    """Exhaustively, the fields of 1, 2, 3, 5 and 8 bits, signed and unsigned, at both ends of the frame,
    with a range inside, at and beyond the field and scales of both signs."""
    for length in (1, 2, 3, 5, 8):
        for signed in (False, True) if length > 1 else (False,):
            r_min, r_max = _bit_field(length, signed)
            for start in (0, 64 - length):
                for scale, offset, lo, hi in [
                    (1, 0, r_min + 1, r_max - 1),
                    (1, 0, r_min, r_max),
                    (0.5, -1, r_min * 0.5 - 1, r_max * 0.5 - 1.25),
                    (-0.25, 3, (r_max - 1) * -0.25 + 3, r_min * -0.25 + 3),
                    (2, 0, r_min * 2 - 9, r_max * 2 + 9),
                ]:
                    sig = Signal(
                        "S0",
                        start=start,
                        length=length,
                        is_signed=signed,
                        conversion=BaseConversion.factory(scale, offset),
                        minimum=lo,
                        maximum=hi,
                    )
                    database = _database([sig], protected=False)
                    cls = _class((Field(sig, float if scale != 1 else int),))
                    with _contract_loaded(database):
                        c = Contract(
                            database, (Field(sig, float if scale != 1 else int),), False, cls, codec._spec(cls)
                        )
                    for raw in range(r_min, r_max + 1):
                        _check_decode(c, [raw], noise=0x5A5A_5A5A_5A5A_5A5A)


# --------------------------------------------------------------------------- encoding


@st.composite
def _values(draw: st.DrawFn, c: Contract) -> list[object]:
    """A physical value per signal: a decoded one, one beside a range or bit-field edge, or anything."""
    out: list[object] = []
    for f, raw in zip(c.fields, draw(_raws(c)), strict=True):
        sig = f.signal
        v = _physical(sig, raw)
        r_min, r_max = _bit_field(sig.length, sig.is_signed)
        edges = [float(sig.minimum), float(sig.maximum), _physical(sig, r_min), _physical(sig, r_max)]  # type: ignore[arg-type]
        step = _tol(sig.scale) * draw(
            st.sampled_from([0.0, 0.5, -0.5, 1.0, -1.0, 2.0, -2.0, 4e5, -4e5, 6e5, -6e5, 1e6, -1e6])
        )  # in tolerances: at, beside, half a quantum
        how = draw(st.sampled_from(["decoded", "decoded", "edge", "any"]))
        if how == "edge":
            v = draw(st.sampled_from(edges)) + step
        elif how == "any":
            v = draw(st.floats(min(edges) - 10 * abs(sig.scale), max(edges) + 10 * abs(sig.scale)))
        if f.annotation is bool:
            v = draw(st.sampled_from([False, True]))
        elif f.annotation is int or issubclass(f.annotation, enum.Enum):
            v = int(v) if math.isfinite(v) and (how == "decoded" or draw(st.booleans())) else v
            if issubclass(f.annotation, enum.Enum) and v in {m.value for m in f.annotation}:
                v = f.annotation(v)
        elif f.annotation is float:
            v = float(v)
        out.append(v)
    return out


def _encodable(c: Contract, sig: Signal, value: object) -> bool:
    """Whether the contract admits ``value`` and cantools can pack it: in range, integral where the scale is 1, a
    VAL_ entry for an enumeration, and its raw value inside the bit field."""
    if not _allowed(c, sig, value) or (sig.scale == 1 and sig.offset == 0 and value != int(value)):  # type: ignore[arg-type]
        return False
    r_min, r_max = _bit_field(sig.length, sig.is_signed)
    return r_min <= sig.conversion.numeric_scaled_to_raw(value) <= r_max  # type: ignore[arg-type]


def _cantools_bytes(c: Contract, values: list[object], counter: int) -> bytes:
    signals = {f.signal.name: v for f, v in zip(c.fields, values, strict=True)}
    if c.protected:
        signals |= {dbc.crc_signal(NAME): 0, dbc.counter_signal(NAME): counter}
    data = bytearray(c.message.encode(signals, scaling=True, strict=False))
    if c.protected:
        e2e_p02_protect(data, DATA_IDS, length=8, increment_counter=False)
    return bytes(data)


@PROPERTY
@given(st.data())
def test_a_value_is_sent_exactly_when_the_contract_admits_it_and_packed_as_cantools_packs_it(
    data: st.DataObject,
) -> None:
    c = data.draw(contracts())
    for _ in range(6):
        values = data.draw(_values(c))
        msg = _message(c, values)
        counter = data.draw(st.integers(0, COUNTER_MODULO - 1))
        ok = all(_encodable(c, f.signal, v) for f, v in zip(c.fields, values, strict=True))
        for spec in (c.spec, dataclasses.replace(c.spec, layout=None)):
            if ok:
                assert bytes(codec._frame_data(spec, msg, counter)) == _cantools_bytes(c, values, counter)
            else:
                with pytest.raises(ValueError, match=f"{NAME}.S") as refused:
                    codec._frame_data(spec, msg, counter)
                assert "not a number" not in str(refused.value)  # the refusal names the value and the problem


# --------------------------------------------------------------------------- what the codec does not generate


@PROPERTY
@given(st.data())
def test_big_endian_signals_fall_back_to_cantools_with_the_same_contract(data: st.DataObject) -> None:
    c = data.draw(contracts(big_endian=True))
    assert c.spec.layout is None
    for _ in range(4):
        _check_decode(c, data.draw(_raws(c)), 0)
        values = data.draw(_values(c))
        msg = c.cls(*values)
        if _encodable(c, c.fields[0].signal, values[0]):
            assert bytes(codec._frame_data(c.spec, msg, 3)) == _cantools_bytes(c, values, 3)
        else:
            with pytest.raises(ValueError, match=f"{NAME}.S0"):
                codec._frame_data(c.spec, msg, 3)


def test_a_signal_without_a_range_is_refused_at_start_up_by_name() -> None:
    sig = Signal("S0", start=12, length=8, conversion=BaseConversion.factory(0.5, 0))
    database = _database([sig], protected=True)
    cls = _class((Field(sig, float),))
    with _contract_loaded(database), pytest.raises(ValueError, match=rf"{NAME}\.S0 has no \[min\|max\]"):
        codec._spec(cls)


# --------------------------------------------------------------------------- E2E and the alive counter at their edges


PROTECTED = [cls for cls, s in specs().items() if s.protected]
_SENT = (
    CtrlCmd(ModeReq.TRACK, Law.TDE_ISMC, Reference(0)),
    SysidCmd(15, SysidSignal.PRBS, 10.23, 40.95, 0.0, 409.5),
    YawFeedback(-838.8608, 838.8607, FeedbackStatus(3)),
    RudderCmd((-40.95, 40.95, 0.01, -0.01)),
    YawSetpoint(-524.288, 327.67, -3276.8),
)
EXAMPLES = {type(m): Decoder().decode(*Encoder().encode(m)).message for m in _SENT}  # type: ignore[union-attr]


def test_every_protected_message_has_an_example() -> None:
    assert set(EXAMPLES) == set(PROTECTED)


@PROPERTY
@given(st.sampled_from(PROTECTED), st.integers(0, 15), st.integers(1, 15), st.integers(0, 15))
def test_the_counter_step_decides_acceptance_at_every_edge(cls: type, last: int, max_delta: int, delta: int) -> None:
    """After a frame with counter ``last`` (the first after a reset, always accepted), a frame ``delta`` later
    (mod 16, through the wrap 15 -> 0) is accepted with ``delta - 1`` lost frames exactly when
    ``1 <= delta <= max_delta_counter``; 0 is stale; beyond is a jump, and the frame right after the jumped one
    resynchronises."""
    msg, spec = EXAMPLES[cls], codec.spec_of(cls)
    encoder, decoder = Encoder(), Decoder(max_delta_counter=max_delta)

    def frame(counter: int) -> tuple[int, bytes]:
        encoder._counters[spec.name] = counter
        return encoder.encode(msg)

    assert decoder.decode(*frame(last)) == Accepted(msg, 0, spec.frame_id)  # the first frame: the reference
    counter = (last + delta) % COUNTER_MODULO
    result = decoder.decode(*frame(counter))
    if delta == 0:
        assert result == Rejected(RejectReason.STALE_COUNTER, spec.frame_id, f"{spec.name}: counter {counter} repeated")
    elif delta <= max_delta:
        assert result == Accepted(msg, delta - 1, spec.frame_id) and decoder.lost_frames == delta - 1
    else:
        assert result == Rejected(
            RejectReason.COUNTER_JUMP,
            spec.frame_id,
            f"{spec.name}: counter jumped by {delta} (max {max_delta}); the next frame after it resynchronises",
        )
        assert decoder.lost_frames == 0
    # the next frame is accepted: after ``counter`` when it was accepted or was the jump, after ``last`` when stale
    step = (counter + 1) % COUNTER_MODULO
    if delta > max_delta and step == last:  # a jump of 15: the frame after it carries the reference's own counter
        repeated = f"{spec.name}: counter {step} repeated"
        assert decoder.decode(*frame(step)) == Rejected(RejectReason.STALE_COUNTER, spec.frame_id, repeated)
    else:
        assert decoder.decode(*frame(step)) == Accepted(msg, 0, spec.frame_id)
    lost = decoder.lost_frames
    decoder.resync(cls)  # a reset: any counter is the new reference, nothing counted as lost
    assert decoder.decode(*frame((step + 7) % COUNTER_MODULO)) == Accepted(msg, 0, spec.frame_id)
    decoder.resync()
    assert decoder.decode(*frame(step)) == Accepted(msg, 0, spec.frame_id)
    assert decoder.lost_frames == lost


@pytest.mark.parametrize("max_delta", [0, 16, -1])
def test_a_max_delta_outside_1_to_15_is_refused(max_delta: int) -> None:
    with pytest.raises(ValueError, match=r"max_delta_counter must be 1\.\.15"):
        Decoder(max_delta_counter=max_delta)


@PROPERTY
@given(st.sampled_from(PROTECTED), st.integers(-3, 20))
def test_the_encoder_writes_exactly_the_counters_0_to_15(cls: type, counter: int) -> None:
    spec = codec.spec_of(cls)
    if 0 <= counter < COUNTER_MODULO:
        data = codec._frame_data(spec, EXAMPLES[cls], counter)
        assert codec.frame_counter(bytes(data)) == counter
        assert data == codec._frame_data(dataclasses.replace(spec, layout=None), EXAMPLES[cls], counter)
    else:
        for s in (spec, dataclasses.replace(spec, layout=None)):
            with pytest.raises(ValueError, match=rf"E2E counter {counter} outside 0\.\.15"):
                codec._frame_data(s, EXAMPLES[cls], counter)


def test_the_default_encoder_and_decoder_pack_with_the_generated_codec() -> None:
    """Both paths give the same bytes, so only the specs tell which one a default ``Encoder``/``Decoder`` uses."""
    for by_key in (Encoder()._specs, Decoder()._specs):
        assert all(s.layout is not None and s.layout is specs()[s.cls].layout for s in by_key.values())
    assert all(s.layout is None for s in Encoder(generated=False)._specs.values())


@PROPERTY
@given(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8), st.floats(0, 1e6))
def test_to_can_message_is_a_classical_11_bit_data_frame(frame_id: int, data: bytes, timestamp: float) -> None:
    msg = codec.to_can_message(frame_id, data, timestamp)
    assert (msg.arbitration_id, bytes(msg.data), msg.timestamp, msg.dlc) == (frame_id, data, timestamp, len(data))
    assert msg.is_extended_id is False and not msg.is_remote_frame and not msg.is_error_frame and not msg.is_fd
    assert codec.to_can_message(frame_id, data).timestamp == 0.0


def _made(fields_: list[Field], scalars: int | None, protected: bool) -> Contract:
    database = _database([f.signal for f in fields_], protected)
    cls = _class(tuple(fields_), scalars)
    with _contract_loaded(database):
        return Contract(database, tuple(fields_), protected, cls, codec._spec(cls))


def _linear(name: str, start: int, length: int, scale: float, offset: float, lo: float, hi: float) -> Signal:
    return Signal(
        name,
        start=start,
        length=length,
        is_signed=True,
        conversion=BaseConversion.factory(scale, offset),
        minimum=lo,
        maximum=hi,
    )


def test_a_scalar_field_beside_a_tuple_field_decodes_alike_on_both_paths() -> None:
    fields_ = [
        Field(Signal("S0", start=12, length=4, conversion=BaseConversion.factory(1, 0), minimum=0, maximum=9), int),
        Field(_linear("S1", 16, 12, 0.01, 0, -20.0, 20.0), float),
        Field(_linear("S2", 28, 12, 0.5, 1, -100.0, 100.0), float),
    ]
    c = _made(fields_, 1, protected=True)
    assert [names for _, names in c.spec.fields] == [("S0",), ("S1", "S2")]
    for raws in ([0, 0, 0], [9, -2000, 198], [3, 2000, -202], [10, 5, 5], [7, -2001, 0], [7, 0, 199]):
        _check_decode(c, raws, noise=0)
    c = _made([fields_[0], Field(_linear("S3", 40, 8, 2, 0, -250, 250), float), *fields_[1:]], 2, protected=True)
    assert [names for _, names in c.spec.fields] == [("S0",), ("S3",), ("S1", "S2")]
    for raws in ([1, 2, 3, 4], [9, -125, -2000, 198], [2, 125, 7, -5]):
        _check_decode(c, raws, noise=0)


@pytest.mark.parametrize(
    ("scale", "offset", "lo", "hi"), [(0.01, 0, -40.95, 40.95), (0.5, 3, 3, 10.5), (-0.25, 1, -2, 1), (2, 0, -100, 100)]
)
def test_the_tolerance_edges_are_inclusive_on_both_paths(scale: float, offset: float, lo: float, hi: float) -> None:
    c = _made([Field(_linear("S0", 12, 16, scale, offset, lo, hi), float)], None, protected=True)
    tol = _tol(scale)
    for v in (lo - tol, hi + tol, math.nextafter(lo - tol, -math.inf), math.nextafter(hi + tol, math.inf)):
        ok = lo - tol <= v <= hi + tol
        for spec in (c.spec, dataclasses.replace(c.spec, layout=None)):
            if ok:
                assert bytes(codec._frame_data(spec, c.cls(v), 9)) == _cantools_bytes(c, [v], 9)
            else:
                with pytest.raises(ValueError, match=rf"{NAME}\.S0 = .* outside"):
                    codec._frame_data(spec, c.cls(v), 9)


def test_a_value_at_the_tolerance_edge_does_not_hide_the_next_signal_s_problem() -> None:
    fields_ = [
        Field(_linear("S0", 12, 16, 0.01, 0, -40.95, 40.95), float),
        Field(_linear("S1", 28, 16, 0.5, 3, 3, 10.5), float),
    ]
    c = _made(fields_, None, protected=True)
    for v in (-40.95 - _tol(0.01), 40.95 + _tol(0.01)):
        for spec in (c.spec, dataclasses.replace(c.spec, layout=None)):
            with pytest.raises(ValueError, match=rf"{NAME}\.S1 = 11.0 outside"):
                codec._frame_data(spec, c.cls(v, 11.0), 0)


def test_a_decoded_value_exactly_at_the_tolerance_edge_is_accepted_on_both_paths() -> None:
    """A DBC edge one tolerance inside a quantum (``minimum = -10 + tol``): the raw value of -10 lies exactly on the
    widened edge, ``minimum - tol``, and is accepted; the raw value below is refused."""
    tol = _tol(0.5)
    lo, hi = -10.0 + tol, 10.0 - tol
    assert lo - tol == -10.0 and hi + tol == 10.0  # the edges are exact in floating point
    c = _made([Field(_linear("S0", 12, 8, 0.5, 0, lo, hi), float)], None, protected=False)
    for raw in (-21, -20, 20, 21):
        _check_decode(c, [raw], noise=0)
    generated, reference = _decoders(c)
    for decoder in (generated, reference):
        assert isinstance(decoder.decode(FRAME_ID, _payload(c, [-20], 0)), Accepted)
        assert isinstance(decoder.decode(FRAME_ID, _payload(c, [20], 0)), Accepted)
    # the value on the edge does not hide the next signal's problem
    c = _made(
        [Field(_linear("S0", 12, 8, 0.5, 0, lo, hi), float), Field(_linear("S1", 20, 8, 1.5, 0, -3, 3), float)],
        None,
        protected=False,
    )
    for decoder in _decoders(c):
        for edge in (-20, 20):
            result = decoder.decode(FRAME_ID, _payload(c, [edge, 3], 0))
            assert isinstance(result, Rejected) and result.detail.startswith(f"{NAME}.S1 = 4.5 outside"), result
