"""ControllerCore on an exact clock (issue 14): every timeout and window boundary to the tick.

The clock is ``T0 + k / 1024`` s with the control rate 1024 Hz and every timeout a whole number of ticks, so
times and their differences are exact binary fractions: a boundary test tells ``>`` from ``>=`` and one period
from two (the drifting ``100.0 + k * 0.001`` clock of the bus tests cannot). Frames are handed to the core with
the time of the tick that follows them, as the node does (drain, then step, at one time).
"""

from __future__ import annotations

import math

import pytest

from firmware_py import config
from firmware_py.control.limits import limit_rudder
from firmware_py.control.references import evaluate, get_reference
from firmware_py.controller import BurstMonitor, ControllerCore
from firmware_py.wire import dbc
from firmware_py.wire.codec import Accepted, Decoder, Encoder, Rejected, RejectReason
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
    law_by_name,
    law_name,
)

RATE_HZ = 1024.0  # the period 1/1024 s is exact
T0 = 100.0
VALID = FeedbackStatus.YAW_VALID | FeedbackStatus.YAW_RATE_VALID
FB_ID, SP_ID, CMD_ID = (dbc.frame_id(m) for m in ("YAW_FEEDBACK", "YAW_SETPOINT", "CTRL_CMD"))
RUDDER_ID, STATUS_ID = dbc.frame_id("RUDDER_CMD"), dbc.frame_id("CTRL_STATUS")
TIMEOUT_TICKS, E2E_WINDOW_TICKS, BUS_WINDOW_TICKS, SETPOINT_TICKS = 32, 128, 64, 48


def t(k: int) -> float:
    return T0 + k / 1024


def ms(ticks: float) -> float:
    """``ticks`` periods in ms (exact: 1000 / 1024 = 0.9765625)."""
    return ticks * 1000 / 1024


class Harness:
    """A ControllerCore on the exact clock; ``step`` hands it frames at tick k + 1, then runs that tick."""

    def __init__(self, autostart: bool = False, **overrides: object) -> None:
        values: dict[str, object] = dict(
            rate_hz=RATE_HZ,
            feedback_timeout_ms=ms(TIMEOUT_TICKS),
            e2e_window_ms=ms(E2E_WINDOW_TICKS),
            bus_error_window_ms=ms(BUS_WINDOW_TICKS),
            setpoint_timeout_ms=ms(SETPOINT_TICKS),
            law="tde-ismc",
        )
        values.update(overrides)
        self.settings = config.build(**values)  # type: ignore[arg-type]
        self.core = ControllerCore(self.settings, autostart=autostart, start_s=t(0))
        self.k = 0
        self.reports = []

    @property
    def now(self) -> float:
        return t(self.k)

    # frames (each at the time of the coming tick)
    def feedback(
        self, yaw: float = 0.0, rate: float = 0.0, status: FeedbackStatus = VALID, lost: int = 0
    ) -> YawFeedback | None:
        return self.core.on_frame(Accepted(YawFeedback(yaw, rate, status), lost, FB_ID), t(self.k + 1))

    def setpoint(self, yaw: float = 10.0, rate: float = 0.0, acc: float = 0.0) -> None:
        assert self.core.on_frame(Accepted(YawSetpoint(yaw, rate, acc), 0, SP_ID), t(self.k + 1)) is None

    def cmd(
        self, mode: ModeReq = ModeReq.TRACK, law: Law = Law.TDE_ISMC, reference: Reference = Reference.SETPOINT
    ) -> None:
        assert self.core.on_frame(Accepted(CtrlCmd(mode, law, reference), 0, CMD_ID), t(self.k + 1)) is None

    def reject(self, reason: RejectReason, frame_id: int = FB_ID) -> None:
        assert self.core.on_frame(Rejected(reason, frame_id, "test"), t(self.k + 1)) is None

    def tick(self):
        self.k += 1
        report = self.core.tick(self.now)
        self.reports.append(report)
        return report

    def step(self, feedback: bool = True, yaw: float = 0.0):
        if feedback:
            self.feedback(yaw)
        return self.tick()

    def track(self, law: Law = Law.TDE_ISMC) -> None:
        self.cmd(ModeReq.TRACK, law)
        self.setpoint()
        self.step()
        assert self.core.state is CtrlState.TRACKING

    @property
    def state(self) -> CtrlState:
        return self.core.state


def statuses(reports) -> list[CtrlStatus]:
    return [m for r in reports for m in r.sent if isinstance(m, CtrlStatus)]


# --- the feedback timeout -------------------------------------------------------------------------------------


