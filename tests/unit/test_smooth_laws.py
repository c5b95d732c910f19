"""The smooth laws against their equations (S1-S9 of ``firmware_py.control.laws``), written out by hand in scalars,
and the properties their design rules promise."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.config import ControllerSettings
from firmware_py.control.laws import NominalModel, SmcSmooth, SmoothDesign, TdeIsmcSmooth
from firmware_py.control.limits import RudderLimits, limit_rudder

DT = 0.001
K, Q, P, C = -0.501, -0.46975, -0.1905, 0.25
DESIGN = SmoothDesign()
PAR = DESIGN.parameters(K)


def lp(x: float, u: float, t: float) -> float:
    return x + (1 - math.exp(-DT / t)) * (u - x)


def reach(x: float, cap: float) -> float:
    lam, rho = PAR["lambda_per_s"], PAR["rho_deg_s3"]
    phi = rho / (2 * lam * lam)
    f = lam * abs(x) if abs(x) <= phi else math.sqrt(2 * rho * abs(x)) - rho / (2 * lam)
    return math.copysign(min(f, cap), x) if x else 0.0


class ByHand:
    """S1-S9 for one channel with C_psi = 1, the delay d = 1 of the default design, written from the equations."""

    def __init__(self, tde: bool) -> None:
        self.tde, self.started = tde, False

    def step(self, yaw: float, rate: float, ref: tuple[float, float, float], tau_prev: float, sat_prev: bool) -> float:
        e, de = ref[0] - yaw, ref[1] - rate
        if not self.started:
            self.dh = self.dh_1 = self.dh_2 = tau_prev  # delta_hat now, one and two samples ago
            self.w_prev, self.l1, self.lh = rate, 0.0, 0.0
            self.eh, self.de_prev, self.d1, self.df, self.a1, self.af = e, de, de, de, ref[2], ref[2]
            self.i, self.dd, self.raw, self.excess = 0.0, tau_prev, tau_prev, 0.0
            self.started = True
        self.dh_2, self.dh_1 = self.dh_1, self.dh
        self.dh = lp(self.dh, tau_prev, DESIGN.rudder_lag_s)  # S1
        limited = (self.raw - tau_prev if sat_prev else 0.0) + self.excess
        self.eh = self.eh + DT / 2 * (de + self.de_prev) + (1 - math.exp(-DT / PAR["T_psi_s"])) * (e - self.eh)  # S3
        self.de_prev = de
        self.d1 = lp(self.d1, de, PAR["T_omega_s"])
        self.df = lp(self.df, self.d1, PAR["T_omega_s"])
        self.a1 = lp(self.a1, ref[2], PAR["T_omega_s"])
        self.af = lp(self.af, self.a1, PAR["T_omega_s"])
        if self.tde:
            lam_raw = C * (rate - self.w_prev) / DT - K * (self.dh_1 + self.dh_2) / 2  # S2 with d = 1
            self.w_prev = rate
            self.l1 = lp(self.l1, lam_raw, PAR["T_lambda_s"])
            self.lh = lp(self.lh, self.l1, PAR["T_lambda_s"])
            if not (self.eh / K) * limited > 0:  # S4
                self.i += DT * self.eh
            sigma = C * (self.df + PAR["K_n_per_s"] * self.eh + PAR["K_i_per_s2"] * self.i)  # S5
            nu = reach(sigma, PAR["K_sigma_deg_s2"])  # S6
            raw = (
                C * self.af + PAR["K_n_per_s"] * C * self.df + PAR["K_i_per_s2"] * C * self.eh + nu
            ) / K - self.lh / K  # S7
        else:
            s = C * (self.df + PAR["K_s_per_s"] * self.eh)
            nu = reach(s, PAR["K_sigma_deg_s2"])
            lam = Q * C * (ref[1] - self.df) + P * C * (ref[0] - self.eh)
            raw = (C * self.af - lam + PAR["K_s_per_s"] * C * self.df + nu) / K
        dd = min(max(raw, -DESIGN.rudder_limit_deg), DESIGN.rudder_limit_deg)  # S8
        slew = PAR["r_delta_deg_s"] * DT
        dd = min(max(dd, self.dd - slew), self.dd + slew)
        self.excess, self.dd = raw - dd, dd
        g = (1 - math.exp(-DT / PAR["T_c_s"])) / (1 - math.exp(-DT / DESIGN.rudder_lag_s))
        self.raw = self.dh + g * (dd - self.dh)  # S9
        return self.raw


@pytest.mark.parametrize("law", [TdeIsmcSmooth, SmcSmooth])
def test_each_step_is_its_equation(law: type) -> None:
    """1500 steps of a noisy, saturating run: the law equals the equations written out by hand."""
    ctrl, hand = law(NominalModel(), DESIGN, DT), ByHand(law is TdeIsmcSmooth)
    limits = RudderLimits(35.0, 400.0, 0.01)
    rng = np.random.default_rng(5)
    sent, sat, yaw, rate, limited = 0.0, False, 0.0, 0.0, 0
    for k in range(1500):
        step = 90.0 if k > 100 else 0.0  # a step the rudders cannot follow at once: the limits act
        ref = (step + 20.0 * math.sin(0.02 * k), 0.4 * math.cos(0.02 * k), -0.008 * math.sin(0.02 * k))
        yaw += float(rng.normal(0, 0.05)) - 0.01 * sent
        rate = float(rng.normal(0, 0.5))
        got, want = ctrl.step(yaw, rate, *ref, sent, sat), hand.step(yaw, rate, ref, sent, sat)
        assert got == pytest.approx(want, rel=1e-11, abs=1e-11), k
        sent, sat = limit_rudder(got, sent, limits, DT)
        limited += sat
    assert limited > 10  # the run did reach a limit, so the anti-windup path ran


def test_design_rules() -> None:
    """The derived parameters are the rules of ``SmoothDesign``, from the plant's structure, not fitted."""
    assert PAR["T_c_s"] == DESIGN.rudder_lag_s / 5 and PAR["lambda_per_s"] == 1 / (2 * PAR["T_c_s"])
    w = PAR["lambda_per_s"] / 5
    assert (PAR["K_n_per_s"], PAR["K_i_per_s2"], PAR["K_s_per_s"]) == (2 * w, w * w, w)
    assert PAR["K_sigma_deg_s2"] == pytest.approx(0.501 * 35.0) and PAR["r_delta_deg_s"] == 35.0
    assert PAR["rho_deg_s3"] == pytest.approx(0.501 * 35.0 / 4)
    assert PAR["T_psi_s"] == pytest.approx(0.01 / 0.05) and PAR["T_lambda_s"] == PAR["T_c_s"]
    # the reaching loop T_c s² + s + lambda is damped 1/sqrt(2)
    assert 1 / (2 * math.sqrt(PAR["T_c_s"] * PAR["lambda_per_s"])) == pytest.approx(1 / math.sqrt(2))
    with pytest.raises(ValueError, match="lag_inversion"):
        SmoothDesign(lag_inversion=0.0)


