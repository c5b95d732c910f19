"""The codec's per-message preparation and its encode/decode checks (issue 14).

The specs are built once per process and cached; each test here clears the cache first, so the preparation itself
(which signals a frame can get wrong, how a value becomes its field's type) runs under the test. Oracles come from
the DBC and cantools, not from the codec.
"""

from __future__ import annotations

import math
import re
import types
from fractions import Fraction
from pathlib import Path

import can
import cantools
import pytest
from e2e.p02 import e2e_p02_protect

from firmware_py.wire import codec, dbc
from firmware_py.wire.codec import (
    COUNTER_MODULO,
    MAX_DELTA_COUNTER,
    Accepted,
    Decoder,
    Encoder,
    Rejected,
    RejectReason,
    encode_frame,
    frame_counter,
    sequence_delta,
    spec_of,
    specs,
    specs_by_id,
)
from firmware_py.wire.messages import (
    MESSAGE_TYPES,
    CtrlCmd,
    CtrlFault,
    CtrlState,
    CtrlStatus,
    FeedbackStatus,
    Law,
    ModeReq,
    PlantFault,
    PlantStatus,
    Reference,
    RudderCmd,
    YawFeedback,
    YawSetpoint,
    message_name,
)

DBC_TEXT = (Path(__file__).resolve().parents[2] / "dbc" / "duav.dbc").read_text()
VALID = FeedbackStatus.YAW_VALID | FeedbackStatus.YAW_RATE_VALID

SAMPLES = [
    CtrlCmd(ModeReq.TRACK, Law.SMC_SMOOTH, Reference.D),
    CtrlCmd(ModeReq.DISARM, Law.TDE_ISMC, Reference.SETPOINT),
    YawFeedback(-838.8608, 838.8607, VALID),
    YawFeedback(0.5, -0.25, FeedbackStatus(0)),
    RudderCmd((-40.95, 40.95, 0.01, -0.01)),
    YawSetpoint(-524.288, 327.67, 3276.7),
    YawSetpoint(524.287, -327.68, -3276.8),
    CtrlStatus(CtrlState.FAILSAFE, CtrlFault(63), Law.SMC, True, 2047, 1023, 4095, -327.68),
    CtrlStatus(CtrlState.BOOT, CtrlFault(0), Law.TDE_ISMC, False, 0, 0, 0, 327.67),
    PlantStatus(4294967.295, PlantFault(63), True, 65535),
    PlantStatus(0.0, PlantFault(0), False, 0),
]


@pytest.fixture(autouse=True)
def fresh_specs():
    specs.cache_clear()
    specs_by_id.cache_clear()
    yield
    specs.cache_clear()
    specs_by_id.cache_clear()


def raw_frame(name: str, counter: int = 0, **raw: int) -> tuple[int, bytes]:
    """A frame of ``name`` with raw signal values (defaults 0), E2E protected when the message is."""
    m = dbc.message(name)
    values = {s.name: 0 for s in m.signals} | raw
    data = bytearray(m.encode(values, scaling=False, strict=False))
    ids = dbc.e2e_data_ids(name)
    if ids is not None:
        data[1] = (data[1] & 0xF0) | counter
        e2e_p02_protect(data, ids, length=8, increment_counter=False)
    return m.frame_id, bytes(data)


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_every_message_at_its_range_edges_survives_the_wire_with_its_field_types(msg) -> None:
    fid, data = Encoder().encode(msg)
    assert fid == dbc.frame_id(message_name(type(msg)))
    result = Decoder().decode(fid, data)
    assert isinstance(result, Accepted) and result.lost_frames == 0 and result.frame_id == fid
    got = result.message
    assert type(got) is type(msg)
    for name in msg.__dataclass_fields__:
        a, b = getattr(got, name), getattr(msg, name)
        assert type(a) is type(b), (name, a, b)
        assert a == (pytest.approx(b, abs=1e-9) if isinstance(b, float | tuple) else b), name
    assert Encoder().encode(got) == (fid, data)  # the decoded message encodes to the very same bytes


def _raw_bounds(sig) -> tuple[int, int]:
    return (-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1) if sig.is_signed else (0, (1 << sig.length) - 1)