def test_failsafe_exactly_one_tick_after_the_timeout_never_before() -> None:
    """Last feedback at tick k: TRACKING up to and including k + timeout (age == timeout is no timeout yet),
    FAILSAFE with neutral rudders at k + timeout + 1, the first tick after the timeout."""
    h = Harness()
    h.track()
    for _ in range(5):
        h.setpoint(10.0)
        h.step(yaw=2.0)
    last = h.k
    for _ in range(TIMEOUT_TICKS):
        r = h.step(feedback=False)
        assert r.state is CtrlState.TRACKING and not h.core.faults & CtrlFault.FEEDBACK_TIMEOUT, h.k - last
        assert r.rudder_deg != 0.0
    assert h.k - last == TIMEOUT_TICKS
    r = h.step(feedback=False)
    assert r.state is CtrlState.FAILSAFE and h.core.faults == CtrlFault.FEEDBACK_TIMEOUT
    assert r.rudder_deg == 0.0 and r.sent[0] == RudderCmd((0.0, 0.0, 0.0, 0.0))
    assert h.core.transitions[-1] == (CtrlState.TRACKING, CtrlState.FAILSAFE)


@pytest.mark.parametrize("timeout_ticks", [2, 7.5, 33])
def test_failsafe_at_the_first_tick_past_any_timeout(timeout_ticks: float) -> None:
    """Timeouts on and off the tick grid: FAILSAFE at the first tick whose age exceeds the timeout."""
    h = Harness(feedback_timeout_ms=ms(timeout_ticks))
    h.track()
    last = h.k
    while h.step(feedback=False).state is CtrlState.TRACKING:
        pass
    assert h.k - last == math.floor(timeout_ticks) + 1


def test_a_valid_feedback_restarts_the_timeout() -> None:
    h = Harness()
    h.track()
    for _ in range(3):  # feedback after exactly the timeout keeps it TRACKING
        for _ in range(TIMEOUT_TICKS):
            assert h.step(feedback=False).state is CtrlState.TRACKING
        assert h.step().state is CtrlState.TRACKING
    assert CtrlState.FAILSAFE not in h.core.states_seen


def test_invalid_feedback_does_not_restart_the_timeout_and_is_not_a_step_trigger() -> None:
    h = Harness()
    h.track()
    last = h.k
    for status in (FeedbackStatus.YAW_VALID, FeedbackStatus.YAW_RATE_VALID, FeedbackStatus(0)):
        assert h.feedback(status=status) is None
    assert h.core.valid_streak == 0
    for _ in range(TIMEOUT_TICKS):
        h.feedback(status=FeedbackStatus.YAW_VALID)
        assert h.tick().state is CtrlState.TRACKING
    h.feedback(status=FeedbackStatus.YAW_RATE_VALID)
    assert h.tick().state is CtrlState.FAILSAFE and h.k - last == TIMEOUT_TICKS + 1
    fb = h.feedback(1.5, -0.5)
    assert fb == YawFeedback(1.5, -0.5, VALID) and h.core.feedback is fb and h.core.feedback_s == t(h.k + 1)


def test_no_feedback_ever_is_a_timeout_from_the_first_tick() -> None:
    h = Harness(autostart=True)
    assert h.core.feedback is None and h.core.setpoint is None
    r = h.tick()
    assert r.state is CtrlState.ARMED and h.core.faults == CtrlFault.FEEDBACK_TIMEOUT and r.rudder_deg == 0.0
    assert h.tick().state is CtrlState.FAILSAFE


# --- recovery ---------------------------------------------------------------------------------------------


def _failsafe_by_timeout(h: Harness) -> None:
    h.track()
    while h.step(feedback=False).state is not CtrlState.FAILSAFE:
        pass


@pytest.mark.parametrize("recovery_frames", [1, 3])
def test_recovery_needs_exactly_recovery_frames_consecutive_valid_frames(recovery_frames: int) -> None:
    h = Harness(recovery_frames=recovery_frames)
    _failsafe_by_timeout(h)
    for i in range(1, recovery_frames):
        assert h.step().state is CtrlState.FAILSAFE
        assert h.core.valid_streak == i
    assert h.step().state is CtrlState.TRACKING


