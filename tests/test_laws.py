"""The control laws against eqs. (3), (5), (6) and (9), (10) written out by hand, per channel, in scalars."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.laws import (
    DEG_PER_RAD,
    NominalModel,
    Smc,
    SmcGains,
    TdeIsmc,
    TdeIsmcGains,
    make_law,
    paper_gains,
)
from firmware_py.safety import RudderLimits
from firmware_py.signals import YawMeasurement, YawReference

DT = 0.001
# A deliberately non-uniform model and gains, so every channel has its own numbers.
MODEL = NominalModel(k=(-0.5, -0.4, -0.6, -0.3), q=(-0.4, -0.5, -0.45, -0.47), p=(-0.2, -0.1, -0.19, -0.3),
                     weights=(0.1, 0.2, 0.3, 0.4), c_psi=(1.0, 2.0, 0.5, 1.5))
TDE_GAINS = TdeIsmcGains(k_sigma=(40.0, 46.0, 50.0, 30.0), k_i=(0.01, 0.0081, 0.02, 0.5),
                         k_n=(0.0152, 0.1, 0.2, 0.3))
SMC_GAINS = SmcGains(k_s=(3.0, 2.0, 1.0, 3.01), k_dot=(63.0, 60.0, 50.0, 40.0))


def sgn(x: float) -> float:
    return (x > 0) - (x < 0)


def tde_by_hand(i: int, e: float, de: float, integral: float, acc_ref: float, acc: float, tau_prev: float,
                model: NominalModel = MODEL, g: TdeIsmcGains = TDE_GAINS,
                lam_hat: float | None = None) -> float:
    """Eq. (6) for channel i with psi* = c psi: -K^-1 psi*''(t-L) + tau(t-L) + K^-1 C^-1 [...]."""
    c = model.weights[i] * model.c_psi[i]  # C_psi c
    k, cpsi = model.k[i], model.c_psi[i]
    sigma = c * de + g.k_n[i] * c * e + g.k_i[i] * c * integral  # eq. (3)
    if lam_hat is None:  # unfiltered: eq. (5) literally
        lam_hat = (c / cpsi) * acc - k * tau_prev
    tde = -lam_hat / k
    ismc = (c * acc_ref + g.k_n[i] * c * de + g.k_i[i] * c * e + g.k_sigma[i] * sgn(sigma)) / (k * cpsi)
    return tde + ismc


def smc_by_hand(i: int, yaw: float, rate: float, e: float, de: float, acc_ref: float,
                model: NominalModel = MODEL, g: SmcGains = SMC_GAINS) -> float:
    """Eq. (10) for channel i with Lambda = Q psi*' + P psi*, psi* = c psi."""
    c = model.weights[i] * model.c_psi[i]
    k, cpsi, w = model.k[i], model.c_psi[i], model.weights[i]
    s = c * de + g.k_s[i] * c * e  # eq. (9)
    lam = model.q[i] * w * rate + model.p[i] * w * yaw
    return (c * acc_ref - cpsi * lam + g.k_s[i] * c * de + g.k_dot[i] * sgn(s)) / (k * cpsi)


def meas(yaw: float, rate: float) -> YawMeasurement:
    return YawMeasurement(yaw, rate)


REF = YawReference(3.0, 2.0, 4.0)


@pytest.mark.parametrize("uniform", [False, True])
def test_tde_ismc_unfiltered_is_eq6_first_and_later_step(uniform: bool) -> None:
    model, gains = (NominalModel(), TdeIsmcGains()) if uniform else (MODEL, TDE_GAINS)
    law = TdeIsmc(model=model, gains=gains, tde_filter_s=0.0)
    # first step after reset: no TDE memory (acc = 0, tau(t-L) = 0); e = 2, de = 1.5, int e = 2 * 0.001
    u1 = law.step(meas(1.0, 0.5), REF).rudder_deg
    for i in range(4):
        assert u1[i] == pytest.approx(tde_by_hand(i, 2.0, 1.5, 0.002, 4.0, 0.0, 0.0, model, gains), rel=1e-12)
    # second step: psi''(t-L) = (0.7 - 0.5) / dt = 200, tau(t-L) = u1, int e = 0.002 + 1.9 * 0.001
    u2 = law.step(meas(1.1, 0.7), REF).rudder_deg
    for i in range(4):
        expected = tde_by_hand(i, 1.9, 1.3, 0.0039, 4.0, 200.0, float(u1[i]), model, gains)
        assert u2[i] == pytest.approx(expected, rel=1e-12)
    assert float(law.integral_deg_s) == pytest.approx(0.0039, rel=1e-12)


def test_tde_ismc_paper_numbers_first_step() -> None:
    """Explicit numbers: c = 0.25, K = -0.501, K_sigma = 0.81 * 180/pi, K_n = 0.0152, K_i = 0.0081."""
    law = TdeIsmc(tde_filter_s=0.0)
    u = law.step(meas(1.0, 0.5), REF).rudder_deg
    expected = (0.25 * 4.0 + 0.0152 * 0.25 * 1.5 + 0.0081 * 0.25 * 2.0 + 0.81 * 180 / math.pi) / -0.501
    np.testing.assert_allclose(u, [expected] * 4, rtol=1e-12)


