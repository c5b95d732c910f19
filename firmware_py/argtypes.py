"""argparse types shared by every command line: finite numbers in a documented range, configuration keys.

Each type reports a bad value with what is allowed (argparse prints it and exits 2), never a traceback.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable, Sequence


def number(
    low: float = -math.inf, high: float = math.inf, *, low_open: bool = False, unit: str = "", integer: bool = False
) -> Callable[[str], float]:
    """A finite number in ``[low, high]`` (``(low, high]`` with ``low_open``), optionally a whole one."""
    bracket = "(" if low_open else "["
    allowed = f"{'a whole number' if integer else 'a finite number'} in {bracket}{low:g}, {high:g}]" + (
        f" {unit}" if unit else ""
    )

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number; expected {allowed}") from None
        above = value > low if low_open else value >= low
        if not math.isfinite(value) or not above or value > high or (integer and not value.is_integer()):
            raise argparse.ArgumentTypeError(f"{text} is not allowed; expected {allowed}")
        return int(value) if integer else value

    return parse


def config_key(name: str) -> Callable[[str], object]:
    """A flag that sets configuration key ``name``: checked against the key's own unit and range."""
    from firmware_py import config

    def parse(text: str) -> object:
        try:
            return config.check(name, text)
        except config.ConfigError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    return parse


def choices_or_all(choices: Sequence[str]) -> Callable[[str], list[str]]:
    """A comma list of ``choices``, or ``all``."""

    def parse(text: str) -> list[str]:
        if text == "all":
            return list(choices)
        items = [t.strip() for t in text.split(",") if t.strip()]
        bad = [t for t in items if t not in choices]
        if bad or not items:
            raise argparse.ArgumentTypeError(f"choose from {', '.join(choices)} or all (comma-separated), got {text!r}")
        return items

    return parse
