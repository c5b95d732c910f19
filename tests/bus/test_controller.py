"""Controller node on python-can's virtual bus with a scripted fake plant and an injectable clock."""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math

import can
import numpy as np
import pytest

from firmware_py import config
from firmware_py.control.limits import limit_rudder
from firmware_py.node import ControllerNode
from firmware_py.scheduler import DeadlineScheduler
from firmware_py.wire.codec import Decoder, Encoder, RejectReason
from firmware_py.wire.messages import (
    CtrlCmd,
    CtrlFault,
    CtrlState,
    CtrlStatus,
    FeedbackStatus,
    Law,
    ModeReq,
    Reference,
    RudderCmd,
    YawFeedback,
    YawSetpoint,
    law_name,
)

VALID = FeedbackStatus.YAW_VALID | FeedbackStatus.YAW_RATE_VALID
PERIOD = 0.001
_channels = itertools.count()


class FakeClock:
    """A monotonic clock under test control; each read costs ``read_cost_s`` (so busy-waits end)."""

    def __init__(self, t: float = 100.0, read_cost_s: float = 1e-6) -> None:
        self.t = t
        self.read_cost_s = read_cost_s

    def __call__(self) -> float:
        self.t += self.read_cost_s
        return self.t

    def sleep(self, s: float) -> None:
        self.t += max(0.0, s)


class Rig:
    """A controller node and a fake plant (an encoder + a listening bus) on one virtual channel."""

    def __init__(self, autostart: bool = False, **overrides: object) -> None:
        ch = f"test-ctrl-{next(_channels)}"
        self.clock = FakeClock()
        self.settings = config.build(**overrides)
        self.node = ControllerNode(
            can.Bus(interface="virtual", channel=ch),
            self.settings,
            autostart=autostart,
            clock=self.clock,
            sleep=self.clock.sleep,
        )
        self.plant = can.Bus(interface="virtual", channel=ch)
        self.enc = Encoder()
        self.dec = Decoder()
        self.yaw = 0.0

    def send(self, msg: object) -> None:
        self.plant.send(self.enc.encode_can(msg))  # type: ignore[arg-type]

    def feedback(self, yaw: float = 0.0, rate: float = 0.0) -> None:
        self.send(YawFeedback(yaw, rate, VALID))

    def tick(self) -> list[object]:
        """Advance the clock one period, let the node drain and step, return the decoded frames it sent."""
        self.clock.t += PERIOD
        self.node.drain(self.clock.t)
        self.node.step(self.clock.t)
        out = []
        while (fr := self.plant.recv(timeout=0.0)) is not None:
            res = self.dec.decode_can(fr)
            assert hasattr(res, "message"), res
            out.append(res.message)
        return out

    def rudders(self, frames: list[object]) -> list[tuple[float, ...]]:
        return [f.rudder_deg for f in frames if isinstance(f, RudderCmd)]

    def close(self) -> None:
        self.plant.shutdown()
        self.node.bus.shutdown()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def track(r: Rig, law: Law = Law.TDE_ISMC) -> None:
    r.send(CtrlCmd(ModeReq.TRACK, law, Reference.SETPOINT))
    r.send(YawSetpoint(10.0, 0.0, 0.0))
    r.feedback()
    r.tick()


def test_boot_disarmed_armed_tracking_disarmed(rig: Rig) -> None:
    core = rig.node.core
    assert core.state == CtrlState.BOOT
    rig.tick()
    assert core.state == CtrlState.DISARMED
    rig.send(CtrlCmd(ModeReq.ARM, Law.TDE_ISMC, Reference.SETPOINT))
    rig.feedback()
    rig.tick()
    assert core.state == CtrlState.ARMED
    rig.send(CtrlCmd(ModeReq.TRACK, Law.TDE_ISMC, Reference.SETPOINT))
    rig.send(YawSetpoint(10.0, 0.0, 0.0))
    rig.feedback()
    frames = rig.tick()
    assert core.state == CtrlState.TRACKING
    assert any(abs(x) > 0 for x in rig.rudders(frames)[0]), "tracking a 10 deg error must move the rudders"
    rig.send(CtrlCmd(ModeReq.ARM, Law.TDE_ISMC, Reference.SETPOINT))
    rig.feedback()
    assert rig.rudders(rig.tick()) == [(0.0, 0.0, 0.0, 0.0)]
    assert core.state == CtrlState.ARMED
    rig.send(CtrlCmd(ModeReq.DISARM, Law.TDE_ISMC, Reference.SETPOINT))
    rig.tick()
    assert core.state == CtrlState.DISARMED
    assert [s.name for s in core.states_seen] == ["BOOT", "DISARMED", "ARMED", "TRACKING", "ARMED", "DISARMED"]


