"""The control laws against eqs. (3), (5), (6) and (9), (10) written out by hand, per channel, in scalars."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.config import ControllerSettings
from firmware_py.control.laws import (
    DEG_PER_RAD,
    NominalModel,
    Smc,
    SmcGains,
    TdeIsmc,
    TdeIsmcGains,
    paper_gains,
    sign,
)
from firmware_py.control.limits import RudderLimits, limit_rudder

DT = 0.001
# A deliberately non-uniform model and gains (one value per rudder), so every channel has its own numbers.
A = np.array
MODEL = NominalModel(
    k=A([-0.5, -0.4, -0.6, -0.3]),
    q=A([-0.4, -0.5, -0.45, -0.47]),
    p=A([-0.2, -0.1, -0.19, -0.3]),
    c=A([0.1, 0.2, 0.3, 0.4]),
    c_psi=A([1.0, 2.0, 0.5, 1.5]),
)
TDE_GAINS = TdeIsmcGains(
    k_sigma=A([40.0, 46.0, 50.0, 30.0]), k_i=A([0.01, 0.0081, 0.02, 0.5]), k_n=A([0.0152, 0.1, 0.2, 0.3])
)
SMC_GAINS = SmcGains(k_s=A([3.0, 2.0, 1.0, 3.01]), k_dot=A([63.0, 60.0, 50.0, 40.0]))
REF = (3.0, 2.0, 4.0)  # psi_d [deg], psi_d' [deg/s], psi_d'' [deg/s²]


def sgn(x: float) -> float:
    return (x > 0) - (x < 0)


def at(x: object, i: int) -> float:
    """Channel i of a per-rudder parameter (or the parameter itself when it is the same on all four)."""
    return float(x[i]) if isinstance(x, np.ndarray) else float(x)  # type: ignore[index,arg-type]


def tde_by_hand(
    i: int,
    e: float,
    de: float,
    integral: float,
    acc_ref: float,
    acc: float,
    tau_prev: float,
    model: NominalModel = MODEL,
    g: TdeIsmcGains = TDE_GAINS,
    lam_hat: float | None = None,
) -> float:
    """Eq. (6) for channel i with psi* = c psi: -K^-1 psi*''(t-L) + tau(t-L) + K^-1 C^-1 [...]."""
    c, k, cpsi = at(model.c, i), at(model.k, i), at(model.c_psi, i)
    cc = cpsi * c  # C_psi c
    sigma = cc * de + at(g.k_n, i) * cc * e + at(g.k_i, i) * cc * integral  # eq. (3)
    if lam_hat is None:  # unfiltered: eq. (5) literally
        lam_hat = c * acc - k * tau_prev
    tde = -lam_hat / k
    ismc = (cc * acc_ref + at(g.k_n, i) * cc * de + at(g.k_i, i) * cc * e + at(g.k_sigma, i) * sgn(sigma)) / (k * cpsi)
    return tde + ismc


def smc_by_hand(
    i: int,
    yaw: float,
    rate: float,
    e: float,
    de: float,
    acc_ref: float,
    model: NominalModel = MODEL,
    g: SmcGains = SMC_GAINS,
) -> float:
    """Eq. (10) for channel i with Lambda = Q psi*' + P psi*, psi* = c psi."""
    c, k, cpsi = at(model.c, i), at(model.k, i), at(model.c_psi, i)
    cc = cpsi * c
    s = cc * de + at(g.k_s, i) * cc * e  # eq. (9)
    lam = at(model.q, i) * c * rate + at(model.p, i) * c * yaw
    return (cc * acc_ref - cpsi * lam + at(g.k_s, i) * cc * de + at(g.k_dot, i) * sgn(s)) / (k * cpsi)


@pytest.mark.parametrize("per_rudder", [True, False])
def test_tde_ismc_unfiltered_is_eq6_first_and_later_step(per_rudder: bool) -> None:
    model, gains = (MODEL, TDE_GAINS) if per_rudder else (NominalModel(), TdeIsmcGains())
    law = TdeIsmc(model, gains, tde_filter_s=0.0)
    # first step after reset: no TDE memory (acc = 0); e = 2, de = 1.5, int e = 2 * 0.001; tau(t-L) = 0.3
    u1 = np.broadcast_to(law.step(1.0, 0.5, *REF, 0.3), (4,))
    for i in range(4):
        assert u1[i] == pytest.approx(tde_by_hand(i, 2.0, 1.5, 0.002, 4.0, 0.0, 0.3, model, gains), rel=1e-12)
    # second step: psi''(t-L) = (0.7 - 0.5) / dt = 200, tau(t-L) = u1, int e = 0.002 + 1.9 * 0.001
    u2 = np.broadcast_to(law.step(1.1, 0.7, *REF, u1.copy() if per_rudder else float(u1[0])), (4,))
    for i in range(4):
        expected = tde_by_hand(i, 1.9, 1.3, 0.0039, 4.0, 200.0, float(u1[i]), model, gains)
        assert u2[i] == pytest.approx(expected, rel=1e-12)
    assert float(law.integral_e) == pytest.approx(0.0039, rel=1e-12)


