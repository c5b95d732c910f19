"""The controller's logic per tick, without a bus or a clock (the functional core of ``duav controller``).

The node (``firmware_py.node``) feeds it decoded frames (``on_frame``) and calls ``tick(now_s)`` at its
deadlines; ``tick`` returns the messages to send. Time is passed in, so tests drive it with any clock.

State machine (``CTRL_STATUS.STATE``)::

    BOOT -> DISARMED                 first tick
    DISARMED -> ARMED                MODE_REQ ARM or TRACK (CTRL_CMD, or --autostart)
    ARMED -> TRACKING                MODE_REQ TRACK and fresh valid feedback (law state reset on entry)
    ARMED | TRACKING -> FAILSAFE     feedback timeout, E2E error burst, bus error burst
    FAILSAFE -> TRACKING | ARMED     no active fault and ``recovery_frames`` consecutive valid feedback
                                     frames (law state reset: no integral or TDE memory carried over)
    any -> DISARMED                  MODE_REQ DISARM

Outside TRACKING every tick commands neutral rudders (0 deg). Setpoint loss (no ``YAW_SETPOINT`` for
``setpoint_timeout_ms``) holds the last measured yaw. A ``CTRL_CMD`` profile other than SETPOINT makes the
controller generate the reference itself (time from entry into TRACKING).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field

from firmware_py import contract
from firmware_py.codec import Accepted, Rejected, RejectReason
from firmware_py.config import ControllerSettings
from firmware_py.laws import Law as LawImpl
from firmware_py.laws import make_law
from firmware_py.messages import (
    CtrlCmd,
    CtrlFault,
    CtrlState,
    CtrlStatus,
    FeedbackStatus,
    Law,
    Message,
    ModeReq,
    Profile,
    RudderCmd,
    YawFeedback,
    YawSetpoint,
)
from firmware_py.references import evaluate, get_reference
from firmware_py.safety import RudderLimits
from firmware_py.signals import RudderCommand, YawMeasurement, YawReference

E2E_REASONS = frozenset({RejectReason.CRC_MISMATCH, RejectReason.STALE_COUNTER, RejectReason.COUNTER_JUMP})
LAW_BY_NAME = {"tde-ismc": Law.TDE_ISMC, "smc": Law.SMC}
NAME_BY_LAW = {v: k for k, v in LAW_BY_NAME.items()}
PROFILE_REFERENCE = {Profile.TRAP_A: "a", Profile.TRAP_B: "b", Profile.SINE_C: "c", Profile.SINE_D: "d"}
NEUTRAL = (0.0, 0.0, 0.0, 0.0)
_FEEDBACK_TIMEOUT, _E2E_ERROR, _BUS_ERROR = (int(f) for f in (CtrlFault.FEEDBACK_TIMEOUT, CtrlFault.E2E_ERROR,
                                                               CtrlFault.BUS_ERROR))
_FAILSAFE_FAULTS = _FEEDBACK_TIMEOUT | _E2E_ERROR | _BUS_ERROR
_SATURATED = int(CtrlFault.SATURATED)


def _sat(signal: str, x: float) -> float:
    """Saturate a CTRL_STATUS value to its DBC range (counters saturate at the sender)."""
    return contract.saturate_signal("CTRL_STATUS", signal, x)


class BurstMonitor:
    """Counts events in a sliding time window; ``burst`` when at least ``threshold`` fall inside it."""

    def __init__(self, threshold: int, window_s: float) -> None:
        self.threshold = threshold
        self.window_s = window_s
        self._times: collections.deque[float] = collections.deque()

    def add(self, now_s: float) -> None:
        self._times.append(now_s)

    def burst(self, now_s: float) -> bool:
        while self._times and now_s - self._times[0] > self.window_s:
            self._times.popleft()
        return len(self._times) >= self.threshold


@dataclass
class TickReport:
    """What one tick did (for the node's log and the tests)."""

    state: CtrlState
    command: RudderCommand | None
    sent: list[Message] = field(default_factory=list)


class ControllerCore:
    """State machine + law + safety + status, driven by decoded frames and an external clock."""

    def __init__(self, settings: ControllerSettings, *, autostart: bool = False, start_s: float = 0.0) -> None:
        self.settings = settings
        self.dt_s = settings.period_s
        self.limits = RudderLimits(settings.rudder_deg, settings.rudder_rate_deg_s, resolution_deg=0.01)
        self.state = CtrlState.BOOT
        self.law_id = LAW_BY_NAME[settings.law]
        self.law: LawImpl = self._make_law()
        self.mode_req = ModeReq.TRACK if autostart else ModeReq.DISARM
        self.profile = Profile.SETPOINT
        self.feedback: YawFeedback | None = None
        self.feedback_s = -math.inf
        self.valid_streak = 0
        self.setpoint: YawSetpoint | None = None
        self.setpoint_s = -math.inf
        self.hold_yaw_deg: float | None = None
        self.tracking_since_s = start_s
        self.e2e = BurstMonitor(settings.e2e_burst, settings.e2e_window_ms / 1000)
        self.bus_errors = BurstMonitor(settings.bus_error_burst, settings.bus_error_window_ms / 1000)
        self.rejections: collections.Counter[RejectReason] = collections.Counter()
        self.lost_frames = 0
        self.bus_error_count = 0
        self.overruns = 0
        self.faults = 0  # active CtrlFault bits
        self._latched = 0  # CtrlFault bits seen since the last CTRL_STATUS
        self._timeout_s = settings.feedback_timeout_ms / 1000
        self.max_lateness_us = 0.0
        self.yaw_error_deg = 0.0
        self.ticks = 0
        self._status_every = max(1, round(settings.status_period_ms / 1000 / self.dt_s))
        self.states_seen: list[CtrlState] = [self.state]

    # -- inputs ---------------------------------------------------------------------------------------
    def _make_law(self) -> LawImpl:
        s = self.settings
        return make_law(NAME_BY_LAW[self.law_id], dt_s=self.dt_s, limits=self.limits, tde_filter_s=s.tde_filter_s,
                        tde_ismc_gains=s.tde_ismc_gains(), smc_gains=s.smc_gains())

    def on_frame(self, result: Accepted | Rejected, now_s: float) -> YawFeedback | None:
        """Take one decoded frame; return the feedback if it is a valid ``YAW_FEEDBACK`` (a step trigger)."""
        if isinstance(result, Rejected):
            self.rejections[result.reason] += 1
            if result.reason in E2E_REASONS:
                self.e2e.add(now_s)
                if result.frame_id == 0x100:
                    self.valid_streak = 0
            return None
        self.lost_frames += result.lost_frames
        msg = result.message
        if isinstance(msg, YawFeedback):
            need = FeedbackStatus.YAW_VALID | FeedbackStatus.YAW_RATE_VALID
            if (msg.status & need) != need:
                self.valid_streak = 0
                return None
            self.feedback, self.feedback_s = msg, now_s
            self.valid_streak += 1
            return msg
        if isinstance(msg, YawSetpoint):
            self.setpoint, self.setpoint_s = msg, now_s
        elif isinstance(msg, CtrlCmd):
            self.mode_req, self.profile = msg.mode_req, msg.profile
            if msg.law != self.law_id:
                self.law_id = msg.law
                self.law = self._make_law()
        return None

    def on_bus_error(self, now_s: float) -> None:
        """A send error (ENOBUFS, buffer full), a received error frame or bus-off."""
        self.bus_error_count += 1
        self.bus_errors.add(now_s)

    def on_overrun(self, missed_ticks: int) -> None:
        self.overruns += missed_ticks
        self._latched |= int(CtrlFault.OVERRUN)

    def on_lateness(self, lateness_s: float) -> None:
        self.max_lateness_us = max(self.max_lateness_us, lateness_s * 1e6)

    # -- the tick ---------------------------------------------------------------------------------------
    def _active_faults(self, now_s: float) -> int:
        """Active fault bits (a plain int on the hot path; ``CtrlFault`` values)."""
        f = 0
        if now_s - self.feedback_s > self._timeout_s:
            f |= _FEEDBACK_TIMEOUT
        if self.e2e.burst(now_s):
            f |= _E2E_ERROR
        if self.bus_errors.burst(now_s):
            f |= _BUS_ERROR
        return f

    def _enter(self, state: CtrlState, now_s: float) -> None:
        if state == CtrlState.FAILSAFE:
            self.valid_streak = 0  # recovery counts frames received after the fault
        if state == CtrlState.TRACKING:
            self.law.reset()
            self.tracking_since_s = now_s
        self.state = state
        if self.states_seen[-1] != state:
            self.states_seen.append(state)

    def _transition(self, now_s: float) -> None:
        faults = self.faults & _FAILSAFE_FAULTS
        s = self.state
        if s == CtrlState.BOOT:
            self._enter(CtrlState.DISARMED, now_s)
            s = self.state
        if self.mode_req == ModeReq.DISARM:
            if s != CtrlState.DISARMED:
                self._enter(CtrlState.DISARMED, now_s)
            return
        if s in (CtrlState.ARMED, CtrlState.TRACKING) and faults:
            self._enter(CtrlState.FAILSAFE, now_s)
        elif s == CtrlState.DISARMED:
            self._enter(CtrlState.ARMED, now_s)
            if self.mode_req == ModeReq.TRACK and not faults:
                self._enter(CtrlState.TRACKING, now_s)
        elif s == CtrlState.ARMED and self.mode_req == ModeReq.TRACK and not faults:
            self._enter(CtrlState.TRACKING, now_s)
        elif s == CtrlState.TRACKING and self.mode_req == ModeReq.ARM:
            self._enter(CtrlState.ARMED, now_s)
        elif s == CtrlState.FAILSAFE and not faults and self.valid_streak >= self.settings.recovery_frames:
            self._enter(CtrlState.TRACKING if self.mode_req == ModeReq.TRACK else CtrlState.ARMED, now_s)

    def _reference(self, now_s: float) -> YawReference:
        if self.profile in PROFILE_REFERENCE:
            return evaluate(get_reference(PROFILE_REFERENCE[self.profile]), now_s - self.tracking_since_s)
        sp = self.setpoint
        if sp is not None and now_s - self.setpoint_s <= self.settings.setpoint_timeout_ms / 1000:
            self.hold_yaw_deg = None
            return YawReference(sp.yaw_ref_deg, sp.yaw_rate_ref_deg_s, sp.yaw_acc_ref_deg_s2)
        if self.hold_yaw_deg is None:  # setpoint lost: hold the last commanded yaw (else the measured one)
            self.hold_yaw_deg = sp.yaw_ref_deg if sp is not None else self.feedback.yaw_deg  # type: ignore[union-attr]
        return YawReference(self.hold_yaw_deg, 0.0, 0.0)

    def tick(self, now_s: float) -> TickReport:
        """One control step at time ``now_s`` [s]; returns the messages to send, in order."""
        self.faults = self._active_faults(now_s)
        self._transition(now_s)
        command = None
        rudder = NEUTRAL
        if self.state == CtrlState.TRACKING and self.feedback is not None:
            fb = self.feedback
            ref = self._reference(now_s)
            command = self.law.step(YawMeasurement(fb.yaw_deg, fb.yaw_rate_deg_s), ref)
            rudder = tuple(command.rudder_deg.tolist())  # type: ignore[assignment]
            self.yaw_error_deg = float(ref.yaw_deg) - fb.yaw_deg
            if command.saturated.any():
                self._latched |= _SATURATED
        self._latched |= self.faults
        sent: list[Message] = [RudderCmd(rudder)]  # type: ignore[arg-type]
        self.ticks += 1
        if self.ticks % self._status_every == 0:
            sent.append(self.status())
            self._latched = 0
            self.max_lateness_us = 0.0
        return TickReport(self.state, command, sent)

    def status(self) -> CtrlStatus:
        return CtrlStatus(
            state=self.state,
            faults=CtrlFault(self._latched | self.faults),
            law=self.law_id,
            overruns=int(_sat("OVERRUNS", self.overruns)),
            max_lateness_us=int(_sat("MAX_LATENESS_US", self.max_lateness_us)),
            rejected_frames=int(_sat("REJECTED_FRAMES", sum(self.rejections.values()))),
            yaw_error_deg=_sat("YAW_ERROR", self.yaw_error_deg),
        )

    def neutral(self) -> RudderCmd:
        return RudderCmd(NEUTRAL)
