"""The paper's yaw control laws, each written once in the paper's symbols, on floats or numpy arrays.

Reading of the model (paper §2, eq. (1)): the yaw psi is the sum of four per-rudder components psi*_i, each
driven by one rudder. The weighting column c = [0.25]^4 gives each component's share of the yaw,
``psi* = c psi`` in symmetric flight, so ``sum(c) = 1`` and ``psi = sum_i psi*_i``. The controller measures
only the yaw (and its rate), so wherever a law needs psi* it uses ``c psi`` (the paper's association), and the
tracking error of channel i is ``C_psi c_i e`` with the scalar e = psi_d - psi. With C_psi = I this is the
reading under which eqs. (3)-(8) close: the sliding dynamics become
``dsigma/dt = -K_sigma sign(sigma) + (Lambda_hat - Lambda)``.

One law object computes one rudder channel. Its parameters and inputs may be Python floats (the controller:
one vehicle whose four channels have the same parameters, so one channel's command drives all four rudders)
or numpy arrays (the simulator: a batch of vehicles, or per-rudder parameters of shape (4,)); the same lines
run on both, elementwise. State is explicit (attributes set by ``reset``), and ``step`` is the only entry point.

Discrete time (sample L = dt, 1 ms): the integral of e is accumulated by the rectangle rule including the
current sample (``I_k = I_{k-1} + e_k dt``). The TDE term needs ``psi*''(t - L)``: it is the backward
difference of the *measured* yaw rate, ``(dpsi_k - dpsi_{k-1}) / dt``; under zero-order hold that difference is
exactly the mean acceleration produced while ``tau(t - L)`` was applied, so the pair is consistent. As
``tau(t - L)`` the law is given the command actually *sent* (after the limits and the wire quantisation),
which keeps the estimate honest under saturation. The reference derivatives come from the reference.

TDE filter (``tde_filter_s``): the estimate Lambda_hat = psi*''(t-L) - K tau(t-L) of eq. (5) may pass a
first-order low-pass 1/(T s + 1), the usual filtered TDE. With ``tde_filter_s = 0`` the law is eq. (6) to the
letter. The paper's "low pass filter 1/(s + 1)" (§4.1) is read as the plant's rudder lag (see ``hil.plant``);
against that lag the unfiltered recursion of eq. (6) is an integrator of gain 1/L around a 1 s lag,
T L s² + L s + 1: stable, but its pair at 31.6 rad/s has zeta = 0.015 (exact 1 ms loop without the sign
term: abs(z) = 0.99952). The sign term, a relay of ±K_sigma/abs(K) = ±92.6 deg of rudder, drives that resonance
(gain ≈ 1050) into a bounded limit cycle at 5.03 Hz with a rudder command amplitude of 1.24e5 deg, reached
within about 10 s (describing function and simulation agree; the yaw carries ±7.9 deg of it). So the
controller default is ``tde_filter_s = 1.0`` and ``duav sim --tde-filter 0`` shows the literal law.
"""

from __future__ import annotations

import collections
import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

# The paper's switching gains are read in the SI units of its identified model (rad/s²); this firmware works
# in degrees, so K_sigma and K_dot are converted by 180/pi. K_n [1/s], K_i [1/s²], K_s [1/s] are rates and need
# no conversion; K, Q, P of the linear model (1) are the same in rad and deg. ``paper_gains('deg')`` gives the
# other reading (0.81 deg/s²) for comparison (duav sim --gain-units deg).
DEG_PER_RAD = 180.0 / math.pi
DEFAULT_TDE_FILTER_S = 1.0  # the paper's 1/(s + 1) on Lambda_hat [s]; see the module docstring

Value = Any  # a float, or a numpy array (a batch, or per-rudder parameters)


def sign(x: Value) -> Value:
    """Elementwise signum, 0 on the surface: ``sign(sigma)`` of eqs. (4), (6), (10)."""
    if isinstance(x, np.ndarray):
        return np.sign(x)
    return 1.0 if x > 0 else -1.0 if x < 0 else 0.0


@dataclass(frozen=True)
class NominalModel:
    """One channel of eq. (1) as the controller knows it (paper §4.1): K [deg/s² per deg], Q [1/s], P [1/s²],
    the weight c of psi* = c psi [-] and C_psi [-]. Floats, or arrays of shape (4,) for per-rudder values."""

    k: Value = -0.501
    q: Value = -0.46975
    p: Value = -0.1905
    c: Value = 0.25
    c_psi: Value = 1.0

    def __post_init__(self) -> None:
        if np.any(np.asarray(self.k) == 0):
            raise ValueError("every K entry must be non-zero (the laws use K^-1)")


@dataclass(frozen=True)
class TdeIsmcGains:
    """Gains of eq. (6), paper §4.2: K_sigma [deg/s²], K_i [1/s²], K_n [1/s]."""

    k_sigma: Value = 0.81 * DEG_PER_RAD
    k_i: Value = 0.0081
    k_n: Value = 0.0152


@dataclass(frozen=True)
class SmcGains:
    """Gains of eq. (10), paper §4.2: K_s [1/s], K_dot [deg/s²]."""

    k_s: Value = 3.01
    k_dot: Value = 1.1 * DEG_PER_RAD


def paper_gains(units: str = "rad") -> tuple[TdeIsmcGains, SmcGains]:
    """The §4.2 gains with the switching gains read in ``rad`` (default, SI) or literally in ``deg``."""
    if units == "rad":
        return TdeIsmcGains(), SmcGains()
    if units == "deg":
        return TdeIsmcGains(k_sigma=0.81), SmcGains(k_dot=1.1)
    raise ValueError(f"gain units must be rad or deg, got {units!r}")


def _check_dt(dt_s: float) -> None:
    if not (dt_s > 0 and math.isfinite(dt_s)):
        raise ValueError(f"dt_s must be a positive number of seconds, got {dt_s}")


