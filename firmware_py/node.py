"""``duav controller``: the fixed-rate firmware task on a python-can bus (the imperative shell).

One process, one bus, one task. Per tick: drain received frames without blocking (each through the E2E
decoder into ``ControllerCore``), run ``ControllerCore.tick``, send its frames. Send errors and error frames
are counted (``BUS_ERROR``) and never escape; the task keeps its rate. SIGINT, SIGTERM and SIGHUP stop the
loop; then a neutral ``RUDDER_CMD`` and a final ``CTRL_STATUS`` are sent, the bus is closed and a summary
logged.

Timing ``timer``: the task's own deadlines (``DeadlineScheduler``), on the wall clock. Timing ``feedback``:
each valid ``YAW_FEEDBACK`` triggers exactly one step (the lockstep partner of the plant node) and the
controller's clock is the simulation's: each valid feedback is one period, so every timeout counts periods
(the plant is the time master, as in PX4 lockstep) however slowly the plant computes. A separate wall-clock
stall timeout (``stall_timeout_s``) catches a dead plant: with no valid feedback for that long the task keeps
time itself, one period per tick of its own, so the feedback timeout then trips FAILSAFE and neutral frames
keep coming (a dead plant is detected after ``stall_timeout_s`` plus ``feedback_timeout_ms``).

Parameters on the bus: the core decides (``firmware_py.params``); this shell writes or removes the state file
(``state_dir``/parameters.json, ``write_state``) when the core asks (an ExecuteOpcode SAVE / ERASE), in a writer
thread of its own so that the file's fsync never delays a tick, and logs every parameter change and refusal.
"""

from __future__ import annotations

import gc
import logging
import os
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import can
from hdrh.histogram import HdrHistogram

from firmware_py.config import ControllerSettings
from firmware_py.control.laws import PlanRequest, make_plans
from firmware_py.controller import FAILSAFE_FAULTS, ControllerCore, TickReport
from firmware_py.endpoint import BusEndpoint, Throttled, dronecan_link, install_stop_handlers
from firmware_py.params import STATE_FILE, StateAction
from firmware_py.planning import PlanService
from firmware_py.realtime import quiet_collector
from firmware_py.scheduler import DeadlineScheduler
from firmware_py.sdnotify import Notifier
from firmware_py.wire.messages import CtrlFault, law_name

log = logging.getLogger("duav.controller")
CAN_ERR_BUSOFF = 0x040  # error class bit of a SocketCAN error frame (linux/can/error.h)
COLLECT_SLACK_S = 300e-6  # a young-generation collection takes tens of microseconds: only with this much to spare


def _histogram_us() -> HdrHistogram:
    """Microseconds from 1 us to 1000 s at 2 significant digits: a fixed 20 KiB however long the run."""
    return HdrHistogram(1, 1_000_000_000, 2)


class Tally:
    """What the loop records into a histogram every tick: whole microseconds below ``FLAT_US`` are counted one list
    slot each (an increment, where ``HdrHistogram.record_value`` costs four Python calls), larger ones recorded at
    once; ``fold`` moves the counts into the histogram (a fixed 32 KiB however long the run)."""

    FLAT_US = 4096

    def __init__(self, histogram: HdrHistogram) -> None:
        self.histogram = histogram
        self.counts = [0] * self.FLAT_US

    def record(self, us: int) -> None:
        if 0 <= us < self.FLAT_US:
            self.counts[us] += 1
        else:
            self.histogram.record_value(us)

    def fold(self) -> HdrHistogram:
        """The histogram with every count recorded so far (the counts start again from zero)."""
        for us, n in enumerate(self.counts):
            if n:
                self.histogram.record_value(us, n)
        self.counts = [0] * self.FLAT_US
        return self.histogram