def _leaves_contract(name: str, sig, raw: int) -> bool:
    """Brute-force oracle: whether cantools decodes ``raw`` of ``sig`` to a value outside the DBC contract."""
    _, data = raw_frame(name, **{sig.name: raw})
    value = dbc.message(name).decode(data, decode_choices=False, scaling=True)[sig.name]
    return not (sig.minimum - 1e-9 <= value <= sig.maximum + 1e-9) or (bool(sig.choices) and value not in sig.choices)


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_decode_checks_exactly_the_signals_whose_raw_bits_can_leave_the_contract(cls: type) -> None:
    spec = spec_of(cls)
    name = spec.name
    application = [s for _, names in spec.fields for s in names]
    can_leave = set()
    for s in application:
        sig = dbc.signal(name, s)
        lo, hi = _raw_bounds(sig)
        candidates = range(lo, hi + 1) if hi - lo < 64 else (lo, lo + 1, hi - 1, hi)
        if any(_leaves_contract(name, sig, r) for r in candidates):
            can_leave.add(s)
    assert {c[0] for c in spec.decode_checks} == can_leave
    assert [c[0] for c in spec.encode_checks] == application
    for s in can_leave:  # and each of those is rejected on the wire, its edge accepted
        sig = dbc.signal(name, s)
        lo, hi = _raw_bounds(sig)
        for raw in range(lo, hi + 1) if hi - lo < 64 else (lo, hi):
            fid, data = raw_frame(name, **{s: raw})
            result = Decoder().decode(fid, data)
            if _leaves_contract(name, sig, raw):
                assert isinstance(result, Rejected) and result.reason is RejectReason.OUT_OF_RANGE, (s, raw)
                assert result.detail.startswith(f"{name}.{s} = ")
            else:
                assert isinstance(result, Accepted), (s, raw, result)


def test_rudder_raw_minimum_is_outside_the_contract() -> None:
    fid, data = raw_frame("RUDDER_CMD", RUDDER_3=-4096)
    result = Decoder().decode(fid, data)
    assert isinstance(result, Rejected) and result.reason is RejectReason.OUT_OF_RANGE
    assert result.detail == "RUDDER_CMD.RUDDER_3 = -40.96 outside [-40.95, 40.95] deg"
    fid, data = raw_frame("RUDDER_CMD", RUDDER_3=-4095)
    assert Decoder().decode(fid, data).message.rudder_deg[2] == -40.95  # type: ignore[union-attr]


def test_encode_checks_name_the_signal_integral_and_enumerations() -> None:
    spec = spec_of(CtrlStatus)
    flags = {c[0]: (c[3], c[4]) for c in spec.encode_checks}
    assert flags["OVERRUNS"] == (True, None) and flags["YAW_ERROR"] == (False, None)
    assert flags["STATE"] == (True, frozenset(range(5)))
    with pytest.raises(ValueError, match=r"CTRL_STATUS\.OVERRUNS = 2\.5 is not an integer"):
        encode_frame(CtrlStatus(CtrlState.BOOT, CtrlFault(0), Law.SMC, False, 2.5, 0, 0, 0.0))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"CTRL_STATUS\.STATE = 5 outside \[0, 4\]"):
        encode_frame(CtrlStatus(5, CtrlFault(0), Law.SMC, False, 0, 0, 0, 0.0))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"YAW_FEEDBACK\.YAW = Fraction\(1, 2\) is not a number"):
        encode_frame(YawFeedback(Fraction(1, 2), 0.0, VALID))  # type: ignore[arg-type]
    for bad in (math.nan, math.inf):
        with pytest.raises(ValueError, match=r"YAW_FEEDBACK\.YAW = .* is not finite"):
            encode_frame(YawFeedback(bad, 0.0, VALID))
    with pytest.raises(ValueError, match=r"YAW_FEEDBACK\.YAW_RATE = 838\.9 outside \[-838\.8608, 838\.8607\] deg/s"):
        encode_frame(YawFeedback(0.0, 838.9, VALID))
    assert encode_frame(YawFeedback(0.0, 838.8607 + 5e-11, VALID))  # within the tolerance of cantools (1e-6 quantum)


