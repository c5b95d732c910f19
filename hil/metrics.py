"""Tracking and effort metrics on 1 kHz samples (pure functions; the horizon is the samples given).

With error samples e_k = psi_d(t_k) - psi(t_k), t_k = k dt, k = 0..N-1 (horizon N dt):
- RMSE = sqrt(mean(e_k²)) [deg]
- ITAE = sum_k t_k |e_k| dt [deg s²]  (eq. (13), rectangle rule)
- IAE = sum_k |e_k| dt [deg s]
- max |e| [deg]
- control total variation = sum_k sum_i |tau_k,i - tau_k-1,i| over the four rudders [deg] (chattering)
- saturated share = fraction of samples with any rudder limited [-]
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import numpy.typing as npt

UNITS = {
    "rmse": "deg",
    "itae": "deg*s^2",
    "iae": "deg*s",
    "max_abs_error": "deg",
    "control_tv": "deg (sum over the four rudders)",
    "saturated_share": "fraction of samples",
    "horizon_s": "s",
}


@dataclass(frozen=True)
class Metrics:
    rmse: float
    itae: float
    iae: float
    max_abs_error: float
    control_tv: float
    saturated_share: float
    horizon_s: float

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def rmse(e: npt.ArrayLike, axis: int = -1) -> npt.NDArray[np.float64]:
    return np.sqrt(np.mean(np.square(e), axis=axis))


def itae(e: npt.ArrayLike, dt_s: float, axis: int = -1) -> npt.NDArray[np.float64]:
    e = np.moveaxis(np.asarray(e, dtype=float), axis, -1)
    t = np.arange(e.shape[-1]) * dt_s
    return np.sum(t * np.abs(e), axis=-1) * dt_s


def iae(e: npt.ArrayLike, dt_s: float, axis: int = -1) -> npt.NDArray[np.float64]:
    return np.sum(np.abs(e), axis=axis) * dt_s


def control_tv(tau: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Total variation of rudder commands of shape (..., N, 4), summed over samples and rudders [deg]."""
    return np.sum(np.abs(np.diff(np.asarray(tau, dtype=float), axis=-2)), axis=(-2, -1))


def compute(error_deg: npt.ArrayLike, rudder_deg: npt.ArrayLike, saturated: npt.ArrayLike, dt_s: float) -> Metrics:
    """All metrics of one run: error (N,), rudder commands (N, 4), saturated flags (N, 4) or (N,)."""
    e = np.asarray(error_deg, dtype=float)
    sat = np.asarray(saturated, dtype=bool)
    if sat.ndim == 2:
        sat = sat.any(axis=-1)
    return Metrics(
        rmse=float(rmse(e)),
        itae=float(itae(e, dt_s)),
        iae=float(iae(e, dt_s)),
        max_abs_error=float(np.max(np.abs(e))) if e.size else 0.0,
        control_tv=float(control_tv(rudder_deg)),
        saturated_share=float(np.mean(sat)) if sat.size else 0.0,
        horizon_s=e.size * dt_s,
    )