class TdeIsmc:
    """TDE-ISMC, eqs. (3), (5), (6), for one rudder channel.

    State: ``integral_e`` = int e dt [deg s], ``yaw_rate_prev`` = the previous measured yaw rate [deg/s] (None
    right after ``reset``), ``lambda_hat`` = the (filtered) estimate Lambda_hat of eq. (5) [deg/s²].
    ``tde_filter_s``: time constant of a low-pass on Lambda_hat [s] (0: eq. (6) to the letter).
    """

    def __init__(
        self,
        model: NominalModel = NominalModel(),
        gains: TdeIsmcGains = TdeIsmcGains(),
        dt_s: float = 0.001,
        tde_filter_s: float = DEFAULT_TDE_FILTER_S,
    ) -> None:
        _check_dt(dt_s)
        if not (tde_filter_s >= 0 and math.isfinite(tde_filter_s)):
            raise ValueError(f"tde_filter_s must be a finite number >= 0 s, got {tde_filter_s}")
        self.model, self.gains, self.dt_s, self.tde_filter_s = model, gains, dt_s, tde_filter_s
        # first-order low-pass on the estimate, exact for a held input: lambda_hat += a (lambda - lambda_hat)
        self.filter_a = -math.expm1(-dt_s / tde_filter_s) if tde_filter_s > 0 else None
        self.c_psi_c = model.c_psi * model.c  # C_psi c of eq. (3)
        self.reset()

    uses_preview = False  # the reference's future is of no use to this law (``t_s`` is ignored)

    def plan_request(self, spec: Any) -> None:
        """Nothing to plan (``TdePreview.plan_request``)."""

    def preview(self, spec: Any, plans: Any = None) -> None:
        """Nothing to plan: eq. (6) reacts to the reference of each sample."""

    def reset(self) -> None:
        """Forget the integral and the TDE memory."""
        self.integral_e: Value = 0.0
        self.yaw_rate_prev: Value | None = None
        self.lambda_hat: Value = 0.0

    def sigma(self, e: Value, de: Value, integral_e: Value) -> Value:
        """Sliding variable, eq. (3): sigma = C c de + K_n C c e + K_i C c int(e) dt."""
        g = self.gains
        return self.c_psi_c * (de + g.k_n * e + g.k_i * integral_e)

    def step(
        self,
        yaw_deg: Value,
        yaw_rate_deg_s: Value,
        yaw_ref_deg: Value,
        yaw_rate_ref_deg_s: Value,
        yaw_acc_ref_deg_s2: Value,
        tau_prev_deg: Value,
        saturated_prev: Value = False,
        t_s: Value = None,
    ) -> Value:
        """The raw command tau [deg] of this sample; ``tau_prev_deg`` is tau(t - L), the command last sent
        (``saturated_prev``, whether the limits changed it, is for the laws with anti-windup)."""
        m, g, dt = self.model, self.gains, self.dt_s
        K, Cc = m.k, self.c_psi_c
        e = yaw_ref_deg - yaw_deg
        de = yaw_rate_ref_deg_s - yaw_rate_deg_s
        self.integral_e = self.integral_e + e * dt
        sigma = self.sigma(e, de, self.integral_e)  # eq. (3)
        prev = self.yaw_rate_prev  # psi''(t - L): backward difference of the measured rate (0 right after reset)
        acc = 0.0 if prev is None else (yaw_rate_deg_s - prev) / dt
        self.yaw_rate_prev = yaw_rate_deg_s
        lam = m.c * acc - K * tau_prev_deg  # eq. (5): Lambda(t - L) = psi*''(t - L) - K tau(t - L)
        if self.filter_a is None:  # eq. (5) to the letter: Lambda_hat(t) = Lambda(t - L)
            self.lambda_hat = lam
        else:  # the filtered TDE: Lambda_hat through 1/(T s + 1)
            self.lambda_hat = self.lambda_hat + self.filter_a * (lam - self.lambda_hat)
        tde = -self.lambda_hat / K  # eq. (6), TDE part: -K^-1 psi*''(t - L) + tau(t - L)
        ismc = (Cc * yaw_acc_ref_deg_s2 + g.k_n * Cc * de + g.k_i * Cc * e + g.k_sigma * sign(sigma)) / (
            K * m.c_psi
        )  # eq. (6), ISMC part: K^-1 C^-1 [...]
        return tde + ismc


class Smc:
    """Classical SMC, eqs. (9), (10), for one rudder channel, with Lambda = Q psi*' + P psi* of the nominal
    model. Stateless (``reset`` does nothing)."""

    def __init__(self, model: NominalModel = NominalModel(), gains: SmcGains = SmcGains(), dt_s: float = 0.001) -> None:
        _check_dt(dt_s)
        self.model, self.gains, self.dt_s = model, gains, dt_s
        self.c_psi_c = model.c_psi * model.c  # C_psi c of eq. (9)

    uses_preview = False

    def plan_request(self, spec: Any) -> None:
        """Nothing to plan (``TdePreview.plan_request``)."""

    def preview(self, spec: Any, plans: Any = None) -> None:
        """Nothing to plan: eq. (10) reacts to the reference of each sample."""

    def reset(self) -> None:
        """Nothing to forget: eq. (10) has no memory."""

    def surface(self, e: Value, de: Value) -> Value:
        """Sliding surface, eq. (9): s = C c de + K_s C c e."""
        return self.c_psi_c * (de + self.gains.k_s * e)

    def step(
        self,
        yaw_deg: Value,
        yaw_rate_deg_s: Value,
        yaw_ref_deg: Value,
        yaw_rate_ref_deg_s: Value,
        yaw_acc_ref_deg_s2: Value,
        tau_prev_deg: Value,
        saturated_prev: Value = False,
        t_s: Value = None,
    ) -> Value:
        """The raw command tau [deg] of this sample (eq. (10) uses neither ``tau_prev_deg`` nor ``saturated_prev``)."""
        m, g = self.model, self.gains
        Cc = self.c_psi_c
        e = yaw_ref_deg - yaw_deg
        de = yaw_rate_ref_deg_s - yaw_rate_deg_s
        s = self.surface(e, de)  # eq. (9)
        lam = m.q * m.c * yaw_rate_deg_s + m.p * m.c * yaw_deg  # Lambda of eq. (2) with psi* = c psi
        return (Cc * yaw_acc_ref_deg_s2 - m.c_psi * lam + g.k_s * Cc * de + g.k_dot * sign(s)) / (
            m.k * m.c_psi
        )  # eq. (10)


