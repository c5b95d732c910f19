"""Controller configuration: defaults, a TOML file (stdlib ``tomllib``), command-line overrides.

``ControllerSettings`` is the one configuration type: ``duav controller`` builds it from a file and flags, and
``duav sim`` from its flags, and both build their law from it (``make_law``), so the two cannot drift apart.
Each field declares its TOML section, unit, allowed range and meaning once (``KEYS``); validation, the error
messages, ``--check-config`` and the commented example file (``render_toml``) all read that table.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Collection
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from firmware_py.control.excitation import DEFAULTS as SYSID_DEFAULTS
from firmware_py.control.excitation import NONE as SYSID_NONE
from firmware_py.control.excitation import SIGNALS as SYSID_SIGNALS
from firmware_py.control.excitation import Excitation
from firmware_py.control.laws import (
    DEFAULT_TDE_FILTER_S,
    ControlLaw,
    NominalModel,
    Smc,
    SmcGains,
    SmcSmooth,
    SmoothDesign,
    TdeIsmc,
    TdeIsmcGains,
    TdeIsmcSmooth,
    TdePreview,
)
from firmware_py.control.limits import RudderLimits
from firmware_py.control.plan import PlanSettings
from firmware_py.control.references import REFERENCES, ReferenceSpec
from firmware_py.wire import dbc
from firmware_py.wire.messages import LAW_NAMES

SECTIONS = ("controller", "realtime", "limits", "model", "gains", "smooth", "preview", "sysid", "wire", "dronecan")
WIRE_PROFILES = ("dbc", "dronecan")  # per link: the project's DBC frames, or DroneCAN (firmware_py.wire.profile)
RUDDER_SIGNAL = ("RUDDER_CMD", "RUDDER_1")  # the wire range of every rudder command
# When a parameter set over the bus (uavcan.protocol.param.GetSet, firmware_py.params) takes effect, by key:
# TRACKING: between two ticks in any state (the laws' gains: the next command moves at most the slew limit);
# IDLE: between two ticks outside TRACKING and FAILSAFE only, refused in them (what the law or the safety layer is
# built from: the law is rebuilt, which forgets its state, and the rudders are neutral then anyway);
# RESTART: accepted and saved (ExecuteOpcode SAVE), applied by the next start (rates, ids, timeouts: what the task,
# the UNITLESS scale or the bus addressing is built from). "" : not a bus parameter.
CHANGE_TRACKING, CHANGE_IDLE, CHANGE_RESTART = "tracking", "idle", "restart"
BUS_CHANGES = (CHANGE_TRACKING, CHANGE_IDLE, CHANGE_RESTART)
#: each section's default class; a key may say otherwise (``bus=``). realtime, sysid and wire are off the bus: the
#: first needs privileges, the second is an experiment's (SYSID_CMD is its run-time path), and a wire profile set
#: to dbc over the bus would leave a node no DroneCAN client could reach again.
_SECTION_CHANGE = {
    "controller": CHANGE_RESTART,
    "realtime": "",
    "limits": CHANGE_IDLE,
    "model": CHANGE_IDLE,
    "gains": CHANGE_TRACKING,
    "smooth": CHANGE_IDLE,
    "preview": CHANGE_IDLE,
    "sysid": "",
    "wire": "",
    "dronecan": CHANGE_RESTART,
}


class ConfigError(ValueError):
    """An invalid configuration value; the message names the key and the allowed range."""


@dataclass(frozen=True)
class Key:
    """What a configuration key is: its section, unit, allowed values and meaning."""

    name: str
    section: str
    doc: str
    unit: str = ""
    kind: type = float
    low: float = -math.inf
    high: float = math.inf
    low_open: bool = False  # the range excludes ``low``
    nonzero: bool = False  # 0 is excluded (the laws divide by K)
    choices: tuple[str, ...] = ()
    bus: str = ""  # when a change over the bus takes effect (CHANGE_*), "" if the key is not a bus parameter

    def allowed(self) -> str:
        if self.choices:
            return "one of " + ", ".join(self.choices)
        if self.kind is str:
            return "a directory path, or empty"
        if self.kind is bool:
            return "true or false"
        if self.kind is tuple:
            return f"a list of CPU numbers in [{self.low:g}, {self.high:g}], [] for any CPU"
        bracket = "(" if self.low_open else "["
        whole = "whole number in " if self.kind is int else "non-zero number in " if self.nonzero else ""
        return f"{whole}{bracket}{self.low:g}, {self.high:g}]" + (f" {self.unit}" if self.unit else "")


def _key(default: Any, section: str, doc: str, **spec: Any) -> Any:
    return field(default=default, metadata={"key": (section, doc, spec)})


_RUDDER_RANGE_DEG = dbc.signal_range(*RUDDER_SIGNAL)[1]
_SYSID_AMPLITUDE_RANGE_DEG = dbc.signal_range("SYSID_CMD", "SYSID_AMPLITUDE")[1]
_SYSID_F_RANGE_HZ = dbc.signal_range("SYSID_CMD", "SYSID_F_END")[1]
_SYSID_DURATION_RANGE_S = dbc.signal_range("SYSID_CMD", "SYSID_DURATION")[1]
_MODEL_RANGE = 1000.0  # |K|, |Q|, |P| beyond this are surely a typo (the paper's are below 1)


@dataclass(frozen=True)
class ControllerSettings:
    """Every setting of the controller task and of the law it runs (see ``KEYS`` for units and ranges)."""

    law: str = _key("tde-ismc-smooth", "controller", "control law until a CTRL_CMD says otherwise", choices=LAW_NAMES)
    rate_hz: float = _key(1000.0, "controller", "control task rate", unit="Hz", low=1.0, high=10000.0)
    timing: str = _key(
        "timer",
        "controller",
        "timer: own deadlines; feedback: one step per valid YAW_FEEDBACK (the lockstep partner of a plant node)",
        choices=("timer", "feedback"),
    )
    feedback_timeout_ms: float = _key(
        20.0,
        "controller",
        "no valid YAW_FEEDBACK for this long: FAILSAFE (in "
        "feedback timing: simulated time, one period per valid feedback)",
        unit="ms",
        low=1.0,
        high=60000.0,
    )
    stall_timeout_s: float = _key(
        1.0,
        "controller",
        "feedback timing only: no valid YAW_FEEDBACK for this long "
        "(wall clock) means the plant is dead; the task then keeps time itself",
        unit="s",
        low=0.001,
        high=600.0,
    )
    recovery_frames: int = _key(
        10, "controller", "consecutive valid feedback frames to leave FAILSAFE", kind=int, low=1, high=10000
    )
    e2e_burst: int = _key(
        10, "controller", "E2E errors within e2e_window_ms that make a burst: FAILSAFE", kind=int, low=1, high=10000
    )
    e2e_window_ms: float = _key(100.0, "controller", "window of the E2E burst", unit="ms", low=1.0, high=60000.0)
    bus_error_burst: int = _key(
        5,
        "controller",
        "send errors and error frames within bus_error_window_ms that make a burst: FAILSAFE",
        kind=int,
        low=1,
        high=10000,
    )
    bus_error_window_ms: float = _key(
        100.0, "controller", "window of the bus-error burst", unit="ms", low=1.0, high=60000.0
    )
    status_period_ms: float = _key(
        dbc.cycle_time_s("CTRL_STATUS") * 1000.0,
        "controller",
        "CTRL_STATUS period (default: its DBC cycle time)",
        unit="ms",
        low=1.0,
        high=1000.0,
    )
    setpoint_timeout_ms: float = _key(
        50.0, "controller", "no YAW_SETPOINT for this long: hold the last yaw", unit="ms", low=1.0, high=60000.0
    )
    spin_us: float = _key(
        200.0, "controller", "busy-wait before each deadline after sleeping", unit="us", low=0.0, high=10000.0
    )
    state_dir: str = _key(
        "",
        "controller",
        "directory of the parameter state file (parameters.json, written by a DroneCAN ExecuteOpcode SAVE and "
        "applied over this file at the next start); empty: $STATE_DIRECTORY (systemd's StateDirectory=), else none",
        kind=str,
        bus="",
    )
    sched_fifo_priority: int = _key(
        0,
        "realtime",
        "SCHED_FIFO priority of the control task, 0 for the normal "
        "scheduler (needs root, CAP_SYS_NICE or the systemd unit's LimitRTPRIO=)",
        kind=int,
        low=0,
        high=99,
    )
    cpu_affinity: tuple[int, ...] = _key(
        (),
        "realtime",
        "CPUs the control task may run on (an isolated core, say), [] for any",
        kind=tuple,
        low=0,
        high=1023,
    )
    mlockall: bool = _key(
        False,
        "realtime",
        "lock all the process's memory in RAM (no page faults in the loop; "
        "needs root, CAP_IPC_LOCK or the unit's LimitMEMLOCK=)",
        kind=bool,
    )
    rudder_limit_deg: float = _key(
        35.0,
        "limits",
        "rudder deflection limit (at most the RUDDER_CMD range)",
        unit="deg",
        low=0.0,
        high=_RUDDER_RANGE_DEG,
        low_open=True,
        bus=CHANGE_RESTART,  # also the UNITLESS ArrayCommand's full scale, which the servos are set up for
    )
    rudder_rate_limit_deg_s: float = _key(
        400.0, "limits", 'rudder slew-rate limit ("inf": none)', unit="deg/s", low=0.0, high=math.inf, low_open=True
    )
    # the nominal model of eq. (1) the laws use (paper §4.1; `duav identify --write-config` sets it from a log)
    k_deg_s2_per_deg: float = _key(
        NominalModel().k,
        "model",
        "K of eq. (1): yaw acceleration of one component per "
        "deg of its rudder (all four alike: psi'' = 4 K delta + Q psi' + P psi)",
        unit="1/s²",
        low=-_MODEL_RANGE,
        high=_MODEL_RANGE,
        nonzero=True,
    )
    q_per_s: float = _key(
        NominalModel().q, "model", "Q of eq. (1): yaw-rate damping", unit="1/s", low=-_MODEL_RANGE, high=_MODEL_RANGE
    )
    p_per_s2: float = _key(
        NominalModel().p, "model", "P of eq. (1): yaw stiffness", unit="1/s²", low=-_MODEL_RANGE, high=_MODEL_RANGE
    )
    k_sigma: float = _key(
        TdeIsmcGains().k_sigma,
        "gains",
        "TDE-ISMC switching gain K_sigma (paper: 0.81 rad/s²)",
        unit="deg/s²",
        low=0.0,
        high=1e6,
    )
    k_i: float = _key(TdeIsmcGains().k_i, "gains", "TDE-ISMC integral gain K_i", unit="1/s²", low=0.0, high=1e6)
    k_n: float = _key(TdeIsmcGains().k_n, "gains", "TDE-ISMC proportional gain K_n", unit="1/s", low=0.0, high=1e6)
    tde_filter_s: float = _key(
        DEFAULT_TDE_FILTER_S,
        "gains",
        "TDE estimate low-pass time constant; 0 = eq. (6) to the letter",
        unit="s",
        low=0.0,
        high=1000.0,
        bus=CHANGE_IDLE,  # the filter's coefficient is made with the law
    )
    k_s: float = _key(SmcGains().k_s, "gains", "SMC surface gain K_s", unit="1/s", low=0.0, high=1e6)
    k_dot: float = _key(
        SmcGains().k_dot, "gains", "SMC switching gain K_dot (paper: 1.1 rad/s²)", unit="deg/s²", low=0.0, high=1e6
    )
    # the smooth laws are designed from what is known of the plant and three rule constants (SmoothDesign)
    rudder_lag_s: float = _key(
        SmoothDesign().rudder_lag_s,
        "smooth",
        "the rudder lag T_delta of the plant: the paper's 1/(s + 1)",
        unit="s",
        low=0.01,
        high=100.0,
    )
    feedback_delay_samples: int = _key(
        SmoothDesign().feedback_delay_samples,
        "smooth",
        "transport delay d of YAW_FEEDBACK (aligns the rudder model with the differenced rate)",
        kind=int,
        low=0,
        high=100,
    )
    yaw_noise_deg: float = _key(
        SmoothDesign().yaw_noise_deg,
        "smooth",
        "IMU yaw noise, 1 sigma: sets the complementary filter T_psi = sigma_psi / sigma_omega",
        unit="deg",
        low=1e-6,
        high=10.0,
    )
    yaw_rate_noise_deg_s: float = _key(
        SmoothDesign().yaw_rate_noise_deg_s, "smooth", "IMU yaw-rate noise, 1 sigma", unit="deg/s", low=1e-6, high=100.0
    )
    lag_inversion: float = _key(
        SmoothDesign().lag_inversion,
        "smooth",
        "T_delta / T_c: how much faster the closed "
        "rudder loop is than the lag (rule: the largest integer whose noise-driven command "
        "change stays below half the RUDDER_CMD quantum)",
        low=1.0,
        high=20.0,
    )
    separation: float = _key(
        SmoothDesign().separation,
        "smooth",
        "lambda / omega_s: the surface a factor this slower than the reaching loop (time-scale separation)",
        low=1.0,
        high=50.0,
    )
    rho_margin: float = _key(
        SmoothDesign().rho_margin,
        "smooth",
        "|K| r_delta / rho: margin of the reaching law against the rudder slew it can count on",
        low=1.0,
        high=100.0,
    )
    # tde-preview's motion plan (firmware_py.control.plan)
    move_weight: float = _key(
        PlanSettings().mu,
        "preview",
        "mu: how much squared tracking error one degree of "
        "rudder travel is worth, relative to the reference's own mean square over delta_max",
        low=0.0,
        high=100.0,
        low_open=True,
    )
    plan_margin: float = _key(
        PlanSettings().margin,
        "preview",
        "the plan's command stays within this share of the rudder limit: the feedback's room",
        low=0.1,
        high=1.0,
    )
    plan_block_s: float = _key(
        PlanSettings().block_s,
        "preview",
        "spacing of the plan's command knots (the command "
        "ramps between them); a reference period must be a whole number of them",
        unit="s",
        low=0.01,
        high=1.0,
    )
    plan_entry_s: float = _key(
        PlanSettings().entry_s,
        "preview",
        "the plan from the state tracking starts in joins the periodic orbit after at least this long",
        unit="s",
        low=0.5,
        high=60.0,
    )
    plan_references: str = _key(
        "none",
        "preview",
        "generated references whose plans are made at start-up, "
        "before READY=1 (a CTRL_CMD selecting one then follows its plan at once): none, one of "
        "a-d, or all",
        choices=("none", *REFERENCES, "all"),
        bus=CHANGE_RESTART,  # made at start-up
    )
    plan_latency_s: float = _key(
        1.0,
        "preview",
        "a plan requested while running (a CTRL_CMD selecting a generated "
        "reference not made at start-up) is made off the control task and taken up this "
        "long after the request (reference time), or at the first tick after it is ready if "
        "later; until then the law tracks with the smooth law's loops",
        unit="s",
        low=0.001,
        high=600.0,
        bus=CHANGE_RESTART,
    )

    # system identification (SYSID_CMD): the cap of every excitation, and one the controller starts itself
    sysid_max_amplitude_deg: float = _key(
        SYSID_DEFAULTS["amplitude_deg"],
        "sysid",
        "largest excitation amplitude added to the rudder command; a larger request (SYSID_AMPLITUDE) is capped here",
        unit="deg",
        low=0.0,
        high=_SYSID_AMPLITUDE_RANGE_DEG,
        low_open=True,
    )
    sysid_signal: str = _key(
        SYSID_NONE,
        "sysid",
        "an excitation the controller starts itself, once, after "
        "sysid_start_s of TRACKING (none: only SYSID_CMD starts one)",
        choices=(SYSID_NONE, *SYSID_SIGNALS),
    )
    sysid_amplitude_deg: float = _key(
        SYSID_DEFAULTS["amplitude_deg"],
        "sysid",
        "its amplitude (peak, at most sysid_max_amplitude_deg)",
        unit="deg",
        low=0.0,
        high=_SYSID_AMPLITUDE_RANGE_DEG,
        low_open=True,
    )
    sysid_f_start_hz: float = _key(
        SYSID_DEFAULTS["f_start_hz"],
        "sysid",
        "its lowest frequency (chirp start, multisine's lowest line, PRBS period)",
        unit="Hz",
        low=0.0,
        high=_SYSID_F_RANGE_HZ,
        low_open=True,
    )
    sysid_f_end_hz: float = _key(
        SYSID_DEFAULTS["f_end_hz"],
        "sysid",
        "its highest frequency (chirp end, PRBS clock; at most half of rate_hz)",
        unit="Hz",
        low=0.0,
        high=_SYSID_F_RANGE_HZ,
        low_open=True,
    )
    sysid_duration_s: float = _key(
        SYSID_DEFAULTS["duration_s"],
        "sysid",
        "its duration",
        unit="s",
        low=0.0,
        high=_SYSID_DURATION_RANGE_S,
        low_open=True,
    )
    sysid_start_s: float = _key(
        SYSID_DEFAULTS["start_s"], "sysid", "seconds of TRACKING before it starts", unit="s", low=0.0, high=1e6
    )

    # the wire profile of each link (the flight computer's link, CTRL_CMD .. CTRL_STATUS, is always the DBC's)
    actuators: str = _key(
        "dbc",
        "wire",
        "the rudder servos' link: dbc (RUDDER_CMD) or dronecan (one "
        "uavcan.equipment.actuator.ArrayCommand of the four rudders)",
        choices=WIRE_PROFILES,
    )
    attitude: str = _key(
        "dbc",
        "wire",
        "the yaw feedback's link: dbc (YAW_FEEDBACK) or dronecan (uavcan.equipment.ahrs.Solution)",
        choices=WIRE_PROFILES,
    )
    node_id: int = _key(
        10,
        "dronecan",
        "this controller's DroneCAN node id (the source of its ArrayCommands)",
        kind=int,
        low=1,
        high=127,
    )
    ahrs_node_id: int = _key(
        0, "dronecan", "the AHRS node whose ahrs.Solution is the yaw feedback (0: any node)", kind=int, low=0, high=127
    )
    actuator_id_1: int = _key(
        1,
        "dronecan",
        "actuator_id of rudder 1 in the ArrayCommand (ArduPilot: servo index + 1; PX4: 0-based)",
        kind=int,
        low=0,
        high=255,
    )
    actuator_id_2: int = _key(2, "dronecan", "actuator_id of rudder 2", kind=int, low=0, high=255)
    actuator_id_3: int = _key(3, "dronecan", "actuator_id of rudder 3", kind=int, low=0, high=255)
    actuator_id_4: int = _key(4, "dronecan", "actuator_id of rudder 4", kind=int, low=0, high=255)
    command_type: str = _key(
        "unitless",
        "dronecan",
        "unitless: +-1 = rudder_limit_deg (what AP_Periph servo nodes accept); position: radians",
        choices=("unitless", "position"),
    )
    actuator_rate_hz: float = _key(
        400.0,
        "dronecan",
        "ArrayCommand send rate in timer timing (at most rate_hz; "
        "in feedback timing every step answers): servos are fed at 50-400 Hz",
        unit="Hz",
        low=1.0,
        high=10000.0,
    )

    @property
    def actuator_ids(self) -> tuple[int, int, int, int]:
        return (self.actuator_id_1, self.actuator_id_2, self.actuator_id_3, self.actuator_id_4)

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    def smooth_design(self) -> SmoothDesign:
        """What the smooth laws are designed from; their deflection bound is the rudder limit (at most the wire's)."""
        return SmoothDesign(
            self.rudder_lag_s,
            self.feedback_delay_samples,
            min(self.rudder_limit_deg, _RUDDER_RANGE_DEG),
            self.yaw_noise_deg,
            self.yaw_rate_noise_deg_s,
            self.lag_inversion,
            self.separation,
            self.rho_margin,
        )

    def nominal_model(self) -> NominalModel:
        """The controller's model of eq. (1) (the ``[model]`` keys; c = 0.25, C_psi = 1: the project's reading)."""
        return NominalModel(self.k_deg_s2_per_deg, self.q_per_s, self.p_per_s2)

    def sysid_excitation(self) -> Excitation | None:
        """The excitation the controller starts itself (``[sysid]``), or None."""
        if self.sysid_signal == SYSID_NONE:
            return None
        return Excitation(
            self.sysid_signal,
            self.sysid_amplitude_deg,
            self.sysid_f_start_hz,
            self.sysid_f_end_hz,
            self.sysid_duration_s,
        )

    def make_law(self, law: str, dt_s: float | None = None, model: NominalModel | None = None) -> ControlLaw:
        """A fresh law ``law`` (a CLI name) with these gains and this model (default: the ``[model]`` keys); one
        channel on floats (or arrays, by its inputs)."""
        dt = self.period_s if dt_s is None else dt_s
        model = self.nominal_model() if model is None else model
        if law == "tde-ismc":
            return TdeIsmc(model, self.gains(law), dt, self.tde_filter_s)  # type: ignore[arg-type]
        if law == "smc":
            return Smc(model, self.gains(law), dt)  # type: ignore[arg-type]
        if law == "tde-ismc-smooth":
            return TdeIsmcSmooth(model, self.smooth_design(), dt)
        if law == "smc-smooth":
            return SmcSmooth(model, self.smooth_design(), dt)
        if law == "tde-preview":
            return TdePreview(
                model,
                self.smooth_design(),
                dt,
                rudder_rate_limit_deg_s=self.rudder_rate_limit_deg_s,
                plan_settings=self.plan_settings(),
            )
        raise ValueError(f"unknown law {law!r}: choose one of {', '.join(LAW_NAMES)}")

    def planned_references(self) -> tuple[ReferenceSpec, ...]:
        """The generated references whose plans are made before READY=1 (``plan_references``)."""
        names = (
            ()
            if self.plan_references == "none"
            else tuple(REFERENCES)
            if self.plan_references == "all"
            else (self.plan_references,)
        )
        return tuple(REFERENCES[n] for n in names)

    def plan_settings(self) -> PlanSettings:
        """How tde-preview makes its plans."""
        return replace(
            PlanSettings(),
            mu=self.move_weight,
            margin=self.plan_margin,
            block_s=self.plan_block_s,
            entry_s=self.plan_entry_s,
        )

    def rudder_limits(self, resolution_deg: float = 0.0) -> RudderLimits:
        """The configured rudder limits, with a wire quantum (0: none)."""
        return RudderLimits(self.rudder_limit_deg, self.rudder_rate_limit_deg_s, resolution_deg)

    def gains(self, law: str) -> TdeIsmcGains | SmcGains | None:
        """The gains of law ``law`` (a CLI name) that may change while it runs (``[gains]``), None for a law whose
        parameters are all designed at its construction (the smooth laws, tde-preview)."""
        if law == "tde-ismc":
            return TdeIsmcGains(self.k_sigma, self.k_i, self.k_n)
        if law == "smc":
            return SmcGains(self.k_s, self.k_dot)
        return None


def _keys() -> dict[str, Key]:
    out = {}
    for f in fields(ControllerSettings):
        section, doc, spec = f.metadata["key"]
        spec = dict(spec)
        kind = str if "choices" in spec else spec.pop("kind", float)
        bus = spec.pop("bus", _SECTION_CHANGE[section] if kind is not tuple else "")
        out[f.name] = Key(f.name, section, doc, kind=kind, bus=bus, **spec)
    return out


KEYS: dict[str, Key] = _keys()


def check(name: str, value: Any) -> Any:
    """``value`` as the type of key ``name`` if it is allowed, else ``ConfigError`` naming the key and range."""
    key = KEYS[name]
    where = f"[{key.section}] {name} = {value!r}"
    if key.choices:
        if value not in key.choices:
            raise ConfigError(f"{where}: allowed values are {', '.join(key.choices)}")
        return value
    if key.kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: allowed {key.allowed()}")
        return value
    if key.kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: allowed {key.allowed()}")
        return value
    if key.kind is tuple:  # a list of whole numbers in the range
        if not isinstance(value, list | tuple) or not all(
            isinstance(v, int) and not isinstance(v, bool) and key.low <= v <= key.high for v in value
        ):
            raise ConfigError(f"{where}: allowed {key.allowed()}")
        return tuple(sorted(set(value)))
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            raise ConfigError(f"{where}: must be a number, allowed {key.allowed()}") from None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{where}: must be a number, allowed {key.allowed()}")
    if key.kind is int and not float(value).is_integer():
        raise ConfigError(f"{where}: must be a whole number, allowed {key.allowed()}")
    above_low = value > key.low if key.low_open else value >= key.low
    if math.isnan(value) or not above_low or value > key.high or (key.nonzero and value == 0):
        raise ConfigError(f"{where}: allowed range is {key.allowed()}")
    return int(value) if key.kind is int else float(value)


def load_toml(path: Path) -> dict[str, Any]:
    """Read a TOML file into flat ``{key: value}``, refusing unknown sections and keys (errors name the file)."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")  # pragma: no mutate: codec names ignore case ("UTF-8" is the same)
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist") from None
    except IsADirectoryError:
        raise ConfigError(f"config file {path} is a directory, not a TOML file") from None
    except PermissionError:
        raise ConfigError(f"config file {path} cannot be read (permission denied)") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config file {path} is not UTF-8 text (byte {exc.start}): is it a TOML file?") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from None
    flat: dict[str, Any] = {}
    for section, table in data.items():
        if section not in SECTIONS:
            raise ConfigError(f"unknown section [{section}] in {path}: allowed are {', '.join(SECTIONS)}")
        if not isinstance(table, dict):
            raise ConfigError(
                f"{section} = {table!r} in {path}: {section} must be a section [{section}] of keys, not a value"
            )
        for name, value in table.items():
            if name not in KEYS or KEYS[name].section != section:
                where = f" (it belongs in [{KEYS[name].section}])" if name in KEYS else ""
                raise ConfigError(f"unknown key {name!r} in [{section}] of {path}{where}")
            flat[name] = value
    return flat


def build(file: Path | None = None, state: dict[str, Any] | None = None, **overrides: Any) -> ControllerSettings:
    """Defaults, then the file, then ``state`` (the parameters a DroneCAN SAVE kept, ``firmware_py.params``), then
    the non-None overrides (command-line flags); all validated."""
    values: dict[str, Any] = load_toml(file) if file else {}
    values.update(state or {})
    values.update({k: v for k, v in overrides.items() if v is not None})
    return validate(replace(ControllerSettings(), **{k: check(k, v) for k, v in values.items()}))


def validate(settings: ControllerSettings) -> ControllerSettings:
    """``settings`` if the keys agree with each other (each one's own range is ``check``'s), else ``ConfigError``."""
    if settings.feedback_timeout_ms < 1000.0 / settings.rate_hz:
        raise ConfigError(
            f"[controller] feedback_timeout_ms = {settings.feedback_timeout_ms:g} is shorter than one "
            f"period at rate_hz = {settings.rate_hz:g} ({1000 / settings.rate_hz:g} ms): every tick "
            "would time out; allowed range is [one period, 60000] ms"
        )
    ids = settings.actuator_ids
    if len(set(ids)) != len(ids):
        raise ConfigError(
            f"[dronecan] actuator_id_1..4 = {list(ids)}: two rudders with one actuator id; allowed are "
            "four different whole numbers in [0, 255]"
        )
    if settings.sysid_signal != SYSID_NONE:
        if settings.sysid_amplitude_deg > settings.sysid_max_amplitude_deg:
            raise ConfigError(
                f"[sysid] sysid_amplitude_deg = {settings.sysid_amplitude_deg:g} is above "
                f"sysid_max_amplitude_deg = {settings.sysid_max_amplitude_deg:g}: allowed range is "
                f"(0, {settings.sysid_max_amplitude_deg:g}] deg"
            )
        if settings.sysid_f_start_hz > settings.sysid_f_end_hz:
            raise ConfigError(
                f"[sysid] sysid_f_start_hz = {settings.sysid_f_start_hz:g} is above sysid_f_end_hz = "
                f"{settings.sysid_f_end_hz:g}: allowed range is (0, sysid_f_end_hz] Hz"
            )
        if settings.sysid_f_end_hz > settings.rate_hz / 2:
            raise ConfigError(
                f"[sysid] sysid_f_end_hz = {settings.sysid_f_end_hz:g} is above half of rate_hz = "
                f"{settings.rate_hz:g} (the highest frequency a {settings.rate_hz:g} Hz command "
                f"carries): allowed range is (0, {min(settings.rate_hz / 2, _SYSID_F_RANGE_HZ):g}] Hz"
            )
    return settings


def describe(settings: ControllerSettings) -> str:
    """The effective settings, one ``[section] key = value unit`` line each, and what the smooth laws derive from
    them (``--check-config``)."""
    lines = []
    for key in KEYS.values():
        value = getattr(settings, key.name)
        lines.append(f"[{key.section}] {key.name} = {value!r}" + (f" {key.unit}" if key.unit else ""))
    derived = settings.smooth_design().parameters(settings.k_deg_s2_per_deg)
    lines.append("smooth laws, derived: " + ", ".join(f"{k} = {v:.6g}" for k, v in derived.items()))
    return "\n".join(lines)


_TOML_HEADER = """\
# duav controller configuration: /etc/duav/controller.toml, read by `duav controller --config`.
# Every key is listed, commented out at its default: the code's defaults apply until a line is uncommented,
# so this file holds only deliberate changes and an upgrade's new defaults are not masked by an old copy.
# Command-line flags of `duav controller` override this file; `duav controller --check-config FILE` checks it.
# An invalid value stops the controller with a message naming the key and its range.
# Generated by `duav controller --print-config` from the key table in firmware_py/config.py."""


def _toml_value(value: Any) -> str:
    """A TOML literal that ``tomllib`` reads back as exactly ``value``."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return "inf" if value == math.inf else repr(value)  # pragma: no mutate: repr(math.inf) is "inf" as well
    if isinstance(value, tuple | list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string (the values here are ASCII)
    raise TypeError(f"no TOML form for {value!r}")


def render_toml(
    settings: ControllerSettings | None = None, given: Collection[str] = (), header: str = _TOML_HEADER
) -> str:
    """The commented example configuration: every key with its meaning, unit, range and default; the keys in
    ``given`` are set (uncommented) to their value in ``settings``, the others stay commented at their default."""
    settings = settings or ControllerSettings()
    defaults = ControllerSettings()
    unknown = sorted(set(given) - set(KEYS))
    if unknown:
        raise ValueError(f"unknown configuration keys {', '.join(unknown)}")
    out = [header]
    for section in SECTIONS:
        out.append(f"\n[{section}]")
        for key in (k for k in KEYS.values() if k.section == section):
            default = _toml_value(getattr(defaults if key.name in given else settings, key.name))
            out.append(f"# {key.doc}")
            out.append(f"# allowed: {key.allowed()}; default: {default}")
            out.append(
                f"{key.name} = {_toml_value(getattr(settings, key.name))}"
                if key.name in given
                else f"# {key.name} = {default}"
            )
            out.append("")
        out.pop()
    return "\n".join(out) + "\n"