@pytest.mark.parametrize("breaker", ["crc", "stale", "jump", "invalid"])
def test_an_e2e_error_or_invalid_frame_on_the_feedback_restarts_the_recovery_count(breaker: str) -> None:
    """The streak counts *consecutive* valid frames: a CRC/counter error or an invalid status on YAW_FEEDBACK
    sets it back to zero."""
    h = Harness(recovery_frames=3)
    _failsafe_by_timeout(h)
    h.step()
    h.step()
    assert h.core.valid_streak == 2
    if breaker == "invalid":
        h.feedback(status=FeedbackStatus.YAW_VALID)
    else:
        h.reject(
            {"crc": RejectReason.CRC_MISMATCH, "stale": RejectReason.STALE_COUNTER, "jump": RejectReason.COUNTER_JUMP}[
                breaker
            ]
        )
    assert h.core.valid_streak == 0
    assert h.tick().state is CtrlState.FAILSAFE
    assert h.step().state is CtrlState.FAILSAFE
    assert h.step().state is CtrlState.FAILSAFE
    assert h.step().state is CtrlState.TRACKING


def test_errors_that_are_not_e2e_or_on_other_frames_keep_the_recovery_count() -> None:
    h = Harness(recovery_frames=3)
    _failsafe_by_timeout(h)
    h.step()
    h.step()
    h.reject(RejectReason.UNKNOWN_ID, 0x7AB)
    h.reject(RejectReason.WRONG_LENGTH, FB_ID)  # not an E2E failure: the frame is simply not there
    h.reject(RejectReason.OUT_OF_RANGE, FB_ID)
    h.reject(RejectReason.CRC_MISMATCH, SP_ID)  # an E2E error, but not on the feedback
    assert h.core.valid_streak == 2
    assert h.step().state is CtrlState.TRACKING
    assert len(h.core.e2e._times) == 1
    assert h.core.rejections == {
        RejectReason.UNKNOWN_ID: 1,
        RejectReason.WRONG_LENGTH: 1,
        RejectReason.OUT_OF_RANGE: 1,
        RejectReason.CRC_MISMATCH: 1,
    }


def test_recovery_counts_only_frames_received_after_the_fault() -> None:
    """An E2E burst on YAW_SETPOINT while valid feedback keeps coming: the frames before FAILSAFE do not count
    towards the recovery, so it comes recovery_frames ticks after the entry (not after the burst clears)."""
    h = Harness(recovery_frames=200, e2e_burst=3)
    h.track()
    while h.k < 9:
        h.step()
    for _ in range(3):
        h.reject(RejectReason.CRC_MISMATCH, SP_ID)
        h.step()
    entry = h.k
    assert h.state is CtrlState.FAILSAFE and entry == 12 and h.core.valid_streak == 0
    while h.step().state is CtrlState.FAILSAFE:
        pass
    assert h.k - entry == 200 and h.state is CtrlState.TRACKING


def test_recovery_goes_back_to_the_requested_mode() -> None:
    h = Harness(recovery_frames=2)
    _failsafe_by_timeout(h)
    h.cmd(ModeReq.ARM)
    h.step()
    assert h.step().state is CtrlState.ARMED
    h.cmd(ModeReq.TRACK)
    assert h.step().state is CtrlState.TRACKING


def test_recovery_waits_for_the_fault_to_clear() -> None:
    h = Harness(recovery_frames=1, e2e_burst=1)
    h.track()
    h.reject(RejectReason.CRC_MISMATCH, SP_ID)
    entry = h.step().state
    assert entry is CtrlState.FAILSAFE
    error_k = h.k
    while h.step().state is CtrlState.FAILSAFE:
        assert h.core.faults == CtrlFault.E2E_ERROR
    assert h.k - error_k == E2E_WINDOW_TICKS + 1


# --- the E2E and bus-error bursts --------------------------------------------------------------------------


def test_e2e_burst_at_exactly_the_threshold_and_the_window_expires_to_the_tick() -> None:
    """e2e_burst errors inside the window make a burst (not one fewer); each error stays in the window for
    exactly its length (age == window still counts) and leaves it on the next tick."""
    h = Harness(e2e_burst=3)
    h.track()
    h.reject(RejectReason.CRC_MISMATCH, FB_ID)
    h.step()
    first = h.k
    h.reject(RejectReason.STALE_COUNTER, FB_ID)
    assert h.step().state is CtrlState.TRACKING and not h.core.faults  # two of three
    h.reject(RejectReason.COUNTER_JUMP, FB_ID)
    assert h.step().state is CtrlState.FAILSAFE and h.core.faults == CtrlFault.E2E_ERROR
    while h.k - first < E2E_WINDOW_TICKS:
        h.step()
        assert h.core.faults == CtrlFault.E2E_ERROR, h.k - first
    h.step()
    assert h.k - first == E2E_WINDOW_TICKS + 1 and not h.core.faults  # the first error left the window