# --- the production laws: chattering-free, consistent with the rudder lag (issue 11) ------------------------------
#
# Why the paper laws chatter on a real servo: eq. (5) estimates Lambda with tau(t - L), but the rudder is
# delta = tau / (T_delta s + 1), so Lambda_hat absorbs K (delta - tau) and the recursion of eq. (6) closes an
# integrator around the lag; against the lag sigma has relative degree 2 in tau, so sign(sigma) cannot slide. The
# smooth laws use the lag the plant is known to have: they predict the deflection delta_hat from the commands
# sent, estimate Lambda with it (consistent), compute the deflection they demand (eq. (6) or (10) with a
# continuous reaching term instead of the sign), and invert the lag so that the rudder reaches that demand with
# the time constant T_c instead of T_delta. The rules that set every parameter are in ``SmoothDesign``.


class _FloatOps:
    """The few non-arithmetic operations of the smooth laws, on Python floats (one vehicle)."""

    minimum, maximum, sqrt, abs = staticmethod(min), staticmethod(max), staticmethod(math.sqrt), staticmethod(abs)

    @staticmethod
    def where(condition: Value, a: Value, b: Value) -> Value:
        return a if condition else b


class _ArrayOps:
    """... and on numpy arrays (a batch): the representation is chosen once, at the first sample."""

    minimum, maximum, sqrt, abs, where = (staticmethod(f) for f in (np.minimum, np.maximum, np.sqrt, np.abs, np.where))


def _gain(t_s: float, dt_s: float) -> float:
    """Per-sample gain of a first-order low-pass 1/(T s + 1), exact for a held input: x += a (u - x)."""
    return -math.expm1(-dt_s / t_s)


@dataclass(frozen=True)
class SmoothDesign:
    """What the smooth laws are designed from: the plant's known structure and three rule constants.

    Known structure: the rudder lag T_delta [s] (the paper's 1/(s + 1)), the feedback transport delay d
    [samples], the rudder deflection limit delta_max [deg], the IMU noise (1 sigma) on yaw [deg] and yaw rate
    [deg/s], and the nominal K of eq. (1). Rule constants (each varied by a factor 0.6-1.6 in the design study,
    every target still met): the lag inversion T_delta/T_c, the time-scale separation lambda/omega_s of the
    reaching loop and the surface, the margin abs(K) r_delta / rho of the reaching law. ``parameters`` applies the
    rules; none of them reads a reference.
    """

    rudder_lag_s: float = 1.0  # T_delta
    feedback_delay_samples: int = 1  # d
    rudder_limit_deg: float = 35.0  # delta_max
    yaw_noise_deg: float = 0.01  # sigma_psi
    yaw_rate_noise_deg_s: float = 0.05  # sigma_omega
    lag_inversion: float = 5.0  # T_delta / T_c
    separation: float = 5.0  # lambda / omega_s
    rho_margin: float = 4.0  # |K| r_delta / rho

    def __post_init__(self) -> None:
        for name in (
            "rudder_lag_s",
            "rudder_limit_deg",
            "yaw_noise_deg",
            "yaw_rate_noise_deg_s",
            "lag_inversion",
            "separation",
            "rho_margin",
        ):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be a finite number > 0, got {value}")
        if self.feedback_delay_samples not in range(0, 101):
            raise ValueError(f"feedback_delay_samples must be 0..100, got {self.feedback_delay_samples}")

    def parameters(self, k: float) -> dict[str, float]:
        """The derived parameters (symbol: value, unit in the name) by the rules written beside each."""
        t_c = self.rudder_lag_s / self.lag_inversion  # the rudder loop T_delta/T_c times faster than the lag
        lam = 1.0 / (2.0 * t_c)  # reaching through the closed rudder loop T_c s² + s + lambda: zeta = 0.707
        omega_s = lam / self.separation  # surface poles a factor `separation` below the reaching loop
        r_delta = self.rudder_limit_deg / self.rudder_lag_s  # the slew the lag gives from neutral, full command
        rho = abs(k) * r_delta / self.rho_margin  # the sigma'' the servo can always deliver, with the margin
        return {
            "T_c_s": t_c,
            "lambda_per_s": lam,
            "omega_s_per_s": omega_s,
            "K_n_per_s": 2.0 * omega_s,  # critically damped surface (s + omega_s)²
            "K_i_per_s2": omega_s * omega_s,
            "K_s_per_s": omega_s,  # SMC: the surface pole at omega_s
            "K_sigma_deg_s2": abs(k) * self.rudder_limit_deg,  # one rudder's full authority: the reaching cap
            "r_delta_deg_s": r_delta,
            "rho_deg_s3": rho,
            "phi_deg_s": rho / (2.0 * lam * lam),  # end of the linear zone of the reaching law
            "T_omega_s": t_c / 10.0,  # 2nd-order low-pass on the error rate and psi_d'': 0.2 rad at 1/T_c
            "T_lambda_s": t_c,  # 2nd-order low-pass on Lambda_hat: what the rudder loop can act on
            "T_psi_s": self.yaw_noise_deg / self.yaw_rate_noise_deg_s,  # steady Kalman gain of psi += L omega
        }


