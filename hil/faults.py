"""Plant-node fault injection, parsed from ``--fault`` flags (pure: parsing and per-step decisions).

Flags (combinable, each ``--fault NAME=VALUE``):
- ``drop=P``               drop each YAW_FEEDBACK with probability P (0..1, seeded)
- ``delay=MS``             deliver YAW_FEEDBACK MS milliseconds late (whole samples)
- ``stuck=I:DEG``          rudder I (1..4) frozen at DEG degrees
- ``noise=T0:DUR:STD``     from T0 s for DUR s add yaw-rate noise of STD deg/s (and STD/10 deg on yaw)
- ``kscale=X`` ``qscale=X`` ``pscale=X``   true K, Q, P = X times the nominal (the model-free claim)
- ``silence=T0:DUR``       send no YAW_FEEDBACK from T0 s for DUR s
"""

from __future__ import annotations

from dataclasses import dataclass, field

from firmware_py.messages import PlantFault


@dataclass(frozen=True)
class Faults:
    drop_probability: float = 0.0
    delay_ms: float = 0.0
    stuck_rudder: int | None = None  # index 0..3
    stuck_rudder_deg: float = 0.0
    noise_window_s: tuple[float, float] | None = None
    noise_std_deg_s: float = 0.0
    k_scale: float = 1.0
    q_scale: float = 1.0
    p_scale: float = 1.0
    silence_window_s: tuple[float, float] | None = None
    seed: int = 1
    flags_given: tuple[str, ...] = field(default=())

    def active(self, t_s: float) -> PlantFault:
        f = PlantFault(0)
        if self.drop_probability > 0:
            f |= PlantFault.DROP
        if self.delay_ms > 0:
            f |= PlantFault.DELAY
        if self.stuck_rudder is not None:
            f |= PlantFault.STUCK_RUDDER
        if _inside(self.noise_window_s, t_s):
            f |= PlantFault.NOISE_BURST
        if (self.k_scale, self.q_scale, self.p_scale) != (1.0, 1.0, 1.0):
            f |= PlantFault.MODEL_SCALE
        if _inside(self.silence_window_s, t_s):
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
    return values


def parse(flags: list[str]) -> Faults:
    """Parse ``NAME=VALUE`` fault flags; errors name the flag and what it expects."""
    kw: dict[str, object] = {}
    for flag in flags:
        name, sep, value = flag.partition("=")
        if not sep:
            raise ValueError(f"fault {flag!r}: expected NAME=VALUE (see duav plant --help)")
        if name == "drop":
            (p,) = _floats(value, 1, name)
            if not 0 <= p <= 1:
                raise ValueError(f"fault drop: probability must be in [0, 1], got {p}")
            kw["drop_probability"] = p
        elif name == "delay":
            (d,) = _floats(value, 1, name)
            if not 0 <= d <= 10000:
                raise ValueError(f"fault delay: must be in [0, 10000] ms, got {d}")
            kw["delay_ms"] = d
        elif name == "stuck":
            i, deg = _floats(value, 2, name)
            if i not in (1, 2, 3, 4) or not -40.95 <= deg <= 40.95:
                raise ValueError(f"fault stuck: rudder must be 1..4 and angle within ±40.95 deg, got {value}")
            kw["stuck_rudder"], kw["stuck_rudder_deg"] = int(i) - 1, deg
        elif name == "noise":
            t0, dur, std = _floats(value, 3, name)
            if t0 < 0 or dur <= 0 or std < 0:
                raise ValueError(f"fault noise: need T0 >= 0 s, DUR > 0 s, STD >= 0 deg/s, got {value}")
            kw["noise_window_s"], kw["noise_std_deg_s"] = (t0, dur), std
        elif name in ("kscale", "qscale", "pscale"):
            (x,) = _floats(value, 1, name)
            if not (x != 0 and abs(x) <= 100):
                raise ValueError(f"fault {name}: scale must be non-zero and |x| <= 100, got {x}")
            kw[f"{name[0]}_scale"] = x
        elif name == "silence":
            t0, dur = _floats(value, 2, name)
            if t0 < 0 or dur <= 0:
                raise ValueError(f"fault silence: need T0 >= 0 s and DUR > 0 s, got {value}")
            kw["silence_window_s"] = (t0, dur)
        else:
            raise ValueError(f"unknown fault {name!r}: choose drop, delay, stuck, noise, kscale, qscale, pscale, "
                             "silence")
    return Faults(flags_given=tuple(flags), **kw)  # type: ignore[arg-type]