def test_burst_monitor_window_boundary_and_threshold() -> None:
    m = BurstMonitor(2, 0.5)
    assert not m.burst(0.0)
    m.add(1.0)
    assert not m.burst(1.0)
    m.add(1.25)
    assert m.burst(1.25) and m.burst(1.5)  # age of the first exactly the window: still inside
    assert not m.burst(1.5 + 2**-20)
    assert list(m._times) == [1.25]  # expired events are dropped, the rest kept
    m.add(1.5)
    assert m.burst(1.75) and not m.burst(1.875)
    assert list(m._times) == [1.5]


def test_burst_monitor_drops_every_expired_event_and_keeps_the_rest() -> None:
    m = BurstMonitor(3, 1.0)
    for x in (0.0, 0.25, 0.5, 2.0, 2.25):
        m.add(x)
    assert not m.burst(2.5) and list(m._times) == [2.0, 2.25]
    m.add(2.5)
    assert m.burst(3.0) and not m.burst(3.125)


def test_bus_error_burst_and_window() -> None:
    h = Harness(bus_error_burst=2)
    h.track()
    h.core.on_bus_error(t(h.k + 1))
    assert h.step().state is CtrlState.TRACKING and h.core.bus_error_count == 1
    first = h.k
    h.core.on_bus_error(t(h.k + 1))
    assert h.step().state is CtrlState.FAILSAFE and h.core.faults == CtrlFault.BUS_ERROR
    assert h.core.bus_error_count == 2
    while h.k - first < BUS_WINDOW_TICKS:
        h.step()
        assert h.core.faults == CtrlFault.BUS_ERROR
    h.step()
    assert not h.core.faults


def test_simultaneous_faults_are_all_active() -> None:
    h = Harness(e2e_burst=1, bus_error_burst=1)
    h.track()
    h.core.on_bus_error(t(h.k + 1))
    h.reject(RejectReason.CRC_MISMATCH)
    h.tick()
    assert h.core.faults == CtrlFault.E2E_ERROR | CtrlFault.BUS_ERROR
    for _ in range(TIMEOUT_TICKS):
        h.tick()
    assert h.core.faults == CtrlFault.E2E_ERROR | CtrlFault.BUS_ERROR | CtrlFault.FEEDBACK_TIMEOUT
    status = h.core.status()
    assert status.faults == CtrlFault.E2E_ERROR | CtrlFault.BUS_ERROR | CtrlFault.FEEDBACK_TIMEOUT


# --- the setpoint timeout -----------------------------------------------------------------------------------


def test_setpoint_fresh_up_to_its_timeout_then_the_last_yaw_is_held() -> None:
    h = Harness()
    h.track()
    h.setpoint(12.0, 3.0, -1.0)
    h.step()
    sp_k = h.k
    while h.k - sp_k < SETPOINT_TICKS:
        h.step()
        assert h.core._reference(h.now) == (12.0, 3.0, -1.0), h.k - sp_k
        assert h.core.hold_yaw_deg is None
    h.step()
    assert h.core._reference(h.now) == (12.0, 0.0, 0.0) and h.core.hold_yaw_deg == 12.0
    h.setpoint(-4.0, 1.0, 2.0)  # a fresh setpoint ends the hold, the next loss holds its yaw
    h.step()
    assert h.core._reference(h.now) == (-4.0, 1.0, 2.0) and h.core.hold_yaw_deg is None
    for _ in range(SETPOINT_TICKS + 1):
        h.step()
    assert h.core._reference(h.now) == (-4.0, 0.0, 0.0)


def test_without_any_setpoint_the_measured_yaw_at_the_loss_is_held() -> None:
    h = Harness()
    h.cmd(ModeReq.TRACK)
    h.step(yaw=7.25)
    assert h.state is CtrlState.TRACKING and h.core.yaw_error_deg == 0.0
    h.step(yaw=9.0)  # the yaw held is the one measured when the hold began, not the newest
    assert h.core.hold_yaw_deg == 7.25 and h.core.yaw_error_deg == 7.25 - 9.0


# --- generated references -------------------------------------------------------------------------------------


@pytest.mark.parametrize("reference", [Reference.A, Reference.C, Reference.D])
def test_generated_reference_runs_on_the_time_since_tracking_began(reference: Reference) -> None:
    h = Harness()
    for _ in range(5):
        h.step()
    h.cmd(ModeReq.TRACK, Law.TDE_ISMC, reference)
    h.step(yaw=1.0)
    start = h.k
    spec = get_reference(reference.name.lower())
    for _ in range(300):
        h.step(yaw=1.0)
    yaw_ref = float(evaluate(spec, (h.k - start) / 1024)[0])
    assert h.core.yaw_error_deg == pytest.approx(yaw_ref - 1.0, abs=1e-12) and yaw_ref != 0.0
    expected = tuple(float(x) for x in evaluate(spec, (h.k - start) / 1024))
    assert h.core._reference(h.now) == pytest.approx(expected, abs=1e-12)


