"""The paper's two yaw control laws as pure objects with explicit state.

Reading of the model (paper §2, eq. (1)): the yaw psi is the sum of four per-rudder components psi*_i,
each driven by one rudder. The weighting column c = [0.25]^4 gives each component's share of the yaw,
``psi* = c psi`` in symmetric flight, so ``sum(c) = 1`` and ``psi = sum_i psi*_i``. The controller
measures only the yaw (and its rate), so wherever a law needs psi* it uses ``c * psi`` (the paper's
association), and the tracking error of channel i is ``C_psi c_i e`` with the scalar e = psi_d - psi.
With C_psi = I this is the reading under which eqs. (3)–(8) close: the sliding dynamics become
``dsigma/dt = -K_sigma sign(sigma) + (Lambda_hat - Lambda)``.

Discrete time (sample L = dt, 1 ms): the integral of e is accumulated by the rectangle rule including
the current sample (``I_k = I_{k-1} + e_k dt``). The TDE term needs ``psi*''(t - L)``: it is taken as the
backward difference of the *measured* yaw rate, ``(dpsi_k - dpsi_{k-1}) / dt``. Under zero-order hold
that difference is exactly the mean acceleration produced while ``tau(t - L)`` was applied, so the pair
is consistent. As ``tau(t - L)`` the law uses the command that was actually *sent* (after the safety
limits), which keeps the estimate honest under saturation. The reference derivatives come from the
reference generator.

TDE filter (``tde_filter_s``): the estimate Lambda_hat = psi*''(t-L) - K tau(t-L) of eq. (5) may pass a
first-order low-pass 1/(T s + 1), the usual filtered TDE. With ``tde_filter_s = 0`` the law is eq. (6)
to the letter. The paper's "low pass filter 1/(s + 1)" (§4.1) is read as the plant's rudder lag (see
``hil.plant``); against that lag the unfiltered recursion of eq. (6) is an integrator of gain 1/L around a
1 s lag, with a phase margin below the 1.5-sample phase loss of sampling: it oscillates without bound.
Applying the same 1/(s + 1) to the estimate makes the loop ``T T_f s² + T_f s + 1`` (stable), so the
controller default is ``tde_filter_s = 1.0`` and ``duav sim --tde-filter 0`` shows the literal law.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from firmware_py.safety import RudderLimits, limit_rudder
from firmware_py.signals import N_RUDDERS, RudderCommand, YawMeasurement, YawReference

Vec4 = tuple[float, float, float, float]


def _four(x: float) -> Vec4:
    return (x, x, x, x)


@dataclass(frozen=True)
class NominalModel:
    """Diagonals of K [deg/s² per deg], Q [1/s], P [1/s²] of eq. (1) and the weights c (paper §4.1)."""

    k: Vec4 = _four(-0.501)
    q: Vec4 = _four(-0.46975)
    p: Vec4 = _four(-0.1905)
    weights: Vec4 = _four(0.25)
    c_psi: Vec4 = _four(1.0)


# The paper's switching gains are read in the SI units of its identified model (rad/s²); this firmware
# works in degrees, so K_sigma and K_dot are converted by 180/pi. K_n [1/s], K_i [1/s²], K_s [1/s] are
# rates and need no conversion; K, Q, P of the linear model (1) are the same in rad and deg.
# ``paper_gains_literal_deg`` gives the other reading (0.81 deg/s²) for comparison (duav sim --gain-units deg).
DEG_PER_RAD = 180.0 / math.pi
DEFAULT_TDE_FILTER_S = 1.0  # the paper's 1/(s + 1) on Lambda_hat [s]; see the module docstring


@dataclass(frozen=True)
class TdeIsmcGains:
    """Gains of eq. (6), paper §4.2: K_sigma [deg/s²], K_i [1/s²], K_n [1/s]."""

    k_sigma: Vec4 = _four(0.81 * DEG_PER_RAD)
    k_i: Vec4 = _four(0.0081)
    k_n: Vec4 = _four(0.0152)


@dataclass(frozen=True)
class SmcGains:
    """Gains of eq. (10), paper §4.2: K_s [1/s], K_dot [deg/s²]."""

    k_s: Vec4 = _four(3.01)
    k_dot: Vec4 = _four(1.1 * DEG_PER_RAD)


def paper_gains(units: str = "rad") -> tuple[TdeIsmcGains, SmcGains]:
    """The §4.2 gains with the switching gains read in ``rad`` (default, SI) or literally in ``deg``."""
    if units == "rad":
        return TdeIsmcGains(), SmcGains()
    if units == "deg":
        return TdeIsmcGains(k_sigma=_four(0.81)), SmcGains(k_dot=_four(1.1))
    raise ValueError(f"gain units must be rad or deg, got {units!r}")


def _arr(x: Vec4) -> npt.NDArray[np.float64]:
    return np.asarray(x, dtype=float)


def _col(x: float | npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """A batch of scalars as a column against the rudder axis: shape (..., 1)."""
    return np.asarray(x, dtype=float)[..., None]


@dataclass
class _LawBase:
    model: NominalModel = field(default_factory=NominalModel)
    dt_s: float = 0.001
    limits: RudderLimits = field(default_factory=RudderLimits)
    batch_shape: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if not (self.dt_s > 0 and math.isfinite(self.dt_s)):
            raise ValueError(f"dt_s must be a positive number of seconds, got {self.dt_s}")
        self._k = _arr(self.model.k)
        if np.any(self._k == 0):
            raise ValueError("every K diagonal entry must be non-zero (the laws use K^-1)")
        self._c = _arr(self.model.weights) * _arr(self.model.c_psi)  # C_psi c
        self._cpsi = _arr(self.model.c_psi)
        self.reset()

    def reset(self) -> None:
        """Forget all memory: integral, TDE memory and the last sent command (neutral)."""
        self.tau_prev_deg = np.zeros((*self.batch_shape, N_RUDDERS))

    def _send(self, raw: npt.NDArray[np.float64]) -> RudderCommand:
        sent, sat = limit_rudder(raw, self.tau_prev_deg, self.limits, self.dt_s)
        self.tau_prev_deg = sent
        return RudderCommand(rudder_deg=sent, raw_deg=raw, saturated=sat)


@dataclass
class TdeIsmc(_LawBase):
    """TDE-ISMC, eqs. (3), (5), (6). ``tde_filter_s``: time constant of a low-pass on Lambda_hat [s] (0: none)."""

    gains: TdeIsmcGains = field(default_factory=TdeIsmcGains)
    tde_filter_s: float = DEFAULT_TDE_FILTER_S

    def reset(self) -> None:
        super().reset()
        self.integral_deg_s = np.zeros(self.batch_shape)
        self.rate_prev_deg_s: npt.NDArray[np.float64] | None = None
        self.lambda_hat = np.zeros((*self.batch_shape, N_RUDDERS))

    def sigma(self, e: npt.NDArray[np.float64], de: npt.NDArray[np.float64], integral: npt.NDArray[np.float64]):  # noqa: ANN201
        """Sliding variable, eq. (3): sigma = C c de + K_n C c e + K_i C c int(e) dt, shape (..., 4)."""
        g = self.gains
        return self._c * (_col(de) + _arr(g.k_n) * _col(e) + _arr(g.k_i) * _col(integral))

    def step(self, measurement: YawMeasurement, reference: YawReference) -> RudderCommand:
        g = self.gains
        yaw = np.asarray(measurement.yaw_deg, dtype=float)
        rate = np.asarray(measurement.yaw_rate_deg_s, dtype=float)
        e = np.asarray(reference.yaw_deg, dtype=float) - yaw
        de = np.asarray(reference.yaw_rate_deg_s, dtype=float) - rate
        self.integral_deg_s = self.integral_deg_s + e * self.dt_s
        sig = self.sigma(e, de, self.integral_deg_s)
        # psi''(t-L): backward difference of the measured yaw rate (0 on the first step after reset)
        acc = np.zeros_like(rate) if self.rate_prev_deg_s is None else (rate - self.rate_prev_deg_s) / self.dt_s
        self.rate_prev_deg_s = rate
        lam = self._c / self._cpsi * _col(acc) - self._k * self.tau_prev_deg  # eq. (5): psi*''(t-L) - K tau(t-L)
        if self.tde_filter_s > 0:  # first-order low-pass on the estimate, exact for a held input
            a = -math.expm1(-self.dt_s / self.tde_filter_s)
            self.lambda_hat = self.lambda_hat + a * (lam - self.lambda_hat)
        else:
            self.lambda_hat = lam
        tde = -self.lambda_hat / self._k  # eq. (6), TDE part: -K^-1 psi*''(t-L) + tau(t-L)
        ismc = (
            self._c * _col(reference.yaw_acc_deg_s2)
            + _arr(g.k_n) * self._c * _col(de)
            + _arr(g.k_i) * self._c * _col(e)
            + _arr(g.k_sigma) * np.sign(sig)
        ) / (self._k * self._cpsi)  # eq. (6), ISMC part: K^-1 C^-1 [...]
        return self._send(tde + ismc)


@dataclass
class Smc(_LawBase):
    """Classical SMC, eqs. (9), (10), with Lambda = Q psi*' + P psi* from the nominal model."""

    gains: SmcGains = field(default_factory=SmcGains)

    def surface(self, e: npt.NDArray[np.float64], de: npt.NDArray[np.float64]):  # noqa: ANN201
        """Sliding surface, eq. (9): s = C c de + K_s C c e, shape (..., 4)."""
        return self._c * (_col(de) + _arr(self.gains.k_s) * _col(e))

    def step(self, measurement: YawMeasurement, reference: YawReference) -> RudderCommand:
        g = self.gains
        yaw = np.asarray(measurement.yaw_deg, dtype=float)
        rate = np.asarray(measurement.yaw_rate_deg_s, dtype=float)
        e = np.asarray(reference.yaw_deg, dtype=float) - yaw
        de = np.asarray(reference.yaw_rate_deg_s, dtype=float) - rate
        s = self.surface(e, de)
        w = self._c / self._cpsi  # psi* = c psi
        lam = _arr(self.model.q) * w * _col(rate) + _arr(self.model.p) * w * _col(yaw)  # Lambda of eq. (2)
        raw = (
            self._c * _col(reference.yaw_acc_deg_s2)
            - self._cpsi * lam
            + _arr(g.k_s) * self._c * _col(de)
            + _arr(g.k_dot) * np.sign(s)
        ) / (self._k * self._cpsi)  # eq. (10)
        return self._send(raw)


Law = TdeIsmc | Smc
LAW_NAMES = ("tde-ismc", "smc")


def make_law(
    name: str,
    *,
    dt_s: float = 0.001,
    limits: RudderLimits | None = None,
    model: NominalModel | None = None,
    batch_shape: tuple[int, ...] = (),
    tde_filter_s: float = DEFAULT_TDE_FILTER_S,
    tde_ismc_gains: TdeIsmcGains | None = None,
    smc_gains: SmcGains | None = None,
) -> Law:
    """Build a law by its CLI name (``tde-ismc`` or ``smc``)."""
    common = {
        "dt_s": dt_s,
        "limits": limits or RudderLimits(),
        "model": model or NominalModel(),
        "batch_shape": batch_shape,
    }
    if name == "tde-ismc":
        return TdeIsmc(**common, gains=tde_ismc_gains or TdeIsmcGains(), tde_filter_s=tde_filter_s)
    if name == "smc":
        return Smc(**common, gains=smc_gains or SmcGains())
    raise ValueError(f"unknown law {name!r}: choose one of {', '.join(LAW_NAMES)}")