@dataclass
class Summary:
    """A run's figures. Lateness and tick time are streaming histograms (the loop tallies into them, ``Tally``), and
    only the last states are kept, so memory stays flat however long the run. Tick time is wall time from the tick's
    start to its last frame sent (``time.perf_counter``): what the next deadline sees, preemption included; a
    thread-CPU clock would cost a system call per reading."""

    ticks: int = 0
    overruns: int = 0
    lateness_us: HdrHistogram = field(default_factory=_histogram_us)
    tick_us: HdrHistogram = field(default_factory=_histogram_us)
    rejected: dict[str, int] = field(default_factory=dict)
    lost_frames: int = 0
    bus_errors: int = 0
    id_conflicts: int = 0
    transitions: int = 0
    states_seen: list[str] = field(default_factory=list)

    @staticmethod
    def percentiles(h: HdrHistogram) -> dict[str, float]:
        if h.get_total_count() == 0:
            return {"p50": 0.0, "p99": 0.0, "max": 0.0}
        return {
            "p50": float(h.get_value_at_percentile(50)),
            "p99": float(h.get_value_at_percentile(99)),
            "max": float(h.get_max_value()),
        }

    def text(self) -> str:
        lat, tick = self.percentiles(self.lateness_us), self.percentiles(self.tick_us)
        rej = ", ".join(f"{k} {v}" for k, v in sorted(self.rejected.items())) or "none"
        states = " -> ".join(self.states_seen)
        if self.transitions + 1 > len(self.states_seen):
            states = f"... -> {states} (the last {len(self.states_seen)} of {self.transitions + 1})"
        return (
            f"ticks {self.ticks}, overruns {self.overruns}, lateness p50 {lat['p50']:.0f} us "
            f"p99 {lat['p99']:.0f} us max {lat['max']:.0f} us, tick time p50 {tick['p50']:.0f} us "
            f"p99 {tick['p99']:.0f} us, rejected frames: {rej}, lost frames {self.lost_frames}, "
            f"bus errors {self.bus_errors}, id conflicts {self.id_conflicts}, "
            f"{self.transitions} state transitions, states {states}"
        )


def write_state(state_dir: Path | None, action: StateAction) -> str | None:
    """Do one SAVE (``action.text`` to ``state_dir``/parameters.json: a temporary file, flushed to the disk and
    renamed over the old one, so a power cut leaves the old file or the new one, never half of one) or ERASE;
    None when done, else why not (the client's reply says not ok)."""
    if state_dir is None:
        return "no state directory ([controller] state_dir, --state-dir or $STATE_DIRECTORY)"
    path = state_dir / STATE_FILE
    try:
        if action.kind == "save":
            tmp = path.with_suffix(".tmp")
            with open(tmp, "w", encoding="utf-8") as f:
                f.write(action.text)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        else:
            path.unlink(missing_ok=True)
    except OSError as exc:
        return f"{path}: {exc.strerror or exc}"
    return None