def test_reaching_term_is_continuous_linear_near_zero_and_capped() -> None:
    law = TdeIsmcSmooth(NominalModel(), DESIGN, DT)
    law.step(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # starts it on floats
    phi, lam = PAR["phi_deg_s"], PAR["lambda_per_s"]
    for x in (1e-6, 0.1 * phi, 0.999 * phi):
        assert law._reach(x, 1e9) == pytest.approx(lam * x, rel=1e-12)
    below, above = law._reach(phi * (1 - 1e-9), 1e9), law._reach(phi * (1 + 1e-9), 1e9)
    assert above == pytest.approx(below, rel=1e-6)  # continuous (and C¹) at phi
    assert law._reach(1e6, 17.0) == 17.0 and law._reach(-1e6, 17.0) == -17.0 and law._reach(0.0, 17.0) == 0.0
    on_arrays = TdeIsmcSmooth(NominalModel(), DESIGN, DT)
    on_arrays.step(*(np.zeros(3) for _ in range(6)))
    xs = np.linspace(-50, 50, 2001)
    ys = on_arrays._reach(xs, 1e9)
    assert np.all(np.diff(ys) >= 0)  # monotonic
    assert list(ys[::100]) == [law._reach(float(x), 1e9) for x in xs[::100]]  # the same numbers on floats


def test_lag_inversion_reaches_the_demand_with_t_c() -> None:
    """S9: with the rudder model exact, the deflection approaches delta_d as exp(-L/T_c) per sample."""
    law = SmcSmooth(NominalModel(), DESIGN, DT)
    law.step(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # start the state
    delta, target = 0.0, 2.0
    law.delta_hat, law.delta_d, law.slew_deg = delta, target, 1e9
    tau = law.delta_hat + law.g * (target - law.delta_hat)
    a = 1 - math.exp(-DT / DESIGN.rudder_lag_s)
    delta_next = delta + a * (tau - delta)  # the plant's lag, exact for a held command
    assert target - delta_next == pytest.approx(math.exp(-DT / PAR["T_c_s"]) * (target - delta), rel=1e-12)


def test_conditional_integration_freezes_while_limited_toward_the_limit() -> None:
    """e > 0 and K < 0: integrating e lowers the demanded deflection (through sigma and nu, divided by K)."""
    law = TdeIsmcSmooth(NominalModel(), DESIGN, DT)
    law.step(0.0, 0.0, 0.01, 0.0, 0.0, 0.0)
    law.excess = 0.0  # the demand filter let the last demand through
    before = law.integral_e
    law.step(0.0, 0.0, 0.01, 0.0, 0.0, law.raw_prev + 3.0, True)  # the law asked for less than the lower limit
    assert law.integral_e == before  # integrating would push further into that limit: frozen
    law.excess = 0.0
    law.step(0.0, 0.0, 0.01, 0.0, 0.0, law.raw_prev - 3.0, True)  # the upper limit cut it: integrating pulls away
    assert law.integral_e > before
    after = law.integral_e
    law.excess = 0.0
    law.step(0.0, 0.0, 0.01, 0.0, 0.0, law.raw_prev + 3.0, False)  # not flagged: the quantum, not a limit
    assert law.integral_e > after


@settings(max_examples=20, deadline=None)
@given(
    st.lists(st.tuples(*[st.floats(-40, 40)] * 5), min_size=2, max_size=12),
    st.sampled_from(["tde-ismc-smooth", "smc-smooth"]),
)
def test_arrays_equal_floats_bit_for_bit(steps: list[tuple[float, ...]], name: str) -> None:
    s = ControllerSettings()
    limits = RudderLimits(35.0, 400.0, 0.01)
    batch, singles = s.make_law(name), [s.make_law(name) for _ in range(3)]
    sent_b, sat_b = np.zeros(3), np.zeros(3, dtype=bool)
    sent_1, sat_1 = [0.0] * 3, [False] * 3
    for n, step in enumerate(steps):
        x = [np.array([v * (b + 1) / 3 + n for b in range(3)]) for v in step]
        raw = batch.step(*x, sent_b, sat_b)
        for b, law in enumerate(singles):
            one = law.step(*(float(v[b]) for v in x), sent_1[b], sat_1[b])
            assert one == raw[b]
            sent_1[b], sat_1[b] = limit_rudder(one, sent_1[b], limits, DT)
        sent_b, sat_b = limit_rudder(raw, sent_b, limits, DT)
        assert list(sent_b) == sent_1


def test_a_law_switch_starts_the_smooth_law_from_the_command_sent() -> None:
    """A fresh smooth law takes over at -35 deg: its rudder model starts there, not at neutral."""
    law = ControllerSettings().make_law("tde-ismc-smooth")
    raw = law.step(0.0, 0.0, 0.0, 0.0, 0.0, -35.0, True)
    assert law.delta_hat == pytest.approx(-35.0) and abs(raw + 35.0) < 5.0
