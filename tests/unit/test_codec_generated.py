"""The generated codec (``codec.Layout``, built from the DBC at start-up) against cantools, frame by frame.

The proof the issue asks for: on every frame of the receive fuzz corpus (``tests/bus/test_receive_fuzz.py``, 120 000
seeded frames: valid, bit-flipped, replayed, random, lying about their length) the generated decoder gives exactly
what the cantools path gives (the same message with the same field types, or the same rejection with the same
detail), every 8-byte payload of a contract id unpacks to exactly cantools' values or is refused for the same signal,
and every accepted message encodes to the very bytes cantools packs. The E2E CRC stays autosar-e2e's on both paths.
"""

from __future__ import annotations

import math
import random

import can
import pytest

from firmware_py.wire import dbc
from firmware_py.wire.codec import (
    Accepted,
    Decoder,
    Encoder,
    Rejected,
    RejectReason,
    _raw_interval,
    specs,
    specs_by_id,
)
from firmware_py.wire.messages import (
    CtrlFault,
    CtrlState,
    CtrlStatus,
    FeedbackStatus,
    Law,
    PlantFault,
    PlantStatus,
    RudderCmd,
    SysidCmd,
    SysidSignal,
    YawFeedback,
    YawSetpoint,
)
from tests.bus.test_receive_fuzz import N_FRAMES, SEED, _frames

pytestmark = pytest.mark.usefixtures("fresh_codec")  # the specs built in each test, under mutmut's mutant


@pytest.fixture(scope="module")
def corpus() -> list[can.Message]:
    return _frames(random.Random(SEED))


def _same(a: Accepted | Rejected, b: Accepted | Rejected) -> bool:
    """Equal results, and for a message equal field types too (an IntFlag is not its int, a bool not its 1)."""
    if a != b or type(a) is not type(b):
        return False
    if isinstance(a, Accepted):
        return all(
            type(getattr(a.message, f)) is type(getattr(b.message, f))  # type: ignore[union-attr]
            for f in a.message.__dataclass_fields__
        )
    return True


def test_every_message_of_the_contract_is_generated() -> None:
    assert all(s.layout is not None for s in specs().values())
    assert all(s.layout is None for s in Decoder(generated=False)._specs.values())


def test_the_generated_decoder_equals_cantools_on_every_frame_of_the_fuzz_corpus(corpus: list[can.Message]) -> None:
    generated, reference = Decoder(), Decoder(generated=False)
    verdicts: dict[str, int] = {}
    for k, frame in enumerate(corpus):
        got, want = generated.decode_can(frame), reference.decode_can(frame)
        assert _same(got, want), (k, frame, got, want)
        key = "accepted" if isinstance(got, Accepted) else got.reason.value
        verdicts[key] = verdicts.get(key, 0) + 1
    assert sum(verdicts.values()) == N_FRAMES and verdicts["accepted"] > 20_000 and verdicts["OUT_OF_RANGE"] > 100
    assert generated.rejections == reference.rejections and generated.lost_frames == reference.lost_frames


def test_every_payload_of_the_corpus_unpacks_as_cantools_unpacks_it(corpus: list[can.Message]) -> None:
    """Below the E2E check: each 8-byte payload under each contract id (the CRC would refuse most of them), through
    the generated unpacking and through cantools' decode, the range check and the field conversion."""
    payloads = {bytes(f.data) for f in corpus if len(f.data) == 8 and not f.is_remote_frame}
    assert len(payloads) > 50_000
    outside = 0
    for spec in specs_by_id().values():
        for payload in payloads:
            got = spec.unpacked(payload)
            values = spec.dbc_message.decode(payload, decode_choices=False, scaling=True)
            problem = spec.decoded_problem(values)  # type: ignore[arg-type]
            if problem is not None:
                assert got == problem, (spec.name, payload.hex())
                outside += 1
                continue
            want = spec.from_signals(values)  # type: ignore[arg-type]
            assert got == want and all(
                type(getattr(got, f)) is type(getattr(want, f)) for f in want.__dataclass_fields__
            ), (spec.name, payload.hex())
    assert outside > 10_000  # the refusals are exercised, not only the acceptances


def test_every_accepted_message_encodes_to_the_bytes_cantools_packs(corpus: list[can.Message]) -> None:
    decoder, generated, reference = Decoder(), Encoder(), Encoder(generated=False)
    encoded = 0
    for frame in corpus:
        result = decoder.decode_can(frame)
        if isinstance(result, Accepted):
            assert generated.encode(result.message) == reference.encode(result.message), result
            can_frame = generated.encode_can(result.message)
            assert bytes(can_frame.data) == reference.encode_can(result.message).data
            encoded += 1
    assert encoded > 20_000


EDGE_MESSAGES = [
    RudderCmd((-40.95, 40.95, -40.95 - 0.01e-6, 40.95 + 0.01e-6)),  # the edges and cantools' tolerance
    RudderCmd((0.004999, -0.005, 0.015, -0.0)),  # half a quantum: cantools' rounding (half to even)
    YawFeedback(-838.8608, 838.8607, FeedbackStatus(3)),
    YawFeedback(1e-9, -1e-9, FeedbackStatus(0)),
    YawSetpoint(-524.288, 327.67, -3276.8),
    CtrlStatus(CtrlState.FAILSAFE, CtrlFault(63), Law.SMC_SMOOTH, True, 2047, 1023, 4095, -327.68),
    CtrlStatus(CtrlState.BOOT, CtrlFault(0), Law.TDE_ISMC, False, 0, 0, 0, 327.67),
    PlantStatus(4294967.295, PlantFault(63), True, 65535),
    SysidCmd(15, SysidSignal.PRBS, 10.23, 40.95, 0.0, 409.5),
]


