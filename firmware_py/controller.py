"""The controller's logic per tick, without a bus or a clock (the functional core of ``duav controller``).

The node (``firmware_py.node``) feeds it decoded frames (``on_frame``) and calls ``tick(now_s)`` at its
deadlines; ``tick`` returns the messages to send. Time is passed in, so tests drive it with any clock.

Frames: the controller consumes the messages the DBC names it a receiver of and judges only those (an E2E
failure on a frame it does not consume is none of its business); a frame carrying an identifier only the
controller sends came from another node: an id conflict, counted and reported (``ID_CONFLICT``), not a
reason to drop the rudders.

State machine (``CTRL_STATUS.STATE``)::

    BOOT -> DISARMED                 first tick
    DISARMED -> ARMED                MODE_REQ ARM or TRACK (CTRL_CMD, or --autostart)
    ARMED -> TRACKING                MODE_REQ TRACK and fresh valid feedback (law state reset on entry)
    ARMED | TRACKING -> FAILSAFE     feedback timeout, E2E error burst, bus error burst
    FAILSAFE -> TRACKING | ARMED     no active fault and ``recovery_frames`` consecutive valid feedback
                                     frames (law state reset: no integral or TDE memory carried over)
    any -> DISARMED                  MODE_REQ DISARM

Outside TRACKING every tick commands neutral rudders (0 deg), at once. In TRACKING every command is limited
against the last one sent (``firmware_py.control.limits``), so the rate limit holds across a law switch, a
recovery and ARM -> TRACK. The four rudders are commanded alike (the law's four channels have the same
parameters), so one channel's command is sent on all four. Setpoint loss (no ``YAW_SETPOINT`` for
``setpoint_timeout_ms``) holds the last commanded yaw. A ``CTRL_CMD`` reference other than SETPOINT makes the
controller generate the reference itself (time from entry into TRACKING).

Plans (tde-preview): the core computes none. Selecting a generated reference (a CTRL_CMD, or entering TRACKING)
asks the law what it needs planned (a ``PlanRequest``, pure data); plans made before READY=1 (the configured
``plan_references``, handed in by ``on_plan(..., ready=True)``) are followed at once. Any other request goes to
``plan_requests`` for the shell's planner, which makes it off the task and hands it back as an input event
(``on_plan``); it takes effect at the first tick whose reference time is at least ``plan_latency_s`` after the
request (0 if the request came before TRACKING), and not before it has arrived: a deterministic tick whenever the
planner keeps to the latency (the lockstep shell waits for it then, ``plan_due``), else the first tick after it is
ready. Until then the law tracks with the smooth law's loops; the switch is rate limited as every command.

System identification (``SYSID_CMD``, contract 1.2): while TRACKING, a known excitation
(``firmware_py.control.excitation``) is added to the law's raw command *before* the limits, so the deflection,
slew and wire limits hold as on every command, and the law is handed the command actually sent (its TDE and
anti-windup see the excitation as what it is: part of the rudder command). A ``SYSID_CMD`` with a request id other
than the one last taken and a signal other than NONE starts one (a new one replaces a running one); the same id
again changes nothing (the frame is cyclic); NONE stops it. It starts only in TRACKING without an active fault;
an active fault, leaving TRACKING (DISARM, ARM, FAILSAFE) or its duration ends it in that tick. Its amplitude is
capped at ``sysid_max_amplitude_deg``; a request the controller cannot run (a frequency above half the rate, a zero
amplitude or duration, start above end) is refused and counted (``sysid_refused``). The ``[sysid]`` keys may name
an excitation the controller starts itself, once per run, after ``sysid_start_s`` of TRACKING.
``CTRL_STATUS.SYSID_ACTIVE`` is set while one runs (and by a status that follows a tick with one).

Parameters (DroneCAN ``param.GetSet`` / ``ExecuteOpcode``, ``firmware_py.params``): a ``ServiceRequest`` is an input
frame like any other, so it is served between ticks, with the state the core is in at that moment: a changed running
configuration is applied at once (``apply_settings``: a gain into the running law, an IDLE parameter by rebuilding
the law and the limits, which ``Parameters`` allows only outside TRACKING and FAILSAFE) and the next tick is the
first to use it; the response goes out with that tick's messages. SAVE and ERASE are file work for the shell
(``state_actions``; it answers through ``on_state_done``).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field

from firmware_py.config import CHANGE_IDLE, KEYS, ControllerSettings
from firmware_py.control.excitation import Excitation
from firmware_py.control.laws import ControlLaw, PlanRequest
from firmware_py.control.limits import limit_rudder
from firmware_py.control.references import ReferenceSpec, YawReference, evaluate, get_reference
from firmware_py.params import Parameters, StateAction
from firmware_py.wire import dbc
from firmware_py.wire.codec import Accepted, Rejected, RejectReason
from firmware_py.wire.messages import (
    CtrlCmd,
    CtrlFault,
    CtrlState,
    CtrlStatus,
    FeedbackStatus,
    Message,
    ModeReq,
    Reference,
    RudderCmd,
    SysidCmd,
    SysidSignal,
    YawFeedback,
    YawSetpoint,
    law_by_name,
    law_name,
)
from firmware_py.wire.services import EXECUTE_OPCODE, GET_SET, ServiceRequest, ServiceResponse

E2E_REASONS = frozenset({RejectReason.CRC_MISMATCH, RejectReason.STALE_COUNTER, RejectReason.COUNTER_JUMP})
NEUTRAL = (0.0, 0.0, 0.0, 0.0)
_LAST_STANDARD_ID = 0x7FF  # the DBC's frames are 11-bit; a DroneCAN frame's identifier is 29-bit
FEEDBACK_VALID = FeedbackStatus.YAW_VALID | FeedbackStatus.YAW_RATE_VALID
# fault and status bits as plain ints: IntFlag operations cost about 1 us each on the hot path
_FEEDBACK_VALID = int(FEEDBACK_VALID)
_FEEDBACK_TIMEOUT, _E2E_ERROR, _BUS_ERROR, _SATURATED, _OVERRUN, _ID_CONFLICT = (
    int(f)
    for f in (
        CtrlFault.FEEDBACK_TIMEOUT,
        CtrlFault.E2E_ERROR,
        CtrlFault.BUS_ERROR,
        CtrlFault.SATURATED,
        CtrlFault.OVERRUN,
        CtrlFault.ID_CONFLICT,
    )
)
NODE = "CONTROLLER"  # this node's name in the DBC
STATES_KEPT = 64  # the summary keeps the last this many states: memory stays flat however often the state changes
_FAILSAFE_FAULTS = _FEEDBACK_TIMEOUT | _E2E_ERROR | _BUS_ERROR
#: the faults that are reasons for FAILSAFE (the node logs each as it is raised)
FAILSAFE_FAULTS = _FAILSAFE_FAULTS
# what the TRACKING path compares every tick, as module constants: an enum member looked up on its class costs about
# 0.13 us in CPython 3.11 (the metaclass), a global a few nanoseconds
_TRACKING, _TRACK, _SETPOINT = CtrlState.TRACKING, ModeReq.TRACK, Reference.SETPOINT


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
    """What one tick did (for the node's log and the tests): the state, the rudder command sent [deg] and
    whether a limit changed it, and the messages to send, in order."""

    state: CtrlState
    rudder_deg: float
    saturated: bool
    sent: list[Message] = field(default_factory=list)


class ControllerCore:
    """State machine + law + limits + status, driven by decoded frames and an external clock."""

    def __init__(
        self,
        settings: ControllerSettings,
        *,
        autostart: bool = False,
        start_s: float = 0.0,
        base: ControllerSettings | None = None,
    ) -> None:
        self.settings = settings
        self.dt_s = settings.period_s
        self._resolution_deg = dbc.scale("RUDDER_CMD", "RUDDER_1")
        self.limits = settings.rudder_limits(resolution_deg=self._resolution_deg)
        # the bus parameters; ``base``: the configuration without the state file (what SAVE compares against)
        self.params = Parameters(settings, base)
        self.replies: list[ServiceResponse] = []  # service responses, sent with the next tick's messages
        self.state_actions: list[tuple[StateAction, ServiceRequest]] = []  # SAVE / ERASE for the shell
        self.state = CtrlState.BOOT
        self.law_id = law_by_name(settings.law)
        self.law: ControlLaw = settings.make_law(settings.law)
        self.last_sent_deg = 0.0  # the rudder command last sent, all four alike (tau(t - L) of the law)
        self.last_saturated = False  # whether the limits changed that command (the anti-windup of the smooth laws)
        self.mode_req = ModeReq.TRACK if autostart else ModeReq.DISARM
        self.reference = Reference.SETPOINT
        self.feedback: YawFeedback | None = None
        self.feedback_s = -math.inf
        self.valid_streak = 0
        self.setpoint: YawSetpoint | None = None
        self.setpoint_s = -math.inf  # pragma: no mutate: read only once a YAW_SETPOINT has set it
        self.hold_yaw_deg: float | None = None
        self.tracking_since_s = start_s
        self.e2e = BurstMonitor(settings.e2e_burst, settings.e2e_window_ms / 1000)
        self.bus_errors = BurstMonitor(settings.bus_error_burst, settings.bus_error_window_ms / 1000)
        self.rejections: collections.Counter[RejectReason] = collections.Counter()
        self.lost_frames = 0
        self.bus_error_count = 0
        self.overruns = 0
        self.faults = 0  # active CtrlFault bits
        self._latched = 0  # CtrlFault bits seen since the last CTRL_STATUS that was sent
        self._timeout_s = settings.feedback_timeout_ms / 1000
        self._feedback_id = dbc.frame_id("YAW_FEEDBACK")
        self.own_ids = frozenset(dbc.frame_id(m) for m in dbc.sent_by(NODE))  # only this node sends these
        self.id_conflicts = 0
        self.max_lateness_us = 0.0
        self.yaw_error_deg = 0.0
        self.ticks = 0
        self._status_every = max(1, round(settings.status_period_ms / 1000 / self.dt_s))
        self._status_ranges = {
            s: dbc.signal_range("CTRL_STATUS", s)
            for s in ("OVERRUNS", "MAX_LATENESS_US", "REJECTED_FRAMES", "YAW_ERROR")
        }
        self._setpoint_timeout_s = settings.setpoint_timeout_ms / 1000
        self.states_seen: collections.deque[CtrlState] = collections.deque([self.state], maxlen=STATES_KEPT)
        self.transitions: list[tuple[CtrlState, CtrlState]] = []  # since the node last took them (for its log)
        self.transition_count = 0
        # system identification: the running excitation, its start, the newest SYSID_CMD (taken by the next tick)
        self.sysid: Excitation | None = None
        self.sysid_start_s = 0.0
        self.sysid_request: SysidCmd | None = None
        self.sysid_request_id: int | None = None  # the request id last taken (a repeat of it changes nothing)
        self.sysid_refused = 0
        self.sysid_events: list[str] = []  # what started and ended an excitation, since the node last took them
        self._sysid_own = settings.sysid_excitation()  # the configured one, started once after sysid_start_s
        self._sysid_latched = False  # an excitation ran since the last CTRL_STATUS
        self._sysid_pending = self._sysid_own is not None  # the tick looks at sysid only when something is due
        # plans (tde-preview): the ones the law may follow at once, the ones handed in but not yet due, the request
        # the law waits for and the reference time it is due at, and the requests for the shell's planner
        self.plans: dict[PlanRequest, object] = {}
        self._received: dict[PlanRequest, object] = {}
        self.plan_wanted: PlanRequest | None = None
        self.plan_due_s = 0.0
        self.plan_requests: list[PlanRequest] = []  # since the shell last took them
        self._asked: set[PlanRequest] = set()
        self._plan_latency_s = settings.plan_latency_s

    # -- inputs ---------------------------------------------------------------------------------------------
    def on_frame(self, result: Accepted | Rejected, now_s: float) -> YawFeedback | None:
        """Take one decoded frame; return the feedback if it is a valid ``YAW_FEEDBACK`` (a step trigger)."""
        if result.frame_id in self.own_ids:  # someone else sends with our identifier: report it, judge nothing
            self.on_id_conflict(now_s)
            return None
        if isinstance(result, Rejected):
            self.rejections[result.reason] += 1
            if result.reason in E2E_REASONS:
                self.e2e.add(now_s)
                # a refused 29-bit frame is an ahrs.Solution: the one DroneCAN transfer the controller judges
                if result.frame_id == self._feedback_id or result.frame_id > _LAST_STANDARD_ID:
                    self.valid_streak = 0
            return None
        self.lost_frames += result.lost_frames
        msg = result.message
        if isinstance(msg, YawFeedback):
            if int(msg.status) & _FEEDBACK_VALID != _FEEDBACK_VALID:
                self.valid_streak = 0
                return None
            self.feedback, self.feedback_s = msg, now_s
            self.valid_streak += 1
            return msg
        if isinstance(msg, YawSetpoint):
            self.setpoint, self.setpoint_s = msg, now_s
        elif isinstance(msg, SysidCmd):
            self.sysid_request = msg
            self._sysid_pending = True
        elif isinstance(msg, CtrlCmd):
            fresh = msg.law != self.law_id or msg.reference is not self.reference
            self.mode_req, self.reference = msg.mode_req, msg.reference
            if msg.law != self.law_id:  # a fresh law; its first command is rate limited against the last sent
                self.law_id = msg.law
                self.law = self.settings.make_law(law_name(msg.law))
            if fresh:  # a law that plans ahead asks for its plan now (made off the task, see the module docstring)
                self._select(now_s)
        elif isinstance(msg, ServiceRequest):
            self._serve(msg, now_s)
        return None

    # -- parameters -----------------------------------------------------------------------------------------
    def _serve(self, req: ServiceRequest, now_s: float) -> None:
        """A GetSet or ExecuteOpcode request, between ticks (see the module docstring)."""
        if req.service == GET_SET:
            answer, running = self.params.get_set(req.request, self.state)
            if running is not None:
                self.apply_settings(running, now_s)
            self.replies.append(ServiceResponse(GET_SET, answer, req.client))
        elif req.service == EXECUTE_OPCODE:
            action = self.params.execute_opcode(req.request.get("opcode"))
            if action is None:
                self.replies.append(ServiceResponse(EXECUTE_OPCODE, {"argument": 0, "ok": False}, req.client))
            else:
                self.state_actions.append((action, req))

    def on_state_done(self, action: StateAction, req: ServiceRequest, error: str | None) -> None:
        """The shell did (``error`` None) or could not do ``action``: the ExecuteOpcode response."""
        saved = ", ".join(f"{k} = {v!r}" for k, v in self.params.saved().items()) or "none"
        what = f"{action.kind.upper()} ({'parameters saved: ' + saved if action.kind == 'save' else 'state file'})"
        self.params.events.append(f"ExecuteOpcode {what}: " + ("done" if error is None else f"failed: {error}"))
        self.replies.append(ServiceResponse(EXECUTE_OPCODE, {"argument": 0, "ok": error is None}, req.client))

    def apply_settings(self, new: ControllerSettings, now_s: float) -> None:
        """Run with ``new`` from the next tick: the running law's gains take the new ones (its state is kept: the
        command moves from the last one sent, slew limited); a changed IDLE parameter rebuilds the law and the
        limits (``Parameters`` allows that only outside TRACKING and FAILSAFE, where the rudders are neutral and
        the law is reset on entering TRACKING anyway)."""
        old, self.settings = self.settings, new
        changed = [n for n in KEYS if getattr(old, n) != getattr(new, n)]
        name = law_name(self.law_id)
        if any(KEYS[n].bus == CHANGE_IDLE for n in changed):
            self.limits = new.rudder_limits(resolution_deg=self._resolution_deg)
            self.law = new.make_law(name)
        elif (gains := new.gains(name)) is not None:
            self.law.gains = gains  # type: ignore[union-attr]

    def on_plan(self, request: PlanRequest, plans: object, *, ready: bool = False) -> None:
        """Finished plans of ``request`` (from the shell's planner): ``ready`` when made before READY=1 (followed at
        once when selected), else taken up at the tick the request is due (``plan_due_s``) or the first after."""
        if ready:
            self.plans[request] = plans
        else:
            self._received[request] = plans

    def plan_due(self, now_s: float) -> PlanRequest | None:
        """The request a tick at ``now_s`` would take up but that has not arrived (the lockstep shell waits for it)."""
        w = self.plan_wanted
        if w is None or w in self._received or self.state is not _TRACKING:
            return None
        return w if now_s - self.tracking_since_s >= self.plan_due_s - 0.5 * self.dt_s else None

    def _select(self, now_s: float) -> None:
        """The law follows the reference selected now: its plans if they are here, else the smooth law's loops
        while the request is made (due ``plan_latency_s`` of reference time from now)."""
        spec = self._generated()
        request = self.law.plan_request(spec) if self.law.uses_preview else None
        plans = self.plans.get(request) if request is not None else None
        self.law.preview(spec, plans)
        self.plan_wanted = request if request is not None and plans is None else None
        if self.plan_wanted is not None:
            since = now_s - self.tracking_since_s if self.state is _TRACKING else 0.0
            self.plan_due_s = since + self._plan_latency_s
            if request not in self._asked and request not in self._received:
                self._asked.add(request)
                self.plan_requests.append(request)

    def _take_plan(self, t_ref: float) -> None:
        """Tick boundary: the plan waited for, if it is due and here, replaces the smooth loops from this tick."""
        w = self.plan_wanted
        if t_ref >= self.plan_due_s - 0.5 * self.dt_s and w in self._received:
            self.plans[w] = plans = self._received.pop(w)  # type: ignore[index]
            self.law.preview(w.spec, plans)  # type: ignore[union-attr]
            self.plan_wanted = None

    def _generated(self) -> ReferenceSpec | None:
        """The reference the controller generates (CTRL_CMD REFERENCE A-D), or None for SETPOINT."""
        return None if self.reference is Reference.SETPOINT else get_reference(self.reference.name.lower())

    def on_id_conflict(self, now_s: float) -> None:
        """A frame with one of this node's own identifiers came from another node."""
        self.id_conflicts += 1
        self._latched |= _ID_CONFLICT

    def on_bus_error(self, now_s: float) -> None:
        """A send error (ENOBUFS, buffer full), a received error frame or bus-off: reported by the next
        ``CTRL_STATUS`` (``BUS_ERROR``); a burst of them is a reason for FAILSAFE."""
        self.bus_error_count += 1
        self.bus_errors.add(now_s)
        self._latched |= _BUS_ERROR

    def on_send_failed(self, msg: Message, now_s: float) -> None:
        """``msg`` from this tick could not be sent: a bus error; a lost ``CTRL_STATUS`` hands what it carried
        (its fault bits, its lateness) to the next one, so a fault that kept the status off the bus is reported
        by the first status that gets through."""
        self.on_bus_error(now_s)
        if isinstance(msg, CtrlStatus):
            self._latched |= int(msg.faults)
            self.max_lateness_us = max(self.max_lateness_us, float(msg.max_lateness_us))

    def on_overrun(self, missed_ticks: int) -> None:
        self.overruns += missed_ticks
        self._latched |= _OVERRUN

    def on_lateness(self, lateness_s: float) -> None:
        self.max_lateness_us = max(self.max_lateness_us, lateness_s * 1e6)

    # -- the tick -----------------------------------------------------------------------------------------
    def _active_faults(self, now_s: float) -> int:
        """Active fault bits (``CtrlFault`` values as a plain int)."""
        f = 0
        if now_s - self.feedback_s > self._timeout_s:
            f |= _FEEDBACK_TIMEOUT  # pragma: no mutate: f is still 0 here, so |= and = agree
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
            self._select(now_s)  # the reference's time starts here (a plan waited for is due from here)
        if state != self.state:
            self.transitions.append((self.state, state))
            self.transition_count += 1
        self.state = state
        if self.states_seen[-1] != state:
            self.states_seen.append(state)

    def _transition(self, now_s: float) -> None:
        # states and modes are enum singletons: ``is`` compares them at the cost of a pointer
        faults = self.faults & _FAILSAFE_FAULTS
        s, mode = self.state, self.mode_req
        if s is _TRACKING and mode is _TRACK and not faults:  # tracking goes on: no transition
            return
        if s is CtrlState.BOOT:
            self._enter(CtrlState.DISARMED, now_s)
            s = self.state
        if mode is ModeReq.DISARM:
            if s is not CtrlState.DISARMED:
                self._enter(CtrlState.DISARMED, now_s)
            return
        if (s is CtrlState.ARMED or s is CtrlState.TRACKING) and faults:
            self._enter(CtrlState.FAILSAFE, now_s)
        elif s is CtrlState.DISARMED:
            self._enter(CtrlState.ARMED, now_s)
            if mode is ModeReq.TRACK and not faults:
                self._enter(CtrlState.TRACKING, now_s)
        elif s is CtrlState.ARMED and mode is ModeReq.TRACK and not faults:
            self._enter(CtrlState.TRACKING, now_s)
        elif s is CtrlState.TRACKING and mode is ModeReq.ARM:
            self._enter(CtrlState.ARMED, now_s)
        elif s is CtrlState.FAILSAFE and not faults and self.valid_streak >= self.settings.recovery_frames:
            self._enter(CtrlState.TRACKING if mode is ModeReq.TRACK else CtrlState.ARMED, now_s)

    def _reference(self, now_s: float) -> YawReference:
        """(psi_d [deg], psi_d' [deg/s], psi_d'' [deg/s²]) for this tick."""
        if self.reference is not _SETPOINT:
            spec = get_reference(self.reference.name.lower())
            return tuple(float(x) for x in evaluate(spec, now_s - self.tracking_since_s))  # type: ignore[return-value]
        sp = self.setpoint
        if sp is not None and now_s - self.setpoint_s <= self._setpoint_timeout_s:
            self.hold_yaw_deg = None
            return sp.yaw_ref_deg, sp.yaw_rate_ref_deg_s, sp.yaw_acc_ref_deg_s2
        if self.hold_yaw_deg is None:  # setpoint lost: hold the last commanded yaw (else the measured one)
            self.hold_yaw_deg = sp.yaw_ref_deg if sp is not None else self.feedback.yaw_deg  # type: ignore[union-attr]
        return self.hold_yaw_deg, 0.0, 0.0

    # -- system identification -------------------------------------------------------------------------------
    def _sysid_begin(self, excitation: Excitation, now_s: float, why: str) -> None:
        self.sysid, self.sysid_start_s = excitation, now_s
        self.sysid_events.append(
            f"sysid {excitation.signal} started ({why}): {excitation.amplitude_deg:g} deg, "
            f"{excitation.f_start_hz:g}..{excitation.f_end_hz:g} Hz, {excitation.duration_s:g} s"
        )

    def _sysid_end(self, why: str) -> None:
        if self.sysid is not None:
            self.sysid_events.append(f"sysid {self.sysid.signal} ended: {why}")
        self.sysid = None

    def _sysid_take(self, req: SysidCmd, tracking: bool, now_s: float) -> None:
        """A ``SYSID_CMD`` frame, in a tick (see the module docstring for the rules)."""
        if req.signal is SysidSignal.NONE:
            self._sysid_end("SYSID_CMD NONE")
            return
        if not tracking or req.request_id == self.sysid_request_id:
            return
        self.sysid_request_id = req.request_id
        try:
            if req.f_end_hz > 0.5 / self.dt_s:
                raise ValueError(f"f_end {req.f_end_hz:g} Hz above half the rate")
            excitation = Excitation(
                req.signal.name.lower(),
                min(req.amplitude_deg, self.settings.sysid_max_amplitude_deg),
                req.f_start_hz,
                req.f_end_hz,
                req.duration_s,
            )
        except ValueError as exc:
            self.sysid_refused += 1
            self.sysid_events.append(f"sysid request {req.request_id} refused: {exc}")
            return
        self._sysid_end(f"replaced by request {req.request_id}")
        self._sysid_begin(excitation, now_s, f"SYSID_CMD request {req.request_id}")

    def _sysid_update(self, now_s: float) -> None:
        """Start, stop or end the excitation of this tick (after the state machine, before the law)."""
        tracking = self.state is CtrlState.TRACKING and not self.faults
        if self.sysid is not None:
            if not tracking:
                self._sysid_end(f"state {self.state.name}" + (" with an active fault" if self.faults else ""))
            elif now_s - self.sysid_start_s >= self.sysid.duration_s:
                self._sysid_end("its duration")
        req, self.sysid_request = self.sysid_request, None
        if req is not None:
            self._sysid_take(req, tracking, now_s)
        own = self._sysid_own
        if own is not None and tracking and now_s - self.tracking_since_s >= self.settings.sysid_start_s:
            self._sysid_own = None  # once per run
            if self.sysid is None:
                self._sysid_begin(own, now_s, f"[sysid] after {self.settings.sysid_start_s:g} s of TRACKING")
        self._sysid_pending = self.sysid is not None or self._sysid_own is not None

    def tick(self, now_s: float) -> TickReport:
        """One control step at time ``now_s`` [s]; returns the messages to send, in order."""
        self.faults = self._active_faults(now_s)
        self._transition(now_s)
        if self._sysid_pending:
            self._sysid_update(now_s)
        rudder, saturated = 0.0, False
        if self.state is _TRACKING:  # (entered only with fresh valid feedback: ``feedback`` is set)
            fb: YawFeedback = self.feedback  # type: ignore[assignment]
            yaw_ref, yaw_rate_ref, yaw_acc_ref = self._reference(now_s)
            t_ref = None if self.reference is _SETPOINT else now_s - self.tracking_since_s
            if self.plan_wanted is not None:
                self._take_plan(t_ref)  # type: ignore[arg-type]
            raw = self.law.step(
                fb.yaw_deg,
                fb.yaw_rate_deg_s,
                yaw_ref,
                yaw_rate_ref,
                yaw_acc_ref,
                self.last_sent_deg,
                self.last_saturated,
                t_ref,
            )
            if self.sysid is not None:  # the excitation, before the limits: they hold as on every command
                raw += self.sysid.value(now_s - self.sysid_start_s)
                self._sysid_latched = True
            rudder, saturated = limit_rudder(raw, self.last_sent_deg, self.limits, self.dt_s)
            self.yaw_error_deg = yaw_ref - fb.yaw_deg
            if saturated:
                self._latched |= _SATURATED
        self.last_sent_deg, self.last_saturated = rudder, saturated
        self._latched |= self.faults
        sent: list[Message] = [RudderCmd((rudder, rudder, rudder, rudder))]
        self.ticks += 1
        if self.ticks % self._status_every == 0:
            sent.append(self.status())
            self._latched = 0
            self._sysid_latched = False
            self.max_lateness_us = 0.0
        if self.replies:  # service responses after the rudders
            sent += self.replies  # type: ignore[arg-type]
            self.replies = []
        return TickReport(self.state, rudder, saturated, sent)

    def status(self) -> CtrlStatus:
        """``CTRL_STATUS`` now; its counters saturate at their DBC maximum (the sender's job)."""

        def saturate(signal: str, x: float) -> float:
            lo, hi = self._status_ranges[signal]
            return min(max(x, lo), hi)

        return CtrlStatus(
            state=self.state,
            faults=CtrlFault(self._latched | self.faults),
            law=self.law_id,
            sysid_active=self.sysid is not None or self._sysid_latched,
            overruns=int(saturate("OVERRUNS", self.overruns)),
            max_lateness_us=int(saturate("MAX_LATENESS_US", self.max_lateness_us)),
            rejected_frames=int(saturate("REJECTED_FRAMES", sum(self.rejections.values()))),
            yaw_error_deg=saturate("YAW_ERROR", self.yaw_error_deg),
        )

    def neutral(self) -> RudderCmd:
        return RudderCmd(NEUTRAL)