def test_a_bool_where_a_number_belongs_is_its_integer_value() -> None:
    assert codec.signal_problem("X", dbc.signal("PLANT_STATUS", "LOCKSTEP"), True) is None
    assert codec.signal_problem("X", dbc.signal("CTRL_CMD", "MODE_REQ"), True) is None
    problem = codec.signal_problem("X", dbc.signal("CTRL_CMD", "MODE_REQ"), 1.5)
    assert problem == (RejectReason.OUT_OF_RANGE, "X.MODE_REQ = 1.5 is not an integer")
    assert codec.signal_problem("X", dbc.signal("CTRL_CMD", "MODE_REQ"), "1") == (
        RejectReason.MALFORMED,
        "X.MODE_REQ = '1' is not a number",
    )
    assert encode_frame(PlantStatus(1.0, PlantFault(0), True, 3)) == encode_frame(PlantStatus(1.0, PlantFault(0), 1, 3))


def test_the_range_tolerance_edges_are_inclusive() -> None:
    """A value within |scale| * 1e-6 of the range (cantools' strict tolerance) is valid, edge included."""
    for message, signal in (("RUDDER_CMD", "RUDDER_1"), ("CTRL_STATUS", "OVERRUNS"), ("YAW_SETPOINT", "YAW_REF")):
        sig = dbc.signal(message, signal)
        lo, hi = float(sig.minimum), float(sig.maximum)
        tol = abs(float(sig.scale)) * 1e-6
        for edge, outward in ((lo - tol, -math.inf), (hi + tol, math.inf)):
            if sig.scale != 1:  # (an integer signal's edge is no whole number)
                assert codec.signal_problem(message, sig, edge) is None
            beyond = codec.signal_problem(message, sig, math.nextafter(edge, outward))
            assert beyond is not None and beyond[0] is RejectReason.OUT_OF_RANGE and "outside" in beyond[1]
        assert codec.signal_problem(message, sig, lo) is None and codec.signal_problem(message, sig, hi) is None
    sig = dbc.signal("YAW_SETPOINT", "YAW_REF")
    tol = abs(float(sig.scale)) * 1e-6
    for edge in (float(sig.minimum) - tol, float(sig.maximum) + tol):  # the encoder takes the edges too
        assert encode_frame(YawSetpoint(edge, 0.0, 0.0))


def test_out_of_range_details_name_the_range_and_the_unit_if_any() -> None:
    overruns = dbc.signal("CTRL_STATUS", "OVERRUNS")
    assert codec.signal_problem("CTRL_STATUS", overruns, 2048) == (
        RejectReason.OUT_OF_RANGE,
        "CTRL_STATUS.OVERRUNS = 2048 outside [0, 2047]",
    )  # no unit: nothing after it
    rudder = dbc.signal("RUDDER_CMD", "RUDDER_1")
    assert codec.signal_problem("RUDDER_CMD", rudder, -41) == (
        RejectReason.OUT_OF_RANGE,
        "RUDDER_CMD.RUDDER_1 = -41 outside [-40.95, 40.95] deg",
    )


def test_to_and_from_signals() -> None:
    spec = spec_of(RudderCmd)
    assert spec.to_signals(RudderCmd((1.0, 2.0, 3.0, 4.0))) == {
        "RUDDER_1": 1.0,
        "RUDDER_2": 2.0,
        "RUDDER_3": 3.0,
        "RUDDER_4": 4.0,
    }
    with pytest.raises(ValueError, match=r"RudderCmd\.rudder_deg needs 4 values, got 5"):
        spec.to_signals(RudderCmd((1.0,) * 5))  # type: ignore[arg-type]
    values = spec_of(CtrlCmd).to_signals(CtrlCmd(ModeReq.ARM, Law.SMC, Reference.B))
    assert values == {"MODE_REQ": 1, "LAW": 1, "REFERENCE": 2} and all(type(v) is int for v in values.values())
    st = spec_of(PlantStatus).from_signals({"SIM_TIME": 1.5, "ACTIVE_FAULTS": 5, "LOCKSTEP": 1, "PLANT_STEP": 7.0})
    assert st == PlantStatus(1.5, PlantFault.DROP | PlantFault.STUCK_RUDDER, True, 7)
    assert type(st.lockstep) is bool and type(st.plant_step) is int and type(st.active_faults) is PlantFault
    cmd = spec_of(CtrlCmd).from_signals(
        {"MODE_REQ": 2, "LAW": 3, "REFERENCE": 4, "CTRL_CMD_CRC": 9, "CTRL_CMD_COUNTER": 3}
    )
    assert cmd == CtrlCmd(ModeReq.TRACK, Law.SMC_SMOOTH, Reference.D) and type(cmd.law) is Law