def test_no_tracking_without_fresh_feedback(rig: Rig) -> None:
    rig.send(CtrlCmd(ModeReq.TRACK, Law.TDE_ISMC, Reference.SETPOINT))
    for _ in range(30):
        assert rig.rudders(rig.tick()) == [(0.0,) * 4]
    # armed, but with no feedback at all it is a fault: FAILSAFE, never TRACKING
    assert CtrlState.TRACKING not in rig.node.core.states_seen
    assert rig.node.core.state == CtrlState.FAILSAFE
    assert rig.node.core.faults & CtrlFault.FEEDBACK_TIMEOUT


def test_failsafe_within_one_period_after_timeout_with_neutral_frames(rig: Rig) -> None:
    track(rig)
    for _ in range(5):
        rig.feedback(0.5)
        rig.tick()
    assert rig.node.core.state == CtrlState.TRACKING
    last_fb = rig.clock.t
    timeout = rig.settings.feedback_timeout_ms / 1000
    states = []
    while rig.clock.t - last_fb <= timeout + PERIOD + 1e-9:
        frames = rig.tick()
        states.append((rig.clock.t - last_fb, rig.node.core.state, rig.rudders(frames)[0]))
    # still tracking up to the timeout, FAILSAFE at most one period after it expires, neutral from then on
    first_fs = next(dt for dt, st, _ in states if st == CtrlState.FAILSAFE)
    assert timeout < first_fs <= timeout + PERIOD + 1e-9
    assert all(st == CtrlState.TRACKING for dt, st, _ in states if dt <= timeout)
    assert all(r == (0.0,) * 4 for dt, st, r in states if st == CtrlState.FAILSAFE)
    status = [f for f in (rig.tick() + rig.tick() * 0) if isinstance(f, CtrlStatus)]
    for _ in range(25):
        status += [f for f in rig.tick() if isinstance(f, CtrlStatus)]
    assert status and status[-1].state == CtrlState.FAILSAFE and status[-1].faults & CtrlFault.FEEDBACK_TIMEOUT


def test_recovery_after_n_valid_frames_resets_law_state(rig: Rig) -> None:
    track(rig)
    for _ in range(200):  # build up integral and TDE memory
        rig.send(YawSetpoint(10.0, 0.0, 0.0))
        rig.feedback(2.0)
        rig.tick()
    assert abs(rig.node.core.law.integral_e) > 1.0
    for _ in range(40):
        rig.tick()
    assert rig.node.core.state == CtrlState.FAILSAFE
    n = rig.settings.recovery_frames
    for i in range(n):
        rig.send(YawSetpoint(10.0, 0.0, 0.0))
        rig.feedback(2.0)
        frames = rig.tick()
        if i < n - 1:
            assert rig.node.core.state == CtrlState.FAILSAFE and rig.rudders(frames) == [(0.0,) * 4]
    assert rig.node.core.state == CtrlState.TRACKING
    # no bump: the first command after recovery equals a fresh law's first command on the same inputs, from
    # the neutral command FAILSAFE sent, through the same limits
    fresh = rig.settings.make_law(law_name(rig.node.core.law_id))
    raw = fresh.step(2.0, 0.0, 10.0, 0.0, 0.0, 0.0)
    expected, _ = limit_rudder(raw, 0.0, rig.node.core.limits, PERIOD)
    assert rig.rudders(frames)[0] == (expected,) * 4
    assert abs(rig.node.core.law.integral_e - 8.0 * PERIOD) < 1e-12


