"""Codec: round trips, quantisation, boundaries, E2E CRC and counters, every rejection reason."""

from __future__ import annotations

import math
import re

import can
import numpy as np
import pytest
from e2e.p02 import e2e_p02_check, e2e_p02_protect
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.control.quantise import quantise
from firmware_py.wire import dbc
from firmware_py.wire.codec import (
    MAX_DELTA_COUNTER,
    Accepted,
    Decoder,
    Encoder,
    MessageSpec,
    Rejected,
    RejectReason,
    encode_frame,
    signal_problem,
    spec_of,
    specs,
)
from firmware_py.wire.messages import (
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
    Reference,
    RudderCmd,
    SysidCmd,
    SysidSignal,
    YawFeedback,
    YawSetpoint,
)

pytestmark = pytest.mark.usefixtures("fresh_codec")  # the specs built in each test, under mutmut's mutant

PROTECTED = {"CTRL_CMD", "YAW_FEEDBACK", "RUDDER_CMD", "YAW_SETPOINT"}


def phys(message: str, signal: str) -> st.SearchStrategy[float]:
    lo, hi = dbc.signal_range(message, signal)
    return st.floats(lo, hi, allow_nan=False)


def raw_int(message: str, signal: str) -> st.SearchStrategy[int]:
    """Every whole value of an integer signal's DBC range."""
    lo, hi = dbc.signal_range(message, signal)
    return st.integers(int(lo), int(hi))


def q(message: str, signal: str, value: float) -> float:
    """What a cantools encode + decode of the signal makes of ``value`` (the codec's own arithmetic)."""
    sig = dbc.signal(message, signal)
    return sig.conversion.raw_to_scaled(sig.conversion.scaled_to_raw(value))  # type: ignore[no-any-return]


def to_signals(msg: Message) -> dict[str, float | int]:
    return spec_of(msg).to_signals(msg)


messages: st.SearchStrategy[Message] = st.one_of(
    st.builds(CtrlCmd, st.sampled_from(ModeReq), st.sampled_from(Law), st.sampled_from(Reference)),
    st.builds(
        YawFeedback,
        phys("YAW_FEEDBACK", "YAW"),
        phys("YAW_FEEDBACK", "YAW_RATE"),
        st.integers(0, 3).map(FeedbackStatus),
    ),
    st.builds(RudderCmd, st.tuples(*[phys("RUDDER_CMD", f"RUDDER_{i}") for i in range(1, 5)])),
    st.builds(
        YawSetpoint,
        phys("YAW_SETPOINT", "YAW_REF"),
        phys("YAW_SETPOINT", "YAW_RATE_REF"),
        phys("YAW_SETPOINT", "YAW_ACC_REF"),
    ),
    st.builds(
        SysidCmd,
        raw_int("SYSID_CMD", "SYSID_REQUEST_ID"),
        st.sampled_from(SysidSignal),
        phys("SYSID_CMD", "SYSID_AMPLITUDE"),
        phys("SYSID_CMD", "SYSID_F_START"),
        phys("SYSID_CMD", "SYSID_F_END"),
        phys("SYSID_CMD", "SYSID_DURATION"),
    ),
    st.builds(
        CtrlStatus,
        st.sampled_from(CtrlState),
        st.integers(0, 63).map(CtrlFault),
        st.sampled_from(Law),
        st.booleans(),
        raw_int("CTRL_STATUS", "OVERRUNS"),
        raw_int("CTRL_STATUS", "MAX_LATENESS_US"),
        raw_int("CTRL_STATUS", "REJECTED_FRAMES"),
        phys("CTRL_STATUS", "YAW_ERROR"),
    ),
    st.builds(
        PlantStatus,
        phys("PLANT_STATUS", "SIM_TIME"),
        st.integers(0, 63).map(PlantFault),
        st.booleans(),
        st.integers(0, 65535),
    ),
)


def expected_after_bus(msg: Message) -> dict[str, float | int]:
    name = spec_of(msg).name
    return {s: (q(name, s, v) if isinstance(v, float) else v) for s, v in to_signals(msg).items()}


@settings(max_examples=400)
@given(messages)
def test_round_trip_every_message_full_range(msg: Message) -> None:
    frame_id, data = Encoder().encode(msg)
    assert len(data) == 8
    result = Decoder().decode(frame_id, data)
    assert isinstance(result, Accepted), result
    assert type(result.message) is type(msg)
    assert to_signals(result.message) == expected_after_bus(msg)
    again = Encoder().encode(result.message)
    assert again == (frame_id, data)  # decoded values re-encode to the same frame


