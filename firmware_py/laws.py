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
1 s lag, with a phase margin below the 1.5-sample phase loss of sampling: the rudder command oscillates with
growing amplitude (about 1e5 deg within 20 s on the paper's references; the yaw, filtered by the lag, stays
within tens of degrees).
Applying the same 1/(s + 1) to the estimate makes the loop ``T T_f s² + T_f s + 1`` (stable), so the
controller default is ``tde_filter_s = 1.0`` and ``duav sim --tde-filter 0`` shows the literal law.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from firmware_py.safety import RudderLimits, limit_rudder
from firmware_py.signals import N_RUDDERS, FloatOrArray, RudderCommand, YawMeasurement, YawReference

Vec4 = tuple[float, float, float, float]
Arr = npt.NDArray[np.float64]


def _four(x: float) -> Vec4:
    return (x, x, x, x)


@dataclass(frozen=True)
class NominalModel:
    """Diagonals of K [deg/s² per deg], Q [1/s], P [1/s²] of eq. (1) and the weights c (paper §4.1)."""

    k: Vec4 = (-0.501,) * 4
    q: Vec4 = (-0.46975,) * 4
    p: Vec4 = (-0.1905,) * 4
    weights: Vec4 = (0.25,) * 4
    c_psi: Vec4 = (1.0,) * 4


# The paper's switching gains are read in the SI units of its identified model (rad/s²); this firmware
# works in degrees, so K_sigma and K_dot are converted by 180/pi. K_n [1/s], K_i [1/s²], K_s [1/s] are
# rates and need no conversion; K, Q, P of the linear model (1) are the same in rad and deg.
# ``paper_gains('deg')`` gives the other reading (0.81 deg/s²) for comparison (duav sim --gain-units deg).
DEG_PER_RAD = 180.0 / math.pi
DEFAULT_TDE_FILTER_S = 1.0  # the paper's 1/(s + 1) on Lambda_hat [s]; see the module docstring


@dataclass(frozen=True)
class TdeIsmcGains:
    """Gains of eq. (6), paper §4.2: K_sigma [deg/s²], K_i [1/s²], K_n [1/s]."""

    k_sigma: Vec4 = (0.81 * DEG_PER_RAD,) * 4
    k_i: Vec4 = (0.0081,) * 4
    k_n: Vec4 = (0.0152,) * 4