def test_tde_ismc_paper_numbers_first_step() -> None:
    """Explicit numbers: c = 0.25, K = -0.501, K_sigma = 0.81 * 180/pi, K_n = 0.0152, K_i = 0.0081."""
    u = TdeIsmc(tde_filter_s=0.0).step(1.0, 0.5, *REF, 0.0)
    expected = (0.25 * 4.0 + 0.0152 * 0.25 * 1.5 + 0.0081 * 0.25 * 2.0 + 0.81 * 180 / math.pi) / -0.501
    assert isinstance(u, float) and u == pytest.approx(expected, rel=1e-12)


def test_tde_ismc_filter_recursion() -> None:
    T = 0.5
    law = TdeIsmc(MODEL, TDE_GAINS, tde_filter_s=T)
    a = 1.0 - math.exp(-DT / T)
    u1 = law.step(1.0, 0.5, *REF, 0.0)
    # first step: the raw estimate is -K * 0 = 0 (no memory), the filtered one stays 0
    np.testing.assert_array_equal(law.lambda_hat, np.zeros(4))
    for i in range(4):
        assert u1[i] == pytest.approx(tde_by_hand(i, 2.0, 1.5, 0.002, 4.0, 0.0, 0.0, lam_hat=0.0), rel=1e-12)
    u2 = law.step(1.1, 0.7, *REF, u1)
    lam1 = np.zeros(4)
    for i in range(4):
        lam_raw = MODEL.c[i] * 200.0 - MODEL.k[i] * float(u1[i])  # eq. (5), c psi'' - K tau
        lam1[i] = 0.0 + a * (lam_raw - 0.0)
        expected = tde_by_hand(i, 1.9, 1.3, 0.0039, 4.0, 200.0, float(u1[i]), lam_hat=lam1[i])
        assert u2[i] == pytest.approx(expected, rel=1e-12)
    np.testing.assert_allclose(law.lambda_hat, lam1, rtol=1e-12)
    # third step: the recursion lambda_k = lambda_{k-1} + a (lam_k - lambda_{k-1})
    law.step(1.2, 0.6, *REF, u2)
    for i in range(4):
        lam_raw = MODEL.c[i] * (-100.0) - MODEL.k[i] * float(u2[i])
        assert law.lambda_hat[i] == pytest.approx(lam1[i] + a * (lam_raw - lam1[i]), rel=1e-9)


@pytest.mark.parametrize("per_rudder", [True, False])
def test_smc_is_eq10_with_nominal_lambda(per_rudder: bool) -> None:
    model, gains = (MODEL, SMC_GAINS) if per_rudder else (NominalModel(), SmcGains())
    law = Smc(model, gains)
    for yaw, rate in [(1.0, 0.5), (-2.0, 3.0), (3.0, 2.0)]:
        u = np.broadcast_to(law.step(yaw, rate, *REF, 0.0), (4,))
        for i in range(4):
            expected = smc_by_hand(i, yaw, rate, 3.0 - yaw, 2.0 - rate, 4.0, model, gains)
            assert u[i] == pytest.approx(expected, rel=1e-12, abs=1e-12)


def test_smc_paper_numbers() -> None:
    u = Smc().step(1.0, 0.5, *REF, 0.0)
    lam = -0.46975 * 0.25 * 0.5 + -0.1905 * 0.25 * 1.0
    expected = (0.25 * 4.0 - lam + 3.01 * 0.25 * 1.5 + 1.1 * 180 / math.pi) / -0.501
    assert u == pytest.approx(expected, rel=1e-12)


def test_sign_is_zero_on_the_surface() -> None:
    """sigma = 0 (and s = 0): sign(0) = 0, so no switching term; with zero feed-forward the command is 0."""
    assert (sign(0.0), sign(-0.0), sign(2.5), sign(-1e-300)) == (0.0, 0.0, 1.0, -1.0)
    np.testing.assert_array_equal(sign(np.array([0.0, 3.0, -2.0])), [0.0, 1.0, -1.0])
    tde = TdeIsmc(MODEL, TDE_GAINS, tde_filter_s=0.0)
    np.testing.assert_array_equal(tde.step(1.0, 2.0, 1.0, 2.0, 0.0, 0.0), np.zeros(4))
    smc = Smc(MODEL, SMC_GAINS)
    np.testing.assert_array_equal(smc.step(0.0, 0.0, 0.0, 0.0, 0.0, 0.0), np.zeros(4))
    # on the surface with a feed-forward: only c psi_d'' / (K C) remains... times C: C c psi_d'' / (K C)
    cmd = smc.step(0.0, 0.0, 0.0, 0.0, 2.0, 0.0)
    np.testing.assert_allclose(cmd, MODEL.c_psi * MODEL.c * 2.0 / (MODEL.k * MODEL.c_psi), rtol=1e-12)


