"""The controller core's system-identification excitation (SYSID_CMD, contract 1.2) on the exact clock of
test_controller_boundaries: when it starts and ends, to the tick, what it adds, and what CTRL_STATUS says."""

from __future__ import annotations

import pytest

from firmware_py.control.excitation import Excitation
from firmware_py.control.limits import limit_rudder
from firmware_py.wire import dbc
from firmware_py.wire.codec import Accepted, Rejected, RejectReason
from firmware_py.wire.messages import CtrlState, Law, ModeReq, SysidCmd, SysidSignal
from tests.unit.test_controller_boundaries import TIMEOUT_TICKS, Harness, Recorder, statuses

SYSID_ID = dbc.frame_id("SYSID_CMD")
CHIRP = SysidSignal.CHIRP
DURATION_TICKS = 512  # 0.5 s on the 1/1024 s clock


class SysidHarness(Harness):
    def sysid(
        self,
        request_id: int = 1,
        signal: SysidSignal = CHIRP,
        amplitude: float = 2.0,
        f_start: float = 0.5,
        f_end: float = 20.0,
        duration_s: float = DURATION_TICKS / 1024,
    ) -> None:
        msg = SysidCmd(request_id, signal, amplitude, f_start, f_end, duration_s)
        assert self.core.on_frame(Accepted(msg, 0, SYSID_ID), self.t_next) is None

    @property
    def t_next(self) -> float:
        return 100.0 + (self.k + 1) / 1024

    def tracking(self, law: Law = Law.TDE_ISMC_SMOOTH, ticks: int = 10) -> None:
        self.track(law)
        for _ in range(ticks):
            self.setpoint(5.0)
            self.step(yaw=1.0)


def excitation(amplitude: float = 2.0, duration_s: float = DURATION_TICKS / 1024) -> Excitation:
    return Excitation("chirp", amplitude, 0.5, 20.0, duration_s)


def harness(**overrides: object) -> SysidHarness:
    return SysidHarness(**{"law": "tde-ismc-smooth", "rudder_rate_limit_deg_s": 1e4, **overrides})


def test_the_limits_hold_and_the_law_is_given_the_command_sent_with_the_excitation() -> None:
    h = harness(rudder_limit_deg=3.0)
    h.tracking()
    recorder = h.core.law = Recorder(h.core.law)
    h.sysid()
    start = h.k + 1
    last, last_sat = h.reports[-1].rudder_deg, h.reports[-1].saturated
    e = excitation()
    for i in range(DURATION_TICKS):
        h.setpoint(5.0)
        r = h.step(yaw=1.0 + 0.001 * i)
        assert recorder.calls[-1][5:] == (last, last_sat, None)  # tau(t - L): the command actually sent (SETPOINT)
        assert abs(r.rudder_deg) <= 3.0
        last, last_sat = r.rudder_deg, r.saturated
        assert h.core.sysid_start_s == 100.0 + start / 1024
        assert h.core.sysid.value(h.now - h.core.sysid_start_s) == e.value((h.k - start) / 1024)
    assert any(r.saturated for r in h.reports[-DURATION_TICKS:])  # the limit held against the excitation


def test_the_command_sent_is_the_shadow_law_plus_the_excitation_limited() -> None:
    """A shadow law fed what the contract names reproduces every command: law + excitation, then the limits."""
    h = harness(rudder_limit_deg=35.0, rudder_rate_limit_deg_s=50.0)
    h.cmd(ModeReq.TRACK, Law.TDE_ISMC_SMOOTH)
    shadow = h.settings.make_law("tde-ismc-smooth")
    limits = h.core.limits
    last, last_sat = 0.0, False
    e = excitation(amplitude=4.0)
    start = None
    rate_limited = 0
    for i in range(DURATION_TICKS + 40):
        if i == 20:
            h.sysid(amplitude=4.0)
            start = h.k + 1
        h.setpoint(5.0)
        yaw = 1.0 + 0.002 * i
        h.feedback(yaw, 0.1)
        r = h.tick()
        raw = shadow.step(yaw, 0.1, 5.0, 0.0, 0.0, last, last_sat)
        if start is not None and h.k - start < DURATION_TICKS:
            raw += e.value((h.k - start) / 1024)
        expected, sat = limit_rudder(raw, last, limits, h.settings.period_s)
        assert (r.rudder_deg, r.saturated) == (expected, sat), i
        rate_limited += sat
        last, last_sat = expected, sat
    assert rate_limited > 0 and h.core.sysid is None