# --- what goes out: the law, the limits, CTRL_STATUS ------------------------------------------------------------


def _shadow_run(
    law: str, script: list[tuple[float, float, tuple[float, float, float] | None]], **overrides: object
) -> None:
    """Drive the core with ``script`` (yaw, rate, setpoint or None) and a shadow law fed the inputs the contract
    names: the feedback, the reference, the command last sent and whether a limit changed it."""
    h = Harness(law=law, **overrides)
    h.cmd(ModeReq.TRACK, law_by_name(law))
    shadow = h.settings.make_law(law)
    limits = h.settings.rudder_limits(resolution_deg=dbc.scale("RUDDER_CMD", "RUDDER_1"))
    last, last_sat, ref, age = 0.0, False, (0.0, 0.0, 0.0), 0
    saturated_seen = held = False
    for yaw, rate, sp in script:
        age += 1
        if sp is not None:
            h.setpoint(*sp)
            ref, age = sp, 0
        if age > SETPOINT_TICKS:  # setpoint lost: its yaw held, no rate or acceleration
            ref, held = (ref[0], 0.0, 0.0), True
        h.feedback(yaw, rate)
        r = h.tick()
        assert r.state is CtrlState.TRACKING
        raw = shadow.step(yaw, rate, *ref, last, last_sat)
        expected, sat = limit_rudder(raw, last, limits, h.settings.period_s)
        assert (r.rudder_deg, r.saturated) == (expected, sat)
        assert r.sent[0] == RudderCmd((expected,) * 4)
        assert h.core.yaw_error_deg == ref[0] - yaw
        last, last_sat = expected, sat
        saturated_seen |= sat
    assert saturated_seen and held


@pytest.mark.parametrize("law", ["tde-ismc", "smc", "tde-ismc-smooth", "smc-smooth"])
def test_the_command_is_the_law_on_feedback_reference_and_last_command_limited(law: str) -> None:
    script: list[tuple[float, float, tuple[float, float, float] | None]] = [(1.0, 0.5, (10.0, 2.0, 1.0))]
    script += [(1.0 + 0.01 * i, 0.5 - 0.002 * i, None) for i in range(60)]
    script += [(3.0, -1.0, (-30.0, -4.0, 2.5))]
    script += [(3.0 - 0.05 * i, -1.0 + 0.01 * i, (-30.0, -4.0, 2.5) if i % 2 else None) for i in range(80)]
    _shadow_run(law, script, rudder_rate_limit_deg_s=20.0, rudder_limit_deg=5.0)


class Recorder:
    """Wraps the core's law and records what each step is given."""

    def __init__(self, law) -> None:
        self.law, self.calls = law, []

    def reset(self) -> None:
        self.law.reset()

    uses_preview = False

    def preview(self, spec: object, plans: object = None) -> None:
        self.law.preview(spec, plans)

    def step(self, *args: object) -> float:
        self.calls.append(args)
        return self.law.step(*args)


@pytest.mark.parametrize("law", ["tde-ismc", "tde-ismc-smooth"])
def test_the_law_is_given_the_command_last_sent_and_whether_a_limit_changed_it(law: str) -> None:
    h = Harness(law=law, rudder_limit_deg=5.0, rudder_rate_limit_deg_s=20.0)
    recorder = h.core.law = Recorder(h.core.law)
    h.cmd(ModeReq.TRACK, law_by_name(law))
    for i in range(120):
        h.setpoint(-30.0, -4.0, 2.5)
        h.step(yaw=3.0 - 0.01 * i)
    assert len(recorder.calls) == 120 == h.core.ticks
    previous = (0.0, False)  # the neutral command of the ticks before TRACKING, unlimited
    for i, (args, report) in enumerate(zip(recorder.calls, h.reports, strict=True)):
        assert args == (3.0 - 0.01 * i, 0.0, -30.0, -4.0, 2.5, *previous, None)  # None: no reference time (SETPOINT)
        previous = (report.rudder_deg, report.saturated)
    assert any(r.saturated for r in h.reports)


def test_outside_tracking_the_command_is_neutral_and_not_saturated() -> None:
    h = Harness()
    h.cmd(ModeReq.ARM)
    reports = [h.step() for _ in range(3)]
    assert all(r.state is CtrlState.ARMED and r.rudder_deg == 0.0 and r.saturated is False for r in reports)
    assert h.core.last_saturated is False and h.core.ticks == 3


