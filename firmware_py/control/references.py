"""Yaw reference generators of the paper's §4.2 with analytic derivatives (pure functions of time).

The paper shows four references but gives no numbers; ours are in ``REFERENCES`` (one table, also in the
README). Trapezium waves (a), (b): each period rises linearly to the amplitude over ``ramp_s``, holds,
falls over ``ramp_s`` back to 0 at half period, holds; (b) is larger and sharper than (a). Their rate is
piecewise constant and their acceleration is 0 except at the corners, where it is an impulse that no
sampled controller can feed forward; ``yaw_acc_deg_s2`` is therefore 0 there too (documented, not
smoothed). Sines (c), (d): ``A sin(2 pi f t)``; (d) has the higher frequency and amplitude.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

YawReference = tuple[float, float, float] | tuple[npt.NDArray[np.float64], ...]


@dataclass(frozen=True)
class ReferenceSpec:
    """One reference: kind, amplitude [deg], period [s], ramp [s] (trapezium), horizon [s]."""

    name: str
    kind: str  # "trapezium" | "sine" | "setpoint"
    amplitude_deg: float
    period_s: float
    ramp_s: float
    horizon_s: float
    description: str

    @property
    def frequency_hz(self) -> float:
        return 1.0 / self.period_s

    def __post_init__(self) -> None:
        if self.kind not in ("trapezium", "sine", "setpoint"):
            raise ValueError(f"unknown reference kind {self.kind!r}")
        if self.kind == "trapezium" and not 0 < self.ramp_s <= self.period_s / 2:
            raise ValueError(f"ramp_s must be in (0, period_s/2], got {self.ramp_s}")
        if not (self.period_s > 0 and self.horizon_s > 0):
            raise ValueError("period_s and horizon_s must be > 0 s")


REFERENCES: dict[str, ReferenceSpec] = {
    "a": ReferenceSpec("a", "trapezium", 20.0, 20.0, 2.0, 20.0, "trapezium, gentle ramps"),
    "b": ReferenceSpec("b", "trapezium", 40.0, 20.0, 0.5, 20.0, "trapezium, larger and sharper"),
    "c": ReferenceSpec("c", "sine", 10.0, 10.0, 0.0, 20.0, "sine, 0.1 Hz"),
    "d": ReferenceSpec("d", "sine", 30.0, 4.0, 0.0, 20.0, "sine, 0.25 Hz, larger"),
}
REFERENCE_NAMES = tuple(REFERENCES)
#: Where the controller's reference comes from: ``setpoint``, the flight computer's YAW_SETPOINT frames, a sample at a
#: time; ``generated``, the controller itself (CTRL_CMD REFERENCE A-D), exact and known ahead.
REFERENCE_SOURCES = ("setpoint", "generated")


def get_reference(name: str) -> ReferenceSpec:
    """The reference called ``name`` (``ValueError`` naming the choices otherwise)."""
    if name not in REFERENCES:
        raise ValueError(f"unknown reference {name!r}: choose one of {', '.join(REFERENCES)}")
    return REFERENCES[name]


def evaluate(spec: ReferenceSpec, t_s: float | npt.NDArray[np.float64]) -> YawReference:
    """``(psi_d, psi_d', psi_d'')`` [deg, deg/s, deg/s²] at time(s) ``t_s`` (>= 0), as arrays of its shape."""
    t = np.asarray(t_s, dtype=float)
    A = spec.amplitude_deg
    if spec.kind == "sine":
        w = 2.0 * math.pi / spec.period_s
        return A * np.sin(w * t), A * w * np.cos(w * t), -A * w * w * np.sin(w * t)
    if spec.kind == "setpoint":
        z = np.zeros_like(t)
        return np.full_like(t, A), z, z
    P, r = spec.period_s, spec.ramp_s
    tau = np.mod(t, P)
    slope = A / r
    rising = tau < r
    high = (tau >= r) & (tau < P / 2)
    falling = (tau >= P / 2) & (tau < P / 2 + r)
    yaw = np.select([rising, high, falling], [slope * tau, A, A - slope * (tau - P / 2)], 0.0)
    rate = np.select([rising, falling], [slope, -slope], 0.0)
    return yaw, rate, np.zeros_like(t)