class _Smooth:
    """What both smooth laws share (steps S1, S3, S6, S8, S9; the module comment gives the reasoning).

    Per step, in this order, for one rudder channel (L = dt, c = C_psi c)::

      S1  rudder model    delta_hat_k = delta_hat_{k-1} + a_delta (tau(t-L) - delta_hat_{k-1})
      S3  error filters   e_hat += L/2 (de_k + de_{k-1}) + a_psi (e_k - e_hat)    (complementary: rate and angle)
                          de_f = LP2_{T_omega}(de),  psi_d''_f = LP2_{T_omega}(psi_d'')
      S6  reaching term   nu(x) = sign(x) min(K_cap, f(|x|)), f = lambda x below phi, sqrt(2 rho x) - rho/(2 lambda)
                          above (C¹ at phi)
      S8  command filter  delta_d = clip(clip(delta_raw, ±delta_max), delta_d,k-1 ± r_delta L)
      S9  lag inversion   tau = delta_hat + g (delta_d - delta_hat), g = a_c / a_delta (exact discrete inversion)
    LP2_T is two cascaded first-order low-passes x += a (u - x), a = 1 - exp(-L/T). The state starts at the first
    sample: the filters at its measurement, delta_hat and delta_d at the command last sent.
    """

    def __init__(self, model: NominalModel, design: SmoothDesign, dt_s: float) -> None:
        _check_dt(dt_s)
        self.model, self.design, self.dt_s = model, design, dt_s
        p = design.parameters(float(np.min(np.abs(model.k))))  # the weakest rudder's authority sets the bounds
        self.p = p
        self.lam, self.rho, self.phi = p["lambda_per_s"], p["rho_deg_s3"], p["phi_deg_s"]
        self.k_n, self.k_i, self.k_s, self.k_cap = p["K_n_per_s"], p["K_i_per_s2"], p["K_s_per_s"], p["K_sigma_deg_s2"]
        self.c_psi_c = model.c_psi * model.c  # C_psi c
        self.a_delta = _gain(design.rudder_lag_s, dt_s)
        self.g = _gain(p["T_c_s"], dt_s) / self.a_delta  # S9: delta_hat -> delta_d with T_c
        self.a_omega, self.a_lambda, self.a_psi = (_gain(p[k], dt_s) for k in ("T_omega_s", "T_lambda_s", "T_psi_s"))
        self.slew_deg = p["r_delta_deg_s"] * dt_s
        self.reset()

    uses_preview = False

    def plan_request(self, spec: Any) -> None:
        """Nothing to plan (``TdePreview.plan_request``)."""

    def preview(self, spec: Any, plans: Any = None) -> None:
        """Nothing to plan: the smooth laws react to the reference of each sample."""

    def reset(self) -> None:
        """Forget everything: the next step starts the filters at its measurement."""
        self.started = False

    def _start(self, yaw: Value, rate: Value, e: Value, de: Value, acc_ref: Value, tau_prev: Value) -> None:
        z = 0.0 * (yaw + rate + e)  # a zero of the inputs' shape (a float, or an array of the batch)
        self.ops = _ArrayOps if isinstance(z, np.ndarray) else _FloatOps
        self.delta_hat = tau_prev + z
        d = self.design.feedback_delay_samples
        self.delta_hat_hist = collections.deque([self.delta_hat] * (d + 1), maxlen=d + 1)  # k-1 ... k-d-1
        self.rate_prev = rate + z
        self.lambda_1 = self.lambda_hat = z
        self.e_hat, self.de_prev = e + z, de + z
        self.de_1 = self.de_f = de + z
        self.acc_1 = self.acc_ref_f = acc_ref + z
        self.integral_e = z
        self.delta_d = self.delta_hat
        self.raw_prev = tau_prev + z
        self.excess = z  # how far the last demand went past the command filter (S8)
        self.started = True

    def _front(
        self, yaw: Value, rate: Value, yaw_ref: Value, rate_ref: Value, acc_ref: Value, tau_prev: Value
    ) -> tuple[Value, Value]:
        """S1 and S3; returns the raw errors (e, de) of this sample."""
        e, de = yaw_ref - yaw, rate_ref - rate
        if not self.started:
            self._start(yaw, rate, e, de, acc_ref, tau_prev)
        self.delta_hat_hist.appendleft(self.delta_hat)  # (the oldest falls off the end)
        self.delta_hat = self.delta_hat + self.a_delta * (tau_prev - self.delta_hat)  # S1
        a_omega = self.a_omega
        self.e_hat = self.e_hat + 0.5 * self.dt_s * (de + self.de_prev) + self.a_psi * (e - self.e_hat)  # S3
        self.de_prev = de
        self.de_1 = self.de_1 + a_omega * (de - self.de_1)
        self.de_f = self.de_f + a_omega * (self.de_1 - self.de_f)
        self.acc_1 = self.acc_1 + a_omega * (acc_ref - self.acc_1)
        self.acc_ref_f = self.acc_ref_f + a_omega * (self.acc_1 - self.acc_ref_f)
        return e, de

    def _reach(self, x: Value, cap: float) -> Value:
        """S6: the continuous reaching term nu(x) in place of cap sign(x)."""
        o, lam, rho, phi = self.ops, self.lam, self.rho, self.phi
        ax = o.abs(x)
        f = o.sqrt(2.0 * rho * o.maximum(ax, phi)) - rho / (2.0 * lam) - lam * o.maximum(phi - ax, 0.0)
        return sign(x) * o.minimum(f, cap)

    def _back(self, delta_raw: Value) -> Value:
        """S8 and S9: the command that makes the rudder reach the filtered demand with T_c."""
        o, limit = self.ops, self.design.rudder_limit_deg
        dd = o.minimum(o.maximum(delta_raw, -limit), limit)
        dd = o.minimum(o.maximum(dd, self.delta_d - self.slew_deg), self.delta_d + self.slew_deg)
        self.excess = delta_raw - dd
        self.delta_d = dd
        raw = self.delta_hat + self.g * (dd - self.delta_hat)  # S9
        self.raw_prev = raw
        return raw