def test_rejections_counted_by_reason(rig: Rig) -> None:
    track(rig)
    good = Encoder()
    fid, data = good.encode(YawFeedback(1.0, 0.0, VALID))
    bad_crc = bytearray(data)
    bad_crc[0] ^= 0xFF
    rig.plant.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
    rig.plant.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))  # repeated counter
    rig.plant.send(can.Message(arbitration_id=fid, data=bytes(bad_crc), is_extended_id=False))
    rig.plant.send(can.Message(arbitration_id=0x7AB, data=b"\x01\x02", is_extended_id=False))
    rig.plant.send(can.Message(arbitration_id=fid, data=data[:5], is_extended_id=False))
    rig.tick()
    rej = rig.node.core.rejections
    # the rig's own encoder sent feedback on this id before, so the first replayed frame may count too
    assert rej[RejectReason.STALE_COUNTER] >= 1
    assert rej[RejectReason.CRC_MISMATCH] == 1
    assert rej[RejectReason.UNKNOWN_ID] == 1
    assert rej[RejectReason.WRONG_LENGTH] == 1
    status = None
    for _ in range(25):
        status = next((f for f in rig.tick() if isinstance(f, CtrlStatus)), status)
    assert status is not None and status.rejected_frames == sum(rej.values())


def test_e2e_burst_goes_failsafe(rig: Rig) -> None:
    track(rig)
    fid, data = Encoder().encode(YawFeedback(1.0, 0.0, VALID))
    bad = bytes([data[0] ^ 1]) + data[1:]
    for _ in range(rig.settings.e2e_burst):
        rig.plant.send(can.Message(arbitration_id=fid, data=bad, is_extended_id=False))
    rig.feedback()
    rig.tick()
    assert rig.node.core.state == CtrlState.FAILSAFE
    assert rig.node.core.faults & CtrlFault.E2E_ERROR


class FailingBus(can.BusABC):
    """A bus whose sends fail like a full transmit queue (ENOBUFS)."""

    def __init__(self) -> None:
        super().__init__(channel="failing")
        self.channel_info = "failing"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("Failed to transmit: [Errno 105] No buffer space available")

    def _recv_internal(self, timeout: float | None):
        return None, False


def test_send_errors_are_counted_and_do_not_escape() -> None:
    clock = FakeClock()
    node = ControllerNode(FailingBus(), config.build(), autostart=True, clock=clock, sleep=clock.sleep)
    node.run_timer(duration_s=0.05)
    assert node.summary.ticks == 50
    assert node.core.bus_error_count >= 50
    assert node.core.faults & CtrlFault.BUS_ERROR


def test_a_status_lost_to_the_bus_hands_its_faults_to_the_first_one_that_gets_through() -> None:
    """The vcan link-down test caught it: the first CTRL_STATUS after an outage said faults 0, because every status
    the outage swallowed had cleared the bits it carried. Now the bits of a status that was not sent go to the next,
    and one bus error below the FAILSAFE burst is still reported."""
    bus = FailingBus()
    bus.down = False
    send = bus.send
    frames: list[CtrlStatus] = []
    dec = Decoder()

    def maybe_send(msg: can.Message, timeout: float | None = None) -> None:
        if bus.down:
            send(msg, timeout)
        status = getattr(dec.decode_can(msg), "message", None)  # (RUDDER_CMD's counter jumps over the lost ones)
        if isinstance(status, CtrlStatus):
            frames.append(status)

    bus.send = maybe_send  # type: ignore[method-assign]
    clock = FakeClock()
    node = ControllerNode(
        bus,
        config.build(bus_error_window_ms=5.0, feedback_timeout_ms=1000.0),
        autostart=True,
        clock=clock,
        sleep=clock.sleep,
    )
    every = node.core._status_every
    t = clock.t
    for k in range(1, 10 * every + 1):
        t += PERIOD
        bus.down = every < k <= 3 * every  # the statuses of ticks 2*every and 3*every are lost
        node.drain(t)
        node.step(t)
    assert [f.faults & CtrlFault.BUS_ERROR for f in frames[:3]] == [0, CtrlFault.BUS_ERROR, 0]
    assert len(frames) == 10 - 2  # two were lost
    node.endpoint.close()

    node2 = ControllerNode(FailingBus(), config.build(), autostart=True, clock=clock, sleep=clock.sleep)
    node2.core.on_bus_error(clock.t)  # one error, no burst: reported, not FAILSAFE
    report = None
    for _ in range(node2.core._status_every):
        report = node2.core.tick(clock.t)
    status = report.sent[-1]  # type: ignore[union-attr]
    assert isinstance(status, CtrlStatus) and status.faults & CtrlFault.BUS_ERROR
    assert not node2.core.faults & CtrlFault.BUS_ERROR  # no burst: not an active fault, no reason for FAILSAFE
    node2.endpoint.close()


