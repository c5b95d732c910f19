"""Rudder limits: order (deflection, rate, quantisation), NaN handling, the representable range."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.control.limits import RudderLimits, limit_rudder
from firmware_py.control.quantise import quantise

DT = 0.001


def test_no_limits_pass_through_and_copy() -> None:
    raw = np.array([1.0, -2.0, 1e6, -0.0])
    sent, sat = limit_rudder(raw, np.zeros(4), RudderLimits(), DT)
    np.testing.assert_array_equal(sent, raw)
    assert not sat.any()
    assert sent is not raw
    sent[0] = 5.0
    assert raw[0] == 1.0


def test_rate_then_deflection() -> None:
    # previous command outside a tightened deflection range: the deflection limit still holds
    # (rate first: clip(30, 19.9, 20.1) = 20.1, then clip to +-10 = 10)
    limits = RudderLimits(rudder_limit_deg=10.0, rudder_rate_limit_deg_s=100.0)
    sent, sat = limit_rudder(np.array([30.0] * 4), np.array([20.0] * 4), limits, DT)
    np.testing.assert_allclose(sent, [10.0] * 4, rtol=1e-12)
    assert sat.all()


def test_rate_then_quantisation() -> None:
    # rate step 0.0123 deg, then the 0.01 grid: 0.01 (quantising first would leave 0.0123)
    limits = RudderLimits(rudder_rate_limit_deg_s=12.3, rudder_resolution_deg=0.01)
    sent, sat = limit_rudder(np.array([1.0, -1.0, 0.004, 0.0]), np.zeros(4), limits, DT)
    np.testing.assert_allclose(sent, [0.01, -0.01, 0.0, 0.0], atol=1e-15)
    np.testing.assert_array_equal(sat, [True, True, False, False])  # 0.004 -> 0 is within half a quantum


def test_deflection_and_rate_values() -> None:
    limits = RudderLimits(rudder_limit_deg=5.0, rudder_rate_limit_deg_s=1000.0)  # 1 deg per sample
    prev = np.array([0.0, 4.5, -4.5, 2.0])
    sent, sat = limit_rudder(np.array([3.0, 9.0, -9.0, 2.5]), prev, limits, DT)
    np.testing.assert_allclose(sent, [1.0, 5.0, -5.0, 2.5])
    np.testing.assert_array_equal(sat, [True, True, True, False])


def test_non_finite_becomes_neutral_and_saturated() -> None:
    raw = np.array([math.nan, 1.0, math.inf, -math.inf])
    for limits in (RudderLimits(), RudderLimits(10.0, math.inf, 0.01)):
        sent, sat = limit_rudder(raw, np.zeros(4), limits, DT)
        np.testing.assert_array_equal(sent, [0.0, 1.0, 0.0, 0.0])
        np.testing.assert_array_equal(sat, [True, False, True, True])
    batch = np.array([[1.0, 2.0, 3.0, 4.0], [math.nan] * 4])
    sent, sat = limit_rudder(batch, np.zeros((2, 4)), RudderLimits(), DT)
    np.testing.assert_array_equal(sent, [[1, 2, 3, 4], [0, 0, 0, 0]])
    np.testing.assert_array_equal(sat.any(axis=1), [False, True])


def test_quantised_range_edge() -> None:
    # 40.955 / 0.01 = 4095.5 rounds (half to even) to 4096 -> 40.96 > range; re-clipped to 40.95
    limits = RudderLimits(rudder_limit_deg=40.955, rudder_resolution_deg=0.01)
    sent, _ = limit_rudder(np.array([100.0, -100.0, 40.0, 0.0]), np.zeros(4), limits, DT)
    np.testing.assert_allclose(sent, [40.95, -40.95, 40.0, 0.0], rtol=1e-12)
    assert np.all(np.abs(sent) <= 40.955)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=4, max_size=4),
    st.lists(st.floats(-50, 50), min_size=4, max_size=4),
    st.floats(0.5, 60.0),
    st.sampled_from([math.inf, 10.0, 500.0]),
    st.sampled_from([0.0, 0.01, 0.05]),
)
def test_properties(raw: list[float], prev: list[float], defl: float, rate: float, res: float) -> None:
    limits = RudderLimits(defl, rate, res)
    # the previous command was itself limited (one outside the range: test_rate_then_deflection)
    raw_a, prev_a = np.array(raw), np.clip(np.array(prev), -defl, defl)
    sent, sat = limit_rudder(raw_a, prev_a, limits, DT)
    assert np.all(np.isfinite(sent))
    assert np.all(np.abs(sent) <= defl)
    np.testing.assert_array_equal(sat[~np.isfinite(raw_a)], True)
    if res > 0:
        np.testing.assert_array_equal(quantise(sent, res), sent)  # on the codec's grid
    # the reference implementation of the documented order
    expected = np.where(np.isfinite(raw_a), raw_a, 0.0)
    if math.isfinite(rate):
        expected = np.clip(expected, prev_a - rate * DT, prev_a + rate * DT)
    expected = np.clip(expected, -defl, defl)
    if res > 0:
        expected = quantise(expected, res)
        n = math.floor(defl / res)
        n -= n * res > defl  # the largest grid value not above the limit
        expected = np.clip(expected, -n * res, n * res)
    np.testing.assert_array_equal(sent, expected)
    changed = np.abs(expected - np.where(np.isfinite(raw_a), raw_a, 0.0)) > 0.5 * res + 1e-12
    np.testing.assert_array_equal(sat, changed | ~np.isfinite(raw_a))


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("rudder_limit_deg", 0.0),
        ("rudder_rate_limit_deg_s", -1.0),
        ("rudder_resolution_deg", -0.01),
        ("rudder_resolution_deg", math.inf),
    ],
)
def test_invalid_limits(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        RudderLimits(**{field: value})


def test_grid_edge_never_exceeds_the_limit() -> None:
    from firmware_py.control.limits import grid_edge

    assert grid_edge(40.95, 0.01) == 4095 * 0.01  # the RUDDER_CMD range is on the grid
    assert grid_edge(1.9, 0.01) == 189 * 0.01  # 190 * 0.01 = 1.9000000000000001 > 1.9
    assert grid_edge(1.905, 0.01) == 190 * 0.01


@pytest.mark.parametrize("raw", [1.0, -37.123, 0.004, 1e6, -1e6])
def test_floats_give_the_same_command_as_arrays(raw: float) -> None:
    limits = RudderLimits(35.0, 400.0, 0.01)
    for previous in (0.0, -35.0, 10.0):
        sent, sat = limit_rudder(raw, previous, limits, DT)
        sent_a, sat_a = limit_rudder(np.array([raw]), np.array([previous]), limits, DT)
        assert isinstance(sent, float) and sent == sent_a[0] and sat == sat_a[0]


def test_non_finite_float_becomes_neutral_and_saturated() -> None:
    for raw in (math.nan, math.inf, -math.inf):
        assert limit_rudder(raw, 0.0, RudderLimits(35.0, 400.0, 0.01), DT) == (0.0, True)