@dataclass(frozen=True)
class SmcGains:
    """Gains of eq. (10), paper §4.2: K_s [1/s], K_dot [deg/s²]."""

    k_s: Vec4 = (3.01,) * 4
    k_dot: Vec4 = (1.1 * DEG_PER_RAD,) * 4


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
    """What both laws share: the nominal model, the sample time, the safety limits and the hot-path layout.

    Layout of the per-step arithmetic (speed only; the numbers are the same either way): when every
    per-rudder constant of the law is the same on all four rudders (the paper's case), all four rudder
    channels compute the same numbers, so the law computes one channel on arrays of the batch shape and
    copies it to the four rudders at the end (``_uniform``). Otherwise it computes on ``(*batch_shape, 4)``
    with the constants broadcast once at construction. Either way each element sees the same operations in
    the same order as the equations are written, so the results are bit-identical.
    """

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
        self._uniform = False
        self.reset()

    def _layout(self, *constants: Arr) -> None:
        """Choose the hot-path layout: uniform if every given per-rudder constant is equal on all rudders."""
        self._uniform = all(bool(np.all(x == x[0])) for x in constants)
        self._ix = (Ellipsis,) if self._uniform else (Ellipsis, None)  # a batch quantity against the rudders
        self._jx = (Ellipsis, 0) if self._uniform else (Ellipsis,)  # a rudder vector in the hot-path layout

    def _const(self, x: Arr) -> Arr:
        """A per-rudder constant in the hot-path layout: a 0-d array (uniform) or ``(*batch_shape, 4)``."""
        if self._uniform:
            return np.array(x[0])
        return np.broadcast_to(x, (*self.batch_shape, N_RUDDERS)).copy()

    def _rudders(self, x: Arr) -> Arr:
        """A hot-path vector as the four rudders, shape ``(..., 4)``."""
        return x[..., None].repeat(N_RUDDERS, axis=-1) if self._uniform else x

    def reset(self) -> None:
        """Forget all memory: integral, TDE memory and the last sent command (neutral)."""
        self.tau_prev_deg = np.zeros((*self.batch_shape, N_RUDDERS))

    def step(self, measurement: YawMeasurement, reference: YawReference) -> RudderCommand:
        """One control step: the command to send for this measurement and reference."""
        sent, raw, sat = self.step_arrays(measurement.yaw_deg, measurement.yaw_rate_deg_s, reference.yaw_deg,
                                          reference.yaw_rate_deg_s, reference.yaw_acc_deg_s2)
        return RudderCommand(rudder_deg=sent, raw_deg=raw, saturated=sat)

    def step_arrays(
        self,
        yaw_deg: FloatOrArray,
        yaw_rate_deg_s: FloatOrArray,
        ref_yaw_deg: FloatOrArray,
        ref_rate_deg_s: FloatOrArray,
        ref_acc_deg_s2: FloatOrArray,
    ) -> tuple[Arr, Arr, npt.NDArray[np.bool_]]:
        """``step`` on bare floats/arrays (the simulator's hot path): returns (sent, raw, saturated)."""
        raw = self._rudders(self._raw(
            np.asarray(yaw_deg, dtype=float),
            np.asarray(yaw_rate_deg_s, dtype=float),
            np.asarray(ref_yaw_deg, dtype=float),
            np.asarray(ref_rate_deg_s, dtype=float),
            np.asarray(ref_acc_deg_s2, dtype=float),
        ))
        sent, sat = limit_rudder(raw, self.tau_prev_deg, self.limits, self.dt_s)
        self.tau_prev_deg = sent  # tau(t - L) of the next step is what was sent
        return sent, raw, sat

    def _raw(self, yaw: Arr, rate: Arr, ref_yaw: Arr, ref_rate: Arr, ref_acc: Arr) -> Arr:
        """The law's raw command (before the safety limits) in the hot-path layout."""
        raise NotImplementedError


@dataclass
class TdeIsmc(_LawBase):
    """TDE-ISMC, eqs. (3), (5), (6).

    ``tde_filter_s``: time constant of a low-pass on Lambda_hat [s] (0: none). Gains, model and filter are
    read once at construction (their constant products are cached); build a new law to change them.
    """

    gains: TdeIsmcGains = field(default_factory=TdeIsmcGains)
    tde_filter_s: float = DEFAULT_TDE_FILTER_S

    def __post_init__(self) -> None:
        g = self.gains
        kn, ki, ksigma = _arr(g.k_n), _arr(g.k_i), _arr(g.k_sigma)
        super().__post_init__()
        c, k, cpsi = self._c, self._k, self._cpsi
        self._layout(c, k, cpsi, kn, ki, ksigma)
        const = self._const
        # constants of eqs. (3), (5), (6), each product formed exactly as the equations below write it
        self._h_c, self._h_k = const(c), const(k)  # C c, K
        self._h_kn, self._h_ki = const(kn), const(ki)  # K_n, K_i
        self._h_kn_c, self._h_ki_c = const(kn * c), const(ki * c)  # K_n C c, K_i C c
        self._h_ksigma = const(ksigma)
        self._h_w = const(c / cpsi)  # psi* = c psi
        self._h_neg_k = const(-k)  # -x / K == x / (-K) exactly (IEEE rounding is sign-symmetric)
        self._h_k_cpsi = const(k * cpsi)  # K C_psi
        # first-order low-pass on the estimate, exact for a held input: lambda += a (lam - lambda)
        self._filter_a = -math.expm1(-self.dt_s / self.tde_filter_s) if self.tde_filter_s > 0 else None
        self.reset()

    def reset(self) -> None:
        super().reset()
        self.integral_deg_s = np.zeros(self.batch_shape)
        self.rate_prev_deg_s: Arr | None = None
        self._lambda_hat = np.zeros(self.batch_shape if self._uniform else (*self.batch_shape, N_RUDDERS))

    @property
    def lambda_hat(self) -> Arr:
        """The (filtered) TDE estimate Lambda_hat of eq. (5) used by the last step, shape ``(..., 4)``."""
        return self._rudders(self._lambda_hat)

    def sigma(self, e: Arr, de: Arr, integral: Arr) -> Arr:
        """Sliding variable, eq. (3): sigma = C c de + K_n C c e + K_i C c int(e) dt, shape (..., 4)."""
        g = self.gains
        return self._c * (_col(de) + _arr(g.k_n) * _col(e) + _arr(g.k_i) * _col(integral))

    def _raw(self, yaw: Arr, rate: Arr, ref_yaw: Arr, ref_rate: Arr, ref_acc: Arr) -> Arr:
        ix = self._ix
        e = ref_yaw - yaw
        de = ref_rate - rate
        self.integral_deg_s = self.integral_deg_s + e * self.dt_s
        e_c, de_c = e[ix], de[ix]
        sig = self._h_c * (de_c + self._h_kn * e_c + self._h_ki * self.integral_deg_s[ix])  # eq. (3)
        # psi''(t-L): backward difference of the measured yaw rate (0 on the first step after reset)
        prev = self.rate_prev_deg_s
        acc = np.zeros_like(rate) if prev is None else (rate - prev) / self.dt_s
        self.rate_prev_deg_s = rate
        tau_prev = self.tau_prev_deg[self._jx]
        lam = self._h_w * acc[ix] - self._h_k * tau_prev  # eq. (5): psi*''(t-L) - K tau(t-L)
        if self._filter_a is not None:  # first-order low-pass on the estimate, exact for a held input
            self._lambda_hat = self._lambda_hat + self._filter_a * (lam - self._lambda_hat)
        else:
            self._lambda_hat = lam
        tde = self._lambda_hat / self._h_neg_k  # eq. (6), TDE part: -K^-1 psi*''(t-L) + tau(t-L)
        ismc = (
            self._h_c * ref_acc[ix]
            + self._h_kn_c * de_c
            + self._h_ki_c * e_c
            + self._h_ksigma * np.sign(sig)
        ) / self._h_k_cpsi  # eq. (6), ISMC part: K^-1 C^-1 [...]
        return tde + ismc


