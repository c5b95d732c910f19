"""``duav plant``: everything on the bus except the controller (the HIL's imperative shell).

Roles: the vehicle (``hil.plant.YawPlant``), the IMU (``YAW_FEEDBACK``), the four servos (they take
``RUDDER_CMD`` through the E2E decoder; a servo watchdog commands neutral after 50 ms without a valid
command) and the flight computer (``YAW_SETPOINT`` from the reference, ``CTRL_CMD`` to arm and track with
the chosen law, and to disarm at the end; ``PLANT_STATUS`` with simulated time, faults, lockstep flag).

Time:
- real time: the node's own deadlines at ``rate_hz``; per tick it takes the newest valid RUDDER_CMD, sends
  setpoint and feedback of sample k, then advances the vehicle one sample.
- lockstep (PX4-style, the plant is the time master): arm first (idle feedback, the vehicle frozen, until
  CTRL_STATUS says ARMED), then CTRL_CMD TRACK; per step k send setpoint and feedback of k, wait for the
  RUDDER_CMD answering it (controller in ``--timing feedback``), then advance exactly one sample.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import can
import numpy as np

from firmware_py import contract
from firmware_py.codec import Accepted, Decoder, Encoder
from firmware_py.controller import LAW_BY_NAME
from firmware_py.messages import (
    CtrlCmd,
    CtrlState,
    CtrlStatus,
    FeedbackStatus,
    Message,
    ModeReq,
    PlantStatus,
    Profile,
    RudderCmd,
    YawFeedback,
    YawSetpoint,
)
from firmware_py.references import evaluate, get_reference
from firmware_py.scheduler import DeadlineScheduler
from hil.faults import Faults
from hil.plant import PlantParams, YawPlant

log = logging.getLogger("duav.plant")
SERVO_WATCHDOG_S = 0.050  # no valid RUDDER_CMD for this long (and at least 5 samples): neutral
CTRL_CMD_PERIOD_S = 0.100
PLANT_STATUS_PERIOD_S = 0.020
VALID = FeedbackStatus.YAW_VALID | FeedbackStatus.YAW_RATE_VALID


@dataclass
class PlantSummary:
    steps: int = 0
    feedback_sent: int = 0
    commands_received: int = 0
    answers_missed: int = 0
    watchdog_neutral_steps: int = 0
    controller_states: list[str] = field(default_factory=list)


class PlantNode:
    def __init__(
        self,
        bus: can.BusABC,
        params: PlantParams,
        reference: str,
        law: str,
        *,
        rate_hz: float = 1000.0,
        lockstep: bool = False,
        duration_s: float | None = None,
        faults: Faults | None = None,
        setpoint_every: int = 1,
        answer_timeout_s: float = 2.0,
        arm_timeout_s: float = 60.0,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.bus = bus
        self.dt_s = 1.0 / rate_hz
        self.spec = get_reference(reference)
        self.law = LAW_BY_NAME[law]
        self.lockstep = lockstep
        self.n_steps = round((duration_s if duration_s is not None else self.spec.horizon_s) / self.dt_s)
        self.faults = faults = faults or Faults()
        delay = round(faults.delay_ms / 1000 / self.dt_s)
        params = replace(params, k_scale=params.k_scale * faults.k_scale, q_scale=params.q_scale * faults.q_scale,
                         p_scale=params.p_scale * faults.p_scale,
                         transport_delay_samples=params.transport_delay_samples + delay)
        if faults.stuck_rudder is not None:
            params = replace(params, stuck_rudder=faults.stuck_rudder, stuck_rudder_deg=faults.stuck_rudder_deg)
        self.plant = YawPlant(params, self.dt_s)
        self.setpoint_every = max(1, setpoint_every)
        self.answer_timeout_s = answer_timeout_s
        self.arm_timeout_s = arm_timeout_s
        self.clock, self.sleep = clock, sleep
        self.encoder, self.decoder = Encoder(), Decoder()
        self.rng = np.random.default_rng(faults.seed)
        self.command = np.zeros(4)
        self.last_command_s = -math.inf
        self.controller_state: CtrlState | None = None
        self.summary = PlantSummary()
        self.stopping = False

    # -- frames ---------------------------------------------------------------------------------------
    def send(self, msg: Message) -> None:
        try:
            self.bus.send(self.encoder.encode_can(msg), timeout=0.1)
        except (can.CanError, OSError) as exc:
            log.warning("send of %s failed: %s", type(msg).__name__, exc)

    def take(self, frame: can.Message, sim_s: float) -> bool:
        """Handle one received frame; True if it was a valid RUDDER_CMD."""
        result = self.decoder.decode_can(frame)
        if not isinstance(result, Accepted):
            return False
        msg = result.message
        if isinstance(msg, RudderCmd):
            self.command = np.asarray(msg.rudder_deg, dtype=float)
            self.last_command_s = sim_s
            self.summary.commands_received += 1
            return True
        if isinstance(msg, CtrlStatus) and msg.state != self.controller_state:
            self.controller_state = msg.state
            self.summary.controller_states.append(msg.state.name)
            log.info("controller state %s", msg.state.name)
        return False

    def wait_answer(self, sim_s: float) -> bool:
        end = self.clock() + self.answer_timeout_s
        while (left := end - self.clock()) > 0 and not self.stopping:
            frame = self.bus.recv(timeout=left)
            if frame is not None and self.take(frame, sim_s):
                return True
        self.summary.answers_missed += 1
        return False

    def drain(self, sim_s: float) -> None:
        while (frame := self.bus.recv(timeout=0.0)) is not None:
            self.take(frame, sim_s)

    def feedback(self, t_s: float) -> YawFeedback | None:
        """The IMU frame of this sample, or None when a fault withholds it."""
        if self.faults.silent(t_s) or (self.faults.drop_probability > 0
                                       and self.rng.random() < self.faults.drop_probability):
            return None
        m = self.plant.measurement
        yaw, rate = float(m.yaw_deg), float(m.yaw_rate_deg_s)
        if self.faults.noisy(t_s):
            std = self.faults.noise_std_deg_s
            yaw += float(self.rng.normal(0, std / 10))
            rate += float(self.rng.normal(0, std))
        status = VALID
        y = contract.saturate_signal("YAW_FEEDBACK", "YAW", yaw)
        r = contract.saturate_signal("YAW_FEEDBACK", "YAW_RATE", rate)
        if (y, r) != (yaw, rate) or not (math.isfinite(yaw) and math.isfinite(rate)):
            status = FeedbackStatus(0)  # out of the sensor's range: report it as invalid
            y, r = (0.0, 0.0) if not (math.isfinite(y) and math.isfinite(r)) else (y, r)
        return YawFeedback(y, r, status)  # the codec puts them on the DBC grid

    def setpoint(self, t_s: float) -> YawSetpoint:
        ref = evaluate(self.spec, t_s)
        return YawSetpoint(
            contract.saturate_signal("YAW_SETPOINT", "YAW_REF", float(ref.yaw_deg)),
            contract.saturate_signal("YAW_SETPOINT", "YAW_RATE_REF", float(ref.yaw_rate_deg_s)),
            contract.saturate_signal("YAW_SETPOINT", "YAW_ACC_REF", float(ref.yaw_acc_deg_s2)),
        )

    def ctrl_cmd(self, mode: ModeReq) -> CtrlCmd:
        return CtrlCmd(mode, self.law, Profile.SETPOINT)

    def servo_command(self, sim_s: float) -> np.ndarray:
        """The rudders the servos hold: the newest valid command, neutral after the watchdog expires."""
        if sim_s - self.last_command_s > max(SERVO_WATCHDOG_S, 5 * self.dt_s):
            self.summary.watchdog_neutral_steps += 1
            return np.zeros(4)
        return self.command

    def periodic(self, k: int) -> None:
        t = k * self.dt_s
        if k % max(1, round(CTRL_CMD_PERIOD_S / self.dt_s)) == 0:
            self.send(self.ctrl_cmd(ModeReq.TRACK))
        if k % max(1, round(PLANT_STATUS_PERIOD_S / self.dt_s)) == 0:
            self.send(PlantStatus(round(t, 3), self.faults.active(t), self.lockstep, k % 65536))

    # -- runs -----------------------------------------------------------------------------------------
    def arm(self) -> None:
        """Lockstep pre-roll: idle feedback with the vehicle frozen until the controller reports ARMED."""
        self.send(self.ctrl_cmd(ModeReq.ARM))
        end = self.clock() + self.arm_timeout_s
        n = 0
        while self.controller_state not in (CtrlState.ARMED, CtrlState.TRACKING):
            if self.clock() > end or self.stopping:
                raise TimeoutError(f"controller did not report ARMED within {self.arm_timeout_s:g} s")
            if n % 100 == 0:
                self.send(self.ctrl_cmd(ModeReq.ARM))
            fb = self.feedback(0.0)
            if fb is not None:
                self.drain(-math.inf)
                self.send(fb)
                self.wait_answer(-math.inf)
            n += 1
        self.last_command_s = -math.inf

    def sample(self, k: int, *, wait_answer: bool) -> None:
        """Sample k: drain, periodic frames, setpoint, feedback (in lockstep: wait for its answer), advance."""
        t = k * self.dt_s
        if k % max(1, self.n_steps // 10) == 0:  # progress of a long run
            log.info("step %d of %d (%.0f %%), simulated time %.2f s", k, self.n_steps, 100 * k / self.n_steps, t)
        self.drain(t)  # in lockstep, stale frames (neutral commands queued while this node started) are not answers
        self.periodic(k)
        if k % self.setpoint_every == 0:
            self.send(self.setpoint(t))
        fb = self.feedback(t)
        if fb is not None:
            self.send(fb)
            self.summary.feedback_sent += 1
            if wait_answer:
                self.wait_answer(t)
        self.plant.step(self.servo_command(t))
        self.summary.steps += 1

    def run_lockstep(self) -> None:
        self.arm()
        self.send(self.ctrl_cmd(ModeReq.TRACK))
        for k in range(self.n_steps):
            if self.stopping:
                break
            self.sample(k, wait_answer=True)

    def run_realtime(self) -> None:
        sched = DeadlineScheduler(self.dt_s, clock=self.clock, sleep=self.sleep)
        k = 0
        while k < self.n_steps and not self.stopping:
            d = sched.wait_next()
            for _ in range(d.missed):  # the vehicle does not wait: elapsed samples are simulated
                self.plant.step(self.servo_command(k * self.dt_s))
                k += 1
            self.sample(k, wait_answer=False)
            k += 1

    def run(self) -> PlantSummary:
        log.info("plant on %s: reference %s, %s, %.0f Hz, %d steps, faults %s", self.bus.channel_info,
                 self.spec.name, "lockstep" if self.lockstep else "real time", 1 / self.dt_s, self.n_steps,
                 ", ".join(self.faults.flags_given) or "none")
        try:
            (self.run_lockstep if self.lockstep else self.run_realtime)()
        finally:
            self.send(self.ctrl_cmd(ModeReq.DISARM))
            try:
                self.bus.shutdown()
            except Exception as exc:
                log.warning("closing the bus failed: %s", exc)
            log.info("plant summary: %s", self.summary)
        return self.summary
