"""A seeded fuzz of the controller's receive path: 120 000 random and mutated frames (issue 10, "Also").

Every frame goes where a received frame goes (``ControllerNode.receive``: the E2E decoder, then the core); none may
raise, and each must come out as accepted or rejected with a reason. The counts are printed (``-s``).
"""

from __future__ import annotations

import collections
import random

import can

from firmware_py import config
from firmware_py.node import ControllerNode
from firmware_py.wire import dbc
from firmware_py.wire.codec import Accepted, Encoder, Rejected, specs
from firmware_py.wire.messages import (
    CtrlCmd,
    FeedbackStatus,
    Law,
    ModeReq,
    Reference,
    RudderCmd,
    YawFeedback,
    YawSetpoint,
)

N_FRAMES = 120_000
SEED = 20261214


def _valid(rng: random.Random, enc: Encoder) -> can.Message:
    kind = rng.randrange(4)
    if kind == 0:
        msg = YawFeedback(rng.uniform(-800, 800), rng.uniform(-800, 800), FeedbackStatus(rng.randrange(4)))
    elif kind == 1:
        msg = YawSetpoint(rng.uniform(-500, 500), rng.uniform(-300, 300), rng.uniform(-3000, 3000))
    elif kind == 2:
        msg = CtrlCmd(ModeReq(rng.randrange(3)), Law(rng.randrange(len(Law))), Reference(rng.randrange(5)))
    else:
        msg = RudderCmd(tuple(rng.uniform(-40, 40) for _ in range(4)))  # type: ignore[arg-type]
    return enc.encode_can(msg)


def _frames(rng: random.Random) -> list[can.Message]:
    enc = Encoder()
    ids = [s.frame_id for s in specs().values()]
    history: list[can.Message] = []
    out = []
    for _ in range(N_FRAMES):
        pick = rng.random()
        if pick < 0.25:  # a valid frame
            frame = _valid(rng, enc)
        elif pick < 0.45 and history:  # a bit flip (or several) of a valid frame
            base = rng.choice(history)
            data = bytearray(base.data)
            for _ in range(rng.randint(1, 3)):
                bit = rng.randrange(64)
                data[bit // 8] ^= 1 << (bit % 8)
            frame = can.Message(arbitration_id=base.arbitration_id, data=bytes(data), is_extended_id=False)
        elif pick < 0.55 and history:  # a replay of an old frame (a stale counter or a jump)
            frame = rng.choice(history)
        elif pick < 0.75:  # random id (the six among them), random payload, DLC 0..8, sometimes lying
            length = rng.randrange(9)
            fid = rng.choice(ids) if rng.random() < 0.5 else rng.randrange(0x800)
            data = bytes(rng.randrange(256) for _ in range(length))
            frame = can.Message(
                arbitration_id=fid,
                data=data,
                is_extended_id=False,
                dlc=rng.randrange(16) if rng.random() < 0.2 else None,
            )
        elif pick < 0.8:
            frame = can.Message(arbitration_id=rng.randrange(1 << 29), data=bytes(8), is_extended_id=True)
        elif pick < 0.85:
            frame = can.Message(arbitration_id=rng.choice(ids), is_remote_frame=True, dlc=8, is_extended_id=False)
        elif pick < 0.9:
            frame = can.Message(arbitration_id=rng.choice([0x040, 0x004, 0x020]), is_error_frame=True, data=bytes(8))
        elif pick < 0.95:
            frame = can.Message(
                arbitration_id=rng.choice(ids),
                data=bytes(rng.randrange(256) for _ in range(16)),
                is_fd=True,
                is_extended_id=False,
            )
        else:  # a counter jump: a valid frame after skipping some
            for _ in range(rng.randrange(2, 15)):
                _valid(rng, enc)
            frame = _valid(rng, enc)
        if pick < 0.25 or pick >= 0.95:
            history.append(frame)
            history = history[-500:]
        out.append(frame)
    return out


def test_every_frame_is_accepted_or_rejected_with_a_reason(capsys) -> None:  # type: ignore[no-untyped-def]
    rng = random.Random(SEED)
    frames = _frames(rng)
    node = ControllerNode(can.Bus(interface="virtual", channel="fuzz"), config.build(), autostart=True)
    own = {dbc.frame_id(m) for m in dbc.sent_by("CONTROLLER")}
    verdicts: collections.Counter[str] = collections.Counter()
    try:
        for k, frame in enumerate(frames):
            now = k * 1e-4
            result = node.endpoint.decoder.decode_can(frame)
            assert isinstance(result, Accepted | Rejected)
            if isinstance(result, Rejected):
                assert result.detail and result.reason.value
            verdicts["accepted" if isinstance(result, Accepted) else result.reason.value] += 1
            node.core.on_frame(result, now)  # the core takes every verdict without raising
            if k % 97 == 0:
                node.core.tick(now)
            node.receive(frame, now)  # and the node's own path (a second decoder pass: replays now) too
    finally:
        node.endpoint.close()
    assert sum(verdicts.values()) == N_FRAMES
    for reason in (
        "accepted",
        "CRC_MISMATCH",
        "STALE_COUNTER",
        "COUNTER_JUMP",
        "UNKNOWN_ID",
        "WRONG_LENGTH",
        "EXTENDED_ID",
        "REMOTE_FRAME",
        "ERROR_FRAME",
        "FD_FRAME",
        "OUT_OF_RANGE",
    ):
        assert verdicts[reason] > 0, (reason, verdicts)
    assert node.core.id_conflicts > 0 and own
    with capsys.disabled():
        print(f"\nfuzz: {N_FRAMES} frames, seed {SEED}: " + ", ".join(f"{k} {v}" for k, v in verdicts.most_common()))