def test_the_same_request_id_changes_nothing_a_new_one_restarts_none_stops_at_once() -> None:
    h = harness()
    h.tracking()
    h.sysid(request_id=3)
    h.step()
    start = h.core.sysid_start_s
    for _ in range(50):  # the cyclic repeats of request 3
        h.sysid(request_id=3)
        h.step()
    assert h.core.sysid is not None and h.core.sysid_start_s == start
    h.sysid(request_id=4, amplitude=1.0)
    h.step()
    assert h.core.sysid.amplitude_deg == 1.0 and h.core.sysid_start_s == h.now
    h.sysid(request_id=4, signal=SysidSignal.NONE)
    r = h.step()
    assert h.core.sysid is None and r.state is CtrlState.TRACKING
    h.sysid(request_id=4)  # the id last taken: no restart
    h.step()
    assert h.core.sysid is None
    h.sysid(request_id=3)  # another id than the last taken: starts again
    h.step()
    assert h.core.sysid is not None


def test_it_ends_by_itself_exactly_after_its_duration() -> None:
    h = harness()
    h.tracking()
    h.sysid()
    h.step()
    begin = h.k
    while h.core.sysid is not None:
        h.step()
    assert h.k - begin == DURATION_TICKS  # active at elapsed 0 .. duration - 1 tick, ended at elapsed == duration
    for _ in range(30):
        h.sysid()  # the request still stands (cyclic): it ran, so it changes nothing
        h.step()
    assert h.core.sysid is None and any("its duration" in e for e in h.core.sysid_events)


@pytest.mark.parametrize("leave", ["disarm", "arm", "failsafe"])
def test_leaving_tracking_ends_it_in_that_tick_and_it_does_not_come_back(leave: str) -> None:
    h = harness(recovery_frames=1)
    h.tracking()
    h.sysid()
    for _ in range(20):
        h.step()
    assert h.core.sysid is not None
    if leave == "failsafe":
        for _ in range(TIMEOUT_TICKS):
            h.step(feedback=False)
        assert h.core.sysid is not None  # age == timeout: still tracking
        r = h.step(feedback=False)
        assert r.state is CtrlState.FAILSAFE and h.core.sysid is None and r.rudder_deg == 0.0
        r = h.step()
        assert r.state is CtrlState.TRACKING  # recovered
    else:
        h.cmd(ModeReq.DISARM if leave == "disarm" else ModeReq.ARM)
        r = h.step()
        assert r.state is not CtrlState.TRACKING and h.core.sysid is None and r.rudder_deg == 0.0
        h.cmd(ModeReq.TRACK)
        assert h.step().state is CtrlState.TRACKING
    for _ in range(10):
        h.sysid()  # the same request, still on the bus: it ran, so nothing
        h.step()
    assert h.core.sysid is None


def test_an_active_fault_ends_it_at_once() -> None:
    """An E2E error burst is an active fault: the excitation ends in the very tick it becomes active."""
    h = harness(e2e_burst=3)
    h.tracking()
    h.sysid()
    h.step()
    for _ in range(2):
        h.core.on_frame(Rejected(RejectReason.CRC_MISMATCH, dbc.frame_id("YAW_SETPOINT"), "test"), h.t_next)
        h.step()
    assert h.core.sysid is not None
    h.core.on_frame(Rejected(RejectReason.CRC_MISMATCH, dbc.frame_id("YAW_SETPOINT"), "test"), h.t_next)
    r = h.step()
    assert h.core.faults and r.state is CtrlState.FAILSAFE and h.core.sysid is None