@dataclass
class Smc(_LawBase):
    """Classical SMC, eqs. (9), (10), with Lambda = Q psi*' + P psi* from the nominal model.

    Gains and model are read once at construction (their constant products are cached).
    """

    gains: SmcGains = field(default_factory=SmcGains)

    def __post_init__(self) -> None:
        super().__post_init__()
        g, m = self.gains, self.model
        c, k, cpsi = self._c, self._k, self._cpsi
        ks, kdot, q, p = _arr(g.k_s), _arr(g.k_dot), _arr(m.q), _arr(m.p)
        self._layout(c, k, cpsi, ks, kdot, q, p)
        const = self._const
        w = c / cpsi  # psi* = c psi
        # constants of eqs. (9), (10), each product formed exactly as the equations below write it
        self._h_c, self._h_cpsi, self._h_ks, self._h_kdot = const(c), const(cpsi), const(ks), const(kdot)
        self._h_ks_c = const(ks * c)  # K_s C c
        self._h_q_w, self._h_p_w = const(q * w), const(p * w)  # Q c, P c
        self._h_k_cpsi = const(k * cpsi)  # K C_psi

    def surface(self, e: Arr, de: Arr) -> Arr:
        """Sliding surface, eq. (9): s = C c de + K_s C c e, shape (..., 4)."""
        return self._c * (_col(de) + _arr(self.gains.k_s) * _col(e))

    def _raw(self, yaw: Arr, rate: Arr, ref_yaw: Arr, ref_rate: Arr, ref_acc: Arr) -> Arr:
        ix = self._ix
        e = ref_yaw - yaw
        de = ref_rate - rate
        de_c = de[ix]
        s = self._h_c * (de_c + self._h_ks * e[ix])  # eq. (9)
        lam = self._h_q_w * rate[ix] + self._h_p_w * yaw[ix]  # Lambda of eq. (2), psi* = c psi
        return (
            self._h_c * ref_acc[ix]
            - self._h_cpsi * lam
            + self._h_ks_c * de_c
            + self._h_kdot * np.sign(s)
        ) / self._h_k_cpsi  # eq. (10)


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
