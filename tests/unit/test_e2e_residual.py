"""Residual risk of E2E Profile 2 on the duav contract: the 1- and 2-bit errors that pass the CRC (issue 10, item 13).

Frame (DBC, ``E2EDataIDs`` attribute): byte 0 = CRC-8H2F over bytes 1..7 followed by ``DataID[counter]``,
alive counter = low nibble of byte 1 (bits 8..11), length 8. Bit i of the frame is bit i % 8 of byte i // 8
(the DBC's Intel numbering). An error pattern e is XORed onto the whole 8-byte frame, CRC byte included.

Why some 2-bit errors pass. The CRC is affine over GF(2): crc(a ^ b) = crc(a) ^ lin(b), with ``lin`` the
CRC without its initial value and final XOR. For a sent frame x with counter c, the received frame
x ^ e carries the counter c' = c ^ e_c (e_c = the counter bits of e), so the receiver computes the CRC
with DataID[c'] instead of DataID[c], and the check passes if and only if

    e[0] == lin(e[1..7] || DataID[c] ^ DataID[c ^ e_c])                        (*)

(``test_pass_condition_is_the_linear_formula``). Neither the payload nor the sent CRC appears in (*):
whether a pattern passes depends only on e and on c, never on the data (checked below on three payloads),
so one exhaustive search per counter value is complete. If e leaves the counter alone (e_c = 0) the
DataID term vanishes and CRC-8H2F, Hamming distance 4 at this length, detects every 1-, 2- and 3-bit
error. If e flips counter bits, the receiver uses another DataID; the DataID difference adds a fixed
8-bit term to the CRC, and when the second flipped bit has exactly that CRC syndrome the two cancel: the
frame passes with a wrong counter and, if the second bit lies in a signal, a wrong signal value, e.g.
RUDDER_CMD counter 2, bits 8 and 63: counter 3 and RUDDER_4 +21.71 deg -> -19.25 deg (the sign bit).
This is a known limitation of Profile 2: the DataID is selected by the very counter it should protect,
so an error in the counter changes the check itself; the effective Hamming distance of these messages is
2, not 4. YAW_FEEDBACK is a special case: its list DataID[k] = 17 k = (k << 4) | k is XOR-linear in k,
all four counter bits have the same syndrome and every pair of counter bits passes for every counter value
(6 x 16 = 96 patterns); they change the counter only, no signal.

Counts below are summed over the 16 counter values (a frame with a uniformly distributed counter
has count / 16 passing patterns on average). "Changes a signal" = a flipped bit lies inside an
application signal (not CRC, not counter), so its decoded value differs (checked by decoding).

Receiver sequence check (the codec's Profile 2 policy, MaxDeltaCounter 3): delta = (c' - last) mod 16;
0 -> STALE_COUNTER, 1 -> ok, 2..3 -> accepted with delta - 1 lost frames, > 3 -> COUNTER_JUMP. With the
previous frame received (last = c - 1) a passing pattern is accepted iff c' - c is 1 or 2 (mod 16), so
about half of the undetected signal corruptions (4 of 10, 4 of 8) also survive the sequence check, as a
"one or two frames lost" event. The range check removes a few more only for special values (a rudder at
raw 0 whose sign bit flips becomes raw -4096, out of range): see ``test_complete_receiver``.

Only cantools, autosar-e2e and the DBC are used; the DBC is found relative to this file.
"""

from __future__ import annotations

import itertools
import random
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import cantools
import pytest
from cantools.database.can import Message
from e2e.crc import calculate_crc8_h2f
from e2e.p02 import e2e_p02_check, e2e_p02_protect

from firmware_py.wire.codec import MAX_DELTA_COUNTER  # the receiver's MaxDeltaCounter

DBC_PATH = Path(__file__).resolve().parents[2] / "dbc" / "duav.dbc"
FRAME_BYTES = 8
FRAME_BITS = 8 * FRAME_BYTES
COUNTER_BITS = range(8, 12)  # low nibble of byte 1