def test_a_lost_status_adds_its_faults_to_what_is_latched_and_keeps_the_rest() -> None:
    """The bits a lost CTRL_STATUS carried are added to those latched since (an overrun, the bus error of the failed
    send itself): none replaces the others."""
    clock = FakeClock()
    node = ControllerNode(FailingBus(), config.build(), autostart=True, clock=clock, sleep=clock.sleep)
    core = node.core

    def next_status() -> CtrlStatus:
        for _ in range(core._status_every):
            report = core.tick(clock.t)
        status = report.sent[-1]
        assert isinstance(status, CtrlStatus)
        return status

    lost = dataclasses.replace(next_status(), faults=CtrlFault.ID_CONFLICT | CtrlFault.E2E_ERROR)
    assert not next_status().faults & (CtrlFault.ID_CONFLICT | CtrlFault.E2E_ERROR | CtrlFault.OVERRUN)
    core.on_overrun(1)
    core.on_send_failed(lost, clock.t)
    want = CtrlFault.ID_CONFLICT | CtrlFault.E2E_ERROR | CtrlFault.OVERRUN | CtrlFault.BUS_ERROR
    assert next_status().faults & want == want
    node.endpoint.close()


def test_timer_loop_has_no_drift_over_10000_ticks() -> None:
    clock = FakeClock(5.0)
    rng = np.random.default_rng(0)

    def jittery_sleep(s: float) -> None:  # oversleeps by up to 150 us, like a real kernel
        clock.t += max(0.0, s) + float(rng.uniform(0, 150e-6))

    sched = DeadlineScheduler(PERIOD, spin_s=200e-6, clock=clock, sleep=jittery_sleep)
    starts = []
    for _ in range(10_000):
        d = sched.wait_next()
        assert d.missed == 0
        assert d.start_s >= d.due_s
        starts.append(d.start_s)
        clock.t += 50e-6  # the tick's work
    assert sched.due(10_000) == sched.t0 + 10_000 * PERIOD  # tick n is due at t0 + n T, exactly
    assert starts[-1] - starts[0] == pytest.approx(9999 * PERIOD, abs=200e-6)


def test_overrun_is_counted_and_skipped_never_accumulated() -> None:
    clock = FakeClock(0.0)
    sched = DeadlineScheduler(PERIOD, spin_s=0.0, clock=clock, sleep=clock.sleep)
    sched.wait_next()
    clock.t += 3.5 * PERIOD  # a stall of 3.5 periods
    d = sched.wait_next()
    assert d.missed == 2 and sched.overruns == 2
    assert d.lateness_s < PERIOD
    d2 = sched.wait_next()
    assert d2.missed == 0 and d2.due_s == pytest.approx(d.due_s + PERIOD)


