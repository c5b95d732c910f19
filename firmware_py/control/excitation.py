"""System-identification excitations: a known signal added to the rudder command (pure; floats or numpy arrays).

``Excitation(signal, amplitude_deg, f_start_hz, f_end_hz, duration_s).value(t_s)`` is the signal at ``t_s``
seconds since its start, 0 outside ``[0, duration_s)``, never beyond ±``amplitude_deg``. ``t_s`` may be a Python
float (the controller: one vehicle, one tick) or a numpy array (the simulator: a batch, or a whole time axis); the
two paths compute the same values (``math`` against ``numpy``: equal to a few ulp). No bus, no clock: the caller
passes the time since the start.

Signals (the names of ``SYSID_SIGNAL`` in the DBC, in lower case):

* ``chirp``: logarithmic sweep, f(t) = f_start r^(t/T), r = f_end / f_start, T = duration_s; the phase is the
  integral 2 pi f_start T / ln r (r^(t/T) - 1), so the sweep spends equal time per decade (the slow modes of the
  vehicle get as many periods as the lag). f_start = f_end is a sine.
* ``multisine``: up to ``MULTISINE_LINES`` sines of equal amplitude on a logarithmic grid between the two
  frequencies, each moved to the nearest harmonic of 1/T (so the lines are orthogonal over the duration), with
  Schroeder phases phi_k = -pi k (k - 1) / N (a low crest factor); scaled so that its peak over one period,
  sampled at 20 points per period of the highest line, is the amplitude, and clipped there.
* ``prbs``: a maximum-length binary sequence of ±amplitude clocked at f_end (one bit per 1/f_end s), from a
  Fibonacci LFSR of the smallest order n (3..15) whose period (2^n - 1)/f_end reaches 1/f_start: its lines span
  f_start .. f_end.

The spec syntax of ``duav plant --sysid``, ``duav hil --sysid`` and ``duav controller --sysid`` is
``SIGNAL[:FIELD=VALUE,...]`` (``parse_spec``), e.g. ``chirp:amplitude_deg=5,f_start_hz=0.05,f_end_hz=5,
duration_s=20``; ``start_s`` says when it starts (seconds of tracking).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

SIGNALS = ("chirp", "multisine", "prbs")  # SYSID_SIGNAL's choices other than NONE, in lower case
NONE = "none"
MULTISINE_LINES = 10
MULTISINE_PEAK_SAMPLES_PER_PERIOD = 20
MULTISINE_PEAK_MAX_SAMPLES = 1 << 14  # the normalisation costs at most this many points once, at the start
PRBS_ORDERS = range(3, 16)
# feedback taps of a maximal-length Fibonacci LFSR of each order (XAPP 052; tests/unit/test_excitation.py checks
# that every sequence has the two-valued autocorrelation of an m-sequence)
PRBS_TAPS: dict[int, tuple[int, ...]] = {
    3: (3, 2),
    4: (4, 3),
    5: (5, 3),
    6: (6, 5),
    7: (7, 6),
    8: (8, 6, 5, 4),
    9: (9, 5),
    10: (10, 7),
    11: (11, 9),
    12: (12, 6, 4, 1),
    13: (13, 4, 3, 1),
    14: (14, 5, 3, 1),
    15: (15, 14),
}
# the defaults of a spec and of the [sysid] configuration keys: a 20 s log chirp of 5 deg over two decades
DEFAULTS: dict[str, float] = {
    "amplitude_deg": 5.0,
    "f_start_hz": 0.05,
    "f_end_hz": 5.0,
    "duration_s": 20.0,
    "start_s": 1.0,
}
FIELDS = tuple(DEFAULTS)
_PRBS_CACHE: dict[int, tuple[int, ...]] = {}


def mls(order: int) -> tuple[int, ...]:
    """The maximum-length sequence (bits 0/1, length 2^order - 1) of the LFSR of ``PRBS_TAPS[order]``."""
    if order not in PRBS_TAPS:
        raise ValueError(f"PRBS order must be in {PRBS_ORDERS.start}..{PRBS_ORDERS.stop - 1}, got {order}")
    if order not in _PRBS_CACHE:
        taps, state, bits = PRBS_TAPS[order], (1 << order) - 1, []
        for _ in range((1 << order) - 1):
            bits.append(state & 1)
            feedback = 0
            for tap in taps:
                feedback ^= (state >> (order - tap)) & 1
            state = (state >> 1) | (feedback << (order - 1))
        _PRBS_CACHE[order] = tuple(bits)
    return _PRBS_CACHE[order]


def prbs_order(f_start_hz: float, f_end_hz: float) -> int:
    """The smallest order whose period (2^n - 1) / f_end reaches 1 / f_start (at most the largest order)."""
    for n in PRBS_ORDERS:
        if (1 << n) - 1 >= f_end_hz / f_start_hz:
            return n
    return PRBS_ORDERS.stop - 1


@dataclass(frozen=True)
class Excitation:
    """One excitation: what ``SYSID_CMD`` requests (see the module docstring for the signals)."""

    signal: str
    amplitude_deg: float
    f_start_hz: float
    f_end_hz: float
    duration_s: float
    # prepared once from the fields (the tick evaluates a few float operations, nothing else)
    _chirp: tuple[float, float] = field(init=False, repr=False, compare=False)  # (2 pi f0 T / ln r, ln r / T)
    _lines: tuple[tuple[float, float, float], ...] = field(init=False, repr=False, compare=False)  # (a, w, phi)
    _bits: tuple[int, ...] = field(init=False, repr=False, compare=False)
    _arrays: dict[str, Any] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.signal not in SIGNALS:
            raise ValueError(f"excitation signal must be one of {', '.join(SIGNALS)}, got {self.signal!r}")
        for name in ("amplitude_deg", "f_start_hz", "f_end_hz", "duration_s"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"excitation {name} must be a finite number > 0, got {value!r}")
        if self.f_start_hz > self.f_end_hz:
            raise ValueError(f"excitation f_start_hz = {self.f_start_hz:g} is above f_end_hz = {self.f_end_hz:g}")
        set_ = object.__setattr__
        log_ratio = math.log(self.f_end_hz / self.f_start_hz)
        if log_ratio > 0:
            set_(
                self,
                "_chirp",
                (2 * math.pi * self.f_start_hz * self.duration_s / log_ratio, log_ratio / self.duration_s),
            )
        else:  # f_start = f_end: a sine; phase 2 pi f t
            set_(self, "_chirp", (2 * math.pi * self.f_start_hz, 0.0))
        set_(self, "_lines", self._multisine_lines() if self.signal == "multisine" else ())
        set_(self, "_bits", mls(prbs_order(self.f_start_hz, self.f_end_hz)) if self.signal == "prbs" else ())
        a, w, phi = (np.array([line[i] for line in self._lines]) for i in range(3))
        set_(
            self,
            "_arrays",
            {
                "a": a[:, None],
                "w": w[:, None],
                "phi": phi[:, None],
                "bits": 2.0 * np.array(self._bits, dtype=float) - 1.0,
            },
        )

    def _multisine_lines(self) -> tuple[tuple[float, float, float], ...]:
        """(amplitude [deg], omega [rad/s], phase [rad]) of each line, Schroeder-phased and normalised to the peak."""
        f_res = 1.0 / self.duration_s
        grid = np.geomspace(self.f_start_hz, self.f_end_hz, MULTISINE_LINES)
        harmonics = sorted({max(1, round(f / f_res)) for f in grid})
        n = len(harmonics)
        w = np.array([2 * math.pi * h * f_res for h in harmonics])
        phi = np.array([-math.pi * k * (k - 1) / n for k in range(1, n + 1)])  # Schroeder
        samples = min(
            MULTISINE_PEAK_MAX_SAMPLES, max(256, math.ceil(MULTISINE_PEAK_SAMPLES_PER_PERIOD * harmonics[-1]))
        )
        t = np.arange(samples) * (self.duration_s / samples)  # one period of the sum: the duration
        peak = float(np.max(np.abs(np.sin(w[:, None] * t + phi[:, None]).sum(axis=0))))
        a = self.amplitude_deg / peak
        return tuple((a, float(wk), float(pk)) for wk, pk in zip(w, phi, strict=True))

    def value(self, t_s: Any) -> Any:
        """The excitation [deg] at ``t_s`` seconds since its start (a float, or an array of times)."""
        if isinstance(t_s, np.ndarray):
            return self._array(t_s)
        if not 0.0 <= t_s < self.duration_s:
            return 0.0
        amp = self.amplitude_deg
        if self.signal == "chirp":
            c, g = self._chirp
            return amp * math.sin(c * math.expm1(g * t_s) if g else c * t_s)
        if self.signal == "prbs":
            return amp if self._bits[int(t_s * self.f_end_hz) % len(self._bits)] else -amp
        x = 0.0
        for a, w, phi in self._lines:
            x += a * math.sin(w * t_s + phi)
        return min(max(x, -amp), amp)

    def _array(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=float)
        inside = (t >= 0.0) & (t < self.duration_s)
        tc = np.where(inside, t, 0.0)
        amp = self.amplitude_deg
        if self.signal == "chirp":
            c, g = self._chirp
            x = amp * np.sin(c * np.expm1(g * tc) if g else c * tc)
        elif self.signal == "prbs":
            bits = self._arrays["bits"]
            x = amp * bits[(tc * self.f_end_hz).astype(np.int64) % len(bits)]
        else:
            arr = self._arrays
            flat = tc.reshape(1, -1)
            x = np.clip((arr["a"] * np.sin(arr["w"] * flat + arr["phi"])).sum(axis=0), -amp, amp).reshape(t.shape)
        return np.where(inside, x, 0.0)


def parse_spec(text: str) -> dict[str, Any]:
    """``SIGNAL[:FIELD=VALUE,...]`` as ``{"signal": ..., FIELD: float, ...}`` with the defaults filled in.

    ``SIGNAL`` is one of ``SIGNALS`` or ``none``; ``FIELD`` one of ``FIELDS``. ``ValueError`` names what is wrong
    and what is allowed (the values' ranges are the caller's: the DBC's for a bus request, the configuration's).
    """
    head, _, rest = text.strip().partition(":")
    signal = head.strip().lower()
    if signal not in (*SIGNALS, NONE):
        raise ValueError(f"sysid {text!r}: the signal must be one of {', '.join((*SIGNALS, NONE))}, got {head!r}")
    out: dict[str, Any] = {"signal": signal, **DEFAULTS}
    for item in (p.strip() for p in rest.split(",") if p.strip()):
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or name not in FIELDS:
            raise ValueError(f"sysid {text!r}: {item!r} is not FIELD=VALUE with FIELD one of {', '.join(FIELDS)}")
        try:
            number = float(value)
        except ValueError:
            raise ValueError(f"sysid {text!r}: {name} = {value!r} is not a number") from None
        if not math.isfinite(number):
            raise ValueError(f"sysid {text!r}: {name} must be finite, got {value!r}")
        out[name] = number
    return out