def test_problem_names_the_first_invalid_value() -> None:
    spec = spec_of(YawSetpoint)
    assert spec.problem({"YAW_REF": 1.0, "YAW_RATE_REF": 2.0, "YAW_ACC_REF": 3.0}) is None
    assert spec.problem({"YAW_REF": 1.0, "YAW_RATE_REF": math.nan, "YAW_ACC_REF": 1e9}) == (
        RejectReason.NOT_FINITE,
        "YAW_SETPOINT.YAW_RATE_REF = nan is not finite",
    )


def test_unsupported_field_types_are_refused() -> None:
    with pytest.raises(TypeError, match="unsupported message field type <class 'str'>"):
        codec._converter(str, dbc.signal("CTRL_CMD", "LAW"))
    assert codec._converter(int, dbc.signal("CTRL_STATUS", "OVERRUNS"))(7.0) == 7
    assert type(codec._converter(int, dbc.signal("CTRL_STATUS", "OVERRUNS"))(7.0)) is int
    assert codec._converter(bool, dbc.signal("PLANT_STATUS", "LOCKSTEP"))(0) is False
    assert codec._converter(float, dbc.signal("YAW_FEEDBACK", "YAW"))(3) == 3.0


def test_representable_ranges_of_the_raw_bits() -> None:
    assert codec._representable(dbc.signal("RUDDER_CMD", "RUDDER_1")) == pytest.approx((-40.96, 40.95))
    assert codec._representable(dbc.signal("CTRL_STATUS", "OVERRUNS")) == (0, 2047)
    assert codec._representable(dbc.signal("CTRL_CMD", "REFERENCE")) == (0, 7)
    db = cantools.database.load_string(
        DBC_TEXT.replace("(0.01,0) [-40.95|40.95]", "(-0.01,1) [-40.95|40.95]", 1)
        + "\nSIG_VALTYPE_ 769 SIM_TIME : 1;\n",
        strict=False,
    )
    negative = db.get_message_by_name("RUDDER_CMD").get_signal_by_name("RUDDER_1")
    assert codec._representable(negative) == pytest.approx((1 - 40.95, 1 + 40.96))  # a negative scale flips it
    floating = db.get_message_by_name("PLANT_STATUS").get_signal_by_name("SIM_TIME")
    assert floating.is_float and codec._representable(floating) == (-math.inf, math.inf)


def _with_contract(monkeypatch: pytest.MonkeyPatch, text: str) -> None:
    db = cantools.database.load_string(text, strict=False)
    monkeypatch.setattr(dbc, "database", lambda: db)


def test_an_enumeration_with_a_gap_is_checked_against_its_val_table(monkeypatch: pytest.MonkeyPatch) -> None:
    """A contract whose CTRL_CMD.LAW has 2 bits and lists no 2: its 2 bits and [0, 3] carry a 2 that has no VAL_
    entry, so the decoder checks LAW though its range is the raw range (without the gap it would not)."""
    two_bits = DBC_TEXT.replace("SG_ LAW : 18|3@1+ (1,0) [0|4]", "SG_ LAW : 18|2@1+ (1,0) [0|3]", 1).replace(
        ' 3 "SMC_SMOOTH" 4 "TDE_PREVIEW" ;', ' 3 "SMC_SMOOTH" ;', 1
    )
    _with_contract(monkeypatch, two_bits)
    assert "LAW" not in {c[0] for c in codec._spec(CtrlCmd).decode_checks}  # no gap: the raw range is the range
    _with_contract(
        monkeypatch,
        two_bits.replace('VAL_ 80 LAW 0 "TDE_ISMC" 1 "SMC" 2 "TDE_ISMC_SMOOTH" ', 'VAL_ 80 LAW 0 "TDE_ISMC" 1 "SMC" '),
    )
    spec = codec._spec(CtrlCmd)
    checks = {c[0]: c[3] for c in spec.decode_checks}
    assert checks == {"MODE_REQ": None, "LAW": frozenset({0, 1, 3}), "REFERENCE": None}
    monkeypatch.setattr(codec, "specs_by_id", lambda: {spec.frame_id: spec})
    fid, data = raw_frame("CTRL_CMD", MODE_REQ=1, LAW=2)
    result = Decoder().decode(fid, data)
    assert isinstance(result, Rejected) and result.reason is RejectReason.OUT_OF_RANGE
    assert result.detail == "CTRL_CMD.LAW = 2 has no VAL_ entry (0=TDE_ISMC, 1=SMC, 3=SMC_SMOOTH)"
    fid, data = raw_frame("CTRL_CMD", MODE_REQ=1, LAW=3, REFERENCE=3)
    assert Decoder().decode(fid, data).message == CtrlCmd(ModeReq.ARM, Law.SMC_SMOOTH, Reference.C)  # type: ignore
    # and the encoder refuses to send the value without an entry
    values = spec.to_signals(CtrlCmd(ModeReq.ARM, Law.TDE_ISMC_SMOOTH, Reference.C))
    assert spec.encode_problem(values) == (RejectReason.OUT_OF_RANGE, result.detail)
    assert spec.encode_problem(spec.to_signals(CtrlCmd(ModeReq.ARM, Law.SMC, Reference.C))) is None