def test_setpoint_loss_holds_last_yaw(rig: Rig) -> None:
    track(rig)
    rig.send(YawSetpoint(12.0, 5.0, 0.0))
    rig.feedback()
    rig.tick()
    timeout = rig.settings.setpoint_timeout_ms / 1000
    for _ in range(round(timeout / PERIOD) + 2):
        rig.feedback()
        rig.tick()
    ref = rig.node.core._reference(rig.clock.t)
    assert ref == (12.0, 0.0, 0.0)


def test_law_switch_by_ctrl_cmd(rig: Rig) -> None:
    track(rig, Law.TDE_ISMC)
    assert type(rig.node.core.law).__name__ == "TdeIsmc"
    rig.send(CtrlCmd(ModeReq.TRACK, Law.SMC, Reference.SETPOINT))
    rig.feedback()
    rig.tick()
    assert type(rig.node.core.law).__name__ == "Smc"
    status = None
    for _ in range(25):
        rig.feedback()
        status = next((f for f in rig.tick() if isinstance(f, CtrlStatus)), status)
    assert status is not None and status.law == Law.SMC


def test_config_refuses_bad_values_naming_the_key(tmp_path) -> None:
    with pytest.raises(config.ConfigError, match=r"\[limits\] rudder_limit_deg .*\(0, 40.95\] deg"):
        config.build(rudder_limit_deg=41.0)
    with pytest.raises(config.ConfigError, match=r"law .*tde-ismc, smc"):
        config.build(law="pid")
    f = tmp_path / "c.toml"
    f.write_text("[controller]\nrate_hz = 500\n[gains]\nk_sigma = 1.5\n")
    s = config.build(f, rate_hz=250)
    assert s.rate_hz == 250 and s.k_sigma == 1.5  # the flag overrides the file
    f.write_text("[controller]\nrate_hz = -3\n")
    with pytest.raises(config.ConfigError, match=r"\[controller\] rate_hz = -3"):
        config.build(f)
    f.write_text("[controller]\nspeed = 3\n")
    with pytest.raises(config.ConfigError, match="unknown key 'speed'"):
        config.build(f)
    assert math.isinf(config.build(rudder_rate_limit_deg_s="inf").rudder_rate_limit_deg_s)


def test_yaw_feedback_with_invalid_status_is_not_used(rig: Rig) -> None:
    track(rig)
    for _ in range(30):
        rig.send(YawFeedback(1.0, 0.0, FeedbackStatus.YAW_VALID))  # rate not valid
        rig.tick()
    assert rig.node.core.state == CtrlState.FAILSAFE


def test_error_frames_are_bus_errors_and_never_escape(rig: Rig) -> None:
    track(rig)
    for _ in range(rig.settings.bus_error_burst):
        rig.plant.send(can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8)))  # bus-off class
    rig.feedback()
    frames = rig.tick()
    assert rig.node.core.bus_error_count == rig.settings.bus_error_burst
    assert rig.node.core.state == CtrlState.FAILSAFE and rig.node.core.faults & CtrlFault.BUS_ERROR
    assert rig.rudders(frames) == [(0.0,) * 4]


def test_a_reason_for_failsafe_raised_while_in_failsafe_is_logged(rig: Rig, caplog: pytest.LogCaptureFixture) -> None:
    """The vcan link-down test caught it under load: the feedback timeout put the controller in FAILSAFE first, so
    the bus error burst that followed changed no state and appeared in no log line. Each reason is logged as raised."""
    track(rig)
    for _ in range(round(rig.settings.feedback_timeout_ms / 1e3 / PERIOD) + 2):  # the plant falls silent
        rig.tick()
    assert rig.node.core.state == CtrlState.FAILSAFE and not rig.node.core.faults & CtrlFault.BUS_ERROR
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="duav.controller"):
        for _ in range(rig.settings.bus_error_burst):
            rig.plant.send(can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8)))
        rig.tick()
        rig.tick()  # still raised: said once
    raised = [r.getMessage() for r in caplog.records if "raised" in r.getMessage()]
    assert raised == [f"fault {CtrlFault.BUS_ERROR!r} raised, state FAILSAFE"]