class ControllerNode:
    """Wires a bus endpoint and ``ControllerCore``; ``clock``/``sleep`` are injectable for tests."""

    def __init__(
        self,
        bus: can.BusABC,
        settings: ControllerSettings,
        *,
        autostart: bool = False,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        notifier: Notifier | None = None,
        planner: PlanService | None = None,
        base: ControllerSettings | None = None,
        state_dir: Path | None = None,
    ) -> None:
        self.endpoint = BusEndpoint(
            bus,
            log,
            on_receive_error=lambda: self.core.on_bus_error(self.now_s),
            link=dronecan_link("controller", settings),
        )
        # systemd supervision (Type=notify, WatchdogSec=): a no-op outside systemd; on the wall clock
        self.notifier = notifier if notifier is not None else Notifier(None)
        self._ready = False
        self._ping_s, self._ping_ticks = 0.0, 0  # when the last READY=1 or WATCHDOG=1 went out, and the ticks then
        self.bus = bus
        self.settings = settings
        self.clock = clock
        self.sleep = sleep
        self.core = ControllerCore(settings, autostart=autostart, start_s=clock(), base=base)
        self.state_dir = state_dir  # where SAVE writes (None: SAVE and ERASE are answered not ok)
        self._state_writer: ThreadPoolExecutor | None = None  # started by the first SAVE / ERASE
        self._causes = 0  # the reasons for FAILSAFE active after the last tick (int bits of CtrlFault)
        self._state_jobs: list[tuple[Future[str | None], StateAction, object]] = []
        self.now_s = self.core.tracking_since_s  # the core's time of the frame or tick being handled
        self.summary = Summary()
        self._lateness_us, self._tick_us = Tally(self.summary.lateness_us), Tally(self.summary.tick_us)
        self.stopping = False
        self._overrun_warning = Throttled(log)
        self._error_frame_warning = Throttled(log)
        self._fault_warning = Throttled(log)  # feedback flapping around its timeout while DISARMED: at most 1/s
        self._take = self._receive_now  # what ``drain`` hands each frame to (bound once, not per tick)
        # tde-preview's plans: made by the planner service off this thread; the configured ones before READY=1
        self.planner = planner if planner is not None else PlanService()
        self._plan_failed: set[PlanRequest] = set()
        self.preplan()

    # -- plans ------------------------------------------------------------------------------------------------
    def preplan(self) -> None:
        """The plans of the configured references (``plan_references``), made here, before the first tick and so
        before READY=1: a CTRL_CMD selecting one follows its plan at once."""
        law = self.settings.make_law("tde-preview")
        for spec in self.settings.planned_references():
            request = law.plan_request(spec)
            t0 = time.perf_counter()
            self.core.on_plan(request, make_plans(request), ready=True)  # type: ignore[arg-type]
            log.info("plan of reference %s made before READY=1 (%.2f s)", spec.name, time.perf_counter() - t0)

    def serve_plans(self, now_s: float) -> None:
        """Before a tick: requests to the planner, finished plans to the core; in feedback timing (lockstep) wait
        for a plan the tick at ``now_s`` takes up, so that simulated time takes it up at its due tick."""
        core, planner = self.core, self.planner
        if core.plan_requests:
            for request in core.plan_requests:
                planner.submit(request)
            core.plan_requests.clear()
        if (
            self.settings.timing == "feedback"
            and (due := core.plan_due(now_s)) is not None
            and (due not in self._plan_failed)
        ):
            t0 = time.perf_counter()
            planner.wait(due)
            log.info(
                "lockstep: waited %.3f s for the plan of reference %s at its due tick",
                time.perf_counter() - t0,
                due.spec.name,
            )
        if planner.in_flight:
            for request, plans in planner.poll():
                if plans is None:
                    self._plan_failed.add(request)
                else:
                    core.on_plan(request, plans)

    # -- the state file -----------------------------------------------------------------------------------------
    def serve_state(self) -> None:
        """Before a tick: hand the SAVE / ERASE the core asked for to the state file's writer thread (an fsync may
        take tens of milliseconds on a companion computer's SD card: never inside the task), and give the core the
        outcome of those that finished (it answers the client then: OK only once the file is on the disk). In
        feedback timing (lockstep) the tick waits for the file instead, so that the reply's tick is reproducible."""
        if self.core.state_actions:
            if self._state_writer is None:
                self._state_writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="duav-state")
            for action, request in self.core.state_actions:
                job = self._state_writer.submit(write_state, self.state_dir, action)
                self._state_jobs.append((job, action, request))
            self.core.state_actions.clear()
        lockstep = self.settings.timing == "feedback"
        while self._state_jobs and (lockstep or self._state_jobs[0][0].done()):
            job, action, request = self._state_jobs.pop(0)
            self.core.on_state_done(action, request, job.result())

    # -- one tick ---------------------------------------------------------------------------------------------
    def receive(self, frame: can.Message, now_s: float):
        self.now_s = now_s
        if frame.is_error_frame:
            self.core.on_bus_error(now_s)
            busoff = frame.arbitration_id & CAN_ERR_BUSOFF
            self._error_frame_warning.warning("%s on the bus: %s", "bus-off" if busoff else "error frame", frame)
        result = self.endpoint.decode(frame)
        return None if result is None else self.core.on_frame(result, now_s)

    def _receive_now(self, frame: can.Message) -> None:
        self.receive(frame, self.now_s)

    def drain(self, now_s: float) -> None:
        self.now_s = now_s
        self.endpoint.drain(self._take)

    def send(self, report: TickReport, now_s: float) -> None:
        for msg in self.endpoint.send(report.sent):  # ENOBUFS, buffer full, bus-off: count, keep the rate
            self.core.on_send_failed(msg, now_s)

    def step(self, now_s: float) -> TickReport:
        t0 = time.perf_counter()
        if self.core.plan_requests or self.planner.in_flight:
            self.serve_plans(now_s)
        if self.core.state_actions or self._state_jobs:  # SAVE / ERASE: rare (an operator's request)
            self.serve_state()
        report = self.core.tick(now_s)
        self.send(report, now_s)
        self._tick_us.record(round((time.perf_counter() - t0) * 1e6))
        self.summary.ticks += 1
        causes = self.core.faults & FAILSAFE_FAULTS
        if self.core.transitions:  # every transition of this tick, in order (state changes only: rare)
            for before, after in self.core.transitions:
                log.info("state %s -> %s (faults %r)", before.name, after.name, CtrlFault(self.core.faults))
            self.core.transitions.clear()
            if self._ready:  # the first tick's state goes out with READY=1
                self.notifier.status(self.status_text())
        elif causes & ~self._causes:  # a reason for FAILSAFE raised with no change of state (in FAILSAFE already)
            self._fault_warning.warning(
                "fault %r raised, state %s", CtrlFault(causes & ~self._causes), self.core.state.name
            )
        self._causes = causes
        if self.core.sysid_events:  # an excitation started, ended or was refused (rare)
            for event in self.core.sysid_events:
                log.info("%s", event)
            self.core.sysid_events.clear()
        if self.core.params.events:  # a parameter changed or a change was refused (rare)
            for event in self.core.params.events:
                log.info("%s", event)
            self.core.params.events.clear()
        self.supervise(self.clock())
        return report

    # -- systemd supervision ------------------------------------------------------------------------------------
    def status_text(self) -> str:
        """What ``systemctl status`` shows: the state, its active faults, the law and the rate."""
        faults = f" ({CtrlFault(self.core.faults).name})" if self.core.faults else ""
        return f"{self.core.state.name}{faults}, law {law_name(self.core.law_id)}, {self.settings.rate_hz:g} Hz"

    def healthy(self, wall_s: float) -> bool:
        """The loop makes progress: in timer timing at least 10 % of the ticks its rate promises since the last
        ping (FAILSAFE and DISARMED are healthy: the loop does its job, and a restart brings back no IMU); in
        feedback timing the plant sets the pace, so a loop that still turns is healthy."""
        if self.settings.timing == "feedback":
            return True
        expected = (wall_s - self._ping_s) * self.settings.rate_hz
        return self.summary.ticks - self._ping_ticks >= 0.1 * expected

    def supervise(self, wall_s: float) -> None:
        """After each tick (and each turn of the feedback loop): READY=1 after the first tick, WATCHDOG=1 when due
        and healthy. Called from the loop itself, never from another thread, so a hung loop stops the pings."""
        n = self.notifier
        if not self._ready:
            if self.summary.ticks == 0:
                return
            self._ready = True
            n.ready(self.status_text())
            self._ping_s, self._ping_ticks = wall_s, self.summary.ticks
        if n.watchdog_due(wall_s) and self.healthy(wall_s):
            n.watchdog(wall_s)
            self._ping_s, self._ping_ticks = wall_s, self.summary.ticks

    # -- the loops --------------------------------------------------------------------------------------------
    def run_timer(self, duration_s: float | None = None) -> None:
        sched = DeadlineScheduler(
            self.settings.period_s, spin_s=self.settings.spin_us * 1e-6, clock=self.clock, sleep=self.sleep
        )
        end = None if duration_s is None else sched.t0 + duration_s
        collect_every, last_collect = max(1, round(self.settings.rate_hz)), 0
        while not self.stopping and (end is None or sched.due(sched.index) < end):
            d = sched.wait_next()
            if d.missed:
                self.core.on_overrun(d.missed)
                self._overrun_warning.warning("overrun: %d tick(s) skipped", d.missed)
            self.core.on_lateness(d.lateness_s)
            self._lateness_us.record(round(d.lateness_s * 1e6))
            self.drain(d.start_s)
            self.step(d.start_s)
            # the youngest generation, at most once a second, only when the next deadline is far enough away
            if sched.index - last_collect >= collect_every and sched.due(sched.index) - self.clock() > COLLECT_SLACK_S:
                gc.collect(0)
                last_collect = sched.index
        self.summary.overruns = sched.overruns

    def run_feedback(self, duration_s: float | None = None) -> None:
        """One step per valid feedback, on simulated time (see the module docstring)."""
        period, stall_s = self.settings.period_s, self.settings.stall_timeout_s
        start = last_feedback_wall = next_own_tick = self.clock()
        sim_s = start  # the controller's clock: one period per valid feedback, or per own tick when stalled
        while not self.stopping and (duration_s is None or self.clock() - start < duration_s):
            stalled = self.clock() - last_feedback_wall > stall_s
            wait = max(0.0, min((next_own_tick if stalled else last_feedback_wall + stall_s) - self.clock(), 0.1))
            frame = self.endpoint.recv(wait)
            wall = self.clock()
            # whatever arrives belongs to the next sample, stamped with the time of its step
            if frame is not None and self.receive(frame, sim_s + period) is not None:
                sim_s += period
                self.step(sim_s)
                last_feedback_wall = wall
                continue
            if stalled and wall >= next_own_tick:  # a dead plant: keep time ourselves (FAILSAFE neutral frames)
                sim_s += period
                self.drain(sim_s)
                self.step(sim_s)
                next_own_tick = next_own_tick + period if next_own_tick + period > wall else wall + period
            else:
                self.supervise(wall)  # waiting for the plant is healthy: the loop turns

    def run(self, timing: str, duration_s: float | None = None) -> Summary:
        log.info(
            "controller on %s: law %s, %.0f Hz, timing %s",
            self.bus.channel_info,
            self.settings.law,
            self.settings.rate_hz,
            timing,
        )
        try:
            with quiet_collector():
                (self.run_feedback if timing == "feedback" else self.run_timer)(duration_s)
        finally:
            self.shutdown()
        return self.summary

    def shutdown(self) -> None:
        """STOPPING=1, then neutral rudders and a final status, then close the bus."""
        self.notifier.stopping("stopping: neutral rudders, final CTRL_STATUS")
        failed = self.endpoint.send([self.core.neutral(), self.core.status()])
        log.info(
            "final frames: neutral RUDDER_CMD and CTRL_STATUS %s",
            "sent" if not failed else f"NOT sent ({len(failed)} send(s) failed)",
        )
        s = self.summary
        self._lateness_us.fold()
        self._tick_us.fold()
        s.rejected = {r.value: n for r, n in self.core.rejections.items()}
        s.lost_frames = self.core.lost_frames
        s.bus_errors = self.core.bus_error_count
        s.overruns = max(s.overruns, self.core.overruns)
        s.id_conflicts = self.core.id_conflicts
        s.transitions = self.core.transition_count
        s.states_seen = [st.name for st in self.core.states_seen]
        if self._state_writer is not None:  # a SAVE under way is finished, never cut off
            self._state_writer.shutdown(wait=True)
        self.endpoint.close()
        self.planner.close()
        log.info("summary: %s", s.text())

    def install_signal_handlers(self) -> None:
        install_stop_handlers(self.stop)

    def stop(self, sig: object) -> None:
        """Stop after the current tick (a stop signal: SIGINT, SIGTERM, SIGHUP)."""
        log.info("received %s, stopping", getattr(sig, "name", sig))
        self.stopping = True
