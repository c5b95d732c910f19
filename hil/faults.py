"""Injected faults: their one definition, parsed from ``--fault`` flags (pure).

Flags (combinable, each ``--fault NAME=VALUE``):
- ``drop=P``               drop each YAW_FEEDBACK with probability P (0..1, seeded)
- ``delay=MS``             deliver YAW_FEEDBACK MS milliseconds late (whole samples), 0..10000
- ``stuck=I:DEG``          rudder I (1..4) frozen at DEG degrees (within the RUDDER_CMD range)
- ``noise=T0:DUR:STD``     from T0 s for DUR s add yaw-rate noise of STD deg/s (and STD/10 deg on yaw)
- ``kscale=X`` ``qscale=X`` ``pscale=X``   true K, Q, P = X times the nominal (the model-free claim), 0 < |X| <= 100
- ``silence=T0:DUR``       send no YAW_FEEDBACK from T0 s for DUR s

Times are simulated seconds from the start of tracking; every field must be finite. The vehicle model
(``hil.plant``) applies the physical faults (scales, stuck rudder, delay); the plant core (``hil.plant_core``)
the IMU and bus faults (drop, noise burst, silence).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from firmware_py.wire import dbc
from firmware_py.wire.messages import PlantFault

MAX_TIME_S = 1e7  # fault windows further out than this are surely a typo
NAMES = ("drop", "delay", "stuck", "noise", "kscale", "qscale", "pscale", "silence")


@dataclass(frozen=True)
class Faults:
    """The faults of a run; the default is none."""

    drop_probability: float = 0.0
    delay_ms: float = 0.0
    stuck_rudder: int | None = None  # index 0..3
    stuck_rudder_deg: float = 0.0
    noise_window_s: tuple[float, float] | None = None  # (start, duration)
    noise_std_deg_s: float = 0.0
    k_scale: float = 1.0
    q_scale: float = 1.0
    p_scale: float = 1.0
    silence_window_s: tuple[float, float] | None = None  # (start, duration)
    seed: int = 1
    flags_given: tuple[str, ...] = field(default=())

    def active(self, t_s: float) -> PlantFault:
        """The ``PLANT_STATUS.ACTIVE_FAULTS`` bits at simulated time ``t_s``."""
        f = PlantFault(0)
        if self.drop_probability > 0:
            f |= PlantFault.DROP  # pragma: no mutate: f is still empty here, so |= and = agree
        if self.delay_ms > 0:
            f |= PlantFault.DELAY
        if self.stuck_rudder is not None:
            f |= PlantFault.STUCK_RUDDER
        if self.noisy(t_s):
            f |= PlantFault.NOISE_BURST
        if (self.k_scale, self.q_scale, self.p_scale) != (1.0, 1.0, 1.0):
            f |= PlantFault.MODEL_SCALE
        if self.silent(t_s):
            f |= PlantFault.FEEDBACK_SILENCE
        return f

    def silent(self, t_s: float) -> bool:
        return _inside(self.silence_window_s, t_s)

    def noisy(self, t_s: float) -> bool:
        return _inside(self.noise_window_s, t_s)


def _inside(window: tuple[float, float] | None, t_s: float) -> bool:
    return window is not None and window[0] <= t_s < window[0] + window[1]


def _floats(text: str, n: int, name: str) -> list[float]:
    parts = text.split(":")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"fault {name}: {text!r} is not {n} number(s) separated by ':'") from None
    if len(values) != n:
        raise ValueError(f"fault {name}: expected {n} value(s) separated by ':', got {text!r}")
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"fault {name}: every value must be a finite number, got {text!r}")
    return values


def _window(name: str, t0: float, dur: float, value: str) -> tuple[float, float]:
    if not (0 <= t0 <= MAX_TIME_S and 0 < dur <= MAX_TIME_S):
        raise ValueError(f"fault {name}: need 0 <= T0 <= {MAX_TIME_S:g} s and 0 < DUR <= {MAX_TIME_S:g} s, got {value}")
    return t0, dur


def parse(flags: list[str]) -> Faults:
    """Parse ``NAME=VALUE`` fault flags; errors name the flag and what it expects."""
    kw: dict[str, object] = {}
    rudder_range = dbc.signal_range("RUDDER_CMD", "RUDDER_1")[1]
    for flag in flags:
        name, sep, value = flag.partition("=")
        if not sep:
            raise ValueError(f"fault {flag!r}: expected NAME=VALUE with NAME one of {', '.join(NAMES)}")
        if name == "drop":
            (p,) = _floats(value, 1, name)
            if not 0 <= p <= 1:
                raise ValueError(f"fault drop: probability must be in [0, 1], got {p:g}")
            kw["drop_probability"] = p
        elif name == "delay":
            (d,) = _floats(value, 1, name)
            if not 0 <= d <= 10000:
                raise ValueError(f"fault delay: must be in [0, 10000] ms, got {d:g}")
            kw["delay_ms"] = d
        elif name == "stuck":
            i, deg = _floats(value, 2, name)
            if i not in (1, 2, 3, 4) or not -rudder_range <= deg <= rudder_range:
                raise ValueError(
                    f"fault stuck: rudder must be 1..4 and the angle within ±{rudder_range:g} deg, got {value}"
                )
            kw["stuck_rudder"], kw["stuck_rudder_deg"] = int(i) - 1, deg
        elif name == "noise":
            t0, dur, std = _floats(value, 3, name)
            if not 0 <= std <= 1000:
                raise ValueError(f"fault noise: STD must be in [0, 1000] deg/s, got {std:g}")
            kw["noise_window_s"], kw["noise_std_deg_s"] = _window(name, t0, dur, value), std
        elif name in ("kscale", "qscale", "pscale"):
            (x,) = _floats(value, 1, name)
            if not (x != 0 and abs(x) <= 100):
                raise ValueError(f"fault {name}: scale must be non-zero and |x| <= 100, got {x:g}")
            kw[f"{name[0]}_scale"] = x
        elif name == "silence":
            t0, dur = _floats(value, 2, name)
            kw["silence_window_s"] = _window(name, t0, dur, value)
        else:
            raise ValueError(f"unknown fault {name!r}: choose one of {', '.join(NAMES)}")
    return Faults(flags_given=tuple(flags), **kw)  # type: ignore[arg-type]
