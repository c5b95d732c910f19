"""Rudder command limits applied between the control law and the bus (pure functions).

The order is fixed and documented because the TDE law feeds back what was *sent*:
1. rate limit        |tau_k - tau_{k-1}| <= rate_limit_deg_s * dt
2. deflection limit  |tau| <= deflection_limit_deg (after the rate limit, so it holds even when the previous
                     command lay outside a limit that was tightened since; with a previous command inside
                     the limit the two clips commute)
3. wire resolution   tau rounded to the ``RUDDER_CMD`` quantum (0.01 deg), as the CAN codec will,
   with the deflection limit re-applied so the quantised value never leaves the representable range.
A non-finite raw command (a diverged law) is replaced by neutral (0 deg) and marked saturated: NaN is
never sent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from firmware_py.quantise import quantise


@dataclass(frozen=True)
class RudderLimits:
    """Limits of the four rudder commands.

    deflection_deg: largest |rudder_cmd| [deg] (inf: none); the CAN contract can carry ±40.95 deg.
    rate_deg_s: largest |d rudder_cmd / dt| [deg/s] (inf: none).
    resolution_deg: wire quantum [deg] (0: no quantisation); ``RUDDER_CMD`` uses 0.01 deg.
    """

    deflection_deg: float = math.inf
    rate_deg_s: float = math.inf
    resolution_deg: float = 0.0

    def __post_init__(self) -> None:
        if not self.deflection_deg > 0:
            raise ValueError(f"deflection_deg must be > 0 deg, got {self.deflection_deg}")
        if not self.rate_deg_s > 0:
            raise ValueError(f"rate_deg_s must be > 0 deg/s, got {self.rate_deg_s}")
        if not (self.resolution_deg >= 0 and math.isfinite(self.resolution_deg)):
            raise ValueError(f"resolution_deg must be a finite value >= 0 deg, got {self.resolution_deg}")


def grid_edge(limit: float, resolution: float) -> float:
    """The largest value on the wire grid (``n * resolution``, as the decoder computes it) that is <= limit."""
    n = math.floor(limit / resolution)
    while n * resolution > limit:
        n -= 1
    return n * resolution


def _clip(x: npt.NDArray[np.float64], low, high):
    return np.minimum(np.maximum(x, low), high)


def limit_rudder(
    raw_deg: npt.NDArray[np.float64],
    previous_deg: npt.NDArray[np.float64],
    limits: RudderLimits,
    dt_s: float,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
    """Apply the limits to ``raw_deg`` given the previously sent command; return (sent_deg, saturated)."""
    raw_deg = np.asarray(raw_deg, dtype=float)
    finite = np.isfinite(raw_deg)
    if not finite.all():  # a diverged law: neutral where not finite, marked saturated
        cmd, saturated = limit_rudder(np.where(finite, raw_deg, 0.0), previous_deg, limits, dt_s)
        return cmd, saturated | ~finite
    cmd = raw_deg
    if math.isfinite(limits.rate_deg_s):
        step = limits.rate_deg_s * dt_s
        cmd = _clip(cmd, previous_deg - step, previous_deg + step)
    if math.isfinite(limits.deflection_deg):
        cmd = _clip(cmd, -limits.deflection_deg, limits.deflection_deg)
    if limits.resolution_deg > 0:
        cmd = np.asarray(quantise(cmd, limits.resolution_deg))
        if math.isfinite(limits.deflection_deg):
            edge = grid_edge(limits.deflection_deg, limits.resolution_deg)
            cmd = _clip(cmd, -edge, edge)
    if cmd is raw_deg:  # no limit is active: nothing changed, nothing saturated
        return raw_deg.copy(), np.zeros(raw_deg.shape, dtype=bool)
    return cmd, np.abs(cmd - raw_deg) > 0.5 * limits.resolution_deg + 1e-12