def test_config_refuses_a_timeout_shorter_than_a_period() -> None:
    with pytest.raises(config.ConfigError, match=r"feedback_timeout_ms = 20 is shorter than one period"):
        config.build(rate_hz=25.0, feedback_timeout_ms=20.0)
    assert config.build(rate_hz=25.0, feedback_timeout_ms=200.0).feedback_timeout_ms == 200.0


# --- issue 10: field hardening -----------------------------------------------------------------------------------


def _saturate_low(r: Rig, law: Law = Law.TDE_ISMC) -> float:
    """Track a setpoint far below the yaw until the rudders sit at the deflection limit; return that command."""
    track(r, law)
    last = 0.0
    for _ in range(200):  # 400 deg/s = 0.4 deg per 1 ms tick: -35 deg is reached in ~88 ticks
        r.send(YawSetpoint(-170.0, 0.0, 0.0))
        r.feedback(100.0)
        last = r.rudders(r.tick())[0][0]
    return last


@pytest.mark.parametrize(("first", "second"), [(Law.TDE_ISMC, Law.SMC), (Law.SMC, Law.TDE_ISMC)])
def test_rate_limit_holds_across_a_law_switch(first: Law, second: Law) -> None:
    """Issue 10 item 1: a CTRL_CMD that switches the law builds a fresh law, limited against the last command sent."""
    r = Rig()
    try:
        at_limit = _saturate_low(r, first)
        step = r.settings.rudder_rate_limit_deg_s * PERIOD
        assert abs(abs(at_limit) - r.settings.rudder_limit_deg) < 1e-9, at_limit
        r.send(CtrlCmd(ModeReq.TRACK, second, Reference.SETPOINT))
        previous = at_limit
        for _ in range(30):
            r.send(YawSetpoint(170.0, 0.0, 0.0))  # and the error turns around: the fresh law wants the other limit
            r.feedback(-100.0)
            now = r.rudders(r.tick())[0][0]
            assert abs(now - previous) <= step + 1e-9, (previous, now)
            previous = now
        assert r.node.core.law_id == second and abs(previous - at_limit) > 20 * step  # it moved, rate limited
    finally:
        r.close()


def test_leaving_neutral_is_rate_limited_and_going_to_neutral_is_immediate(rig: Rig) -> None:
    """ARM -> TRACK and FAILSAFE -> TRACKING start from the neutral command sent; FAILSAFE is neutral at once."""
    step = rig.settings.rudder_rate_limit_deg_s * PERIOD
    track(rig)  # ARM -> TRACK: the first tracking command is one rate step from neutral
    rig.send(YawSetpoint(-170.0, 0.0, 0.0))
    rig.feedback(100.0)
    assert abs(rig.rudders(rig.tick())[0][0]) <= step + 1e-9
    at_limit = _saturate_low(rig)
    for _ in range(25):  # feedback stops: FAILSAFE, and the rudders go to neutral in one tick
        frames = rig.tick()
    assert rig.node.core.state == CtrlState.FAILSAFE and rig.rudders(frames) == [(0.0,) * 4] and abs(at_limit) > 30
    commands = [0.0]
    for _ in range(rig.settings.recovery_frames + 3):  # recovery: from neutral again, one step at a time
        rig.send(YawSetpoint(-170.0, 0.0, 0.0))
        rig.feedback(100.0)
        commands.append(rig.rudders(rig.tick())[0][0])
    assert rig.node.core.state == CtrlState.TRACKING and abs(commands[-1]) > 0
    assert all(abs(b - a) <= step + 1e-9 for a, b in itertools.pairwise(commands)), commands


def test_every_transition_is_logged_in_order(rig: Rig, caplog: pytest.LogCaptureFixture) -> None:
    """Issue 10 item 14: BOOT -> DISARMED -> ARMED -> TRACKING in one tick is three log lines, not one."""
    with caplog.at_level("INFO", logger="duav.controller"):
        track(rig)
    lines = [m for m in caplog.messages if m.startswith("state ")]
    assert [m.split(" (")[0] for m in lines] == [
        "state BOOT -> DISARMED",
        "state DISARMED -> ARMED",
        "state ARMED -> TRACKING",
    ]