def test_tde_ismc_filter_recursion() -> None:
    T = 0.5
    law = TdeIsmc(model=MODEL, gains=TDE_GAINS, tde_filter_s=T)
    a = 1.0 - math.exp(-DT / T)
    u1 = law.step(meas(1.0, 0.5), REF).rudder_deg
    # first step: the raw estimate is 0 (no memory), the filtered one stays 0
    np.testing.assert_array_equal(law.lambda_hat, np.zeros(4))
    for i in range(4):
        assert u1[i] == pytest.approx(tde_by_hand(i, 2.0, 1.5, 0.002, 4.0, 0.0, 0.0, lam_hat=0.0), rel=1e-12)
    u2 = law.step(meas(1.1, 0.7), REF).rudder_deg
    lam1 = np.zeros(4)
    for i in range(4):
        lam_raw = MODEL.weights[i] * 200.0 - MODEL.k[i] * float(u1[i])  # eq. (5), c psi'' - K tau
        lam1[i] = 0.0 + a * (lam_raw - 0.0)
        expected = tde_by_hand(i, 1.9, 1.3, 0.0039, 4.0, 200.0, float(u1[i]), lam_hat=lam1[i])
        assert u2[i] == pytest.approx(expected, rel=1e-12)
    np.testing.assert_allclose(law.lambda_hat, lam1, rtol=1e-12)
    # third step: the recursion lambda_k = lambda_{k-1} + a (lam_k - lambda_{k-1})
    law.step(meas(1.2, 0.6), REF)
    for i in range(4):
        lam_raw = MODEL.weights[i] * (-100.0) - MODEL.k[i] * float(u2[i])
        assert law.lambda_hat[i] == pytest.approx(lam1[i] + a * (lam_raw - lam1[i]), rel=1e-9)


@pytest.mark.parametrize("uniform", [False, True])
def test_smc_is_eq10_with_nominal_lambda(uniform: bool) -> None:
    model, gains = (NominalModel(), SmcGains()) if uniform else (MODEL, SMC_GAINS)
    law = Smc(model=model, gains=gains)
    for yaw, rate in [(1.0, 0.5), (-2.0, 3.0), (3.0, 2.0)]:
        u = law.step(meas(yaw, rate), REF).rudder_deg
        for i in range(4):
            expected = smc_by_hand(i, yaw, rate, 3.0 - yaw, 2.0 - rate, 4.0, model, gains)
            assert u[i] == pytest.approx(expected, rel=1e-12, abs=1e-12)


def test_smc_paper_numbers() -> None:
    u = Smc().step(meas(1.0, 0.5), REF).rudder_deg
    lam = -0.46975 * 0.25 * 0.5 + -0.1905 * 0.25 * 1.0
    expected = (0.25 * 4.0 - lam + 3.01 * 0.25 * 1.5 + 1.1 * 180 / math.pi) / -0.501
    np.testing.assert_allclose(u, [expected] * 4, rtol=1e-12)


def test_sign_is_zero_on_the_surface() -> None:
    """sigma = 0 (and s = 0): sign(0) = 0, so no switching term; with zero feed-forward the command is 0."""
    tde = TdeIsmc(model=MODEL, gains=TDE_GAINS, tde_filter_s=0.0)
    np.testing.assert_array_equal(tde.step(meas(1.0, 2.0), YawReference(1.0, 2.0, 0.0)).raw_deg, np.zeros(4))
    smc = Smc(model=MODEL, gains=SMC_GAINS)
    np.testing.assert_array_equal(smc.step(meas(0.0, 0.0), YawReference(0.0, 0.0, 0.0)).raw_deg, np.zeros(4))
    # on the surface with a feed-forward: only c psi_d'' / (K C) remains
    cmd = smc.step(meas(0.0, 0.0), YawReference(0.0, 0.0, 2.0)).raw_deg
    np.testing.assert_allclose(cmd, [MODEL.weights[i] * 2.0 / MODEL.k[i] for i in range(4)], rtol=1e-12)


def test_sigma_and_surface_methods() -> None:
    tde = TdeIsmc(model=MODEL, gains=TDE_GAINS)
    sig = tde.sigma(np.array(2.0), np.array(1.5), np.array(0.01))
    for i in range(4):
        c = MODEL.weights[i] * MODEL.c_psi[i]
        expected = c * 1.5 + TDE_GAINS.k_n[i] * c * 2.0 + TDE_GAINS.k_i[i] * c * 0.01
        assert sig[i] == pytest.approx(expected, rel=1e-12)
    s = Smc(model=MODEL, gains=SMC_GAINS).surface(np.array(2.0), np.array(1.5))
    for i in range(4):
        c = MODEL.weights[i] * MODEL.c_psi[i]
        assert s[i] == pytest.approx(c * 1.5 + SMC_GAINS.k_s[i] * c * 2.0, rel=1e-12)