def test_a_ctrl_cmd_with_the_running_law_keeps_its_state_and_another_law_is_fresh() -> None:
    h = Harness()
    h.track(Law.TDE_ISMC)
    for _ in range(50):
        h.step(yaw=2.0)
    law = h.core.law
    integral = law.integral_e
    assert integral != 0.0
    h.cmd(ModeReq.TRACK, Law.TDE_ISMC)
    assert h.core.law is law and law.integral_e == integral
    h.cmd(ModeReq.TRACK, Law.SMC)
    assert h.core.law_id == Law.SMC and type(h.core.law).__name__ == "Smc"
    h.step()
    assert h.core.status().law == Law.SMC


def test_entering_tracking_resets_the_law() -> None:
    h = Harness()
    h.track(Law.TDE_ISMC)
    for _ in range(50):
        h.step(yaw=2.0)
    law = h.core.law
    h.cmd(ModeReq.ARM)
    assert h.step().state is CtrlState.ARMED and law.integral_e != 0.0
    h.cmd(ModeReq.TRACK)
    assert h.step(yaw=2.0).state is CtrlState.TRACKING
    fresh = h.settings.make_law("tde-ismc")
    fresh.step(2.0, 0.0, 10.0, 0.0, 0.0, 0.0)
    assert law.integral_e == fresh.integral_e


def test_transitions_every_state_and_disarm_from_each() -> None:
    h = Harness(recovery_frames=1)
    assert h.state is CtrlState.BOOT and h.core.transitions == [] and h.core.transition_count == 0
    assert h.tick().state is CtrlState.DISARMED and h.core.transitions == [(CtrlState.BOOT, CtrlState.DISARMED)]
    assert h.step().state is CtrlState.DISARMED  # no mode request: stays
    h.cmd(ModeReq.ARM)
    assert h.step().state is CtrlState.ARMED
    assert h.step().state is CtrlState.ARMED  # ARM holds
    h.cmd(ModeReq.DISARM)
    assert h.step().state is CtrlState.DISARMED
    h.cmd(ModeReq.TRACK)
    assert h.step().state is CtrlState.TRACKING  # DISARMED -> ARMED -> TRACKING in one tick
    h.cmd(ModeReq.ARM)
    assert h.step().state is CtrlState.ARMED
    h.cmd(ModeReq.TRACK)
    assert h.step().state is CtrlState.TRACKING  # ARMED -> TRACKING
    h.cmd(ModeReq.DISARM)
    assert h.step().state is CtrlState.DISARMED
    h.cmd(ModeReq.ARM)
    h.step()
    while h.step(feedback=False).state is CtrlState.ARMED:  # ARMED with a fault: FAILSAFE as well
        pass
    assert h.state is CtrlState.FAILSAFE
    h.cmd(ModeReq.DISARM)
    assert h.step(feedback=False).state is CtrlState.DISARMED  # DISARM wins over a fault
    assert h.step(feedback=False).state is CtrlState.DISARMED
    assert [s.name for s in h.core.states_seen] == [
        "BOOT",
        "DISARMED",
        "ARMED",
        "DISARMED",
        "ARMED",
        "TRACKING",
        "ARMED",
        "TRACKING",
        "DISARMED",
        "ARMED",
        "FAILSAFE",
        "DISARMED",
    ]
    assert h.core.transition_count == 11 == len(h.core.transitions)


def test_a_track_request_with_a_fault_arms_but_never_tracks() -> None:
    h = Harness()
    h.cmd(ModeReq.TRACK)
    r = h.tick()
    assert r.state is CtrlState.ARMED and h.core.transitions == [
        (CtrlState.BOOT, CtrlState.DISARMED),
        (CtrlState.DISARMED, CtrlState.ARMED),
    ]
    assert h.tick().state is CtrlState.FAILSAFE