@settings(max_examples=300)
@given(
    st.floats(-838.8608, 838.8607, allow_nan=False),
    st.floats(-838.8608, 838.8607, allow_nan=False),
)
def test_quantise_equals_cantools_round_trip(yaw: float, rate: float) -> None:
    db = dbc.database()
    values = {
        "YAW_FEEDBACK_CRC": 0,
        "YAW_FEEDBACK_COUNTER": 0,
        "YAW_FEEDBACK_STATUS": 0,
        "YAW": yaw,
        "YAW_RATE": rate,
    }
    decoded = db.decode_message("YAW_FEEDBACK", db.encode_message("YAW_FEEDBACK", values))
    assert float(decoded["YAW"]).hex() == q("YAW_FEEDBACK", "YAW", yaw).hex()
    assert float(decoded["YAW_RATE"]).hex() == q("YAW_FEEDBACK", "YAW_RATE", rate).hex()


@pytest.mark.parametrize(
    ("message", "signal"),
    [
        ("YAW_FEEDBACK", "YAW"),
        ("RUDDER_CMD", "RUDDER_1"),
        ("YAW_SETPOINT", "YAW_REF"),
        ("YAW_SETPOINT", "YAW_ACC_REF"),
        ("CTRL_STATUS", "YAW_ERROR"),
        ("PLANT_STATUS", "SIM_TIME"),
    ],
)
def test_quantise_vectorised_bit_for_bit(message: str, signal: str) -> None:
    rng = np.random.default_rng(12345)
    sig = dbc.signal(message, signal)
    lo, hi = dbc.signal_range(message, signal)
    scale = dbc.scale(message, signal)
    halves = (rng.integers(round(lo / scale), round(hi / scale), 1000) + 0.5) * scale  # ties: half-even matters
    values = np.concatenate([rng.uniform(lo, hi, 3000), halves, [lo, hi, 0.0, -0.0]])
    values = values[(values >= lo) & (values <= hi)]
    vectorised = quantise(values, scale)
    assert isinstance(vectorised, np.ndarray)
    expected = [sig.conversion.raw_to_scaled(sig.conversion.scaled_to_raw(float(v))) for v in values]
    assert vectorised.tobytes() == np.asarray(expected, dtype=np.float64).tobytes()


def test_quantise_is_half_even() -> None:
    assert quantise(0.5, 1.0) == 0.0 and quantise(1.5, 1.0) == 2.0
    assert quantise(2.5, 1.0) == 2.0


@pytest.mark.parametrize(
    ("message", "signal", "scale"),
    [
        ("YAW_FEEDBACK", "YAW", 1e-4),
        ("YAW_FEEDBACK", "YAW_RATE", 1e-4),
        ("RUDDER_CMD", "RUDDER_3", 0.01),
        ("YAW_SETPOINT", "YAW_REF", 1e-3),
        ("YAW_SETPOINT", "YAW_RATE_REF", 0.01),
        ("YAW_SETPOINT", "YAW_ACC_REF", 0.1),
        ("CTRL_STATUS", "YAW_ERROR", 0.01),
        ("PLANT_STATUS", "SIM_TIME", 1e-3),
    ],
)
def test_resolution(message: str, signal: str, scale: float) -> None:
    assert dbc.scale(message, signal) == scale


def test_one_lsb_of_yaw_rate_reaches_the_wire() -> None:
    fid, a = encode_frame(YawFeedback(0.0, 0.0001, FeedbackStatus(0)))
    _, b = encode_frame(YawFeedback(0.0, 0.0, FeedbackStatus(0)))
    assert int.from_bytes(a[5:8], "little") == 1 and int.from_bytes(b[5:8], "little") == 0
    result = Decoder().decode(fid, a)
    assert isinstance(result, Accepted) and result.message.yaw_rate_deg_s == 0.0001  # type: ignore[union-attr]


def _rudder(v: float) -> RudderCmd:
    return RudderCmd((0.0, v, 0.0, 0.0))


