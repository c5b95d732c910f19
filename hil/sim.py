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
from firmware_py.control.limits import RudderLimits, limit_rudder
from firmware_py.control.quantise import quantise
from firmware_py.control.references import REFERENCE_SOURCES, ReferenceSpec, evaluate, get_reference
from firmware_py.wire import dbc
from hil import metrics as metrics_mod
from hil.faults import Faults
from hil.plant import N_RUDDERS, PlantParams, YawPlant, wire_feedback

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
    return replace(ControllerSettings(), rudder_limit_deg=params.rudder_limit_deg,
                   rudder_rate_limit_deg_s=params.rudder_rate_limit_deg_s, **overrides)  # type: ignore[arg-type]


def wire_limits(limits: RudderLimits) -> RudderLimits:
    """Controller limits with the ``RUDDER_CMD`` range and resolution of the DBC."""
    return replace(limits, rudder_limit_deg=min(limits.rudder_limit_deg, dbc.signal_range(*RUDDER_SIGNAL)[1]),
                   rudder_resolution_deg=dbc.scale(*RUDDER_SIGNAL))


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
                np.max(np.abs(np.nan_to_num(self.yaw_true_deg, nan=math.inf)), axis=0) > DIVERGED_YAW_DEG)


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
    reference_source: str = "setpoint",
    excitation_deg: npt.NDArray[np.float64] | None = None,
) -> Trajectories:
    """``law`` on the batch of references ``specs`` for ``n_steps`` samples (faults may carry one value per run).

    ``excitation_deg`` (shape (N,) or (N, B)) is added to the law's raw command before the limits, as the
    controller adds a system-identification excitation (``firmware_py.controller``)."""
    if reference_source not in REFERENCE_SOURCES:
        raise ValueError(f"reference_source must be one of {', '.join(REFERENCE_SOURCES)}, got {reference_source!r}")
    N, B = n_steps, len(specs)
    limits = settings.rudder_limits()
    if wire:
        limits = wire_limits(limits)
    plant = YawPlant(wire_feedback(params) if wire else params, dt_s, batch_shape=(B,), faults=faults)
    ctrl = settings.make_law(law, dt_s)
    t = np.arange(N) * dt_s
    exact = tuple(np.stack(x, axis=1) for x in zip(*(evaluate(s, t) for s in specs), strict=True))
    scored = wire_reference(exact) if wire else exact  # the reference as YAW_SETPOINT carries it
    generated = reference_source == "generated"
    ref_yaw, ref_rate, ref_acc = exact if generated else scored
    if generated and ctrl.uses_preview:
        if len({s.name for s in specs}) != 1:
            raise ValueError(f"{law} plans one reference per batch; simulate() runs each reference alone")
        ctrl.preview(specs[0])
    y_meas, y_true, u_hist, r_meas = np.empty((N, B)), np.empty((N, B)), np.empty((N, B)), np.empty((N, B))
    sat_hist = np.empty((N, B), dtype=bool)
    every = max(1, N // 20)
    sent = np.zeros(B)  # one channel's command, sent on all four rudders
    sat = np.zeros(B, dtype=bool)
    with np.errstate(all="ignore"):
        yaw, rate = plant.measurement
        for k in range(N):
            y_meas[k] = yaw
            r_meas[k] = rate
            y_true[k] = plant.yaw_deg
            raw = ctrl.step(yaw, rate, ref_yaw[k], ref_rate[k], ref_acc[k], sent, sat, t[k] if generated else None)
            if excitation_deg is not None:
                raw = raw + excitation_deg[k]
            sent, sat = limit_rudder(raw, sent, limits, dt_s)
            u_hist[k] = sent
            sat_hist[k] = sat
            yaw, rate = plant.step(sent[:, None].repeat(N_RUDDERS, axis=1))
            if progress is not None and k % every == 0:
                progress(k / N)
    if progress is not None:
        progress(1.0)
    return Trajectories(t, scored[0], y_meas, r_meas, y_true, u_hist, sat_hist)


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
    if reference_source == "generated" and settings.make_law(law, dt_s).uses_preview and len(specs) > 1:
        out: list[RunRecord] = []  # a plan per reference: one run each
        for i, spec in enumerate(specs):
            part = None if progress is None else (lambda f, i=i: progress((i + f) / len(specs)))
            out += simulate(law, [spec], params, settings, dt_s=dt_s, duration_s=duration_s, wire=wire,
                            faults=faults, progress=part, reference_source=reference_source)
        return out
    traj = closed_loop(law, specs, params, settings, n_steps=max(n_steps), dt_s=dt_s, wire=wire, faults=faults,
                       progress=progress, reference_source=reference_source)
    out = []
    for b, (spec, n) in enumerate(zip(specs, n_steps, strict=True)):
        yt = traj.yaw_true_deg[:n, b]
        diverged = bool(not np.all(np.isfinite(yt))
                        or np.max(np.abs(np.nan_to_num(yt, nan=math.inf))) > DIVERGED_YAW_DEG)
        out.append(RunRecord(spec.name, law, dt_s, traj.t_s[:n], traj.yaw_ref_deg[:n, b], traj.yaw_meas_deg[:n, b],
                             yt, traj.rudder_deg[:n, b, None].repeat(N_RUDDERS, axis=1),
                             traj.saturated[:n, b, None].repeat(N_RUDDERS, axis=1), diverged))
    return out