class TdeIsmcSmooth(_Smooth):
    """tde-ismc-smooth: eqs. (3), (5), (6) made consistent with the rudder lag, with a continuous reaching term.

    Besides S1, S3, S6, S8, S9 (``_Smooth``), per step::

      S2  TDE on the deflection   Lambda = c psi''(t-L) - K (delta_hat_{k-d} + delta_hat_{k-d-1}) / 2   eq. (5) with
                                  the deflection that acted over the differenced interval instead of tau(t-L);
                                  Lambda_hat = LP2_{T_lambda}(Lambda)
      S4  conditional integration int e += L e_hat, unless the last command was limited in the direction that
                                  integrating pushes (anti-windup: sign(e_hat / K) = sign of the limited excess)
      S5  surface                 sigma = C c (de_f + K_n e_hat + K_i int e)                          eq. (3)
      S7  demanded deflection     delta_raw = K^-1 C^-1 [C c psi_d''_f + K_n C c de_f + K_i C c e_hat + nu(sigma)]
                                              - K^-1 Lambda_hat                                      eq. (6)
    """

    def step(
        self,
        yaw_deg: Value,
        yaw_rate_deg_s: Value,
        yaw_ref_deg: Value,
        yaw_rate_ref_deg_s: Value,
        yaw_acc_ref_deg_s2: Value,
        tau_prev_deg: Value,
        saturated_prev: Value = False,
        t_s: Value = None,
    ) -> Value:
        """The raw command tau [deg]; ``tau_prev_deg`` was sent last, ``saturated_prev``: the limits changed it."""
        m, dt = self.model, self.dt_s
        K, Cc = m.k, self.c_psi_c
        self._front(yaw_deg, yaw_rate_deg_s, yaw_ref_deg, yaw_rate_ref_deg_s, yaw_acc_ref_deg_s2, tau_prev_deg)
        # how far the last command went past a limit: the controller's (when it flagged one) and the demand filter's
        limited = self.ops.where(saturated_prev, self.raw_prev - tau_prev_deg, 0.0 * tau_prev_deg) + self.excess
        d = self.design.feedback_delay_samples
        hist = self.delta_hat_hist
        delta_bar = 0.5 * (hist[d - 1] + hist[d]) if d >= 1 else 0.5 * (self.delta_hat + hist[0])
        lam = m.c * (yaw_rate_deg_s - self.rate_prev) / dt - K * delta_bar  # S2, eq. (5) on the deflection
        self.rate_prev = yaw_rate_deg_s
        self.lambda_1 = self.lambda_1 + self.a_lambda * (lam - self.lambda_1)
        self.lambda_hat = self.lambda_hat + self.a_lambda * (self.lambda_1 - self.lambda_hat)
        e = self.e_hat
        pushes = (e / K) * limited > 0  # S4: integrating would push further into the limit
        self.integral_e = self.ops.where(pushes, self.integral_e, self.integral_e + dt * e)
        k_n, k_i = self.k_n, self.k_i
        sigma = Cc * (self.de_f + k_n * e + k_i * self.integral_e)  # S5, eq. (3)
        nu = self._reach(sigma, self.k_cap)
        delta_raw = (Cc * self.acc_ref_f + k_n * Cc * self.de_f + k_i * Cc * e + nu) / (
            K * m.c_psi
        ) - self.lambda_hat / K  # S7, eq. (6)
        return self._back(delta_raw)


class SmcSmooth(_Smooth):
    """smc-smooth: eqs. (9), (10) with a continuous reaching term and the lag inversion.

    Besides S1, S3, S6, S8, S9 (``_Smooth``), per step::

      S5  surface             s = C c (de_f + K_s e_hat)                                               eq. (9)
      S7  demanded deflection delta_raw = K^-1 C^-1 [C c psi_d''_f - C Lambda + K_s C c de_f + nu(s)],
                              Lambda = Q c (psi_d' - de_f) + P c (psi_d - e_hat) (nominal model, filtered)  eq. (10)
    """

    def step(
        self,
        yaw_deg: Value,
        yaw_rate_deg_s: Value,
        yaw_ref_deg: Value,
        yaw_rate_ref_deg_s: Value,
        yaw_acc_ref_deg_s2: Value,
        tau_prev_deg: Value,
        saturated_prev: Value = False,
        t_s: Value = None,
    ) -> Value:
        """The raw command tau [deg] (``saturated_prev`` is not used: eq. (10) has no integral)."""
        m = self.model
        Cc = self.c_psi_c
        self._front(yaw_deg, yaw_rate_deg_s, yaw_ref_deg, yaw_rate_ref_deg_s, yaw_acc_ref_deg_s2, tau_prev_deg)
        e, de = self.e_hat, self.de_f
        k_s = self.k_s
        s = Cc * (de + k_s * e)  # S5, eq. (9)
        nu = self._reach(s, self.k_cap)
        lam = m.q * m.c * (yaw_rate_ref_deg_s - de) + m.p * m.c * (yaw_ref_deg - e)  # Lambda of eq. (2), filtered
        delta_raw = (Cc * self.acc_ref_f - m.c_psi * lam + k_s * Cc * de + nu) / (m.k * m.c_psi)  # S7, eq. (10)
        return self._back(delta_raw)


# --- the preview law: a motion plan fed forward, the smooth law's loops around it (issue 21) ----------------------
#
# When the controller generates the reference (CTRL_CMD REFERENCE A-D) it knows its future. ``firmware_py.control.
# plan`` turns that into the best nominal command within the servo's limits (a QP once per reference: its periodic
# orbit, and an entry from the state tracking starts in), which this law feeds forward; it closes its loops on the
# deviation from the trajectory the plan predicts, with the smooth law's rudder model, TDE and lag inversion, so
# that what the nominal model gets wrong (K, Q, P off by half) is estimated and cancelled as in tde-ismc-smooth.