BOUNDARIES = [
    ("YAW_FEEDBACK.YAW", lambda v: YawFeedback(v, 0.0, FeedbackStatus(3)), -838.8608, 838.8607, 1e-4),
    ("YAW_FEEDBACK.YAW_RATE", lambda v: YawFeedback(0.0, v, FeedbackStatus(3)), -838.8608, 838.8607, 1e-4),
    ("RUDDER_CMD.RUDDER_2", _rudder, -40.95, 40.95, 0.01),
    ("YAW_SETPOINT.YAW_REF", lambda v: YawSetpoint(v, 0.0, 0.0), -524.288, 524.287, 1e-3),
    ("YAW_SETPOINT.YAW_RATE_REF", lambda v: YawSetpoint(0.0, v, 0.0), -327.68, 327.67, 0.01),
    ("YAW_SETPOINT.YAW_ACC_REF", lambda v: YawSetpoint(0.0, 0.0, v), -3276.8, 3276.7, 0.1),
    (
        "CTRL_STATUS.YAW_ERROR",
        lambda v: CtrlStatus(CtrlState.BOOT, CtrlFault(0), Law.SMC, False, 0, 0, 0, v),
        -327.68,
        327.67,
        0.01,
    ),
    (
        "CTRL_STATUS.OVERRUNS",
        lambda v: CtrlStatus(CtrlState.BOOT, CtrlFault(0), Law.SMC, False, v, 0, 0, 0.0),
        0,
        2047,
        1,
    ),
    (
        "CTRL_STATUS.MAX_LATENESS_US",
        lambda v: CtrlStatus(CtrlState.BOOT, CtrlFault(0), Law.SMC, False, 0, v, 0, 0.0),
        0,
        1023,
        1,
    ),
    (
        "CTRL_STATUS.REJECTED_FRAMES",
        lambda v: CtrlStatus(CtrlState.BOOT, CtrlFault(0), Law.SMC, False, 0, 0, v, 0.0),
        0,
        4095,
        1,
    ),
    ("PLANT_STATUS.SIM_TIME", lambda v: PlantStatus(v, PlantFault(0), False, 0), 0.0, 4294967.295, 1e-3),
    ("PLANT_STATUS.PLANT_STEP", lambda v: PlantStatus(0.0, PlantFault(0), False, v), 0, 65535, 1),
]


@pytest.mark.parametrize(("where", "make", "lo", "hi", "step"), BOUNDARIES, ids=[b[0] for b in BOUNDARIES])
def test_boundaries(where: str, make, lo: float, hi: float, step: float) -> None:  # type: ignore[no-untyped-def]
    decoder = Decoder()
    for value in (lo, hi):
        result = decoder.decode(*Encoder().encode(make(value)))
        assert isinstance(result, Accepted), (where, value, result)
        decoder.resync()
    encoder = Encoder()
    for beyond in (lo - step, hi + step):
        beyond = type(lo)(round(beyond, 6)) if isinstance(lo, float) else beyond
        with pytest.raises(ValueError, match=rf"{where} = .* outside {re.escape(f'[{lo:.10g}, {hi:.10g}]')}"):
            encoder.encode(make(beyond))
    if isinstance(lo, float):
        for bad in (math.nan, math.inf, -math.inf):
            with pytest.raises(ValueError, match=rf"{where} = .*(not finite|outside)"):
                encoder.encode(make(bad))
    assert encoder.next_counter(make(lo)) == 0  # failed encodes do not consume the counter


def test_invalid_enum_and_non_integer_rejected_at_encode() -> None:
    with pytest.raises(ValueError, match=r"CTRL_CMD.REFERENCE = 5 outside \[0, 4\]"):
        encode_frame(CtrlCmd(ModeReq.ARM, Law.SMC, 5))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"CTRL_STATUS\.OVERRUNS = 1\.5 is not an integer"):
        encode_frame(CtrlStatus(CtrlState.BOOT, CtrlFault(0), Law.SMC, False, 1.5, 0, 0, 0.0))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="needs 4 values"):
        encode_frame(RudderCmd((1.0, 2.0, 3.0)))  # type: ignore[arg-type]


@pytest.mark.parametrize("bad", ["1.0", None, True, [1.0]], ids=repr)
def test_a_value_that_is_no_number_is_a_value_error_naming_the_signal(bad: object) -> None:
    """Not a TypeError from a comparison deep inside: the encoder names the signal (bool is no number either)."""
    encoder = Encoder()
    with pytest.raises(ValueError, match=rf"RUDDER_CMD\.RUDDER_2 = {re.escape(repr(bad))} is not a number"):
        encoder.encode(RudderCmd((1.0, bad, 3.0, 4.0)))  # type: ignore[arg-type]
    assert encoder.next_counter(RudderCmd) == 0