@pytest.mark.parametrize("msg", EDGE_MESSAGES, ids=lambda m: type(m).__name__)
def test_the_edges_encode_as_cantools_encodes_them(msg: object) -> None:
    for counter in range(16):
        generated, reference = Encoder(), Encoder(generated=False)
        for _ in range(counter):
            generated.encode(msg)  # type: ignore[arg-type]
            reference.encode(msg)  # type: ignore[arg-type]
        assert generated.encode(msg) == reference.encode(msg)  # type: ignore[arg-type]


BAD_MESSAGES = [
    RudderCmd((math.nan, 0.0, 0.0, 0.0)),
    RudderCmd((0.0, math.inf, 0.0, 0.0)),
    RudderCmd((0.0, 0.0, 40.96, 0.0)),
    RudderCmd((0.0, 0.0, 0.0)),  # type: ignore[arg-type]
    RudderCmd((0.0, 0.0, True, 0.0)),  # type: ignore[arg-type]
    RudderCmd((0.0, 0.0, 0.0, "1")),  # type: ignore[arg-type]
    CtrlStatus(CtrlState.BOOT, CtrlFault(0), Law.SMC, False, 2.5, 0, 0, 0.0),  # type: ignore[arg-type]
    CtrlStatus(5, CtrlFault(0), Law.SMC, False, 0, 0, 0, 0.0),  # type: ignore[arg-type]
    CtrlStatus(CtrlState.BOOT, CtrlFault(0), Law.SMC, False, 0, 1024, 0, 0.0),
    YawFeedback(0.0, 838.9, FeedbackStatus(3)),
    YawSetpoint(1.0, 2.0, None),  # type: ignore[arg-type]
]


@pytest.mark.parametrize("msg", BAD_MESSAGES, ids=repr)
def test_a_value_outside_the_contract_is_refused_alike_and_consumes_no_counter(msg: object) -> None:
    generated, reference = Encoder(), Encoder(generated=False)
    with pytest.raises(ValueError) as want:
        reference.encode(msg)  # type: ignore[arg-type]
    with pytest.raises(ValueError) as got:
        generated.encode(msg)  # type: ignore[arg-type]
    assert str(got.value) == str(want.value)
    assert generated.next_counter(type(msg)) == 0


def test_the_raw_range_of_each_checked_signal_is_exactly_its_physical_range() -> None:
    """The raw integers the generated decoder accepts are those whose physical value (cantools' arithmetic) the
    contract allows: brute force over every raw value of the narrow signals, the edges and their neighbours of all."""
    for spec in specs().values():
        checks = {name: (lo, hi, choices) for name, lo, hi, choices in spec.decode_checks}
        for name, _, _, _, checked, raw_lo, raw_hi, choices, scale, offset, _ in spec.layout.unpack:  # type: ignore
            assert checked == (name in checks)
            if not checked:
                continue
            sig = dbc.signal(spec.name, name)
            lo, hi, want_choices = checks[name]
            assert choices == want_choices and (raw_lo, raw_hi) == _raw_interval(sig, lo, hi)
            low = -(1 << (sig.length - 1)) if sig.is_signed else 0
            high = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
            edges = (low, raw_lo - 1, raw_lo, raw_hi, raw_hi + 1, high)
            candidates = range(low, high + 1) if sig.length <= 16 else edges
            for raw in candidates:
                if low <= raw <= high:
                    assert (raw_lo <= raw <= raw_hi) == (lo <= raw * scale + offset <= hi), (spec.name, name, raw)


def test_a_degenerate_range_admits_nothing_and_an_open_one_everything() -> None:
    sig = dbc.signal("RUDDER_CMD", "RUDDER_1")
    lo, hi = _raw_interval(sig, 1.0, 0.5)
    assert lo > hi
    assert _raw_interval(sig, -math.inf, math.inf) == (-4096, 4095)
    assert _raw_interval(sig, 40.9, 100.0) == (4090, 4095)
    assert _raw_interval(sig, -100.0, -40.95) == (-4096, -4095)
    assert _raw_interval(dbc.signal("CTRL_STATUS", "OVERRUNS"), 0.5, 3.2) == (1, 3)


def test_a_rejected_frame_names_the_physical_value_as_before() -> None:
    frame = Encoder().encode_can(RudderCmd((0.0, 0.0, 0.0, 0.0)))
    data = bytearray(frame.data)
    x = int.from_bytes(data, "little") | (0x1000 << 38)  # RUDDER_3 raw -4096
    data[:] = x.to_bytes(8, "little")
    from e2e.p02 import e2e_p02_protect

    e2e_p02_protect(data, dbc.e2e_data_ids("RUDDER_CMD"), length=8, increment_counter=False)
    for decoder in (Decoder(), Decoder(generated=False)):
        result = decoder.decode(frame.arbitration_id, bytes(data))
        assert result == Rejected(
            RejectReason.OUT_OF_RANGE, frame.arbitration_id, "RUDDER_CMD.RUDDER_3 = -40.96 outside [-40.95, 40.95] deg"
        )
