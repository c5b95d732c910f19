"""Reference generators: values, periodicity and analytic derivatives."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.control.references import REFERENCES, ReferenceSpec, evaluate, get_reference

H = 1e-6


def _away_from_corners(spec: ReferenceSpec, t: float) -> bool:
    tau = t % spec.period_s
    corners = (0.0, spec.ramp_s, spec.period_s / 2, spec.period_s / 2 + spec.ramp_s, spec.period_s)
    return min(abs(tau - c) for c in corners) > 1e-3


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(["a", "b"]), st.floats(0.01, 60.0))
def test_trapezium_rate_is_the_derivative(name: str, t: float) -> None:
    spec = get_reference(name)
    if not _away_from_corners(spec, t):
        return
    r = evaluate(spec, np.array([t - H, t, t + H]))
    assert (r[0][2] - r[0][0]) / (2 * H) == pytest.approx(float(r[1][1]), abs=1e-5)
    assert r[2][1] == 0.0


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(["c", "d"]), st.floats(0.0, 60.0))
def test_sine_derivatives(name: str, t: float) -> None:
    spec = get_reference(name)
    r = evaluate(spec, np.array([t - H, t, t + H]))
    assert (r[0][2] - r[0][0]) / (2 * H) == pytest.approx(float(r[1][1]), abs=1e-5)
    assert (r[1][2] - r[1][0]) / (2 * H) == pytest.approx(float(r[2][1]), abs=1e-4)
    w = 2 * math.pi / spec.period_s
    assert float(r[0][1]) == pytest.approx(spec.amplitude_deg * math.sin(w * t), abs=1e-9)


def test_trapezium_a_values() -> None:
    spec = get_reference("a")  # A = 20 deg, period 20 s, ramp 2 s
    t = np.array([0.0, 1.0, 2.0, 5.0, 9.999, 10.0, 11.0, 12.0, 15.0, 20.0, 21.0])
    r = evaluate(spec, t)
    np.testing.assert_allclose(r[0], [0, 10, 20, 20, 20, 20, 10, 0, 0, 0, 10], atol=1e-9)
    np.testing.assert_allclose(r[1], [10, 10, 0, 0, 0, -10, -10, 0, 0, 10, 10])
    np.testing.assert_array_equal(r[2], np.zeros_like(t))


@settings(max_examples=100, deadline=None)
@given(st.sampled_from(list(REFERENCES)), st.floats(0.0, 40.0), st.integers(1, 3))
def test_periodicity(name: str, t: float, n: int) -> None:
    spec = get_reference(name)
    a = evaluate(spec, np.array([t]))
    b = evaluate(spec, np.array([t + n * spec.period_s]))
    if spec.kind == "trapezium" and not _away_from_corners(spec, t):
        return
    assert float(b[0][0]) == pytest.approx(float(a[0][0]), abs=1e-8)
    assert float(b[1][0]) == pytest.approx(float(a[1][0]), abs=1e-8)


def test_bounds_and_shapes() -> None:
    t = np.arange(0, 40, 0.001)
    for spec in REFERENCES.values():
        r = evaluate(spec, t)
        assert r[0].shape == t.shape
        assert np.max(np.abs(r[0])) == pytest.approx(spec.amplitude_deg, rel=1e-6)
        if spec.kind == "trapezium":
            assert np.min(r[0]) == 0.0


def test_b_is_larger_and_sharper_than_a_and_d_faster_and_larger_than_c() -> None:
    a, b, c, d = (get_reference(n) for n in "abcd")
    assert (a.kind, b.kind, c.kind, d.kind) == ("trapezium", "trapezium", "sine", "sine")
    assert b.amplitude_deg > a.amplitude_deg and b.ramp_s < a.ramp_s
    assert d.frequency_hz > c.frequency_hz and d.amplitude_deg > c.amplitude_deg


def test_invalid_specs() -> None:
    with pytest.raises(ValueError, match="unknown reference"):
        get_reference("e")
    with pytest.raises(ValueError, match="kind"):
        ReferenceSpec("x", "square", 1, 1, 0.1, 1, "")
    with pytest.raises(ValueError, match="ramp_s"):
        ReferenceSpec("x", "trapezium", 1, 1, 0.6, 1, "")


def test_the_docs_show_the_reference_table_of_the_code() -> None:
    """One table, not typed twice out of step: the paper page renders REFERENCES itself at build time."""
    from pathlib import Path

    page = (Path(__file__).resolve().parents[2] / "docs" / "paper.md").read_text()
    assert ":python: firmware_py.control.references:REFERENCES" in page
    assert "| a | trapezium" not in page  # no hand-typed copy beside it
