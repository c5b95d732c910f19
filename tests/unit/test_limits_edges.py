"""Rudder limits at their edges (issue 14): what counts as saturated, the refusals, the types returned."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.control.limits import RudderLimits, grid_edge, limit_rudder

DT = 2**-10


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("rudder_limit_deg", -1.0),
        ("rudder_rate_limit_deg_s", 0.0),
        ("rudder_limit_deg", math.nan),
        ("rudder_rate_limit_deg_s", math.nan),
        ("rudder_resolution_deg", math.nan),
    ],
)
def test_limits_refuse_zero_negative_and_nan(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=f"{field} must be "):
        RudderLimits(**{field: value})


def test_the_grid_edge_of_each_kind_of_limit() -> None:
    assert RudderLimits(1.9, 400.0, 0.01).grid_edge_deg == grid_edge(1.9, 0.01) < 1.9
    assert RudderLimits(1.9).grid_edge_deg == 1.9  # no quantum: the limit itself
    assert RudderLimits(0.01, rudder_resolution_deg=0.01).grid_edge_deg == 0.01  # a limit of one quantum
    assert RudderLimits(rudder_resolution_deg=0.01).grid_edge_deg == math.inf  # no limit: no edge
    assert grid_edge(0.5, 0.25) == 0.5 and grid_edge(0.74, 0.25) == 0.5


def test_saturated_means_a_limit_moved_the_command_by_more_than_half_a_quantum() -> None:
    limits = RudderLimits(rudder_rate_limit_deg_s=10.24, rudder_resolution_deg=0.01)  # 0.01 deg per 1/1024 s
    assert limit_rudder(0.02, 0.0, limits, DT) == (0.01, True)  # the rate limit moved it by a whole quantum
    assert limit_rudder(0.012, 0.0, limits, DT) == (0.01, False)  # only the wire rounding: not saturated
    sent, sat = limit_rudder(np.array([0.02, 0.012, -0.02]), np.zeros(3), limits, DT)
    np.testing.assert_allclose(sent, [0.01, 0.01, -0.01])
    np.testing.assert_array_equal(sat, [True, False, True])
    exact = RudderLimits(rudder_limit_deg=2.0)
    assert limit_rudder(2.0, 0.0, exact, DT) == (2.0, False) and limit_rudder(2.5, 0.0, exact, DT) == (2.0, True)


def test_unlimited_arrays_come_back_as_copies_with_a_boolean_mask() -> None:
    raw = np.array([[1.0, 2.0], [3.0, -4.0]])
    sent, sat = limit_rudder(raw, np.zeros((2, 2)), RudderLimits(), DT)
    assert sent is not raw and sent.shape == raw.shape and sat.shape == raw.shape
    assert sat.dtype == np.bool_ and not sat.any()
    np.testing.assert_array_equal(sent, raw)
    assert limit_rudder(7.5, 0.0, RudderLimits(), DT) == (7.5, False)


def test_a_diverged_array_keeps_the_good_channels_and_marks_the_bad() -> None:
    limits = RudderLimits(5.0, 1024.0, 0.01)  # one deg per sample
    sent, sat = limit_rudder(np.array([math.nan, 0.5, math.inf, 3.0]), np.array([2.0, 0.0, -2.0, 0.0]), limits, DT)
    np.testing.assert_allclose(sent, [1.0, 0.5, -1.0, 1.0])  # neutral is approached at the rate limit
    np.testing.assert_array_equal(sat, [True, False, True, True])
    assert sat.dtype == np.bool_