def test_outside_tracking_a_request_does_nothing_and_starts_when_repeated_in_tracking() -> None:
    h = harness()
    h.cmd(ModeReq.ARM)
    for _ in range(5):
        h.sysid()
        r = h.step()
        assert r.state is CtrlState.ARMED and r.rudder_deg == 0.0 and h.core.sysid is None
    assert h.core.sysid_request_id is None
    h.cmd(ModeReq.TRACK)
    h.setpoint(5.0)
    h.step()
    assert h.core.sysid is None  # no request in this tick
    h.sysid()
    h.step()
    assert h.core.sysid is not None


def test_the_amplitude_is_capped_at_the_configured_limit() -> None:
    h = harness(sysid_max_amplitude_deg=1.5)
    h.tracking()
    h.sysid(amplitude=10.0)
    h.step()
    assert h.core.sysid == excitation(amplitude=1.5)


@pytest.mark.parametrize(
    ("field", "value"), [("f_end", 600.0), ("amplitude", 0.0), ("duration_s", 0.0), ("f_start", 30.0)]
)
def test_a_request_it_cannot_run_is_refused_and_counted(field: str, value: float) -> None:
    h = harness()
    h.tracking()
    h.sysid(**{field: value})
    r = h.step()
    assert h.core.sysid is None and h.core.sysid_refused == 1 and r.state is CtrlState.TRACKING
    h.sysid(**{field: value})  # its repeats: taken once
    h.step()
    assert h.core.sysid_refused == 1 and "refused" in h.core.sysid_events[-1]


def test_ctrl_status_shows_it_while_it_runs_and_in_the_status_after_a_short_one() -> None:
    h = harness()
    h.tracking(ticks=40)
    assert not any(s.sysid_active for s in statuses(h.reports))
    h.sysid(duration_s=3 / 1024)  # three ticks, between two statuses
    mark = len(h.reports)
    for _ in range(60):
        h.step()
    after = statuses(h.reports[mark:])
    assert [s.sysid_active for s in after][:2] == [True, False]
    h.sysid(request_id=2, duration_s=1.0)
    mark = len(h.reports)
    for _ in range(100):
        h.step()
    assert all(s.sysid_active for s in statuses(h.reports[mark:])) and h.core.status().sysid_active
    h.cmd(ModeReq.DISARM)
    mark = len(h.reports)
    for _ in range(60):
        h.step()
    after = statuses(h.reports[mark:])
    assert all(s.state is CtrlState.DISARMED for s in after)
    assert not any(s.sysid_active for s in after[1:])  # the first may still report the ticks before the DISARM


def test_the_configured_excitation_starts_after_its_seconds_of_tracking_once_per_run() -> None:
    start_ticks = 100
    h = harness(
        sysid_signal="chirp",
        sysid_start_s=start_ticks / 1024,
        sysid_duration_s=64 / 1024,
        sysid_amplitude_deg=2.0,
        sysid_f_start_hz=0.5,
        sysid_f_end_hz=20.0,
    )
    h.cmd(ModeReq.ARM)
    for _ in range(300):  # not outside TRACKING, however long
        h.step()
    assert h.core.sysid is None
    h.cmd(ModeReq.TRACK)
    h.setpoint(5.0)
    h.step()
    entered = h.k
    while h.core.sysid is None:
        h.step()
    assert h.k - entered == start_ticks and h.core.sysid == excitation(duration_s=64 / 1024)
    while h.core.sysid is not None:
        h.step()
    h.cmd(ModeReq.ARM)
    h.step()
    h.cmd(ModeReq.TRACK)
    for _ in range(300):  # once per run
        h.step()
    assert h.core.sysid is None


def test_a_bus_request_runs_over_the_configured_one_which_is_then_dropped() -> None:
    h = harness(sysid_signal="chirp", sysid_start_s=20 / 1024, sysid_duration_s=1.0)
    h.track()
    h.sysid(amplitude=1.0, duration_s=100 / 1024)
    h.step()
    for _ in range(300):
        h.step()
    assert h.core.sysid is None and sum("started" in e for e in h.core.sysid_events) == 1
