"""The plant node on python-can's virtual bus (issue 14): real-time samples on a fake clock, the lockstep pre-roll
and its timeouts, the stop path (DISARM last, bus closed)."""

from __future__ import annotations

import itertools
import signal
import threading

import can
import numpy as np
import pytest

from firmware_py.wire.codec import Accepted, Decoder, Encoder
from firmware_py.wire.messages import (
    CtrlCmd,
    CtrlFault,
    CtrlState,
    CtrlStatus,
    Law,
    ModeReq,
    PlantStatus,
    RudderCmd,
    YawFeedback,
    YawSetpoint,
)
from hil.faults import parse
from hil.plant import plant_params
from hil.plant_core import PlantCore
from hil.plant_node import ARM_CTRL_CMD_EVERY, PlantNode

DT = 2**-10
_channels = itertools.count()


class StepClock:
    """A fake monotonic clock: each read costs 1 us (so busy-waits end), ``sleep`` advances it, and the sleep
    numbered in ``stalls`` oversleeps by its value."""

    def __init__(self) -> None:
        self.t = 50.0
        self.stalls: dict[int, float] = {}
        self.sleeps = 0

    def __call__(self) -> float:
        self.t += 1e-6
        return self.t

    def sleep(self, s: float) -> None:
        self.sleeps += 1
        self.t += max(0.0, s) + self.stalls.pop(self.sleeps, 0.0)


def received(bus: can.BusABC) -> list[object]:
    dec, out = Decoder(), []
    while (frame := bus.recv(timeout=0.0)) is not None:
        result = dec.decode_can(frame)
        assert isinstance(result, Accepted), result
        out.append(result.message)
    return out


def rig(duration_s: float, *, lockstep: bool = False, faults: list[str] | None = None, **node_kw: object):
    ch = f"test-plant-{next(_channels)}"
    core = PlantCore(
        plant_params("paper"),
        "c",
        Law.SMC,
        dt_s=DT,
        lockstep=lockstep,
        duration_s=duration_s,
        faults=parse(faults or []),
        setpoint_every=2,
    )
    node = PlantNode(can.Bus(interface="virtual", channel=ch), core, **node_kw)  # type: ignore[arg-type]
    return node, can.Bus(interface="virtual", channel=ch)


def test_real_time_run_sends_every_sample_and_simulates_the_ones_it_was_late_for() -> None:
    clock = StepClock()
    clock.stalls[20] = 3.5 * DT  # one stall of 3.5 periods: three samples are simulated without frames
    node, listener = rig(64 * DT, clock=clock, sleep=clock.sleep)
    sampled: list[int] = []
    real_sample = node.core.sample

    def spy(k: int):
        sampled.append(k)
        return real_sample(k)

    node.core.sample = spy  # type: ignore[method-assign]
    try:
        summary = node.run()
        frames = received(listener)
    finally:
        listener.shutdown()
    assert summary.steps == 64 == node.core.plant.steps  # the vehicle did not wait
    feedback = [f for f in frames if isinstance(f, YawFeedback)]
    assert summary.feedback_sent == len(feedback) == 64 - 3
    skipped = sorted(set(range(64)) - set(sampled))
    assert len(skipped) == 3 and skipped == list(range(skipped[0], skipped[0] + 3)) and sampled == sorted(sampled)
    assert sum(isinstance(f, YawSetpoint) for f in frames) == len([k for k in sampled if k % 2 == 0])
    status_steps = [f.plant_step for f in frames if isinstance(f, PlantStatus)]
    assert status_steps == [k for k in sampled if k % node.core.status_every == 0]
    assert frames[-1] == CtrlCmd(ModeReq.DISARM, Law.SMC, node.core.ctrl_cmd(ModeReq.TRACK).reference)
    assert summary.watchdog_neutral_steps == 64  # nobody commanded the rudders