class TdePreview(_Smooth):
    """tde-preview: the plan's command fed forward, tracked through the lag inversion; tde-ismc-smooth without one.

    The law computes no plan itself: ``plan_request(spec)`` describes the plans a generated reference needs (a
    ``PlanRequest``, pure data), ``make_plans`` (the QPs of ``firmware_py.control.plan``, a fraction of a second to
    a second) turns it into them off the control task (``firmware_py.planning``), and ``preview(spec, plans)``
    hands them in: the generated reference (None for SETPOINT) and its finished plans, or None while they are being
    made, when the law is tde-ismc-smooth. Tracking that starts with the reference (its sample 0) follows the entry
    from rest; starting anywhere else (the plan arrived while tracking) it follows the orbit from that sample, the
    loops taking up the difference. Per step with a plan, at reference sample n = t / L (psi_p, psi_p', delta_p,
    tau_p: the plan at n, its states taken d samples back, where the feedback comes from)::

      S1  rudder model       as tde-ismc-smooth
      S2  TDE on the model   Lambda = c psi''(t-L) - K delta_bar - c (Q psi' + P psi): eq. (5) less what the
                             nominal model already explains (the plan uses Q and P); Lambda_hat = LP2_{T_lambda}
      S3  deviation filters  e_hat: complementary filter of psi - psi_p and the integrated rate deviation;
                             de_f = LP2_{T_omega}(psi' - psi_p')
      S5  demanded deflection delta_d = delta_p - K^-1 C^-1 C c (w^2 e_hat + 2 w de_f) - K^-1 Lambda_hat   (e'' =
                             -w^2 e - 2 w e', critically damped, w = lambda / 2; eq. (6)'s K^-1 C^-1 form)
      S8  deflection limit   delta_d within +-delta_max
      S9  lag inversion      tau = delta_hat + (tau_p - delta_p) + g (delta_d - delta_hat): the plan's own command
                             when on plan, corrections reaching the rudder with T_c

    On streamed setpoints (SETPOINT, or a generated reference whose plan is still being made) the "plan" is made per
    sample, in closed form, from what YAW_SETPOINT carries (the flight case)::

      F1  sine recogniser    means over T_sine (exponential window) of psi_d psi_d'', psi_d², psi_d''²:
                             w² = -<psi_d psi_d''> / <psi_d²> (psi_d'' = -w² psi_d, least squares); a sine when
                             1 - <psi_d psi_d''>² / (<psi_d²> <psi_d''²>) < SINE_RESIDUAL and its period is below
                             SINE_PERIOD_MAX_S; amplitude A² = psi_d² + psi_d'² / w²
      F2  inverse at w       H_delta = (-w² - j Q w - P) / (4 K) (eq. (1), all four rudders alike),
                             H_tau = (1 + j w T_delta) H_delta (the rudder lag)
      F3  feasible share     s = min(1, m delta_max / (A |H_tau|), m r_delta / (A |H_tau| w)), m the plan margin:
                             the part of the sine the servo's deflection and slew limits deliver, in phase
      F4  plan               psi_p = s psi_d, psi_p' = s psi_d'; tau_p, delta_p = Re(H) psi_p + Im(H) psi_p' / w
                             (the phasor of the feasible sine times H), the yaw and rate taken d samples back by
                             Taylor; then S1-S9 around it
      F5  tracking loop      w = omega_fb (1 + (SINE_LOOP_GAIN - 1) max(0, 1 - s A |H_tau| / (m delta_max))): faster
                             while the feasible sine leaves the rudder room, omega_fb when it takes all of it

    Otherwise (a trapezium: psi_d'' = 0, no sine; a held setpoint) the command is tde-ismc-smooth's. Both run every
    sample, so either is warm when the recogniser changes its mind; the command is the one it chooses.
    """

    uses_preview = True

    def __init__(
        self,
        model: NominalModel,
        design: SmoothDesign,
        dt_s: float,
        *,
        rudder_rate_limit_deg_s: float,
        plan_settings: Any = None,
    ) -> None:
        from firmware_py.control.plan import PlanModel, PlanSettings  # here: the other laws need no planner

        self.smooth = TdeIsmcSmooth(model, design, dt_s)  # before the base's reset, which resets it too
        super().__init__(model, design, dt_s)
        self.plan_model = PlanModel(
            float(np.mean(model.k)), float(np.mean(model.q)), float(np.mean(model.p)), design.rudder_lag_s, dt_s
        )
        self.rudder_rate_limit_deg_s = min(rudder_rate_limit_deg_s, 1e9)  # "inf": no slew bound the solver sees
        self.plan_settings = plan_settings if plan_settings is not None else PlanSettings()
        self.omega_fb = self.lam / 2.0  # the tracking loop an octave below the reaching loop
        self.a_sine = _gain(SINE_WINDOW_S, dt_s)
        self.w2_min = (2.0 * math.pi / SINE_PERIOD_MAX_S) ** 2
        self.spec: Any = None
        self.plans: Any = None  # (orbit, entry from rest) of the selected reference
        self.plan: Any = None  # what this tracking follows

    def plan_request(self, spec: Any) -> PlanRequest | None:
        """What must be planned to follow the generated reference ``spec`` (None: SETPOINT, nothing)."""
        if spec is None:
            return None
        return PlanRequest(
            self.plan_model, spec, self.design.rudder_limit_deg, self.rudder_rate_limit_deg_s, self.plan_settings
        )

    def preview(self, spec: Any, plans: Any = None) -> None:
        """The reference the controller generates from now on (a ``ReferenceSpec``, or None: no preview) and its
        finished plans (``make_plans`` of ``plan_request(spec)``), or None: the smooth law until they are handed in."""
        self.spec, self.plan = spec, None
        self.plans = None if spec is None else plans
        self.smooth.reset()
        self.started = False

    def reset(self) -> None:
        super().reset()
        self.plan = None
        self.smooth.reset()
        # the sine recogniser (SETPOINT): exponential-window means of psi_d psi_d'', psi_d², psi_d''²
        self.s_pa: Value = 0.0
        self.s_pp: Value = 0.0
        self.s_aa: Value = 0.0
        self.locked: Value = False

    def step(
        self,
        yaw_deg: Value,
        yaw_rate_deg_s: Value,
        yaw_ref_deg: Value,
        yaw_rate_ref_deg_s: Value,
        yaw_acc_ref_deg_s2: Value,
        tau_prev_deg: Value,
        saturated_prev: Value = False,
        t_s: Value = None,
    ) -> Value:
        """The raw command tau [deg]; ``t_s`` is the reference's time [s] when the controller generates it."""
        if self.plans is None or t_s is None:
            return self._streamed(
                yaw_deg,
                yaw_rate_deg_s,
                yaw_ref_deg,
                yaw_rate_ref_deg_s,
                yaw_acc_ref_deg_s2,
                tau_prev_deg,
                saturated_prev,
            )
        dt = self.dt_s
        n = round(t_s / dt)
        d = self.design.feedback_delay_samples
        if self.plan is None:
            from firmware_py.control.plan import MotionPlan

            orbit, from_rest = self.plans
            self.plan = from_rest if n == 0 else MotionPlan(n, np.empty(0), np.empty((0, 3)), orbit)
        tau_p, _, _, delta_p = self.plan.sample(n)
        _, psi_p, rate_p, _ = self.plan.sample(max(n - d, self.plan.start))  # the feedback is d samples old
        return self._track(yaw_deg, yaw_rate_deg_s, tau_p, delta_p, psi_p, rate_p, tau_prev_deg)

    def _track(
        self,
        yaw_deg: Value,
        yaw_rate_deg_s: Value,
        tau_p: Value,
        delta_p: Value,
        psi_p: Value,
        rate_p: Value,
        tau_prev_deg: Value,
        w: Value = None,
    ) -> Value:
        """S1-S9 around a plan: its command tau_p and deflection delta_p now, its yaw psi_p and rate psi_p' where the
        feedback comes from (d samples back); ``w`` the tracking loop's frequency [rad/s] (default omega_fb)."""
        m, dt = self.model, self.dt_s
        K, Cc, c = m.k, self.c_psi_c, m.c
        d = self.design.feedback_delay_samples
        e, de = yaw_deg - psi_p, yaw_rate_deg_s - rate_p
        if not self.started:
            self._start(yaw_deg, yaw_rate_deg_s, e, de, 0.0, tau_prev_deg)
        self.delta_hat_hist.appendleft(self.delta_hat)  # (the oldest falls off the end)
        self.delta_hat = self.delta_hat + self.a_delta * (tau_prev_deg - self.delta_hat)  # S1
        hist = self.delta_hat_hist
        delta_bar = 0.5 * (hist[d - 1] + hist[d]) if d >= 1 else 0.5 * (self.delta_hat + hist[0])
        lam = (
            c * (yaw_rate_deg_s - self.rate_prev) / dt - K * delta_bar - c * (m.q * yaw_rate_deg_s + m.p * yaw_deg)
        )  # S2, eq. (5) less the nominal model
        self.rate_prev = yaw_rate_deg_s
        self.lambda_1 = self.lambda_1 + self.a_lambda * (lam - self.lambda_1)
        self.lambda_hat = self.lambda_hat + self.a_lambda * (self.lambda_1 - self.lambda_hat)
        self.e_hat = self.e_hat + 0.5 * dt * (de + self.de_prev) + self.a_psi * (e - self.e_hat)  # S3
        self.de_prev = de
        self.de_1 = self.de_1 + self.a_omega * (de - self.de_1)
        self.de_f = self.de_f + self.a_omega * (self.de_1 - self.de_f)
        w = self.omega_fb if w is None else w
        delta_d = delta_p - Cc * (w * w * self.e_hat + 2.0 * w * self.de_f) / (K * m.c_psi) - self.lambda_hat / K  # S5
        o, limit = self.ops, self.design.rudder_limit_deg
        delta_d = o.minimum(o.maximum(delta_d, -limit), limit)  # S8
        return self.delta_hat + (tau_p - delta_p) + self.g * (delta_d - self.delta_hat)  # S9

    # -- SETPOINT: the reference a sample at a time ----------------------------------------------------------------
    def _streamed(
        self,
        yaw_deg: Value,
        yaw_rate_deg_s: Value,
        yaw_ref_deg: Value,
        yaw_rate_ref_deg_s: Value,
        yaw_acc_ref_deg_s2: Value,
        tau_prev_deg: Value,
        saturated_prev: Value,
    ) -> Value:
        """F1-F4 (see the class docstring): a sine recognised in (psi_d, psi_d', psi_d'') is tracked in phase at the
        share the servo can deliver; anything else, the smooth law. Both run every sample (their state stays warm,
        the switch is bumpless as far as the loops go; the limits rate-limit the command as always)."""
        smooth = self.smooth.step(
            yaw_deg, yaw_rate_deg_s, yaw_ref_deg, yaw_rate_ref_deg_s, yaw_acc_ref_deg_s2, tau_prev_deg, saturated_prev
        )
        o, m, dt = self.ops if self.started else _ops(yaw_deg), self.model, self.dt_s
        psi, rate, acc = yaw_ref_deg, yaw_rate_ref_deg_s, yaw_acc_ref_deg_s2
        a = self.a_sine  # F1: exponential-window means over T_sine
        self.s_pa = self.s_pa + a * (psi * acc - self.s_pa)
        self.s_pp = self.s_pp + a * (psi * psi - self.s_pp)
        self.s_aa = self.s_aa + a * (acc * acc - self.s_aa)
        s_pp, s_aa = o.maximum(self.s_pp, SINE_FLOOR_DEG2), o.maximum(self.s_aa, SINE_FLOOR_DEG2)
        w2 = -self.s_pa / s_pp  # F1: psi_d'' = -w² psi_d, least squares over the window
        residual = 1.0 - self.s_pa * self.s_pa / (s_pp * s_aa)  # 1 - corr(psi_d, psi_d'')²: 0 for a sine
        self.locked = (
            (self.s_pp > SINE_FLOOR_DEG2)
            & (self.s_aa > SINE_FLOOR_DEG2)
            & (w2 > self.w2_min)
            & (residual < SINE_RESIDUAL)
        )
        w2 = o.maximum(w2, self.w2_min)
        w = o.sqrt(w2)
        # F2: what one deg of yaw at w takes of deflection (H_delta) and of command (H_tau), eq. (1) with the lag
        K, Q, P, T = m.k, m.q, m.p, self.design.rudder_lag_s
        hd_re, hd_im = (-w2 - P) / (4.0 * K), (-Q * w) / (4.0 * K)  # delta = H_delta psi
        ht_re, ht_im = hd_re - hd_im * w * T, hd_im + hd_re * w * T  # tau = (1 + j w T_delta) delta
        amplitude = o.sqrt(psi * psi + rate * rate / w2)  # A² = psi_d² + psi_d'²/w²
        need = o.maximum(amplitude * o.sqrt(ht_re * ht_re + ht_im * ht_im), 1e-9)  # the command amplitude at A
        share = o.minimum(
            o.minimum(
                self.plan_settings.margin * self.design.rudder_limit_deg / need,
                self.plan_settings.margin * self.rudder_rate_limit_deg_s / (need * w),
            ),
            1.0,
        )  # F3
        psi_g, rate_g = share * psi, share * rate  # the feasible part, in phase
        quad = rate_g / w  # the quadrature component A s cos(theta)
        tau_p, delta_p = ht_re * psi_g + ht_im * quad, hd_re * psi_g + hd_im * quad  # F4: the sine's inverse
        lag = self.design.feedback_delay_samples * dt  # the yaw and rate where the feedback comes from
        psi_back = psi_g - lag * rate_g - 0.5 * lag * lag * w2 * psi_g
        rate_back = rate_g + lag * w2 * psi_g - 0.5 * lag * lag * w2 * rate_g
        # F5: the tracking loop up to SINE_LOOP_GAIN times faster while the feasible sine leaves the rudder room
        # (its command amplitude s A |H_tau| well below m delta_max); at the limit it would only fight the limit
        room = o.maximum(1.0 - share * need / (self.plan_settings.margin * self.design.rudder_limit_deg), 0.0)
        w_track = self.omega_fb * (1.0 + (SINE_LOOP_GAIN - 1.0) * room)
        tracked = self._track(yaw_deg, yaw_rate_deg_s, tau_p, delta_p, psi_back, rate_back, tau_prev_deg, w_track)
        return o.where(self.locked, tracked, smooth)