@pytest.mark.parametrize("kind", [s for s in specs().values() if s.name in PROTECTED], ids=lambda s: s.name)
def test_crc_matches_e2e_package_and_every_bit_flip_breaks_it(kind) -> None:  # type: ignore[no-untyped-def]
    sample = {
        "CTRL_CMD": CtrlCmd(ModeReq.TRACK, Law.TDE_ISMC, Reference.C),
        "YAW_FEEDBACK": YawFeedback(-12.5, 3.25, FeedbackStatus.YAW_VALID),
        "RUDDER_CMD": RudderCmd((1.0, -2.0, 3.0, -4.0)),
        "YAW_SETPOINT": YawSetpoint(45.0, 1.0, -2.0),
    }[kind.name]
    ids = dbc.e2e_data_ids(kind.name)
    encoder = Encoder()
    for counter in range(16):
        frame_id, data = encoder.encode(sample)
        assert frame_id == kind.frame_id and data[1] & 0x0F == counter
        assert e2e_p02_check(data, ids, length=8)
        reference = bytearray(data)
        reference[0] = 0
        e2e_p02_protect(reference, ids, length=8, increment_counter=False)
        assert bytes(reference) == data
        for bit in range(64):
            flipped = bytearray(data)
            flipped[bit // 8] ^= 1 << (bit % 8)
            assert not e2e_p02_check(flipped, ids, length=8), (counter, bit)
            result = Decoder().decode(frame_id, bytes(flipped))
            assert isinstance(result, Rejected) and result.reason is RejectReason.CRC_MISMATCH


def test_frame_under_another_protected_id_fails_crc() -> None:
    _, data = Encoder().encode(YawFeedback(1.0, 2.0, FeedbackStatus(3)))
    result = Decoder().decode(0x101, data)
    assert isinstance(result, Rejected) and result.reason is RejectReason.CRC_MISMATCH


def test_encoder_counter_increments_and_wraps() -> None:
    encoder = Encoder()
    counters = [encoder.encode(_rudder(0.0))[1][1] & 0x0F for _ in range(33)]
    assert counters == [i % 16 for i in range(33)]
    assert encoder.next_counter(RudderCmd) == 1
    assert encoder.next_counter("YAW_FEEDBACK") == 0  # counters are per message


def _feedback_frames(n: int) -> list[tuple[int, bytes]]:
    encoder = Encoder()
    return [encoder.encode(YawFeedback(float(i), 0.0, FeedbackStatus(3))) for i in range(n)]


def test_repeated_counter_is_stale() -> None:
    frames, decoder = _feedback_frames(2), Decoder()
    assert isinstance(decoder.decode(*frames[0]), Accepted)
    stale = decoder.decode(*frames[0])
    assert isinstance(stale, Rejected) and stale.reason is RejectReason.STALE_COUNTER
    ok = decoder.decode(*frames[1])
    assert isinstance(ok, Accepted) and ok.lost_frames == 0
    assert decoder.rejections == {RejectReason.STALE_COUNTER: 1}


def test_counter_jumps_count_lost_frames_up_to_max_delta() -> None:
    frames, decoder = _feedback_frames(40), Decoder()
    assert MAX_DELTA_COUNTER == 3
    assert decoder.decode(*frames[5]) == Accepted(
        YawFeedback(5.0, 0.0, FeedbackStatus(3)), 0, 0x100
    )  # first = reference
    assert decoder.decode(*frames[7]).lost_frames == 1  # type: ignore[union-attr]
    assert decoder.decode(*frames[10]).lost_frames == 2  # type: ignore[union-attr]
    assert decoder.lost_frames == 3
    jump = decoder.decode(*frames[14])
    assert isinstance(jump, Rejected) and jump.reason is RejectReason.COUNTER_JUMP
    resumed = decoder.decode(*frames[15])  # the jump frame became the reference
    assert isinstance(resumed, Accepted) and resumed.lost_frames == 0
    wrapped = decoder.decode(*frames[17])  # counter 15 -> 1 across the wrap: delta 2
    assert isinstance(wrapped, Accepted) and wrapped.lost_frames == 1
    assert decoder.lost_frames == 4 and decoder.rejections[RejectReason.COUNTER_JUMP] == 1
    decoder.reset_counters()
    assert decoder.lost_frames == 0 and not decoder.rejections
    assert isinstance(decoder.decode(*frames[18]), Accepted)  # sequence state survives reset_counters


def test_a_replayed_old_frame_never_costs_the_genuine_frame_after_it() -> None:
    """A replay of a frame 1..12 frames older than the newest (one that waited behind newer ones, as under load on
    vcan) is a COUNTER_JUMP that keeps the reference: the genuine frame after it follows the reference and is
    accepted with nothing lost. (A jump that became the reference made that genuine frame a jump too: one genuine
    sample lost per replay, and in lockstep a controller waiting for a feedback that was on the bus.) A replay 13..15
    frames old is delta 3..1 to a 4-bit counter: indistinguishable from fresh, the residual of Profile 2."""
    for age in range(1, 13):
        frames, decoder = _feedback_frames(40), Decoder()
        for k in range(20):
            assert isinstance(decoder.decode(*frames[k]), Accepted)
        replay = decoder.decode(*frames[19 - age])
        assert isinstance(replay, Rejected) and replay.reason is RejectReason.COUNTER_JUMP, age
        for k in range(20, 25):
            genuine = decoder.decode(*frames[k])
            assert isinstance(genuine, Accepted) and genuine.lost_frames == 0, (age, k, genuine)
            assert genuine.message.yaw_deg == float(k)
        assert decoder.lost_frames == 0 and decoder.rejections == {RejectReason.COUNTER_JUMP: 1}


def test_a_replay_after_the_next_genuine_frame_loses_nothing_and_a_repeated_jump_is_stale() -> None:
    frames, decoder = _feedback_frames(8), Decoder()
    for k in range(4):
        decoder.decode(*frames[k])
    late = decoder.decode(*frames[2])  # frame 2 replayed after frame 3: delta 15
    assert isinstance(late, Rejected) and late.reason is RejectReason.COUNTER_JUMP
    again = decoder.decode(*frames[2])
    assert isinstance(again, Rejected) and again.reason is RejectReason.STALE_COUNTER
    nxt = decoder.decode(*frames[4])
    assert isinstance(nxt, Accepted) and nxt.lost_frames == 0 and decoder.lost_frames == 0


def test_a_sender_that_really_jumped_is_resynchronised_by_its_second_frame() -> None:
    frames, decoder = _feedback_frames(40), Decoder()
    decoder.decode(*frames[0])
    assert decoder.decode(*frames[8]).reason is RejectReason.COUNTER_JUMP  # type: ignore[union-attr]
    assert decoder.decode(*frames[13]).reason is RejectReason.COUNTER_JUMP  # type: ignore[union-attr]
    resumed = decoder.decode(*frames[14])  # follows the last jump by one: the new reference
    assert isinstance(resumed, Accepted) and resumed.lost_frames == 0
    assert isinstance(decoder.decode(*frames[15]), Accepted)
    assert decoder.decode(*frames[8]).reason is RejectReason.COUNTER_JUMP  # type: ignore[union-attr]


def test_max_delta_counter_configurable_and_resync() -> None:
    frames = _feedback_frames(20)
    decoder = Decoder(max_delta_counter=15)
    decoder.decode(*frames[0])
    assert decoder.decode(*frames[15]).lost_frames == 14  # type: ignore[union-attr]
    decoder = Decoder(max_delta_counter=1)
    decoder.decode(*frames[0])
    assert decoder.decode(*frames[2]).reason is RejectReason.COUNTER_JUMP  # type: ignore[union-attr]
    decoder.resync(YawFeedback)
    decoder.decode(*frames[3])
    decoder.resync("YAW_FEEDBACK")
    assert isinstance(decoder.decode(*frames[3]), Accepted)  # after resync even a repeat is the new reference
    decoder.resync()
    assert isinstance(decoder.decode(*frames[9]), Accepted)
    with pytest.raises(ValueError):
        Decoder(max_delta_counter=16)


def test_status_messages_have_no_counter() -> None:
    frame = Encoder().encode(PlantStatus(1.0, PlantFault.DELAY, False, 7))
    decoder = Decoder()
    assert all(isinstance(decoder.decode(*frame), Accepted) for _ in range(3))


def _protected_raw(name: str, raw: dict[str, int], counter: int = 0) -> tuple[int, bytes]:
    """A frame with arbitrary raw values and a valid E2E CRC (bypasses the encoder's checks)."""
    db = dbc.database()
    data = bytearray(
        db.encode_message(name, {**raw, f"{name}_CRC": 0, f"{name}_COUNTER": counter}, scaling=False, strict=False)
    )
    e2e_p02_protect(data, dbc.e2e_data_ids(name), length=8, increment_counter=False)
    return db.get_message_by_name(name).frame_id, bytes(data)


@pytest.mark.parametrize(
    ("frame", "detail"),
    [
        (
            _protected_raw("RUDDER_CMD", {"RUDDER_1": 0, "RUDDER_2": -4096, "RUDDER_3": 0, "RUDDER_4": 0}),
            "RUDDER_CMD.RUDDER_2 = -40.96 outside",
        ),
        (_protected_raw("CTRL_CMD", {"MODE_REQ": 3, "LAW": 0, "REFERENCE": 0}), "MODE_REQ = 3"),
        (_protected_raw("CTRL_CMD", {"MODE_REQ": 0, "LAW": 0, "REFERENCE": 7}), "REFERENCE = 7"),
        (_protected_raw("YAW_FEEDBACK", {"YAW_FEEDBACK_STATUS": 4, "YAW": 0, "YAW_RATE": 0}), "STATUS = 4"),
        ((0x300, bytes([0x05, 0, 0, 0, 0, 0, 0, 0])), "STATE = 5"),
        ((0x300, bytes([0x00, 0x02, 0, 0, 0, 0, 0, 0])), "FAULTS = 64"),
        ((0x301, bytes([0, 0, 0, 0, 0x40, 0, 0, 0])), "ACTIVE_FAULTS = 64"),
    ],
)
def test_out_of_range_rejected(frame: tuple[int, bytes], detail: str) -> None:
    decoder = Decoder()
    result = decoder.decode(*frame)
    assert isinstance(result, Rejected) and result.reason is RejectReason.OUT_OF_RANGE
    assert detail in result.detail
    assert decoder.rejections == {RejectReason.OUT_OF_RANGE: 1}


def test_out_of_range_frame_does_not_move_the_reference() -> None:
    bad = _protected_raw("RUDDER_CMD", {"RUDDER_1": -4096, "RUDDER_2": 0, "RUDDER_3": 0, "RUDDER_4": 0}, counter=1)
    good0 = _protected_raw("RUDDER_CMD", {"RUDDER_1": 1, "RUDDER_2": 0, "RUDDER_3": 0, "RUDDER_4": 0}, counter=0)
    good2 = _protected_raw("RUDDER_CMD", {"RUDDER_1": 2, "RUDDER_2": 0, "RUDDER_3": 0, "RUDDER_4": 0}, counter=2)
    decoder = Decoder()
    assert isinstance(decoder.decode(*good0), Accepted)
    assert decoder.decode(*bad).reason is RejectReason.OUT_OF_RANGE  # type: ignore[union-attr]
    result = decoder.decode(*good2)
    assert isinstance(result, Accepted) and result.lost_frames == 1


def test_frame_level_rejections() -> None:
    frame_id, data = Encoder().encode(_rudder(1.0))
    decoder = Decoder()
    cases = [
        (decoder.decode(0x123, data), RejectReason.UNKNOWN_ID),
        (decoder.decode(frame_id, data[:7]), RejectReason.WRONG_LENGTH),
        (decoder.decode(frame_id, data + b"\0"), RejectReason.WRONG_LENGTH),
        (decoder.decode(frame_id, data, is_extended_id=True), RejectReason.EXTENDED_ID),
        (decoder.decode(frame_id, b"", is_remote=True), RejectReason.REMOTE_FRAME),
        (decoder.decode(0, b"", is_error=True), RejectReason.ERROR_FRAME),
        (decoder.decode(frame_id, None), RejectReason.MALFORMED),  # type: ignore[arg-type]
        (decoder.decode(frame_id, "not bytes"), RejectReason.MALFORMED),  # type: ignore[arg-type]
    ]
    for result, reason in cases:
        assert isinstance(result, Rejected) and result.reason is reason, (result, reason)
    assert sum(decoder.rejections.values()) == len(cases)
    assert decoder.rejections[RejectReason.WRONG_LENGTH] == 2
    assert isinstance(decoder.decode(frame_id, data), Accepted)  # rejections did not disturb the sequence


def test_not_finite_reason(monkeypatch: pytest.MonkeyPatch) -> None:
    sig = dbc.signal("YAW_FEEDBACK", "YAW")
    assert signal_problem("YAW_FEEDBACK", sig, math.nan) == (
        RejectReason.NOT_FINITE,
        "YAW_FEEDBACK.YAW = nan is not finite",
    )
    with pytest.raises(ValueError, match=r"YAW_FEEDBACK\.YAW = nan is not finite"):
        Encoder().encode(YawFeedback(math.nan, 1.0, FeedbackStatus(3)))
    # integer-coded signals decode to finite numbers, so the decoder checks only what the raw bits can get wrong:
    # a signal whose DBC range is narrower than its bits, an enumeration with gaps
    checked = {name for s in specs().values() for name, *_ in s.decode_checks}
    assert "RUDDER_1" in checked and "MODE_REQ" in checked and "YAW_FEEDBACK_STATUS" in checked
    assert "YAW" not in checked and "YAW_RATE" not in checked  # full 24-bit range: no raw value is out of it


def test_unexpected_exception_becomes_malformed(monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(*_a: object, **_k: object) -> None:
        raise RuntimeError("boom")

    frame = Encoder().encode(PlantStatus(1.0, PlantFault(0), True, 1))
    monkeypatch.setattr(dbc.message("PLANT_STATUS"), "decode", boom)  # cantools' unpacking raises
    result = Decoder(generated=False).decode(*frame)
    assert isinstance(result, Rejected) and result.reason is RejectReason.MALFORMED and "boom" in result.detail
    monkeypatch.setattr(MessageSpec, "unpacked", boom)  # and so does the generated codec's
    result = Decoder().decode(*frame)
    assert isinstance(result, Rejected) and result.reason is RejectReason.MALFORMED and "boom" in result.detail


@settings(max_examples=500)
@given(
    st.integers(-(2**40), 2**40),
    st.binary(max_size=12),
    st.booleans(),
    st.booleans(),
    st.booleans(),
)
def test_decoder_never_raises(frame_id: int, data: bytes, ext: bool, rtr: bool, err: bool) -> None:
    result = Decoder().decode(frame_id, data, ext, rtr, err)
    assert isinstance(result, Accepted | Rejected)


@settings(max_examples=300)
@given(st.sampled_from([0x050, 0x100, 0x101, 0x110, 0x300, 0x301]), st.binary(min_size=8, max_size=8))
def test_random_payloads_are_accepted_only_if_valid(frame_id: int, data: bytes) -> None:
    result = Decoder().decode(frame_id, data)
    name = {0x050: "CTRL_CMD", 0x100: "YAW_FEEDBACK", 0x101: "RUDDER_CMD", 0x110: "YAW_SETPOINT"}.get(frame_id)
    if name is not None:
        assert isinstance(result, Accepted) == e2e_p02_check(data, dbc.e2e_data_ids(name), length=8) or (
            isinstance(result, Rejected) and result.reason is RejectReason.OUT_OF_RANGE
        )
    if isinstance(result, Accepted):  # an accepted message survives a re-encode unchanged
        again = Decoder().decode(*encode_frame(result.message, data[1] & 0x0F))
        assert isinstance(again, Accepted) and again.message == result.message


def test_can_message_helpers() -> None:
    msg = Encoder().encode_can(YawSetpoint(1.0, 2.0, 3.0), timestamp=1.5)
    assert isinstance(msg, can.Message) and not msg.is_extended_id and msg.dlc == 8 and msg.timestamp == 1.5
    result = Decoder().decode_can(msg)
    assert isinstance(result, Accepted) and result.message == YawSetpoint(1.0, 2.0, 3.0)


def test_fd_frames_and_a_wrong_dlc_are_rejected_with_a_named_reason() -> None:
    """Issue 10 item 10: an FD frame, or DLC 2 with 8 data bytes, is not a contract frame."""
    frame = Encoder().encode_can(YawFeedback(1.0, 2.0, FeedbackStatus(3)))
    fd = can.Message(arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=False, is_fd=True)
    result = Decoder().decode_can(fd)
    assert isinstance(result, Rejected) and result.reason is RejectReason.FD_FRAME and "FD" in result.detail
    short_dlc = can.Message(arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=False, dlc=2)
    result = Decoder().decode_can(short_dlc)
    assert isinstance(result, Rejected) and result.reason is RejectReason.WRONG_LENGTH
    assert "DLC 2 with 8 data bytes" in result.detail
    assert isinstance(Decoder().decode_can(frame), Accepted)  # the same frame with DLC 8 is fine
