"""Rudder command limits applied between the control law and the bus (pure; on floats or numpy arrays).

Each command is limited against the previous command *sent*, whatever came before it (a law switch, a
recovery from FAILSAFE, ARM -> TRACK, a tightened limit), in a fixed order, because the TDE law feeds back
what was sent:

1. rate limit        abs(tau_k - tau_{k-1}) <= rudder_rate_limit_deg_s * dt
2. deflection limit  abs(tau) <= rudder_limit_deg (after the rate limit, so it holds even when the previous
                     command lay outside a limit that was tightened since; with a previous command inside
                     the limit the two clips commute)
3. wire resolution   tau rounded to the ``RUDDER_CMD`` quantum, as the CAN codec will, with the deflection
                     limit re-applied so the quantised value never leaves the representable range.

A non-finite raw command (a diverged law) is replaced by neutral (0 deg) and marked saturated: NaN is never
sent. Going *to* neutral outside TRACKING is the controller's decision and is immediate (not rate limited):
neutral is the safe state and must not wait for a slew.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from firmware_py.control.quantise import quantise


@dataclass(frozen=True)
class RudderLimits:
    """Limits of the four rudder commands.

    rudder_limit_deg: largest abs(tau) [deg] (inf: none).
    rudder_rate_limit_deg_s: largest abs(d tau / dt) [deg/s] (inf: none).
    rudder_resolution_deg: wire quantum [deg] (0: no quantisation).
    """

    rudder_limit_deg: float = math.inf
    rudder_rate_limit_deg_s: float = math.inf
    rudder_resolution_deg: float = 0.0
    grid_edge_deg: float = field(init=False, repr=False, compare=False)  # the largest wire command within the limit
    # which limits are active, decided once (per command they are three comparisons saved)
    rate_limited: bool = field(init=False, repr=False, compare=False)
    deflection_limited: bool = field(init=False, repr=False, compare=False)
    limited: bool = field(init=False, repr=False, compare=False)  # any of the three: else a command passes as it is

    def __post_init__(self) -> None:
        if not self.rudder_limit_deg > 0:
            raise ValueError(f"rudder_limit_deg must be > 0 deg, got {self.rudder_limit_deg}")
        if not self.rudder_rate_limit_deg_s > 0:
            raise ValueError(f"rudder_rate_limit_deg_s must be > 0 deg/s, got {self.rudder_rate_limit_deg_s}")
        if not (self.rudder_resolution_deg >= 0 and math.isfinite(self.rudder_resolution_deg)):
            raise ValueError(f"rudder_resolution_deg must be a finite value >= 0 deg, got {self.rudder_resolution_deg}")
        edge = (
            grid_edge(self.rudder_limit_deg, self.rudder_resolution_deg)
            if self.rudder_resolution_deg > 0 and math.isfinite(self.rudder_limit_deg)
            else self.rudder_limit_deg
        )
        object.__setattr__(self, "grid_edge_deg", edge)
        object.__setattr__(self, "rate_limited", math.isfinite(self.rudder_rate_limit_deg_s))
        object.__setattr__(self, "deflection_limited", math.isfinite(self.rudder_limit_deg))
        object.__setattr__(
            self, "limited", self.rate_limited or self.deflection_limited or self.rudder_resolution_deg > 0
        )


def grid_edge(limit: float, resolution: float) -> float:
    """The largest value on the wire grid (``n * resolution``, as the decoder computes it) that is <= limit."""
    n = math.floor(limit / resolution)
    while n * resolution > limit:
        n -= 1
    return n * resolution


def _clip_array(x: Any, low: Any, high: Any) -> Any:
    return np.minimum(np.maximum(x, low), high)


def _clip_float(x: float, low: float, high: float) -> float:
    return min(max(x, low), high)


def limit_rudder(raw_deg: Any, previous_deg: Any, limits: RudderLimits, dt_s: float) -> tuple[Any, Any]:
    """``(sent_deg, saturated)``: ``raw_deg`` limited against the previously sent command.

    Floats in, floats out (one rudder, or all four when they are commanded alike); arrays in, arrays out.
    ``saturated`` is true where a limit changed the value by more than half a wire quantum.
    """
    if isinstance(raw_deg, np.ndarray):
        finite = np.isfinite(raw_deg)
        if not finite.all():  # a diverged law: neutral where not finite, marked saturated
            cmd, saturated = limit_rudder(np.where(finite, raw_deg, 0.0), previous_deg, limits, dt_s)
            return cmd, saturated | ~finite
        if not limits.limited:  # nothing to limit: nothing changed, nothing saturated
            return raw_deg.copy(), np.zeros(raw_deg.shape, dtype=bool)
        clip = _clip_array
    elif not math.isfinite(raw_deg):
        return limit_rudder(0.0, previous_deg, limits, dt_s)[0], True
    elif not limits.limited:
        return raw_deg, False
    else:
        clip = _clip_float
    cmd = raw_deg
    if limits.rate_limited:  # 1.
        step = limits.rudder_rate_limit_deg_s * dt_s
        cmd = clip(cmd, previous_deg - step, previous_deg + step)
    if limits.deflection_limited:  # 2.
        cmd = clip(cmd, -limits.rudder_limit_deg, limits.rudder_limit_deg)
    if limits.rudder_resolution_deg > 0:  # 3.
        cmd = quantise(cmd, limits.rudder_resolution_deg)
        if limits.deflection_limited:
            cmd = clip(cmd, -limits.grid_edge_deg, limits.grid_edge_deg)
    return cmd, abs(cmd - raw_deg) > 0.5 * limits.rudder_resolution_deg + 1e-12