def test_status_every_status_period_and_what_it_latches() -> None:
    """CTRL_STATUS every status_period_ms / period ticks exactly, carrying the active faults and every fault bit
    seen since the last one (then cleared), the lateness maximum since the last one, the counters."""
    every = 8
    h = Harness(status_period_ms=ms(every), feedback_timeout_ms=ms(100))
    h.cmd(ModeReq.ARM)
    h.step()
    assert h.k == 1
    while h.k < every - 1:
        assert len(h.step().sent) == 1
    r = h.step()
    assert h.k == every and [type(m) for m in r.sent] == [RudderCmd, CtrlStatus]
    first = r.sent[1]
    assert first.state is CtrlState.ARMED and first.faults == CtrlFault(0) and first.law == Law.TDE_ISMC
    assert (first.overruns, first.max_lateness_us, first.rejected_frames) == (0, 0, 0)
    h.core.on_overrun(2)
    h.core.on_overrun(3)
    h.core.on_lateness(2**-12)  # 244.140625 us
    h.core.on_lateness(2**-13)
    h.core.on_id_conflict(h.now)
    h.reject(RejectReason.UNKNOWN_ID, 0x7AB)
    h.feedback(lost=1)
    h.feedback(lost=2)
    for _ in range(every - 1):
        assert len(h.tick().sent) == 1
    second = h.tick().sent[1]
    assert second.faults == CtrlFault.OVERRUN | CtrlFault.ID_CONFLICT
    assert (second.overruns, second.max_lateness_us, second.rejected_frames) == (5, 244, 1)
    assert h.core.lost_frames == 3 and h.core.id_conflicts == 1
    for _ in range(every):
        r = h.step()
    third = r.sent[1]
    assert third.faults == CtrlFault(0) and third.max_lateness_us == 0 and third.overruns == 5
    h.core.on_id_conflict(h.now)  # latched bits accumulate whatever the order
    h.core.on_overrun(1)
    h.core.on_lateness(999.9995e-6)  # reported in whole microseconds, truncated
    for _ in range(every):
        r = h.step()
    fourth = r.sent[1]
    assert fourth.faults == CtrlFault.OVERRUN | CtrlFault.ID_CONFLICT and fourth.overruns == 6
    assert fourth.max_lateness_us == 999


@pytest.mark.parametrize(
    ("rate_hz", "period_ms", "every"), [(1000.0, None, 20), (1024.0, 1000.0, 1024), (1024.0, ms(3), 3)]
)
def test_status_cadence_is_its_period_in_ticks(rate_hz: float, period_ms: float | None, every: int) -> None:
    """The default is the DBC cycle time of CTRL_STATUS (20 ms)."""
    settings = config.build(rate_hz=rate_hz, status_period_ms=period_ms)
    core = ControllerCore(settings)
    at = [k for k in range(1, 2 * every + 1) if len(core.tick(k / rate_hz).sent) == 2]
    assert at == [every, 2 * every]


def test_status_every_tick_when_its_period_is_one_tick() -> None:
    h = Harness(rate_hz=1000.0, feedback_timeout_ms=20.0, status_period_ms=1.0)
    assert all(len(h.tick().sent) == 2 for _ in range(5))


def test_status_counters_saturate_at_their_dbc_range() -> None:
    h = Harness()
    h.core.on_overrun(10**6)
    h.core.on_lateness(10.0)
    for _ in range(5000):
        h.reject(RejectReason.UNKNOWN_ID, 0x7AB)
    s = h.core.status()
    assert s.overruns == dbc.signal_range("CTRL_STATUS", "OVERRUNS")[1]
    assert s.max_lateness_us == dbc.signal_range("CTRL_STATUS", "MAX_LATENESS_US")[1]
    assert s.rejected_frames == dbc.signal_range("CTRL_STATUS", "REJECTED_FRAMES")[1]
    for yaw, bound in ((1000.0, 0), (-1000.0, 1)):  # the yaw error saturates on both sides
        h.core.yaw_error_deg = -yaw
        assert h.core.status().yaw_error_deg == dbc.signal_range("CTRL_STATUS", "YAW_ERROR")[bound]


def test_a_core_without_autostart_waits_for_a_ctrl_cmd_and_with_it_tracks_the_setpoint() -> None:
    plain = Harness()
    plain.setpoint(5.0)
    for _ in range(3):
        assert plain.step().state is CtrlState.DISARMED
    auto = Harness(autostart=True)
    auto.setpoint(5.0)
    assert auto.step(yaw=1.0).state is CtrlState.TRACKING and auto.core.yaw_error_deg == 4.0
    core = ControllerCore(config.build())
    assert core.mode_req is ModeReq.DISARM and core.tracking_since_s == 0.0


@pytest.mark.parametrize("entry", ["armed", "failsafe"])
def test_a_generated_reference_starts_at_every_entry_into_tracking(entry: str) -> None:
    h = Harness(recovery_frames=1)
    spec = get_reference("c")
    h.cmd(ModeReq.ARM if entry == "armed" else ModeReq.TRACK, Law.TDE_ISMC, Reference.C)
    h.step()
    if entry == "failsafe":
        while h.step(feedback=False).state is not CtrlState.FAILSAFE:
            pass
    else:
        assert h.state is CtrlState.ARMED
        h.cmd(ModeReq.TRACK, Law.TDE_ISMC, Reference.C)
    h.step()
    assert h.state is CtrlState.TRACKING
    start = h.k
    for _ in range(100):
        h.step()
    assert h.core.yaw_error_deg == pytest.approx(float(evaluate(spec, (h.k - start) / 1024)[0]), abs=1e-12)


