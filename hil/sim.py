"""Closed-loop simulation without a bus: plant + law + limits + reference, batched over references (pure).

One call runs one law on several references at once (numpy batch axis), with unchanged gains (the paper's
rule). Per sample k: the IMU measurement y_k and the reference r_k go into the law with the command sent at
k - 1, the limits give the command u_k sent at k, which the plant holds for one sample. The law and the
limits are the controller's own (``ControllerSettings.make_law``, ``limit_rudder``): only the representation
differs (arrays of the batch instead of floats). The headline metrics use the error of the true yaw; those of
the error the controller sees, ``e_k = psi_d,k - y_k`` (what crosses the bus in the HIL, so a lockstep run
scores the same), are reported beside them. The two differ where the IMU differs from the vehicle: a sensor lag,
noise, quantisation, a transport delay. ``wire=True`` applies the CAN resolutions of the DBC exactly as the codec does
(reference, feedback and command), so ``duav sim --wire`` equals a lockstep HIL run.

``reference_source``: ``setpoint`` (the default) is the flight computer sending the reference as YAW_SETPOINT, one
sample at a time (on the setpoint grid with ``wire``); ``generated`` is the controller generating it itself (CTRL_CMD
REFERENCE A-D): exact, and known ahead, which the preview law (``tde-preview``) plans on. The error is scored on the
reference as it crosses the bus in both (the plant node sends YAW_SETPOINT for scoring either way).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from firmware_py.config import ControllerSettings
from firmware_py.control.laws import ControlLaw, make_plans
from firmware_py.control.limits import RudderLimits, limit_rudder
from firmware_py.control.quantise import quantise
from firmware_py.control.references import REFERENCE_SOURCES, ReferenceSpec, evaluate, get_reference
from firmware_py.wire import dbc
from firmware_py.wire.messages import FeedbackStatus, RudderCmd, YawFeedback
from hil import metrics as metrics_mod
from hil.faults import Faults
from hil.plant import N_RUDDERS, FloatVehicle, PlantParams, YawPlant, imu_noise, wire_feedback

DIVERGED_YAW_DEG = 1.0e6  # a run whose |yaw| passes this is reported as diverged
RUDDER_SIGNAL = ("RUDDER_CMD", "RUDDER_1")
SETPOINT_SIGNALS = ("YAW_REF", "YAW_RATE_REF", "YAW_ACC_REF")


@dataclass
class RunRecord:
    """Time histories of one run (N samples)."""

    reference: str
    law: str
    dt_s: float
    t_s: npt.NDArray[np.float64]
    yaw_ref_deg: npt.NDArray[np.float64]
    yaw_meas_deg: npt.NDArray[np.float64]
    yaw_true_deg: npt.NDArray[np.float64]
    rudder_deg: npt.NDArray[np.float64]  # (N, 4) as sent
    saturated: npt.NDArray[np.bool_]  # (N, 4)
    diverged: bool

    def metrics(self, yaw: str = "true") -> metrics_mod.Metrics:
        """The run's metrics on the error of the ``true`` yaw (the vehicle's), or of the ``measured`` one (what the
        IMU reports and crosses the bus: a lockstep HIL run scores this one)."""
        if yaw not in ("true", "measured"):
            raise ValueError(f"yaw must be true or measured, got {yaw!r}")
        error = self.yaw_ref_deg - (self.yaw_true_deg if yaw == "true" else self.yaw_meas_deg)
        return metrics_mod.compute(error, self.rudder_deg, self.saturated, self.dt_s)


def sim_settings(params: PlantParams, **overrides: object) -> ControllerSettings:
    """The controller settings a simulation uses: the plant's own servo limits, plus ``overrides``."""
    return replace(
        ControllerSettings(),
        rudder_limit_deg=params.rudder_limit_deg,
        rudder_rate_limit_deg_s=params.rudder_rate_limit_deg_s,
        **overrides,
    )  # type: ignore[arg-type]


def wire_limits(limits: RudderLimits) -> RudderLimits:
    """Controller limits with the ``RUDDER_CMD`` range and resolution of the DBC."""
    return replace(
        limits,
        rudder_limit_deg=min(limits.rudder_limit_deg, dbc.signal_range(*RUDDER_SIGNAL)[1]),
        rudder_resolution_deg=dbc.scale(*RUDDER_SIGNAL),
    )