def test_sigma_and_surface_methods() -> None:
    sig = TdeIsmc(MODEL, TDE_GAINS).sigma(2.0, 1.5, 0.01)
    s = Smc(MODEL, SMC_GAINS).surface(2.0, 1.5)
    for i in range(4):
        c = MODEL.c[i] * MODEL.c_psi[i]
        assert sig[i] == pytest.approx(c * 1.5 + TDE_GAINS.k_n[i] * c * 2.0 + TDE_GAINS.k_i[i] * c * 0.01, rel=1e-12)
        assert s[i] == pytest.approx(c * 1.5 + SMC_GAINS.k_s[i] * c * 2.0, rel=1e-12)


def test_tde_uses_the_command_it_is_given_as_tau_prev() -> None:
    """tau(t-L) is what was sent (after the limits), not what the law asked for."""
    limits = RudderLimits(rudder_limit_deg=5.0)
    law = TdeIsmc(tde_filter_s=0.0)
    raw = law.step(1.0, 0.5, *REF, 0.0)
    sent, saturated = limit_rudder(raw, 0.0, limits, DT)
    assert abs(raw) > 5.0 and sent == -5.0 and saturated
    second = law.step(1.1, 0.7, *REF, sent)
    expected = tde_by_hand(0, 1.9, 1.3, 0.0039, 4.0, 200.0, sent, NominalModel(), TdeIsmcGains())
    assert second == pytest.approx(expected, rel=1e-12)
    wrong = tde_by_hand(0, 1.9, 1.3, 0.0039, 4.0, 200.0, raw, NominalModel(), TdeIsmcGains())
    assert abs(second - wrong) > 1.0


@pytest.mark.parametrize("name", ["tde-ismc", "smc"])
def test_reset_restores_first_step(name: str) -> None:
    law = ControllerSettings().make_law(name)
    first = law.step(1.0, 0.5, *REF, 0.0)
    for y in (1.1, 1.3, -0.4):
        law.step(y, 0.7, *REF, 2.0)
    law.reset()
    assert law.step(1.0, 0.5, *REF, 0.0) == first


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(*[st.floats(-50, 50)] * 5), min_size=1, max_size=8), st.sampled_from(["tde-ismc", "smc"]))
def test_arrays_equal_floats_bit_for_bit(steps: list[tuple[float, ...]], name: str) -> None:
    """The same lines on a batch of 3 vehicles (arrays) and on each vehicle alone (floats), limits included."""
    B = 3
    settings_ = ControllerSettings()
    limits = RudderLimits(20.0, 5000.0, 0.01)
    batch = settings_.make_law(name)
    singles = [settings_.make_law(name) for _ in range(B)]
    sent_b, sent_1 = np.zeros(B), [0.0] * B
    for n, s in enumerate(steps):
        x = [np.array([v * (b + 1) + n for b in range(B)]) for v in s]
        raw = batch.step(*x, sent_b)
        sent_b, sat_b = limit_rudder(raw, sent_b, limits, DT)
        for b, law in enumerate(singles):
            one = law.step(*(float(v[b]) for v in x), sent_1[b])
            assert isinstance(one, float)
            assert one == raw[b] or (math.isnan(one) and math.isnan(raw[b]))
            sent_1[b], sat_1 = limit_rudder(one, sent_1[b], limits, DT)
            assert sent_1[b] == sent_b[b] and sat_1 == sat_b[b]


@pytest.mark.parametrize("dt", [0.0, -0.001, math.inf, math.nan])
@pytest.mark.parametrize("name", ["tde-ismc", "smc"])
def test_invalid_dt_raises(name: str, dt: float) -> None:
    with pytest.raises(ValueError, match="dt_s"):
        ControllerSettings().make_law(name, dt_s=dt)


def test_zero_k_and_bad_filter_raise() -> None:
    with pytest.raises(ValueError, match="K"):
        NominalModel(k=A([-0.5, 0.0, -0.5, -0.5]))
    with pytest.raises(ValueError, match="tde_filter_s"):
        TdeIsmc(tde_filter_s=-1.0)


def test_unknown_law_raises() -> None:
    with pytest.raises(ValueError, match="unknown law 'pid'"):
        ControllerSettings().make_law("pid")


def test_paper_gains_units() -> None:
    tde_rad, smc_rad = paper_gains("rad")
    tde_deg, smc_deg = paper_gains("deg")
    assert tde_deg.k_sigma == 0.81 and smc_deg.k_dot == 1.1
    assert tde_rad.k_sigma / tde_deg.k_sigma == pytest.approx(180 / math.pi, rel=1e-15)
    assert smc_rad.k_dot / smc_deg.k_dot == pytest.approx(180 / math.pi, rel=1e-15)
    assert pytest.approx(180 / math.pi, rel=1e-15) == DEG_PER_RAD
    assert (tde_rad.k_i, tde_rad.k_n, smc_rad.k_s) == (tde_deg.k_i, tde_deg.k_n, smc_deg.k_s) == (0.0081, 0.0152, 3.01)
    with pytest.raises(ValueError, match="gain units"):
        paper_gains("grad")