def test_e2e_errors_on_frames_not_consumed_are_an_id_conflict_not_a_failsafe(rig: Rig) -> None:
    """Issue 10 item 9: bad-CRC RUDDER_CMD frames (an id only the controller sends) are an id conflict."""
    track(rig)
    fid, data = Encoder().encode(RudderCmd((1.0, 1.0, 1.0, 1.0)))
    bad = bytes([data[0] ^ 0x55]) + data[1:]
    for _ in range(3 * rig.settings.e2e_burst):  # well over a burst within the window
        rig.plant.send(can.Message(arbitration_id=fid, data=bad, is_extended_id=False))
    rig.plant.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))  # and a valid one
    rig.feedback()
    rig.tick()
    core = rig.node.core
    assert core.state == CtrlState.TRACKING and not core.faults & CtrlFault.E2E_ERROR
    assert core.id_conflicts == 3 * rig.settings.e2e_burst + 1
    assert not core.rejections, core.rejections  # not counted as rejected frames either: they are not ours to judge
    status = None
    for _ in range(25):
        rig.feedback()
        status = next((f for f in rig.tick() if isinstance(f, CtrlStatus)), status)
    assert status is not None and status.faults & CtrlFault.ID_CONFLICT and status.state == CtrlState.TRACKING


def test_states_kept_for_the_summary_are_bounded() -> None:
    """Issue 10 item 6 (the state list): a controller that flaps keeps the last states only, and counts them all."""
    from firmware_py.controller import STATES_KEPT

    r = Rig()
    try:
        track(r)
        for _ in range(STATES_KEPT):  # FAILSAFE and back, again and again
            for _ in range(25):
                r.tick()
            for _ in range(r.settings.recovery_frames + 1):
                r.feedback()
                r.tick()
        core = r.node.core
        assert core.transition_count > 2 * STATES_KEPT and len(core.states_seen) == STATES_KEPT
        r.node.shutdown()
        assert f"{core.transition_count} state transitions" in r.node.summary.text()
    finally:
        r.plant.shutdown()