@dataclass(frozen=True)
class Residual:
    """Pinned counts, summed over the 16 counter values (all payload-independent)."""

    crc_pass: int  # 2-bit patterns that pass the CRC
    changes_signal: int  # ... of which flip at least one application signal bit (undetected corruption)
    crc_pass_in_sequence: int  # ... that pass the CRC and the counter check with last = c - 1
    changes_signal_in_sequence: int  # undetected corruption that also passes the counter check


PINNED = {
    "CTRL_CMD": Residual(crc_pass=20, changes_signal=0, crc_pass_in_sequence=4, changes_signal_in_sequence=0),
    "SYSID_CMD": Residual(crc_pass=12, changes_signal=4, crc_pass_in_sequence=1, changes_signal_in_sequence=1),
    "YAW_FEEDBACK": Residual(crc_pass=96, changes_signal=0, crc_pass_in_sequence=8, changes_signal_in_sequence=0),
    "RUDDER_CMD": Residual(crc_pass=38, changes_signal=10, crc_pass_in_sequence=6, changes_signal_in_sequence=4),
    "YAW_SETPOINT": Residual(crc_pass=36, changes_signal=8, crc_pass_in_sequence=6, changes_signal_in_sequence=4),
}

# The signal-changing patterns as (counter value, bit, bit); CTRL_CMD's four non-counter partners (bits 51,
# 52) are unused bits, YAW_FEEDBACK has none.
SIGNAL_PATTERNS = {
    "RUDDER_CMD": {
        (2, 8, 63),
        (3, 8, 63),
        (10, 8, 63),
        (11, 8, 63),  # RUDDER_4 sign bit: +-40.96 deg
        (5, 9, 48),
        (7, 9, 48),  # RUDDER_3 raw bit 10: +-10.24 deg
        (7, 11, 30),
        (15, 11, 30),  # RUDDER_2 raw bit 5: +-0.32 deg
        (13, 9, 14),
        (15, 9, 14),  # RUDDER_1 raw bit 2: +-0.04 deg
    },
    "SYSID_CMD": {
        (14, 8, 13),
        (15, 8, 13),  # SYSID_REQUEST_ID raw bit 1: another request id (a new excitation, or none)
        (11, 10, 49),
        (15, 10, 49),  # SYSID_F_END raw bit 9: +-5.12 Hz
    },
    "YAW_SETPOINT": {
        (2, 8, 51),
        (3, 8, 51),
        (10, 8, 51),
        (11, 8, 51),  # YAW_ACC_REF raw bit 3: +-0.8 deg/s^2
        (5, 9, 52),
        (7, 9, 52),
        (13, 9, 52),
        (15, 9, 52),  # YAW_ACC_REF raw bit 4: +-1.6 deg/s^2
    },
}

# Undetected signal corruptions accepted by the complete receiver (CRC, counter with last = c - 1, range),
# for two payloads: every application signal at raw 0 ("neutral") and at its DBC maximum ("max").
COMPLETE_RECEIVER = {
    "CTRL_CMD": {"neutral": 0, "max": 0},
    "SYSID_CMD": {"neutral": 1, "max": 1},
    "YAW_FEEDBACK": {"neutral": 0, "max": 0},
    "RUDDER_CMD": {"neutral": 2, "max": 4},  # neutral: the RUDDER_4 sign flip gives raw -4096, rejected
    "YAW_SETPOINT": {"neutral": 4, "max": 4},
}


# --- the contract ---------------------------------------------------------------------------------------------


@cache
def database() -> cantools.database.can.Database:
    return cantools.database.load_file(str(DBC_PATH), strict=True)  # type: ignore[return-value]


def e2e_attribute(msg: Message) -> str:
    attrs = msg.dbc.attributes if msg.dbc is not None else {}
    return str(attrs["E2EDataIDs"].value).strip() if "E2EDataIDs" in attrs else ""


def protected_messages() -> list[Message]:
    return [m for m in database().messages if e2e_attribute(m)]


def data_ids(msg: Message) -> bytes:
    return bytes(int(v) for v in e2e_attribute(msg).split(","))


def application_signals(msg: Message) -> list[str]:
    return [s.name for s in msg.signals if s.name not in (f"{msg.name}_CRC", f"{msg.name}_COUNTER")]