def test_lockstep_pre_roll_times_out_without_a_controller_and_still_disarms() -> None:
    node, listener = rig(0.1, lockstep=True, answer_timeout_s=0.005, arm_timeout_s=0.05)
    try:
        with pytest.raises(TimeoutError, match=r"controller did not report ARMED within 0\.05 s"):
            node.run()
        frames = received(listener)
    finally:
        listener.shutdown()
    assert node.summary.answers_missed >= 1 and node.summary.steps == 0
    arms = [f for f in frames if isinstance(f, CtrlCmd) and f.mode_req is ModeReq.ARM]
    assert len(arms) >= 2 and frames[-1].mode_req is ModeReq.DISARM  # type: ignore[union-attr]
    assert all(f == YawFeedback(0.0, 0.0, f.status) for f in frames if isinstance(f, YawFeedback))


def test_lockstep_with_a_scripted_controller_steps_once_per_answer() -> None:
    """The controller is played by a thread on the bus: it reports ARMED once asked to arm and answers each
    feedback with a RUDDER_CMD; the plant advances one sample per answer, with the commanded rudders."""
    node, ctrl = rig(10 * DT, lockstep=True, answer_timeout_s=2.0)
    done = threading.Event()
    feedback_seen: list[YawFeedback] = []

    def controller() -> None:
        enc, dec = Encoder(), Decoder()
        while not done.is_set():
            frame = ctrl.recv(timeout=0.01)
            if frame is None:
                continue
            msg = dec.decode_can(frame).message  # type: ignore[union-attr]
            if isinstance(msg, CtrlCmd) and msg.mode_req is ModeReq.ARM:
                ctrl.send(enc.encode_can(CtrlStatus(CtrlState.ARMED, CtrlFault(0), Law.SMC, False, 0, 0, 0, 0.0)))
            elif isinstance(msg, YawFeedback):
                feedback_seen.append(msg)
                ctrl.send(enc.encode_can(RudderCmd((2.0,) * 4)))

    thread = threading.Thread(target=controller)
    thread.start()
    try:
        summary = node.run()
    finally:
        done.set()
        thread.join(timeout=10)
        ctrl.shutdown()
    assert node.core.controller_state is CtrlState.ARMED and summary.controller_states == ["ARMED"]
    assert summary.steps == 10 and summary.answers_missed == 0 and summary.feedback_sent == 10
    assert summary.watchdog_neutral_steps == 0
    np.testing.assert_array_equal(node.core.plant.applied_deg, [2.0] * 4)
    assert len(feedback_seen) >= 11  # at least one idle frame of the pre-roll, then one per sample


def test_a_stop_signal_ends_the_run_after_the_current_sample(monkeypatch: pytest.MonkeyPatch) -> None:
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    node, listener = rig(1.0, lockstep=True, answer_timeout_s=0.001)
    node.core.controller_state = CtrlState.ARMED  # no pre-roll
    try:
        node.install_signal_handlers()
        original = node.sample

        def sample_then_signal(k: int, *, wait_answer: bool) -> None:
            original(k, wait_answer=wait_answer)
            if k == 4:
                signal.raise_signal(signal.SIGHUP)

        monkeypatch.setattr(node, "sample", sample_then_signal)
        summary = node.run()
        frames = received(listener)
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
        listener.shutdown()
    assert node.stopping and summary.steps == 5 and summary.answers_missed == 5
    assert frames[-1].mode_req is ModeReq.DISARM  # type: ignore[union-attr]
    np.testing.assert_array_equal(node.core.plant.applied_deg, [0.0] * 4)


def test_the_pre_roll_repeats_ctrl_cmd_arm_and_a_stop_ends_it() -> None:
    node, listener = rig(0.1, lockstep=True, answer_timeout_s=0.0, arm_timeout_s=60.0)
    calls = itertools.count()
    real_wait = node.wait_answer

    def wait(sim_s: float) -> bool:
        if next(calls) == ARM_CTRL_CMD_EVERY + 1:
            node.stopping = True
        return real_wait(sim_s)

    node.wait_answer = wait  # type: ignore[method-assign]
    try:
        with pytest.raises(TimeoutError):
            node.arm()
        frames = received(listener)
    finally:
        listener.shutdown()
        node.endpoint.close()
    arms = [f for f in frames if isinstance(f, CtrlCmd)]
    assert len(arms) == 3  # the first, then one at idle frame 0 and one at idle frame ARM_CTRL_CMD_EVERY
    assert sum(isinstance(f, YawFeedback) for f in frames) == ARM_CTRL_CMD_EVERY + 2
