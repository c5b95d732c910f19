"""The system-identification excitations (firmware_py.control.excitation): each signal against its definition."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.control.excitation import (
    DEFAULTS,
    FIELDS,
    PRBS_TAPS,
    SIGNALS,
    Excitation,
    mls,
    parse_spec,
    prbs_order,
)
from firmware_py.wire import dbc


def test_the_signals_are_the_dbc_choices() -> None:
    assert set(dbc.choices("SYSID_CMD", "SYSID_SIGNAL")) == {"NONE", *(s.upper() for s in SIGNALS)}


def test_chirp_sweeps_logarithmically_from_start_to_end() -> None:
    """The instantaneous frequency from the zero crossings follows f_start (f_end/f_start)^(t/T)."""
    e = Excitation("chirp", 2.0, 0.5, 20.0, 10.0)
    t = np.arange(0, 10.0, 1e-5)
    x = e.value(t)
    assert x[0] == 0.0 and np.max(np.abs(x)) <= 2.0 and np.max(np.abs(x)) > 1.999
    crossings = t[1:][np.diff(np.signbit(x)) != 0]
    mid, half_period = (crossings[1:] + crossings[:-1]) / 2, np.diff(crossings)
    f_measured = 1 / (2 * half_period)
    f_expected = 0.5 * 40.0 ** (mid / 10.0)
    assert np.max(np.abs(f_measured / f_expected - 1)) < 3e-3  # half periods: the sweep's curvature within one
    # the phase of a log sweep: T (f_end - f_start) / ln(f_end / f_start) periods in all (a linear one has 102.5)
    assert len(crossings) / 2 == pytest.approx(10.0 * 19.5 / math.log(40.0), abs=0.5)


def test_chirp_with_equal_frequencies_is_a_sine() -> None:
    e = Excitation("chirp", 3.0, 2.0, 2.0, 5.0)
    t = np.linspace(0, 4.9, 1000)
    assert np.allclose(e.value(t), 3.0 * np.sin(2 * np.pi * 2.0 * t), atol=1e-12)


@pytest.mark.parametrize("signal", SIGNALS)
def test_zero_outside_its_duration_and_never_beyond_the_amplitude(signal: str) -> None:
    e = Excitation(signal, 4.0, 0.1, 10.0, 3.0)
    t = np.arange(-1.0, 4.0, 1e-4)
    x = e.value(t)
    assert np.all(x[(t < 0) | (t >= 3.0)] == 0.0)
    assert np.max(np.abs(x)) <= 4.0
    assert np.max(np.abs(x[(t >= 0) & (t < 3.0)])) > 3.9  # it uses its amplitude
    assert e.value(-1e-9) == 0.0 and e.value(3.0) == 0.0 and e.value(1e9) == 0.0


@settings(max_examples=200, deadline=None)
@given(
    signal=st.sampled_from(SIGNALS),
    t=st.floats(-1.0, 25.0),
    amp=st.floats(0.01, 10.0),
    f0=st.floats(0.01, 2.0),
    ratio=st.floats(1.0, 100.0),
)
def test_float_and_array_paths_agree(signal: str, t: float, amp: float, f0: float, ratio: float) -> None:
    """One vehicle (floats, the controller) and a batch (arrays, the simulator) get the same signal."""
    e = Excitation(signal, amp, f0, f0 * ratio, 20.0)
    a = e.value(np.array([t, t]))
    assert isinstance(e.value(t), float)
    assert e.value(t) == pytest.approx(float(a[0]), abs=1e-9 * amp)


def test_multisine_lines_are_schroeder_phased_harmonics_of_the_duration() -> None:
    e = Excitation("multisine", 5.0, 0.05, 5.0, 20.0)
    n = 20000
    t = np.arange(n) * (20.0 / n)
    x = e.value(t)
    spectrum = np.abs(np.fft.rfft(x)) / n * 2
    lines = np.flatnonzero(spectrum > 1e-3 * spectrum.max())  # harmonics of 1/20 s
    f_lines = lines / 20.0
    assert 5 <= len(lines) <= 10
    assert f_lines.min() == pytest.approx(0.05) and f_lines.max() == pytest.approx(5.0)
    assert np.allclose(spectrum[lines], spectrum[lines][0], rtol=0.05)  # equal amplitudes (clipping aside)
    ratios = f_lines[1:] / f_lines[:-1]
    assert ratios.max() < 3 * ratios.min()  # roughly logarithmic spacing
    phases = np.angle(np.fft.rfft(x)[lines]) + np.pi / 2  # sin(w t + phi) has FFT phase phi - pi/2
    k = np.arange(1, len(lines) + 1)
    expected = -np.pi * k * (k - 1) / len(lines)
    assert np.allclose(np.angle(np.exp(1j * (phases - expected))), 0.0, atol=0.05)
    assert np.max(np.abs(x)) == pytest.approx(5.0, rel=1e-3)


@pytest.mark.parametrize("order", sorted(PRBS_TAPS))
def test_every_prbs_order_is_a_maximum_length_sequence(order: int) -> None:
    """2^n - 1 bits, one more 1 than 0, and the two-valued autocorrelation (-1 off the peak) of an m-sequence."""
    b = 2 * np.array(mls(order)) - 1
    assert len(b) == 2**order - 1 and b.sum() == 1
    spectrum = np.abs(np.fft.fft(b)) ** 2
    circular = np.real(np.fft.ifft(spectrum))
    assert circular[0] == pytest.approx(len(b)) and np.allclose(circular[1:], -1.0)


def test_prbs_is_clocked_at_f_end_with_a_period_reaching_f_start() -> None:
    e = Excitation("prbs", 2.0, 0.05, 5.0, 30.0)
    n = prbs_order(0.05, 5.0)
    assert (2**n - 1) / 5.0 >= 1 / 0.05 > (2 ** (n - 1) - 1) / 5.0
    t = np.arange(0, 30.0, 1e-3)
    x = e.value(t)
    assert set(np.unique(x)) == {-2.0, 2.0}
    changes = t[1:][np.diff(x) != 0]
    assert np.allclose(np.round(changes * 5.0), changes * 5.0, atol=1e-6)  # only on the 0.2 s bit clock
    bits = (x[::200] > 0).astype(int)
    assert tuple(bits[: 2**n - 1]) == mls(n)
    assert tuple(bits[2**n - 1 : 2 * (2**n - 1)]) == mls(n)[: len(bits) - (2**n - 1)]  # periodic


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"signal": "sine"}, "signal must be one of chirp, multisine, prbs"),
        ({"amplitude_deg": 0.0}, "amplitude_deg must be a finite number > 0"),
        ({"duration_s": math.inf}, "duration_s must be a finite number > 0"),
        ({"f_start_hz": -1.0}, "f_start_hz must be a finite number > 0"),
        ({"f_start_hz": 6.0}, "f_start_hz = 6 is above f_end_hz = 5"),
    ],
)
def test_an_impossible_excitation_is_refused_naming_the_field(kwargs: dict, message: str) -> None:
    spec = {"signal": "chirp", "amplitude_deg": 5.0, "f_start_hz": 0.05, "f_end_hz": 5.0, "duration_s": 20.0, **kwargs}
    with pytest.raises(ValueError, match=message):
        Excitation(**spec)


def test_parse_spec_fills_the_defaults_and_reads_each_field() -> None:
    assert parse_spec("chirp") == {"signal": "chirp", **DEFAULTS}
    spec = parse_spec(" PRBS : amplitude_deg=2.5, f_end_hz=10,start_s=3 ")
    assert spec == {**DEFAULTS, "signal": "prbs", "amplitude_deg": 2.5, "f_end_hz": 10.0, "start_s": 3.0}
    assert parse_spec("none")["signal"] == "none"
    assert set(FIELDS) == {"amplitude_deg", "f_start_hz", "f_end_hz", "duration_s", "start_s"}


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("sweep", "the signal must be one of chirp, multisine, prbs, none"),
        ("chirp:amp=5", "'amp=5' is not FIELD=VALUE with FIELD one of amplitude_deg"),
        ("chirp:amplitude_deg", "is not FIELD=VALUE"),
        ("chirp:duration_s=long", "duration_s = 'long' is not a number"),
        ("chirp:f_end_hz=nan", "f_end_hz must be finite"),
    ],
)
def test_parse_spec_refuses_naming_what_is_wrong(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_spec(text)