def test_an_enumeration_that_starts_above_zero_has_no_gap(monkeypatch: pytest.MonkeyPatch) -> None:
    """REFERENCE in [1, 4] with VAL_ 1..4: checked for its range (raw 0 and 5..7 leave it), not for gaps."""
    text = DBC_TEXT.replace("SG_ REFERENCE : 21|3@1+ (1,0) [0|4]", "SG_ REFERENCE : 21|3@1+ (1,0) [1|4]")
    _with_contract(monkeypatch, text.replace('VAL_ 80 REFERENCE 0 "SETPOINT" ', "VAL_ 80 REFERENCE "))
    spec = codec._spec(CtrlCmd)
    assert {c[0]: c[3] for c in spec.decode_checks}["REFERENCE"] is None
    convert = spec.converters[[f for f, _ in spec.fields].index("reference")]
    assert [convert(v) for v in (1, 4)] == [Reference.A, Reference.D]
    for outside in (0, 5):
        with pytest.raises(KeyError):
            convert(outside)
    _with_contract(
        monkeypatch, DBC_TEXT.replace("SG_ FAULTS : 3|8@1+ (1,0) [0|63]", "SG_ FAULTS : 3|8@1+ (1,0) [1|63]")
    )
    status = codec._spec(CtrlStatus)
    flags = status.converters[[f for f, _ in status.fields].index("faults")]
    assert flags(1) == CtrlFault.FEEDBACK_TIMEOUT and flags(63) == CtrlFault(63)
    with pytest.raises(KeyError):
        flags(0)


def test_enumeration_converters_take_exactly_the_contracts_values() -> None:
    spec = spec_of(CtrlStatus)
    convert = dict(zip([f for f, _ in spec.fields], spec.converters, strict=True))
    assert [convert["state"](v) for v in range(5)] == list(CtrlState)
    assert convert["faults"](63) == CtrlFault(63) and type(convert["faults"](0)) is CtrlFault
    for field, outside in (("state", 5), ("state", -1), ("faults", 64), ("law", 5)):
        with pytest.raises(KeyError):
            convert[field](outside)


def test_every_signal_is_checked_even_after_one_at_its_edge() -> None:
    fid, data = raw_frame("RUDDER_CMD", RUDDER_1=4095, RUDDER_2=-4096)
    result = Decoder().decode(fid, data)
    assert isinstance(result, Rejected) and result.detail.startswith("RUDDER_CMD.RUDDER_2 = -40.96 outside")
    fid, data = raw_frame("RUDDER_CMD", RUDDER_1=4095, RUDDER_4=-4095)
    assert Decoder().decode(fid, data).message.rudder_deg == (40.95, 0.0, 0.0, -40.95)  # type: ignore[union-attr]


