"""Controller configuration: defaults, a TOML file (stdlib ``tomllib``), command-line overrides.

Every key is validated against its allowed range; an invalid value is refused with a message naming the
key (``ConfigError``). File layout (all keys optional)::

    [controller]
    law = "tde-ismc"            # tde-ismc | smc
    rate_hz = 1000.0            # control task rate [Hz], 1..10000
    timing = "timer"            # timer | feedback
    feedback_timeout_ms = 20.0  # no valid YAW_FEEDBACK for this long -> FAILSAFE [ms], 1..60000
    recovery_frames = 10        # consecutive valid feedback frames to leave FAILSAFE, 1..10000
    e2e_burst = 10              # E2E errors within e2e_window_ms that make a burst -> FAILSAFE, 1..10000
    e2e_window_ms = 100.0       # [ms], 1..60000
    bus_error_burst = 5         # send errors / error frames within bus_error_window_ms -> FAILSAFE
    bus_error_window_ms = 100.0 # [ms]
    status_period_ms = 20.0     # CTRL_STATUS period [ms], 1..1000
    setpoint_timeout_ms = 50.0  # no YAW_SETPOINT for this long: hold the last yaw [ms]
    spin_us = 200.0             # busy-wait before each deadline after sleeping [us], 0..10000

    [limits]
    rudder_deg = 35.0           # deflection limit [deg], 0 < x <= 40.95 (the RUDDER_CMD range)
    rudder_rate_deg_s = 400.0   # slew-rate limit [deg/s], > 0 (inf allowed via "inf")

    [gains]
    k_sigma = 46.41             # TDE-ISMC K_sigma [deg/s²] (paper 0.81 rad/s²)
    k_i = 0.0081                # [1/s²]
    k_n = 0.0152                # [1/s]
    tde_filter_s = 1.0          # TDE estimate low-pass [s], 0 = eq. (6) literally
    k_s = 3.01                  # SMC K_s [1/s]
    k_dot = 63.03               # SMC K_dot [deg/s²] (paper 1.1 rad/s²)
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

from firmware_py.laws import DEFAULT_TDE_FILTER_S, LAW_NAMES, SmcGains, TdeIsmcGains

RUDDER_RANGE_DEG = 40.95  # what RUDDER_CMD can carry


class ConfigError(ValueError):
    """An invalid configuration value; the message names the key and the allowed range."""


@dataclass(frozen=True)
class ControllerSettings:
    law: str = "tde-ismc"
    rate_hz: float = 1000.0
    timing: str = "timer"
    feedback_timeout_ms: float = 20.0
    recovery_frames: int = 10
    e2e_burst: int = 10
    e2e_window_ms: float = 100.0
    bus_error_burst: int = 5
    bus_error_window_ms: float = 100.0
    status_period_ms: float = 20.0
    setpoint_timeout_ms: float = 50.0
    spin_us: float = 200.0
    rudder_deg: float = 35.0
    rudder_rate_deg_s: float = 400.0
    k_sigma: float = TdeIsmcGains().k_sigma[0]
    k_i: float = TdeIsmcGains().k_i[0]
    k_n: float = TdeIsmcGains().k_n[0]
    tde_filter_s: float = DEFAULT_TDE_FILTER_S
    k_s: float = SmcGains().k_s[0]
    k_dot: float = SmcGains().k_dot[0]

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    def tde_ismc_gains(self) -> TdeIsmcGains:
        four = lambda x: (x, x, x, x)  # noqa: E731
        return TdeIsmcGains(k_sigma=four(self.k_sigma), k_i=four(self.k_i), k_n=four(self.k_n))

    def smc_gains(self) -> SmcGains:
        return SmcGains(k_s=(self.k_s,) * 4, k_dot=(self.k_dot,) * 4)


# key -> (section, kind, low, high, low inclusive); choice keys list their choices instead
_RANGES: dict[str, tuple[str, type, float, float, bool]] = {
    "rate_hz": ("controller", float, 1.0, 10000.0, True),
    "feedback_timeout_ms": ("controller", float, 1.0, 60000.0, True),
    "recovery_frames": ("controller", int, 1, 10000, True),
    "e2e_burst": ("controller", int, 1, 10000, True),
    "e2e_window_ms": ("controller", float, 1.0, 60000.0, True),
    "bus_error_burst": ("controller", int, 1, 10000, True),
    "bus_error_window_ms": ("controller", float, 1.0, 60000.0, True),
    "status_period_ms": ("controller", float, 1.0, 1000.0, True),
    "setpoint_timeout_ms": ("controller", float, 1.0, 60000.0, True),
    "spin_us": ("controller", float, 0.0, 10000.0, True),
    "rudder_deg": ("limits", float, 0.0, RUDDER_RANGE_DEG, False),
    "rudder_rate_deg_s": ("limits", float, 0.0, math.inf, False),
    "k_sigma": ("gains", float, 0.0, 1e6, True),
    "k_i": ("gains", float, 0.0, 1e6, True),
    "k_n": ("gains", float, 0.0, 1e6, True),
    "tde_filter_s": ("gains", float, 0.0, 1000.0, True),
    "k_s": ("gains", float, 0.0, 1e6, True),
    "k_dot": ("gains", float, 0.0, 1e6, True),
}
_CHOICES = {"law": ("controller", LAW_NAMES), "timing": ("controller", ("timer", "feedback"))}
SECTIONS = ("controller", "limits", "gains")


def _check(key: str, value: Any) -> Any:
    if key in _CHOICES:
        section, choices = _CHOICES[key]
        if value not in choices:
            raise ConfigError(f"[{section}] {key} = {value!r}: allowed values are {', '.join(choices)}")
        return value
    section, kind, low, high, low_incl = _RANGES[key]
    if isinstance(value, str) and value.strip().lower() in ("inf", "+inf"):
        value = math.inf
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"[{section}] {key} = {value!r}: must be a number")
    if kind is int and not float(value).is_integer():
        raise ConfigError(f"[{section}] {key} = {value!r}: must be a whole number")
    ok = (value >= low if low_incl else value > low) and value <= high and not math.isnan(value)
    if not ok:
        bracket = "[" if low_incl else "("
        raise ConfigError(f"[{section}] {key} = {value!r}: allowed range is {bracket}{low:g}, {high:g}]")
    return kind(value) if kind is int else float(value)


def load_toml(path: Path) -> dict[str, Any]:
    """Read a TOML file into flat ``{key: value}``, refusing unknown sections and keys."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from None
    flat: dict[str, Any] = {}
    known = {f.name for f in fields(ControllerSettings)}
    for section, table in data.items():
        if section not in SECTIONS or not isinstance(table, dict):
            raise ConfigError(f"unknown section [{section}] in {path}: allowed are {', '.join(SECTIONS)}")
        for key, value in table.items():
            expected = _CHOICES.get(key, _RANGES.get(key, (None,)))[0]
            if key not in known or expected != section:
                raise ConfigError(f"unknown key {key!r} in [{section}] of {path}")
            flat[key] = value
    return flat


def build(file: Path | None = None, **overrides: Any) -> ControllerSettings:
    """Defaults, then the file, then the non-None overrides (command-line flags); all validated."""
    values: dict[str, Any] = load_toml(file) if file else {}
    values.update({k: v for k, v in overrides.items() if v is not None})
    checked = {k: _check(k, v) for k, v in values.items()}
    settings = replace(ControllerSettings(), **checked)
    if settings.feedback_timeout_ms < 1000.0 / settings.rate_hz:
        raise ConfigError(f"[controller] feedback_timeout_ms = {settings.feedback_timeout_ms:g} is shorter than one "
                          f"period at rate_hz = {settings.rate_hz:g} ({1000 / settings.rate_hz:g} ms): every tick "
                          "would time out; allowed range is [one period, 60000]")
    return settings


def as_dict(settings: ControllerSettings) -> dict[str, Any]:
    return asdict(settings)
