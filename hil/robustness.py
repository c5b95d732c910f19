"""Monte Carlo robustness: the true plant's K, Q, P each scaled by U[1 - spread, 1 + spread], the law unchanged (pure).

The controller keeps the nominal model (the paper's "model-free" claim is exactly this); each draw is one run of
the batch, with its own true plant (``hil.plant.YawPlant`` takes one scale per run). Per draw: the RMSE of the true
yaw, the control total variation of the four rudders, the share of samples a limit changed the command, and
whether it diverged. A draw *tracks* when its RMSE is below the reference's own RMS (better than no control).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from firmware_py.config import ControllerSettings
from firmware_py.control.references import evaluate, get_reference
from hil.faults import Faults
from hil.plant import N_RUDDERS, plant_params
from hil.sim import closed_loop, sim_settings

CHUNK = 200  # draws simulated at once: the batch's histories cost about 0.5 MB per draw per 20 s


def draw_scales(draws: int, seed: int, spread: float) -> npt.NDArray[np.float64]:
    """(draws, 3): the K, Q, P scale of each draw, independent and uniform in [1 - spread, 1 + spread]."""
    rng = np.random.default_rng(seed)
    return rng.uniform(1.0 - spread, 1.0 + spread, size=(draws, 3))


def _percentiles(x: npt.NDArray[np.float64], qs: tuple[int, ...]) -> dict[str, float]:
    return {f"p{q}": float(np.percentile(x, q)) for q in qs}


@dataclass
class Robustness:
    """The statistics of one law over the draws (``as_dict`` is the ``--json`` object)."""

    law: str
    plant: str
    reference: str
    draws: int
    seed: int
    spread: float
    rmse_deg: npt.NDArray[np.float64]  # per draw (inf when diverged)
    control_tv_deg: npt.NDArray[np.float64]
    saturated_share: npt.NDArray[np.float64]
    diverged: npt.NDArray[np.bool_]
    reference_rms_deg: float
    bound_rmse_deg: float | None = None  # the nominal plant's bound at the median control TV, when asked for

    def as_dict(self) -> dict[str, object]:
        def finite(d: dict[str, float]) -> dict[str, float | None]:
            return {k: (v if math.isfinite(v) else None) for k, v in d.items()}

        return {
            "law": self.law,
            "plant": self.plant,
            "reference": self.reference,
            "draws": self.draws,
            "seed": self.seed,
            "spread": self.spread,
            "diverged": int(self.diverged.sum()),
            "tracking_share": float(np.mean(self.rmse_deg < self.reference_rms_deg)),
            "rmse": finite({**_percentiles(self.rmse_deg, (5, 50, 95)), "max": float(np.max(self.rmse_deg))}),
            "control_tv": finite(_percentiles(self.control_tv_deg, (50, 95))),
            "saturated_share": _percentiles(self.saturated_share, (50, 95)),
            **(
                {}
                if self.bound_rmse_deg is None
                else {
                    "bound_rmse": self.bound_rmse_deg,
                    "rmse_over_bound": finite(
                        {k: v / self.bound_rmse_deg for k, v in _percentiles(self.rmse_deg, (50, 95)).items()}
                    ),
                }
            ),
        }

    def text(self) -> str:
        d = self.as_dict()
        r, tv, sat = d["rmse"], d["control_tv"], d["saturated_share"]

        def f(x: object) -> str:
            return "-" if x is None else f"{x:.3f}"

        return (
            f"{self.law:16s} {self.draws} draws, spread ±{100 * self.spread:g} %: diverged {d['diverged']}, "
            f"tracking share {d['tracking_share']:.3f}; RMSE p5 {f(r['p5'])} p50 {f(r['p50'])} "  # type: ignore[index]
            f"p95 {f(r['p95'])} max {f(r['max'])} deg; control TV p50 {f(tv['p50'])} p95 {f(tv['p95'])} deg; "  # type: ignore[index]
            f"saturated share p50 {sat['p50']:.3f} p95 {sat['p95']:.3f}"  # type: ignore[index]
            + (
                ""
                if self.bound_rmse_deg is None
                else f"; RMSE p50 {d['rmse_over_bound']['p50']:.2f}x p95 {d['rmse_over_bound']['p95']:.2f}x the "  # type: ignore[index]
                f"nominal plant's bound at the median TV ({self.bound_rmse_deg:.3f} deg)"
            )
        )


def robustness(
    law: str,
    plant: str = "realistic",
    reference: str = "c",
    *,
    draws: int = 200,
    seed: int = 0,
    spread: float = 0.5,
    settings: ControllerSettings | None = None,
    dt_s: float = 0.001,
    progress: Callable[[float], None] | None = None,
    reference_source: str = "setpoint",
) -> Robustness:
    """Run ``law`` on ``draws`` true plants around the nominal one; ``settings`` default to the plant's servo limits."""
    if not 0 <= spread < 1:
        raise ValueError(f"spread must be in [0, 1) (a scale must stay positive), got {spread}")
    if draws < 1:
        raise ValueError(f"draws must be at least 1, got {draws}")
    params = plant_params(plant, seed=seed)
    settings = settings or sim_settings(params)
    spec = get_reference(reference)
    n = round(spec.horizon_s / dt_s)
    reference_rms = float(np.sqrt(np.mean(np.square(evaluate(spec, np.arange(n) * dt_s)[0]))))
    scales = draw_scales(draws, seed, spread)
    rmse, tv, sat, diverged = (np.empty(draws), np.empty(draws), np.empty(draws), np.empty(draws, dtype=bool))
    for start in range(0, draws, CHUNK):
        chunk = scales[start : start + CHUNK]
        b = len(chunk)

        def chunk_progress(frac: float, start: int = start, b: int = b) -> None:
            if progress is not None:
                progress((start + frac * b) / draws)

        faults = Faults(k_scale=chunk[:, 0], q_scale=chunk[:, 1], p_scale=chunk[:, 2])
        traj = closed_loop(
            law,
            [spec] * b,
            params,
            settings,
            n_steps=n,
            dt_s=dt_s,
            faults=faults,
            progress=chunk_progress,
            reference_source=reference_source,
        )
        with np.errstate(all="ignore"):
            error = traj.yaw_ref_deg - traj.yaw_true_deg
            out = traj.diverged()
            rmse[start : start + b] = np.where(out, math.inf, np.sqrt(np.mean(np.square(error), axis=0)))
            tv[start : start + b] = N_RUDDERS * np.sum(np.abs(np.diff(traj.rudder_deg, axis=0)), axis=0)
            sat[start : start + b] = np.mean(traj.saturated, axis=0)
            diverged[start : start + b] = out
    return Robustness(law, plant, reference, draws, seed, spread, rmse, tv, sat, diverged, reference_rms)
