"""Closed-loop simulation without a bus: plant + law + reference, batched over references (pure).

One call runs one law on several references at once (numpy batch axis), with unchanged gains (the
paper's rule). Per sample k: the IMU measurement y_k and the reference r_k go into the law, the law's
sent command u_k is held for one sample, the plant advances. Metrics use the error the controller sees,
``e_k = psi_d,k - y_k`` (what crosses the bus in the HIL, so a lockstep run scores the same), and the true
yaw error is reported beside it. ``wire=True`` applies the CAN resolutions exactly as the codec does
(reference, feedback and command), so ``duav sim --wire`` equals a lockstep HIL run.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from firmware_py import metrics as metrics_mod
from firmware_py.laws import DEFAULT_TDE_FILTER_S, SmcGains, TdeIsmcGains, make_law
from firmware_py.quantise import quantise
from firmware_py.references import ReferenceSpec, evaluate, get_reference
from firmware_py.safety import RudderLimits
from firmware_py.signals import YawReference
from hil.plant import WIRE_YAW_RATE_RESOLUTION_DEG_S, WIRE_YAW_RESOLUTION_DEG, PlantParams, YawPlant

DIVERGED_YAW_DEG = 1.0e6  # a run whose |yaw| passes this is reported as diverged


@dataclass(frozen=True)
class WireResolution:
    """CAN resolutions (dbc/duav.dbc; tests check they equal the DBC's scales)."""

    yaw_ref_deg: float = 0.001
    yaw_rate_ref_deg_s: float = 0.01
    yaw_acc_ref_deg_s2: float = 0.1
    rudder_deg: float = 0.01
    rudder_range_deg: float = 40.95


WIRE = WireResolution()


@dataclass(frozen=True)
class ControllerConfig:
    """What the controller adds around the law: its limits and the TDE estimate's low-pass."""

    limits: RudderLimits = field(default_factory=RudderLimits)
    tde_filter_s: float = DEFAULT_TDE_FILTER_S
    tde_ismc_gains: TdeIsmcGains = field(default_factory=TdeIsmcGains)
    smc_gains: SmcGains = field(default_factory=SmcGains)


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

    def metrics(self) -> metrics_mod.Metrics:
        error = self.yaw_ref_deg - self.yaw_meas_deg
        return metrics_mod.compute(error, self.rudder_deg, self.saturated, self.dt_s)

    def rmse_true(self) -> float:
        return float(metrics_mod.rmse(self.yaw_ref_deg - self.yaw_true_deg))


def wire_plant(params: PlantParams) -> PlantParams:
    """The plant with its IMU output on the CAN grid (idempotent)."""
    return replace(params, yaw_resolution_deg=WIRE_YAW_RESOLUTION_DEG,
                   yaw_rate_resolution_deg_s=WIRE_YAW_RATE_RESOLUTION_DEG_S)


def wire_limits(limits: RudderLimits) -> RudderLimits:
    """Controller limits with the ``RUDDER_CMD`` range and resolution."""
    return replace(limits, deflection_deg=min(limits.deflection_deg, WIRE.rudder_range_deg),
                   resolution_deg=WIRE.rudder_deg)


def wire_reference(r: YawReference) -> YawReference:
    return YawReference(
        quantise(r.yaw_deg, WIRE.yaw_ref_deg),
        quantise(r.yaw_rate_deg_s, WIRE.yaw_rate_ref_deg_s),
        quantise(r.yaw_acc_deg_s2, WIRE.yaw_acc_ref_deg_s2),
    )


def simulate(
    law: str,
    references: Sequence[str | ReferenceSpec],
    params: PlantParams,
    controller: ControllerConfig = ControllerConfig(),
    *,
    dt_s: float = 0.001,
    duration_s: float | None = None,
    wire: bool = False,
    progress: Callable[[float], None] | None = None,
) -> list[RunRecord]:
    """Run ``law`` on each reference (batched); ``duration_s`` overrides every reference's horizon."""
    specs = [get_reference(r) if isinstance(r, str) else r for r in references]
    horizons = [duration_s if duration_s is not None else s.horizon_s for s in specs]
    n_steps = [round(h / dt_s) for h in horizons]
    N, B = max(n_steps), len(specs)
    limits = wire_limits(controller.limits) if wire else controller.limits
    plant = YawPlant(wire_plant(params) if wire else params, dt_s, batch_shape=(B,))
    ctrl = make_law(law, dt_s=dt_s, limits=limits, batch_shape=(B,), tde_filter_s=controller.tde_filter_s,
                    tde_ismc_gains=controller.tde_ismc_gains, smc_gains=controller.smc_gains)
    t = np.arange(N) * dt_s
    refs = [evaluate(s, t) for s in specs]
    ref = YawReference(*(np.stack([getattr(r, f) for r in refs], axis=1)
                         for f in ("yaw_deg", "yaw_rate_deg_s", "yaw_acc_deg_s2")))
    if wire:
        ref = wire_reference(ref)
    y_meas = np.empty((N, B))
    u_hist = np.empty((N, B, 4))
    sat_hist = np.empty((N, B, 4), dtype=bool)
    states = []  # the plant's state arrays (each step makes a new one); the true yaw is summed at the end
    every = max(1, N // 20)
    # The hot loop uses the array-level entry points (``step_arrays``, ``advance``): the same computation
    # as ``ctrl.step(YawMeasurement, YawReference)`` / ``plant.step`` without per-step dataclasses.
    ref_yaw, ref_rate, ref_acc = ref.yaw_deg, ref.yaw_rate_deg_s, ref.yaw_acc_deg_s2
    ctrl_step, plant_advance, keep_state = ctrl.step_arrays, plant.advance, states.append
    with np.errstate(all="ignore"):
        yaw, rate = plant.measured
        for k in range(N):
            y_meas[k] = yaw
            keep_state(plant.state)
            sent, _, sat = ctrl_step(yaw, rate, ref_yaw[k], ref_rate[k], ref_acc[k])
            u_hist[k] = sent
            sat_hist[k] = sat
            yaw, rate = plant_advance(sent)
            if progress is not None and k % every == 0:
                progress(k / N)
        y_true = np.add.reduce(np.array(states)[..., 0], axis=-1)  # (N, B), = plant.yaw_deg at each step
    if progress is not None:
        progress(1.0)
    out = []
    for b, spec in enumerate(specs):
        n = n_steps[b]
        yt = y_true[:n, b]
        diverged = bool(not np.all(np.isfinite(yt))
                        or np.max(np.abs(np.nan_to_num(yt, nan=math.inf))) > DIVERGED_YAW_DEG)
        out.append(RunRecord(spec.name, law, dt_s, t[:n], ref.yaw_deg[:n, b], y_meas[:n, b], yt,
                             u_hist[:n, b], sat_hist[:n, b], diverged))
    return out