def test_a_float_signal_is_always_checked(monkeypatch: pytest.MonkeyPatch) -> None:
    _with_contract(monkeypatch, DBC_TEXT + "\nSIG_VALTYPE_ 769 SIM_TIME : 1;\n")
    spec = codec._spec(PlantStatus)
    assert [c[0] for c in spec.decode_checks] == ["SIM_TIME", "ACTIVE_FAULTS"]
    nan = bytearray(8)
    nan[0:4] = bytes.fromhex("0000c07f")  # a float32 NaN, little endian
    assert spec.decoded_problem(spec.dbc_message.decode(bytes(nan), decode_choices=False, scaling=True))[0] is (
        RejectReason.NOT_FINITE
    )


def test_the_specs_are_indexed_by_class_name_and_id() -> None:
    by_id = specs_by_id()
    assert sorted(by_id) == sorted(dbc.frame_id(message_name(c)) for c in MESSAGE_TYPES)
    for cls in MESSAGE_TYPES:
        s = spec_of(cls)
        assert spec_of(message_name(cls)) is s and by_id[s.frame_id] is s and s.cls is cls
        assert s.protected == (dbc.e2e_data_ids(s.name) is not None) and s.data_ids == dbc.e2e_data_ids(s.name)
        assert (s.crc, s.counter) == ((dbc.crc_signal(s.name), dbc.counter_signal(s.name)) if s.protected else ("", ""))
    assert spec_of(SAMPLES[0]) is spec_of(CtrlCmd)
    with pytest.raises(KeyError, match="no message 'NOPE' in the contract"):
        spec_of("NOPE")


# --- counters and the shells ---------------------------------------------------------------------------------


def test_frame_counter_and_sequence_delta() -> None:
    enc = Encoder()
    for expected in [*range(16), 0, 1]:
        assert frame_counter(enc.encode(RudderCmd((0.0,) * 4))[1]) == expected
    assert frame_counter(bytes([0x00, 0xF7, 0, 0, 0, 0, 0, 0])) == 7
    assert sequence_delta(None, 5) is None
    assert [sequence_delta(14, c) for c in (14, 15, 0, 1, 13)] == [0, 1, 2, 3, 15]


def test_encoder_counters_are_per_message_and_advance_only_for_protected_ones() -> None:
    enc = Encoder()
    assert enc.next_counter(RudderCmd) == 0 and enc.next_counter("CTRL_CMD") == 0
    enc.encode(RudderCmd((0.0,) * 4))
    enc.encode(RudderCmd((0.0,) * 4))
    enc.encode(CtrlStatus(CtrlState.BOOT, CtrlFault(0), Law.SMC, False, 0, 0, 0, 0.0))
    assert enc.next_counter(RudderCmd((1.0,) * 4)) == 2 and enc.next_counter(CtrlCmd) == 0
    assert enc.next_counter(CtrlStatus) == 0
    for _ in range(14):
        enc.encode(RudderCmd((0.0,) * 4))
    assert enc.next_counter(RudderCmd) == 0
    msg = enc.encode_can(YawSetpoint(1.0, 2.0, 3.0), timestamp=12.5)
    assert isinstance(msg, can.Message) and msg.timestamp == 12.5 and msg.is_extended_id is False
    assert enc.encode_can(YawSetpoint(1.0, 2.0, 3.0)).timestamp == 0.0
    assert msg.arbitration_id == dbc.frame_id("YAW_SETPOINT") and len(msg.data) == 8
    assert codec.to_can_message(5, b"\x01" * 8).timestamp == 0.0


def test_encode_frame_refuses_a_counter_outside_0_15() -> None:
    msg = RudderCmd((0.0,) * 4)
    assert frame_counter(encode_frame(msg, 15)[1]) == 15 and frame_counter(encode_frame(msg)[1]) == 0
    for counter in (-1, COUNTER_MODULO):
        with pytest.raises(ValueError, match=f"E2E counter {counter} outside 0..15"):
            encode_frame(msg, counter)
    assert encode_frame(CtrlStatus(CtrlState.BOOT, CtrlFault(0), Law.SMC, False, 0, 0, 0, 0.0), 99)  # not protected


def test_decoder_max_delta_counter_bounds() -> None:
    for bad in (0, 16, -1):
        with pytest.raises(ValueError, match=r"max_delta_counter must be 1\.\.15"):
            Decoder(bad)
    assert Decoder(1).max_delta_counter == 1 and Decoder(15).max_delta_counter == 15
    assert Decoder().max_delta_counter == MAX_DELTA_COUNTER