def test_summary_memory_is_flat_over_time() -> None:
    """Issue 10 item 6: lateness and tick time go into fixed-size histograms, not lists."""
    from firmware_py.node import Summary

    s = Summary()
    size = (len(s.lateness_us.counts), len(s.tick_us.counts))
    rng = np.random.default_rng(3)
    for v in rng.integers(0, 2_000_000, 200_000):
        s.lateness_us.record_value(int(v))
        s.tick_us.record_value(int(v) // 7)
    assert (len(s.lateness_us.counts), len(s.tick_us.counts)) == size
    p = Summary.percentiles(s.lateness_us)
    assert p["p50"] == pytest.approx(1_000_000, rel=0.02) and p["max"] == pytest.approx(2_000_000, rel=0.01)


def _lockstep_plant(ch: str, steps: int, gap_s: float, answers: list[float]) -> None:
    """A slow lockstep plant: every ``gap_s`` of wall clock one setpoint + feedback, then wait for the answer."""
    import time as _time

    bus = can.Bus(interface="virtual", channel=ch)
    enc, dec = Encoder(), Decoder()
    bus.send(enc.encode_can(CtrlCmd(ModeReq.TRACK, Law.TDE_ISMC, Reference.SETPOINT)))
    try:
        for _ in range(steps):
            bus.send(enc.encode_can(YawSetpoint(10.0, 0.0, 0.0)))
            bus.send(enc.encode_can(YawFeedback(0.0, 0.0, VALID)))
            end = _time.monotonic() + 2.0
            while _time.monotonic() < end:
                res = dec.decode_can(m) if (m := bus.recv(timeout=0.1)) is not None else None
                if res is not None and hasattr(res, "message") and isinstance(res.message, RudderCmd):
                    answers.append(res.message.rudder_deg[0])
                    break
            _time.sleep(gap_s)
    finally:
        bus.shutdown()


def test_feedback_timing_counts_periods_so_a_slow_plant_never_times_out() -> None:
    """Issue 10 item 8: in feedback timing the controller's clock is the simulation's; a plant that computes for
    60 ms per sample (3x the 20 ms feedback timeout) must not flap TRACKING -> FAILSAFE."""
    import threading

    ch = f"test-ctrl-{next(_channels)}"
    node = ControllerNode(can.Bus(interface="virtual", channel=ch), config.build(timing="feedback"))
    answers: list[float] = []
    plant = threading.Thread(target=_lockstep_plant, args=(ch, 20, 0.06, answers))
    plant.start()
    runner = threading.Thread(target=node.run_feedback, args=(None,))
    runner.start()
    plant.join(timeout=30)
    node.stopping = True
    runner.join(timeout=10)
    node.endpoint.close()
    states = [s.name for s in node.core.states_seen]
    assert len(answers) == 20 and "FAILSAFE" not in states and node.core.state == CtrlState.TRACKING, states
    assert any(a != 0.0 for a in answers)


def test_feedback_timing_detects_a_dead_plant_by_the_stall_timeout() -> None:
    """...and a plant that stops answering is caught by the wall-clock stall timeout: FAILSAFE, neutral frames."""
    import threading
    import time as _time

    ch = f"test-ctrl-{next(_channels)}"
    settings = config.build(timing="feedback", stall_timeout_s=0.3)
    node = ControllerNode(can.Bus(interface="virtual", channel=ch), settings)
    listener = can.Bus(interface="virtual", channel=ch)
    answers: list[float] = []
    runner = threading.Thread(target=node.run_feedback, args=(None,))
    runner.start()
    _lockstep_plant(ch, 15, 0.0, answers)
    died = _time.monotonic()
    while node.core.state != CtrlState.FAILSAFE and _time.monotonic() - died < 5:
        _time.sleep(0.01)
    detected = _time.monotonic() - died
    _time.sleep(0.2)
    node.stopping = True
    runner.join(timeout=10)
    dec, rudders = Decoder(), []
    while (m := listener.recv(timeout=0.0)) is not None:
        res = dec.decode_can(m)
        if hasattr(res, "message") and isinstance(res.message, RudderCmd):
            rudders.append(res.message.rudder_deg)
    listener.shutdown()
    node.endpoint.close()
    assert node.core.state == CtrlState.FAILSAFE
    assert settings.stall_timeout_s <= detected < settings.stall_timeout_s + 1.0, detected
    assert rudders[-1] == (0.0,) * 4 and len(rudders) > 15 + settings.feedback_timeout_ms  # it kept ticking


class LinkDownBus(can.BusABC):
    """A bus whose link is down: every receive raises ENETDOWN (python-can's CanOperationError), sends fail too."""

    def __init__(self) -> None:
        super().__init__(channel="down")
        self.channel_info = "down"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("Failed to transmit: [Errno 100] Network is down")

    def _recv_internal(self, timeout: float | None):
        raise can.CanOperationError("Error receiving: [Errno 100] Network is down")


def test_a_link_that_goes_down_is_a_bus_error_never_an_exception(caplog: pytest.LogCaptureFixture) -> None:
    """Issue 13: receive and send errors (ENETDOWN) are counted as bus errors, the task keeps its rate, and the
    log says so a few times, not once per tick."""
    clock = FakeClock()
    node = ControllerNode(LinkDownBus(), config.build(), autostart=True, clock=clock, sleep=clock.sleep)
    with caplog.at_level("WARNING", logger="duav.controller"):
        node.run_timer(duration_s=0.2)
    assert node.summary.ticks == 200
    assert node.endpoint.receive_failures >= 200 and node.core.bus_error_count >= 400
    assert node.core.state == CtrlState.FAILSAFE and node.core.faults & CtrlFault.BUS_ERROR
    failures = [m for m in caplog.messages if "failed" in m]
    assert 1 <= len(failures) <= 4, failures  # throttled: once, then at most once a second (fake clock: 0.2 s)