def wire_reference(ref: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    """The reference on the ``YAW_SETPOINT`` grid of the DBC."""
    return tuple(quantise(x, dbc.scale("YAW_SETPOINT", s)) for s, x in zip(SETPOINT_SIGNALS, ref, strict=True))


@dataclass
class Trajectories:
    """The time histories of a batch of B runs over N samples (all four rudders get the same command)."""

    t_s: npt.NDArray[np.float64]  # (N,)
    yaw_ref_deg: npt.NDArray[np.float64]  # (N, B)
    yaw_meas_deg: npt.NDArray[np.float64]  # (N, B): what the IMU reports
    yaw_rate_meas_deg_s: npt.NDArray[np.float64]  # (N, B): the yaw rate the IMU reports
    yaw_true_deg: npt.NDArray[np.float64]  # (N, B): the vehicle
    rudder_deg: npt.NDArray[np.float64]  # (N, B): the command sent
    saturated: npt.NDArray[np.bool_]  # (N, B): a limit changed it

    def diverged(self) -> npt.NDArray[np.bool_]:
        """(B,): the runs whose true yaw left the finite numbers or passed ``DIVERGED_YAW_DEG``."""
        with np.errstate(invalid="ignore"):
            return ~np.all(np.isfinite(self.yaw_true_deg), axis=0) | (
                np.max(np.abs(np.nan_to_num(self.yaw_true_deg, nan=math.inf)), axis=0) > DIVERGED_YAW_DEG
            )


# The representation is chosen by the batch: below this many vehicles Python floats, one vehicle per loop, beat
# numpy arrays of the batch (a step of the batch costs a few dozen numpy calls of about a microsecond each, nearly
# whatever its size; a vehicle on floats 3-9 us a step); from it on, the arrays. Measured crossover: 12 to 24
# vehicles depending on the law and the plant (README, "Benchmarks").
FLOAT_BATCH_MAX = 16


def on_floats(batch: int, faults: Faults = Faults()) -> bool:
    """Whether a batch of ``batch`` vehicles runs on floats: small, and no stuck rudder (the four channels alike)."""
    return batch < FLOAT_BATCH_MAX and faults.stuck_rudder is None


def _loop(
    ctrl: ControlLaw,
    plant: YawPlant | FloatVehicle,
    limits: RudderLimits,
    ref: tuple,
    sent: object,
    sat: object,
    dt_s: float,
    progress: Callable[[int], None] | None,
    excitation: Sequence[object] | None = None,
    t_ref: Sequence[float] | None = None,
) -> tuple[list, list, list, list, list]:
    """The closed loop, written once: on floats (one vehicle, ``FloatVehicle``) or on arrays (the batch's rows,
    ``YawPlant``). Per sample k: measurement y_k and reference r_k into the law with the command sent at k - 1, the
    excitation e_k added to its raw command (as the controller adds it); the limits give the command u_k sent at k,
    held by the plant on all four rudders for one sample. ``t_ref``: the reference's time of each sample when the
    controller generates it (the law may plan on it), else None."""
    ref_yaw, ref_rate, ref_acc = ref
    n = len(ref_yaw)
    times = [None] * n if t_ref is None else t_ref
    y_meas, r_meas, y_true, u_hist, sat_hist = [0.0] * n, [0.0] * n, [0.0] * n, [0.0] * n, [False] * n
    every = max(1, n // 20)
    law, hold = ctrl.step, plant.step_alike
    yaw, rate = plant.measurement
    for start in range(0, n, every):  # (in 20 parts, for the progress bar)
        for k in range(start, min(start + every, n)):
            y_meas[k] = yaw
            r_meas[k] = rate
            y_true[k] = plant.yaw_deg
            raw = law(yaw, rate, ref_yaw[k], ref_rate[k], ref_acc[k], sent, sat, times[k])
            if excitation is not None:
                raw = raw + excitation[k]
            sent, sat = limit_rudder(raw, sent, limits, dt_s)
            u_hist[k] = sent
            sat_hist[k] = sat
            yaw, rate = hold(sent)
        if progress is not None:
            progress(start)
    return y_meas, r_meas, y_true, u_hist, sat_hist


class DroneCanWire:
    """A ``FloatVehicle`` seen through the DroneCAN profile's links, frame by frame, by the nodes' own codec
    (``firmware_py.wire.profile``): the plant applies the command an ArrayCommand carries (float16), the law gets
    the yaw and rate an ahrs.Solution carries (float16 quaternion and rate); what the profile does not cover stays
    as the DBC wire has it. ``duav sim --wire`` with a DroneCAN profile equals its lockstep HIL run."""

    def __init__(self, vehicle: FloatVehicle, settings: ControllerSettings) -> None:
        from firmware_py.wire.profile import CONTROLLER, PLANT, link_for

        # lockstep: every step's command goes out; the full deflection of a UNITLESS command is the HIL
        # controller's limit (the plant's servo limit within the RUDDER_CMD range: hil.orchestrate)
        feedback = replace(
            settings,
            timing="feedback",
            rudder_limit_deg=min(settings.rudder_limit_deg, dbc.signal_range(*RUDDER_SIGNAL)[1]),
        )
        self.vehicle = vehicle
        self._controller, self._plant = link_for(CONTROLLER, feedback), link_for(PLANT, feedback)
        self._actuators, self._attitude = settings.actuators == "dronecan", settings.attitude == "dronecan"
        self.measurement = self._feedback(vehicle.measurement)
        self.wire_commands: list[float] = []  # the command as each ArrayCommand carried it (what a recording holds)

    @property
    def yaw_deg(self) -> float:
        return self.vehicle.yaw_deg

    def _across(self, frames: list[tuple[int, bytes]] | None, to: object) -> object:
        got = None
        for can_id, data in frames or ():
            got = to.take(can_id, data)  # type: ignore[attr-defined]
        if got is None or not hasattr(got, "message"):
            raise RuntimeError(f"the DroneCAN link refused its own transfer: {got!r}")
        return got.message

    def _feedback(self, m: tuple[float, float]) -> tuple[float, float]:
        if not self._attitude:
            return m
        fb = self._across(self._plant.frames(YawFeedback(m[0], m[1], FeedbackStatus(3))), self._controller)
        return fb.yaw_deg, fb.yaw_rate_deg_s  # type: ignore[attr-defined]

    def step_alike(self, rudder_cmd_deg: float) -> tuple[float, float]:
        u = rudder_cmd_deg
        if self._actuators:
            u = self._across(self._controller.frames(RudderCmd((u, u, u, u))), self._plant).rudder_deg[0]  # type: ignore
        self.wire_commands.append(u)
        self.measurement = self._feedback(self.vehicle.step_alike(u))
        return self.measurement


def closed_loop(
    law: str,
    specs: Sequence[ReferenceSpec],
    params: PlantParams,
    settings: ControllerSettings,
    *,
    n_steps: int,
    dt_s: float = 0.001,
    wire: bool = False,
    faults: Faults = Faults(),
    progress: Callable[[float], None] | None = None,
    floats: bool | None = None,
    reference_source: str = "setpoint",
    excitation_deg: npt.NDArray[np.float64] | None = None,
) -> Trajectories:
    """``law`` on the batch of references ``specs`` for ``n_steps`` samples (faults may carry one value per run).

    ``excitation_deg`` (shape (N,) or (N, B)) is added to the law's raw command before the limits, as the
    controller adds a system-identification excitation (``firmware_py.controller``).

    A small batch runs on Python floats, one vehicle after the other (``FloatVehicle``, the IMU noise drawn for the
    batch as the arrays would draw it); a large one on numpy arrays of the batch (``YawPlant``): ``on_floats``
    chooses, unless ``floats`` says which. The law (``settings.make_law``) and the limits are the same code either
    way.
    """
    if reference_source not in REFERENCE_SOURCES:
        raise ValueError(f"reference_source must be one of {', '.join(REFERENCE_SOURCES)}, got {reference_source!r}")
    N, B = n_steps, len(specs)
    limits = settings.rudder_limits()
    if wire:
        limits = wire_limits(limits)
        if settings.attitude != "dronecan":  # DroneCAN's feedback is float16, not the YAW_FEEDBACK grid (DroneCanWire)
            params = wire_feedback(params)
    t = np.arange(N) * dt_s
    evaluated = {spec: evaluate(spec, t) for spec in dict.fromkeys(specs)}  # each reference once (a Monte Carlo batch
    exact = tuple(np.stack(x, axis=1) for x in zip(*(evaluated[s] for s in specs), strict=True))  # repeats its own)
    scored = wire_reference(exact) if wire else exact  # the reference as YAW_SETPOINT carries it
    generated = reference_source == "generated"
    ref = exact if generated else scored  # a generated reference is the controller's own: exact
    t_ref = t.tolist() if generated else None  # and the law knows its time (tde-preview plans on it)

    def make_law(batch: Sequence[ReferenceSpec]) -> ControlLaw:
        ctrl = settings.make_law(law, dt_s)
        if generated and ctrl.uses_preview:
            if len(set(batch)) != 1:
                raise ValueError(f"{law} plans one reference per batch of arrays; simulate() runs each alone")
            # the simulated flight's reference is the configured one: planned before the run (before READY=1)
            ctrl.preview(batch[0], make_plans(ctrl.plan_request(batch[0])))
        return ctrl

    kinds = (float, float, float, float, bool)  # the histories: measured yaw and rate, true yaw, command, saturated
    excite = (
        None
        if excitation_deg is None
        else np.broadcast_to(np.asarray(excitation_deg, dtype=float).reshape(N, -1), (N, B))
    )
    with np.errstate(all="ignore"):
        dronecan = wire and "dronecan" in (settings.actuators, settings.attitude)
        if dronecan and (floats is False or faults.stuck_rudder is not None):
            raise ValueError("the DroneCAN wire runs each vehicle on floats (no stuck rudder)")
        if dronecan or (on_floats(B, faults) if floats is None else floats):
            scales = np.broadcast_arrays(faults.k_scale, faults.q_scale, faults.p_scale, np.zeros(B))[:3]
            noise = imu_noise(params, N + 1, B)
            runs = []
            for b in range(B):
                vehicle = FloatVehicle(
                    params,
                    dt_s,
                    replace(
                        faults, k_scale=float(scales[0][b]), q_scale=float(scales[1][b]), p_scale=float(scales[2][b])
                    ),
                    noise=tuple(None if n is None else n[b] for n in noise),
                )  # type: ignore

                def part(k: int, b: int = b) -> None:
                    if progress is not None:
                        progress((b * N + k) / (B * N))

                seen = DroneCanWire(vehicle, settings) if dronecan else vehicle
                runs.append(
                    _loop(
                        make_law([specs[b]]),
                        seen,
                        limits,
                        tuple(x[:, b].tolist() for x in ref),
                        0.0,
                        False,
                        dt_s,
                        part,
                        None if excite is None else excite[:, b].tolist(),
                        t_ref,
                    )
                )
                if isinstance(seen, DroneCanWire):  # the command sent: what crossed the bus (float16)
                    runs[-1] = (*runs[-1][:3], seen.wire_commands, runs[-1][4])
            histories = [
                np.stack([np.fromiter(run[i], kind, N) for run in runs], axis=1) for i, kind in enumerate(kinds)
            ]
        else:
            plant = YawPlant(params, dt_s, batch_shape=(B,), faults=faults)

            def whole(k: int) -> None:
                if progress is not None:
                    progress(k / N)

            run = _loop(
                make_law(specs), plant, limits, ref, np.zeros(B), np.zeros(B, dtype=bool), dt_s, whole, excite, t_ref
            )
            histories = [np.array(rows, dtype=kind).reshape(N, B) for rows, kind in zip(run, kinds, strict=True)]
    if progress is not None:
        progress(1.0)
    return Trajectories(t, scored[0], *histories)


def simulate(
    law: str,
    references: Sequence[str | ReferenceSpec],
    params: PlantParams,
    settings: ControllerSettings | None = None,
    *,
    dt_s: float = 0.001,
    duration_s: float | None = None,
    wire: bool = False,
    faults: Faults = Faults(),
    progress: Callable[[float], None] | None = None,
    reference_source: str = "setpoint",
) -> list[RunRecord]:
    """Run ``law`` on each reference (batched); ``duration_s`` overrides every reference's horizon.

    ``settings`` default to ``sim_settings(params)``: the controller's defaults with the plant's servo limits.
    """
    settings = settings or sim_settings(params)
    specs = [get_reference(r) if isinstance(r, str) else r for r in references]
    n_steps = [round((duration_s if duration_s is not None else s.horizon_s) / dt_s) for s in specs]
    traj = closed_loop(
        law,
        specs,
        params,
        settings,
        n_steps=max(n_steps),
        dt_s=dt_s,
        wire=wire,
        faults=faults,
        progress=progress,
        reference_source=reference_source,
    )
    out = []
    for b, (spec, n) in enumerate(zip(specs, n_steps, strict=True)):
        yt = traj.yaw_true_deg[:n, b]
        diverged = bool(
            not np.all(np.isfinite(yt)) or np.max(np.abs(np.nan_to_num(yt, nan=math.inf))) > DIVERGED_YAW_DEG
        )
        out.append(
            RunRecord(
                spec.name,
                law,
                dt_s,
                traj.t_s[:n],
                traj.yaw_ref_deg[:n, b],
                traj.yaw_meas_deg[:n, b],
                yt,
                traj.rudder_deg[:n, b, None].repeat(N_RUDDERS, axis=1),
                traj.saturated[:n, b, None].repeat(N_RUDDERS, axis=1),
                diverged,
            )
        )
    return out