@pytest.mark.parametrize("max_delta", [1, 3, 15])
def test_the_counter_window_to_the_frame(max_delta: int) -> None:
    """delta 1..max accepted (delta - 1 frames lost), max + 1 a jump that resynchronises, 0 a stale frame."""
    for delta in range(0, 16):
        dec = Decoder(max_delta)
        assert isinstance(dec.decode(*raw_frame("YAW_SETPOINT", 5)), Accepted)
        result = dec.decode(*raw_frame("YAW_SETPOINT", (5 + delta) % 16))
        if delta == 0:
            assert result.reason is RejectReason.STALE_COUNTER  # type: ignore[union-attr]
            assert result.frame_id == dbc.frame_id("YAW_SETPOINT")  # type: ignore[union-attr]
        elif delta <= max_delta:
            assert isinstance(result, Accepted) and result.lost_frames == delta - 1 == dec.lost_frames
        else:
            assert result.reason is RejectReason.COUNTER_JUMP  # type: ignore[union-attr]
            assert (
                f"counter jumped by {delta} (max {max_delta}); the next frame after it resynchronises" in result.detail
            )  # type: ignore[union-attr]
            assert result.frame_id == dbc.frame_id("YAW_SETPOINT")  # type: ignore[union-attr]
            # the jump is remembered: the same frame again is stale, the next one resynchronises
            again = dec.decode(*raw_frame("YAW_SETPOINT", (5 + delta) % 16))
            assert again.reason is RejectReason.STALE_COUNTER  # type: ignore[union-attr]
            nxt = dec.decode(*raw_frame("YAW_SETPOINT", (6 + delta) % 16))
            if delta == 15:  # the frame after the jump carries the reference's own counter: a repeat
                assert nxt.reason is RejectReason.STALE_COUNTER  # type: ignore[union-attr]
                nxt = dec.decode(*raw_frame("YAW_SETPOINT", 6))  # and the one after it follows the reference
            assert isinstance(nxt, Accepted) and nxt.lost_frames == 0


def test_resync_forgets_one_message_or_all_and_reset_counters_keeps_the_sequence() -> None:
    dec = Decoder()
    dec.decode(*raw_frame("YAW_SETPOINT", 1))
    dec.decode(*raw_frame("RUDDER_CMD", 1))
    dec.resync(YawSetpoint)
    assert isinstance(dec.decode(*raw_frame("YAW_SETPOINT", 9)), Accepted)  # a new reference
    assert dec.decode(*raw_frame("RUDDER_CMD", 9)).reason is RejectReason.COUNTER_JUMP  # type: ignore[union-attr]
    dec.resync()
    dec.resync(CtrlCmd)  # nothing to forget: no error
    assert isinstance(dec.decode(*raw_frame("RUDDER_CMD", 1)), Accepted)
    assert isinstance(dec.decode(*raw_frame("YAW_SETPOINT", 1)), Accepted)
    dec.decode(*raw_frame("YAW_SETPOINT", 3))
    assert dec.lost_frames == 1 and dec.rejections[RejectReason.COUNTER_JUMP] == 1
    dec.reset_counters()
    assert dec.lost_frames == 0 and not dec.rejections
    assert dec.decode(*raw_frame("YAW_SETPOINT", 3)).reason is RejectReason.STALE_COUNTER  # type: ignore


def test_a_rejected_frame_does_not_move_the_reference() -> None:
    dec = Decoder()
    dec.decode(*raw_frame("RUDDER_CMD", 1))
    fid, bad = raw_frame("RUDDER_CMD", 2, RUDDER_1=-4096)
    assert dec.decode(fid, bad).reason is RejectReason.OUT_OF_RANGE  # type: ignore[union-attr]
    result = dec.decode(*raw_frame("RUDDER_CMD", 3))
    assert isinstance(result, Accepted) and result.lost_frames == 1