def test_tde_feeds_back_the_sent_clipped_command() -> None:
    limits = RudderLimits(deflection_deg=5.0)
    law = TdeIsmc(tde_filter_s=0.0, limits=limits)
    first = law.step(meas(1.0, 0.5), REF)
    assert np.all(np.abs(first.raw_deg) > 5.0)  # the law asks for more than the limit
    np.testing.assert_array_equal(first.rudder_deg, np.clip(first.raw_deg, -5.0, 5.0))
    assert first.saturated.all()
    second = law.step(meas(1.1, 0.7), REF)
    sent = float(first.rudder_deg[0])
    assert sent == -5.0
    expected = tde_by_hand(0, 1.9, 1.3, 0.0039, 4.0, 200.0, sent, NominalModel(), TdeIsmcGains())
    assert second.raw_deg[0] == pytest.approx(expected, rel=1e-12)
    # and not the unclipped one
    unclipped = float(first.raw_deg[0])
    wrong = tde_by_hand(0, 1.9, 1.3, 0.0039, 4.0, 200.0, unclipped, NominalModel(), TdeIsmcGains())
    assert abs(second.raw_deg[0] - wrong) > 1.0


@pytest.mark.parametrize("name", ["tde-ismc", "smc"])
def test_reset_restores_first_step(name: str) -> None:
    law = make_law(name, model=MODEL, tde_ismc_gains=TDE_GAINS, smc_gains=SMC_GAINS)
    first = law.step(meas(1.0, 0.5), REF).raw_deg
    for y in (1.1, 1.3, -0.4):
        law.step(meas(y, 0.7), REF)
    law.reset()
    np.testing.assert_array_equal(law.step(meas(1.0, 0.5), REF).raw_deg, first)
    np.testing.assert_array_equal(law.tau_prev_deg, np.clip(first, -np.inf, np.inf))


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(*[st.floats(-50, 50)] * 5), min_size=1, max_size=8), st.booleans(),
       st.sampled_from(["tde-ismc", "smc"]))
def test_batch_equals_scalar_runs(steps: list[tuple[float, ...]], uniform: bool, name: str) -> None:
    B = 3
    kw = {} if uniform else {"model": MODEL, "tde_ismc_gains": TDE_GAINS, "smc_gains": SMC_GAINS}
    limits = RudderLimits(20.0, 5000.0, 0.01)
    batch = make_law(name, batch_shape=(B,), limits=limits, **kw)
    singles = [make_law(name, limits=limits, **kw) for _ in range(B)]
    for n, s in enumerate(steps):
        x = [np.array([v * (b + 1) + n for b in range(B)]) for v in s]
        out = batch.step(YawMeasurement(x[0], x[1]), YawReference(x[2], x[3], x[4]))
        assert out.rudder_deg.shape == (B, 4)
        for b, law in enumerate(singles):
            one = law.step(YawMeasurement(float(x[0][b]), float(x[1][b])),
                           YawReference(float(x[2][b]), float(x[3][b]), float(x[4][b])))
            np.testing.assert_array_equal(out.rudder_deg[b], one.rudder_deg)
            np.testing.assert_array_equal(out.raw_deg[b], one.raw_deg)
            np.testing.assert_array_equal(out.saturated[b], one.saturated)


def test_non_finite_measurement_gives_neutral_saturated() -> None:
    out = TdeIsmc().step(meas(math.nan, 0.0), REF)
    np.testing.assert_array_equal(out.rudder_deg, np.zeros(4))
    assert out.saturated.all()


@pytest.mark.parametrize("dt", [0.0, -0.001, math.inf, math.nan])
@pytest.mark.parametrize("name", ["tde-ismc", "smc"])
def test_invalid_dt_raises(name: str, dt: float) -> None:
    with pytest.raises(ValueError, match="dt_s"):
        make_law(name, dt_s=dt)


@pytest.mark.parametrize("name", ["tde-ismc", "smc"])
def test_zero_k_raises(name: str) -> None:
    with pytest.raises(ValueError, match="K"):
        make_law(name, model=NominalModel(k=(-0.5, 0.0, -0.5, -0.5)))


def test_unknown_law_raises() -> None:
    with pytest.raises(ValueError, match="unknown law"):
        make_law("pid")


def test_paper_gains_units() -> None:
    tde_rad, smc_rad = paper_gains("rad")
    tde_deg, smc_deg = paper_gains("deg")
    assert tde_deg.k_sigma == (0.81,) * 4 and smc_deg.k_dot == (1.1,) * 4
    for r, d in zip(tde_rad.k_sigma + smc_rad.k_dot, tde_deg.k_sigma + smc_deg.k_dot, strict=True):
        assert r / d == pytest.approx(180 / math.pi, rel=1e-15)
    assert pytest.approx(180 / math.pi, rel=1e-15) == DEG_PER_RAD
    assert (tde_rad.k_i, tde_rad.k_n, smc_rad.k_s) == (tde_deg.k_i, tde_deg.k_n, smc_deg.k_s)
    assert tde_rad.k_i == (0.0081,) * 4 and tde_rad.k_n == (0.0152,) * 4 and smc_rad.k_s == (3.01,) * 4
    with pytest.raises(ValueError, match="gain units"):
        paper_gains("grad")