def test_a_status_before_the_first_tick_is_boot_with_nothing_counted() -> None:
    """What the node's final CTRL_STATUS says when it stops before its first tick."""
    core = ControllerCore(config.build(), start_s=5.0)
    s = core.status()
    assert s == CtrlStatus(CtrlState.BOOT, CtrlFault(0), Law.TDE_ISMC_SMOOTH, False, 0, 0, 0, 0.0)
    assert core.neutral() == RudderCmd((0.0, 0.0, 0.0, 0.0))
    assert (core.lost_frames, core.bus_error_count, core.id_conflicts, core.ticks, core.valid_streak) == (0,) * 5
    assert core.last_sent_deg == 0.0 and core.last_saturated is False and core.tracking_since_s == 5.0
    assert law_name(core.law_id) == "tde-ismc-smooth"


def test_saturation_is_latched_into_the_next_status() -> None:
    h = Harness(status_period_ms=ms(4), rudder_limit_deg=1.0)
    h.track()
    h.setpoint(40.0)
    for _ in range(3):
        h.step(yaw=-40.0)
    assert h.reports[-1].saturated and h.reports[-1].sent[1].faults & CtrlFault.SATURATED


def test_id_conflicts_are_counted_and_judge_nothing() -> None:
    h = Harness()
    h.track()
    for fid in (RUDDER_ID, STATUS_ID):
        assert h.core.on_frame(Rejected(RejectReason.CRC_MISMATCH, fid, "x"), t(h.k + 1)) is None
        assert h.core.on_frame(Accepted(YawFeedback(1.0, 0.0, VALID), 0, fid), t(h.k + 1)) is None
    assert h.core.id_conflicts == 4 and not h.core.rejections and h.core.valid_streak == 1
    assert len(h.core.e2e._times) == 0
    assert h.step().state is CtrlState.TRACKING


# --- replays on the feedback path (the lockstep partner steps once per genuine sample) --------------------------


def _feedback_step_run(replays_after: dict[int, list[int]], n: int = 120) -> tuple[list[float], ControllerCore]:
    """A lockstep run on the exact clock without a bus: genuine YAW_FEEDBACK frames 0..n-1 through the controller's
    decoder, one step per valid feedback (as ``ControllerNode.run_feedback``); after genuine frame j the frames
    ``replays_after[j]`` (indices of earlier genuine frames; negative: frame -i CRC-corrupted) come again, as the
    vcan test's injector sends them. Returns the rudder commands and the core."""
    h = Harness()
    h.cmd(ModeReq.TRACK, Law.TDE_ISMC, Reference.C)
    encoder, decoder = Encoder(), Decoder()
    frames = [encoder.encode(YawFeedback(2.0 * math.sin(0.05 * j), 0.1 * math.cos(0.05 * j), VALID)) for j in range(n)]
    commands: list[float] = []

    def deliver(frame_id: int, data: bytes) -> None:
        if h.core.on_frame(decoder.decode(frame_id, data), t(h.k + 1)) is not None:
            commands.append(h.tick().rudder_deg)

    for j, frame in enumerate(frames):
        deliver(*frame)
        for i in replays_after.get(j, []):
            frame_id, data = frames[abs(i)]
            deliver(frame_id, bytes([data[0] ^ 0x5A]) + data[1:] if i < 0 else data)
    return commands, h.core


def test_replayed_feedback_neither_steps_the_controller_nor_costs_a_genuine_sample() -> None:
    """The vcan garbage test's race, to the frame: its injector replays a feedback frame it read a while ago, so
    the replay can arrive after newer genuine frames (recorded under User-mode Linux: counter 10 again right after
    counter 1). The replay is refused, and the genuine frame after it is still taken: the controller steps once per
    genuine sample and commands exactly what it commands on a clean bus."""
    clean, _ = _feedback_step_run({})
    # nine refusals: one fewer than the default E2E burst (10 in the window), which is not the subject here
    replays = {20: [13], 40: [39], 41: [41], 60: [52], 61: [60], 80: [-80], 90: [85], 100: [-100, 99]}
    commands, core = _feedback_step_run(replays)
    assert len(clean) == 120 and commands == clean
    assert core.state is CtrlState.TRACKING and not core.faults
    n_crc = sum(i < 0 for frames in replays.values() for i in frames)
    assert core.rejections[RejectReason.CRC_MISMATCH] == n_crc
    assert sum(core.rejections.values()) == sum(map(len, replays.values()))  # every replay refused, nothing else
    assert core.lost_frames == 0