def application_bits(msg: Message) -> frozenset[int]:
    return frozenset(
        b for s in msg.signals if s.name in application_signals(msg) for b in range(s.start, s.start + s.length)
    )


def frame(msg: Message, values: dict[str, float], counter: int) -> bytes:
    """The protected frame as the sender builds it (cantools encode, then e2e_p02_protect)."""
    full = {**values, f"{msg.name}_CRC": 0, f"{msg.name}_COUNTER": counter}
    data = bytearray(msg.encode(full, scaling=True, strict=True))
    e2e_p02_protect(data, data_ids(msg), length=FRAME_BYTES, increment_counter=False)
    return bytes(data)


def random_frame(msg: Message, counter: int, rng: random.Random) -> bytes:
    """Arbitrary bytes 1..7 (any content, valid or not), the counter, and a correct CRC."""
    data = bytearray([0, *rng.randbytes(FRAME_BYTES - 1)])
    data[1] = (data[1] & 0xF0) | counter
    e2e_p02_protect(data, data_ids(msg), length=FRAME_BYTES, increment_counter=False)
    return bytes(data)


def flip(data: bytes, bits: tuple[int, ...]) -> bytes:
    out = bytearray(data)
    for b in bits:
        out[b // 8] ^= 1 << (b % 8)
    return bytes(out)


def passes(msg: Message, data: bytes) -> bool:
    return e2e_p02_check(data, data_ids(msg), length=FRAME_BYTES)


def sequence_ok(last: int, counter: int) -> bool:
    """The receiver's counter check: 1 <= (counter - last) mod 16 <= MaxDeltaCounter."""
    return 1 <= (counter - last) % 16 <= MAX_DELTA_COUNTER


def in_range(msg: Message, values: dict[str, float]) -> bool:
    """The receiver's range check: DBC [min, max] (cantools' tolerance) and VAL_ entries."""
    for name in application_signals(msg):
        sig, v = msg.get_signal_by_name(name), float(values[name])
        tol = abs(float(sig.scale)) * 1e-6
        if not float(sig.minimum) - tol <= v <= float(sig.maximum) + tol:  # type: ignore[arg-type]
            return False
        if sig.choices and int(v) not in sig.choices:
            return False
    return True


def decode(msg: Message, data: bytes) -> dict[str, float]:
    return msg.decode(data, decode_choices=False, scaling=True)  # type: ignore[return-value]


PAIRS = list(itertools.combinations(range(FRAME_BITS), 2))


@cache
def passing_pairs(name: str) -> frozenset[tuple[int, int, int]]:
    """Every (counter, bit, bit) that passes the CRC, found on the all-zero-payload frame of each counter."""
    msg = database().get_message_by_name(name)
    found = set()
    for c in range(16):
        x = frame(msg, zero_values(msg), c)
        found.update((c, i, j) for i, j in PAIRS if passes(msg, flip(x, (i, j))))
    return frozenset(found)


def zero_values(msg: Message) -> dict[str, float]:
    return {name: 0.0 for name in application_signals(msg)}


def max_values(msg: Message) -> dict[str, float]:
    return {name: float(msg.get_signal_by_name(name).maximum) for name in application_signals(msg)}  # type: ignore[arg-type]


# --- tests ----------------------------------------------------------------------------------------------------


def test_protected_messages_and_layout() -> None:
    assert sorted(m.name for m in protected_messages()) == sorted(PINNED)
    for msg in protected_messages():
        assert msg.length == FRAME_BYTES
        crc, counter = msg.get_signal_by_name(f"{msg.name}_CRC"), msg.get_signal_by_name(f"{msg.name}_COUNTER")
        assert (crc.start, crc.length, counter.start, counter.length) == (0, 8, 8, 4)
        assert len(set(data_ids(msg))) == 16


@pytest.mark.parametrize("name", sorted(PINNED))
def test_no_single_bit_error_passes(name: str) -> None:
    msg = database().get_message_by_name(name)
    rng = random.Random(1)
    for c in range(16):
        for x in (frame(msg, zero_values(msg), c), random_frame(msg, c, rng)):
            assert passes(msg, x)
            assert not [b for b in range(FRAME_BITS) if passes(msg, flip(x, (b,)))]


@pytest.mark.parametrize("name", sorted(PINNED))
def test_passing_two_bit_patterns_do_not_depend_on_the_payload(name: str) -> None:
    msg = database().get_message_by_name(name)
    rng = random.Random(2)
    for c in range(16):
        for _ in range(2):
            x = random_frame(msg, c, rng)
            found = {(c, i, j) for i, j in PAIRS if passes(msg, flip(x, (i, j)))}
            assert found == {p for p in passing_pairs(name) if p[0] == c}


@pytest.mark.parametrize("name", sorted(PINNED))
def test_pass_condition_is_the_linear_formula(name: str) -> None:
    """(*) of the module docstring: e[0] == lin(e[1..7] || DataID[c] ^ DataID[c ^ e_c]), for all 2-bit e."""
    msg = database().get_message_by_name(name)
    ids = data_ids(msg)

    def lin(data: bytes) -> int:
        return calculate_crc8_h2f(data) ^ calculate_crc8_h2f(bytes(len(data)))

    for c in range(16):
        for i, j in PAIRS:
            e = flip(bytes(FRAME_BYTES), (i, j))
            predicted = e[0] == lin(e[1:] + bytes([ids[c] ^ ids[c ^ (e[1] & 0x0F)]]))
            assert predicted == ((c, i, j) in passing_pairs(name))


@pytest.mark.parametrize("name", sorted(PINNED))
def test_two_bit_residual_counts(name: str) -> None:
    msg = database().get_message_by_name(name)
    found = passing_pairs(name)
    app_bits = application_bits(msg)
    assert all(i in COUNTER_BITS for _, i, _ in found), "every passing pattern flips a counter bit"
    changing = set()
    for c, i, j in found:
        x = frame(msg, zero_values(msg), c)
        before, after = decode(msg, x), decode(msg, flip(x, (i, j)))
        differs = any(before[s] != after[s] for s in application_signals(msg))
        assert differs == bool({i, j} & app_bits)
        if differs:
            changing.add((c, i, j))

    def in_sequence(p: tuple[int, int, int]) -> bool:
        c, i, j = p
        counter = c ^ sum(1 << (b - 8) for b in (i, j) if b in COUNTER_BITS)
        return sequence_ok((c - 1) % 16, counter)

    got = Residual(len(found), len(changing), sum(map(in_sequence, found)), sum(map(in_sequence, changing)))
    assert got == PINNED[name]
    assert changing == SIGNAL_PATTERNS.get(name, set())


@pytest.mark.parametrize("name", sorted(PINNED))
@pytest.mark.parametrize("payload", ["neutral", "max"])
def test_complete_receiver(name: str, payload: str) -> None:
    """CRC, then counter (previous frame c - 1 received), then range: the undetected corruptions left."""
    msg = database().get_message_by_name(name)
    values = zero_values(msg) if payload == "neutral" else max_values(msg)
    accepted = 0
    for c, i, j in passing_pairs(name):
        x = frame(msg, values, c)
        y = flip(x, (i, j))
        before, after = decode(msg, x), decode(msg, y)
        changed = any(before[s] != after[s] for s in application_signals(msg))
        if changed and sequence_ok((c - 1) % 16, y[1] & 0x0F) and in_range(msg, after):
            accepted += 1
    assert accepted == COMPLETE_RECEIVER[name][payload]


def test_issue_example_rudder_4() -> None:
    """Issue 10: RUDDER_4 +21.71 deg, counter 2, bits 8 and 63 flipped: CRC ok, -19.25 deg, counter 3."""
    msg = database().get_message_by_name("RUDDER_CMD")
    values = {**zero_values(msg), "RUDDER_4": 21.71}
    x = frame(msg, values, counter=2)
    y = flip(x, (8, 63))
    assert passes(msg, y)
    after = decode(msg, y)
    assert after["RUDDER_4"] == pytest.approx(-19.25) and after["RUDDER_CMD_COUNTER"] == 3
    assert sequence_ok(last=1, counter=3)  # delta 2: accepted, one frame counted as lost
    assert in_range(msg, after)