def _ops(x: Value) -> Any:
    return _ArrayOps if isinstance(0.0 * x, np.ndarray) else _FloatOps


SINE_FLOOR_DEG2 = 1e-6  # F1: below this mean square [deg², (deg/s²)²] the window holds no sine to speak of
SINE_RESIDUAL = 0.02  # F1: 1 - corr² below this: a sine (a trapezium's psi_d'' = 0 never is)
SINE_PERIOD_MAX_S = 60.0  # F1: slower motion is left to the smooth law
SINE_WINDOW_S = 0.3  # F1: T_sine of the recogniser's means
SINE_LOOP_GAIN = 2.0  # F5: the tracking loop's frequency with the whole rudder to spare, over omega_fb


@dataclass(frozen=True)
class PlanRequest:
    """The plans tde-preview needs for one generated reference, as pure data (hashable, picklable: it crosses to a
    worker process): its plan model, the reference, the servo's deflection [deg] and slew [deg/s] limits, and how
    the plan is made (``PlanSettings``)."""

    model: Any
    spec: Any
    rudder_limit_deg: float
    rudder_rate_limit_deg_s: float
    settings: Any


def make_plans(request: PlanRequest) -> tuple[Any, Any]:
    """(orbit, entry from rest) of ``request``: the QPs, a fraction of a second to a second each; never called on the
    control task's thread (``firmware_py.planning`` runs it in a worker, or before READY=1)."""
    return reference_plans(
        request.model, request.spec, request.rudder_limit_deg, request.rudder_rate_limit_deg_s, request.settings
    )


@functools.lru_cache(maxsize=32)
def reference_plans(
    model: Any, spec: Any, rudder_limit_deg: float, rudder_rate_limit_deg_s: float, settings: Any
) -> tuple[Any, Any]:
    """(orbit, entry from rest at the reference's start) of a generated reference: the QPs of ``firmware_py.control.
    plan``, made once per process and argument set (each a fraction of a second to a second here)."""
    from firmware_py.control.plan import Planner
    from firmware_py.control.references import evaluate

    period = round(spec.period_s / model.dt_s)
    planner = Planner(
        model,
        evaluate(spec, np.arange(period) * model.dt_s)[0],
        rudder_limit_deg=rudder_limit_deg,
        rudder_rate_limit_deg_s=rudder_rate_limit_deg_s,
        settings=settings,
    )
    orbit = planner.orbit()
    return orbit, planner.entry(orbit, 0, (0.0, 0.0, 0.0), 0.0)


ControlLaw = TdeIsmc | Smc | TdeIsmcSmooth | SmcSmooth | TdePreview