@pytest.mark.parametrize(
    ("kwargs", "reason", "detail"),
    [
        ({"is_error": True}, RejectReason.ERROR_FRAME, "CAN error frame"),
        ({"is_remote": True}, RejectReason.REMOTE_FRAME, "remote frames are not used"),
        ({"is_extended_id": True}, RejectReason.EXTENDED_ID, "29-bit id 0x00000110; contract is 11-bit only"),
        ({"is_fd": True}, RejectReason.FD_FRAME, "CAN FD frame on id 0x110; contract is classical CAN"),
        ({"dlc": 7}, RejectReason.WRONG_LENGTH, "YAW_SETPOINT: DLC 7 with 8 data bytes, expected DLC 8"),
    ],
)
def test_frame_level_rejections_in_order(kwargs: dict[str, object], reason: RejectReason, detail: str) -> None:
    fid, data = raw_frame("YAW_SETPOINT", 1)
    dec = Decoder()
    result = dec.decode(fid, data, **kwargs)  # type: ignore[arg-type]
    assert result == Rejected(reason, fid, detail) and dec.rejections == {reason: 1}
    assert isinstance(dec.decode(fid, data, dlc=8), Accepted)  # the rejected frame set no reference


def test_can_messages_are_decoded_with_their_flags() -> None:
    fid, data = raw_frame("YAW_SETPOINT", 1)
    dec = Decoder()
    for kwargs, reason in (
        ({"is_error_frame": True}, RejectReason.ERROR_FRAME),
        ({"is_remote_frame": True}, RejectReason.REMOTE_FRAME),
        ({"is_extended_id": True}, RejectReason.EXTENDED_ID),
        ({"is_fd": True}, RejectReason.FD_FRAME),
    ):
        frame = can.Message(arbitration_id=fid, data=data, **{"is_extended_id": False, **kwargs})
        assert dec.decode_can(frame).reason is reason  # type: ignore[union-attr]
    short = can.Message(arbitration_id=fid, data=data[:6], is_extended_id=False)
    assert dec.decode_can(short) == Rejected(RejectReason.WRONG_LENGTH, fid, "YAW_SETPOINT: 6 bytes, expected 8")
    unknown = dec.decode_can(can.Message(arbitration_id=0x7AB, data=data, is_extended_id=False))
    assert unknown == Rejected(RejectReason.UNKNOWN_ID, 0x7AB, "id 0x7AB is not in the contract")
    assert isinstance(dec.decode_can(can.Message(arbitration_id=fid, data=data, is_extended_id=False)), Accepted)


def test_crc_and_unexpected_errors() -> None:
    fid, data = raw_frame("YAW_SETPOINT", 1)
    bad = bytes([data[0] ^ 1]) + data[1:]
    assert Decoder().decode(fid, bad) == Rejected(RejectReason.CRC_MISMATCH, fid, "YAW_SETPOINT: E2E P02 CRC mismatch")
    result = Decoder().decode("x", data)  # type: ignore[arg-type]
    assert result.reason is RejectReason.MALFORMED and result.frame_id == -1  # type: ignore[union-attr]
    assert re.match(r"\w+Error: ", result.detail)  # type: ignore[union-attr]
    result = Decoder().decode(fid, None)  # type: ignore[arg-type]
    assert result.reason is RejectReason.MALFORMED and result.frame_id == fid  # type: ignore[union-attr]
    assert codec._malformed(7.0, ValueError("v")) == Rejected(RejectReason.MALFORMED, 7, "ValueError: v")
    assert codec._malformed(object(), KeyError("k")).frame_id == -1


def test_a_frame_that_makes_the_decoder_raise_is_malformed_counted_and_named() -> None:
    """decode_can never raises on what a bus hands it: a frame whose fields are broken is MALFORMED, with its id
    where it has one, the exception named, and counted like any rejection."""
    fid, data = raw_frame("YAW_SETPOINT", 1)
    dec = Decoder()
    broken = can.Message(arbitration_id=fid, data=data, is_extended_id=False)
    broken.data = None  # type: ignore[assignment]
    result = dec.decode_can(broken)
    assert isinstance(result, Rejected) and result.reason is RejectReason.MALFORMED and result.frame_id == fid
    assert result.detail.startswith("TypeError: ")
    no_id = types.SimpleNamespace(data=data)
    assert dec.decode_can(no_id) == Rejected(  # type: ignore[arg-type]
        RejectReason.MALFORMED, -1, "AttributeError: 'types.SimpleNamespace' object has no attribute 'arbitration_id'"
    )
    assert dec.rejections == {RejectReason.MALFORMED: 2}
