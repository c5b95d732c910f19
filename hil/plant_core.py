"""Everything on the bus except the controller, without a bus or a clock (the functional core of ``duav plant``).

Roles, all driven by simulated sample numbers k (time ``k dt``) and decoded frames:
- the vehicle (``hil.plant.YawPlant``, with the run's physical faults);
- the IMU: ``YAW_FEEDBACK`` of each sample (dropped, silenced or noisy as the faults say; marked invalid when the
  measurement leaves the signal's DBC range);
- the four servos: they hold the newest valid ``RUDDER_CMD`` and go neutral when none came for the servo
  watchdog time (``PlantParams.servo_watchdog_s``, and at least 5 samples);
- the flight computer: ``YAW_SETPOINT`` from the reference every ``setpoint_every`` samples, ``CTRL_CMD`` at its
  DBC cycle time (ARM during the lockstep pre-roll, TRACK afterwards, DISARM at the end; REFERENCE SETPOINT, or with
  ``reference_source="generated"`` the reference's letter, which the controller then generates itself, the
  setpoints still sent for the record), ``PLANT_STATUS`` at its DBC cycle time, and, with ``sysid``, the excitation
  request ``SYSID_CMD`` at its DBC cycle time from ``sysid_start_s`` (simulated time from the start of tracking) for
  the excitation's duration.
The shell (``hil.plant_node``) moves frames and decides when the next sample starts (lockstep or real time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from firmware_py.control.excitation import Excitation
from firmware_py.control.references import REFERENCE_SOURCES, evaluate, get_reference
from firmware_py.wire import dbc
from firmware_py.wire.codec import Accepted, Rejected
from firmware_py.wire.messages import (
    CtrlCmd,
    CtrlState,
    CtrlStatus,
    FeedbackStatus,
    Law,
    Message,
    ModeReq,
    PlantStatus,
    Reference,
    RudderCmd,
    SysidCmd,
    SysidSignal,
    YawFeedback,
    YawSetpoint,
)
from hil.faults import Faults
from hil.plant import N_RUDDERS, PlantParams, YawPlant

VALID = FeedbackStatus.YAW_VALID | FeedbackStatus.YAW_RATE_VALID
NEUTRAL = np.zeros(N_RUDDERS)
PLANT_STEP_MODULO = int(dbc.signal_range("PLANT_STATUS", "PLANT_STEP")[1]) + 1
MAX_SYSID_START_S = 1e7
SYSID_REQUEST_ID = 1  # the flight computer's one request of a run (the controller starts with none taken)


def sysid_request(text: str) -> tuple[Excitation, float]:
    """``--sysid SIGNAL[:FIELD=VALUE,...]`` of the flight computer: the excitation it requests and when [s].

    Each field must fit its ``SYSID_CMD`` signal (range of the DBC); ``ValueError`` names the field and the range.
    """
    from firmware_py.control.excitation import parse_spec

    spec = parse_spec(text)
    if spec["signal"] == "none":
        raise ValueError(f"sysid {text!r}: the flight computer requests an excitation: choose chirp, multisine or prbs")
    for name, signal in (
        ("amplitude_deg", "SYSID_AMPLITUDE"),
        ("f_start_hz", "SYSID_F_START"),
        ("f_end_hz", "SYSID_F_END"),
        ("duration_s", "SYSID_DURATION"),
    ):
        lo, hi = dbc.signal_range("SYSID_CMD", signal)
        quantum = dbc.scale("SYSID_CMD", signal)
        if not (max(lo, quantum) <= spec[name] <= hi):
            raise ValueError(
                f"sysid {text!r}: {name} = {spec[name]:g} is outside [{max(lo, quantum):g}, {hi:g}] "
                f"(the range of {signal})"
            )
    if not 0 <= spec["start_s"] <= MAX_SYSID_START_S:
        raise ValueError(f"sysid {text!r}: start_s = {spec['start_s']:g} is outside [0, {MAX_SYSID_START_S:g}] s")
    try:
        excitation = Excitation(
            spec["signal"], spec["amplitude_deg"], spec["f_start_hz"], spec["f_end_hz"], spec["duration_s"]
        )
    except ValueError as exc:  # f_start above f_end
        raise ValueError(f"sysid {text!r}: {exc}") from None
    return excitation, spec["start_s"]


def _saturate(message: str, signal: str, x: float) -> float:
    lo, hi = dbc.signal_range(message, signal)
    return min(max(x, lo), hi)


@dataclass
class PlantSummary:
    steps: int = 0
    feedback_sent: int = 0
    commands_received: int = 0
    answers_missed: int = 0
    watchdog_neutral_steps: int = 0
    controller_states: list[str] = field(default_factory=list)


class PlantCore:
    """The vehicle, IMU, servos and flight computer of one run."""

    def __init__(
        self,
        params: PlantParams,
        reference: str,
        law: Law,
        *,
        dt_s: float = 0.001,
        lockstep: bool = False,
        duration_s: float | None = None,
        faults: Faults = Faults(),
        setpoint_every: int = 1,
        sysid: Excitation | None = None,
        sysid_start_s: float = 1.0,
        reference_source: str = "setpoint",
    ) -> None:
        if reference_source not in REFERENCE_SOURCES:
            raise ValueError(
                f"reference_source must be one of {', '.join(REFERENCE_SOURCES)}, got {reference_source!r}"
            )
        self.dt_s = dt_s
        self.spec = get_reference(reference)
        self.requested = Reference.SETPOINT if reference_source == "setpoint" else Reference[self.spec.name.upper()]
        self.law = law
        self.lockstep = lockstep
        self.n_steps = round((duration_s if duration_s is not None else self.spec.horizon_s) / dt_s)
        self.faults = faults
        self.params = params
        self.plant = YawPlant(params, dt_s, faults=faults)
        self.setpoint_every = max(1, setpoint_every)
        self.rng = np.random.default_rng(faults.seed)
        self.command = NEUTRAL
        self.last_command_s = -math.inf
        self.watchdog_s = max(params.servo_watchdog_s, 5 * dt_s)
        self.ctrl_cmd_every = max(1, round(dbc.cycle_time_s("CTRL_CMD") / dt_s))
        self.status_every = max(1, round(dbc.cycle_time_s("PLANT_STATUS") / dt_s))
        self.controller_state: CtrlState | None = None
        self.summary = PlantSummary()
        self.sysid_cmd = (
            None
            if sysid is None
            else SysidCmd(
                SYSID_REQUEST_ID,
                SysidSignal[sysid.signal.upper()],
                sysid.amplitude_deg,
                sysid.f_start_hz,
                sysid.f_end_hz,
                sysid.duration_s,
            )
        )
        self.sysid_every = max(1, round(dbc.cycle_time_s("SYSID_CMD") / dt_s))
        self.sysid_from = round(sysid_start_s / dt_s)  # the sample of the first request
        self.sysid_until = self.sysid_from + (0 if sysid is None else round(sysid.duration_s / dt_s))

    # -- inputs ---------------------------------------------------------------------------------------------
    def on_frame(self, result: Accepted | Rejected, sim_s: float) -> bool:
        """Take one decoded frame at simulated time ``sim_s``; True if it was a valid ``RUDDER_CMD``."""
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
        return False

    # -- outputs --------------------------------------------------------------------------------------------
    def ctrl_cmd(self, mode: ModeReq) -> CtrlCmd:
        return CtrlCmd(mode, self.law, self.requested)

    def feedback(self, t_s: float) -> YawFeedback | None:
        """The IMU frame of this sample, or None when a fault withholds it."""
        f = self.faults
        if f.silent(t_s) or (f.drop_probability > 0 and self.rng.random() < f.drop_probability):
            return None
        yaw_m, rate_m = self.plant.measurement
        yaw, rate = float(yaw_m), float(rate_m)
        if f.noisy(t_s):
            std = f.noise_std_deg_s
            yaw += float(self.rng.normal(0, std / 10))
            rate += float(self.rng.normal(0, std))
        status = VALID
        y = _saturate("YAW_FEEDBACK", "YAW", yaw)
        r = _saturate("YAW_FEEDBACK", "YAW_RATE", rate)
        if (y, r) != (yaw, rate) or not (math.isfinite(yaw) and math.isfinite(rate)):
            status = FeedbackStatus(0)  # out of the sensor's range: report it as invalid
            y, r = (0.0, 0.0) if not (math.isfinite(y) and math.isfinite(r)) else (y, r)
        return YawFeedback(y, r, status)  # the codec puts them on the DBC grid

    def setpoint(self, t_s: float) -> YawSetpoint:
        yaw, rate, acc = (float(x) for x in evaluate(self.spec, t_s))
        return YawSetpoint(
            _saturate("YAW_SETPOINT", "YAW_REF", yaw),
            _saturate("YAW_SETPOINT", "YAW_RATE_REF", rate),
            _saturate("YAW_SETPOINT", "YAW_ACC_REF", acc),
        )

    def periodic(self, k: int) -> list[Message]:
        """The cyclic frames due at sample k: CTRL_CMD TRACK and PLANT_STATUS at their DBC cycle times."""
        t = k * self.dt_s
        out: list[Message] = []
        if k % self.ctrl_cmd_every == 0:
            out.append(self.ctrl_cmd(ModeReq.TRACK))
        if k % self.status_every == 0:
            out.append(PlantStatus(round(t, 3), self.faults.active(t), self.lockstep, k % PLANT_STEP_MODULO))
        if (
            self.sysid_cmd is not None
            and self.sysid_from <= k < self.sysid_until
            and ((k - self.sysid_from) % self.sysid_every == 0)
        ):  # the request stands for the excitation's duration
            out.append(self.sysid_cmd)
        return out

    def sample(self, k: int) -> tuple[list[Message], YawFeedback | None]:
        """The frames of sample k in order (cyclic frames, setpoint) and the feedback (None: withheld)."""
        t = k * self.dt_s
        out = self.periodic(k)
        if k % self.setpoint_every == 0:
            out.append(self.setpoint(t))
        fb = self.feedback(t)
        if fb is not None:
            self.summary.feedback_sent += 1
        return out, fb

    def servo_command(self, sim_s: float) -> np.ndarray:
        """The rudders the servos hold: the newest valid command, neutral after the watchdog expires."""
        if sim_s - self.last_command_s > self.watchdog_s:
            self.summary.watchdog_neutral_steps += 1
            return NEUTRAL
        return self.command

    def advance(self, k: int) -> None:
        """The vehicle moves from sample k to k + 1 with the rudders the servos hold."""
        self.plant.step(self.servo_command(k * self.dt_s))
        self.summary.steps += 1

    def armed(self) -> bool:
        return self.controller_state in (CtrlState.ARMED, CtrlState.TRACKING)
