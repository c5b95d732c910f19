"""The controller's parameters on the bus (``uavcan.protocol.param.GetSet`` / ``ExecuteOpcode``): pure logic, no
bus, no clock, no file.

One source: the parameters are the configuration keys (``firmware_py.config.KEYS``) whose ``bus`` says when a
change takes effect (``CHANGE_TRACKING`` / ``CHANGE_IDLE`` / ``CHANGE_RESTART``; sections realtime, sysid and wire
and ``state_dir`` are off the bus); name, type, default, range and unit are the key's, and a value set over the bus
passes the very ``check`` and ``validate`` that judge the TOML. The name on the bus is the TOML key's, the index the
key's place in ``KEYS`` (stable for a given version; the DSDL asks only for a well-defined order).

``Parameters`` answers a GetSet request (a ``dict`` of the DSDL's fields, decoded by the link) given the controller's
state at that moment, and returns the response and, when the running configuration changed, the new
``ControllerSettings`` for the core to apply; the core hands it requests between ticks only, so a change never
lands inside a law's step. Its two configurations: ``running`` (what the core runs) and ``configured`` (what GetSet
reports and SAVE keeps: ``running`` plus the RESTART parameters set since the start, which only the next start
applies). ``state_text`` is what SAVE writes (the parameters whose value differs from ``base``, the configuration
the controller started from without the state file); ``parse_state`` reads it back at the next start.

The DSDL's real values are float32: a value reported and written back unchanged keeps its float64 value (a float32
equal to the current value's float32 *is* the current value), and a bound's float32 is the bound, so a client can
set the minimum it was told.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from firmware_py import config
from firmware_py.config import CHANGE_IDLE, CHANGE_RESTART, KEYS, ConfigError, ControllerSettings
from firmware_py.wire.messages import CtrlState

STATE_FILE = "parameters.json"  # in the state directory
STATE_FORMAT = "duav parameters"
STATE_VERSION = 1
#: the DSDL Value union's field of each key type (``uavcan.protocol.param.Value``)
VALUE_FIELD = {float: "real_value", int: "integer_value", bool: "boolean_value", str: "string_value"}
TYPE_NAMES = {float: "real", int: "integer", bool: "boolean", str: "string"}
EMPTY = {"empty": {}}
#: IDLE parameters change only in these states: the rudders are neutral and no tracking is under way or resumes
#: by itself (FAILSAFE recovers to TRACKING on its own, so it is not one of them)
IDLE_STATES = frozenset({CtrlState.BOOT, CtrlState.DISARMED, CtrlState.ARMED})
_F32 = struct.Struct("<f")


def _f32(x: float) -> float:
    """``x`` rounded to float32 (beyond float32's range: infinity, as the DSDL's truncated cast would)."""
    try:
        return float(_F32.unpack(_F32.pack(x))[0])
    except OverflowError:
        return math.copysign(math.inf, x)


@dataclass(frozen=True)
class Parameter:
    """A bus parameter: the configuration key's index on the bus, name, type, default, range (None: unbounded or
    not numeric; ``low_open``: the bound itself is excluded), unit, when a change takes effect and meaning."""

    index: int
    name: str
    section: str
    type: str
    default: Any
    min: float | int | None
    max: float | int | None
    low_open: bool
    unit: str
    change: str
    doc: str

    @property
    def key(self) -> config.Key:
        return KEYS[self.name]


def _parameters() -> tuple[Parameter, ...]:
    defaults = ControllerSettings()
    out = []
    for key in (k for k in KEYS.values() if k.bus):
        numeric = key.kind in (int, float) and not key.choices
        low = key.low if numeric and math.isfinite(key.low) else None
        high = key.high if numeric and math.isfinite(key.high) else None
        out.append(
            Parameter(
                len(out),
                key.name,
                key.section,
                TYPE_NAMES[key.kind],
                getattr(defaults, key.name),
                None if low is None else key.kind(low),
                None if high is None else key.kind(high),
                key.low_open,
                key.unit,
                key.bus,
                key.doc,
            )
        )
    return tuple(out)


PARAMETERS: tuple[Parameter, ...] = _parameters()
BY_NAME: dict[str, Parameter] = {p.name: p for p in PARAMETERS}


def lookup(name: str) -> Parameter:
    """The parameter ``name``, or ``ConfigError`` saying it does not exist."""
    try:
        return BY_NAME[name]
    except KeyError:
        raise ConfigError(
            f"no bus parameter {name!r}: `duav controller --print-params` lists the {len(PARAMETERS)} there are"
        ) from None


def _value(p: Parameter, value: Any) -> dict[str, Any]:
    """``value`` of ``p`` as the DSDL's ``Value`` union."""
    kind = p.key.kind
    if kind is str:
        return {"string_value": value.encode()}
    if kind is bool:
        return {"boolean_value": int(value)}
    return {VALUE_FIELD[kind]: value}


def _numeric(p: Parameter, bound: float | int | None) -> dict[str, Any]:
    """A bound as the DSDL's ``NumericValue`` (empty: none)."""
    if bound is None:
        return dict(EMPTY)
    return {"integer_value": bound} if p.key.kind is int else {"real_value": bound}


EMPTY_RESPONSE: dict[str, Any] = {
    "value": EMPTY,
    "default_value": EMPTY,
    "max_value": EMPTY,
    "min_value": EMPTY,
    "name": b"",
}


def response(p: Parameter, value: Any) -> dict[str, Any]:
    """The GetSet response of ``p`` holding ``value``."""
    return {
        "value": _value(p, value),
        "default_value": _value(p, p.default),
        "max_value": _numeric(p, p.max),
        "min_value": _numeric(p, p.min),
        "name": p.name.encode(),
    }


class Refused(ValueError):
    """A set request that changes nothing (the response carries the old value); the message says why."""


@dataclass(frozen=True)
class StateAction:
    """What the shell is to do with the state file for an ExecuteOpcode: ``save`` ``text``, or ``erase``."""

    kind: str
    text: str = ""


class Parameters:
    """The bus parameters of one controller run (see the module docstring). ``events``: one line per change,
    refusal and unknown name, since the shell last took them (for its log)."""

    def __init__(self, settings: ControllerSettings, base: ControllerSettings | None = None) -> None:
        self.running = self.configured = settings
        self.base = settings if base is None else base
        self.events: list[str] = []

    # -- GetSet ---------------------------------------------------------------------------------------------------
    def find(self, request: Mapping[str, Any]) -> Parameter | None:
        """The parameter a request names (by name when it has one, else by index), or None."""
        raw = bytes(request.get("name", b""))
        if raw:
            p = BY_NAME.get(raw.decode("utf-8", "replace"))
            if p is None:
                self.events.append(f"GetSet: no parameter {raw.decode('utf-8', 'replace')!r}")
            return p
        index = int(request.get("index", 0))
        return PARAMETERS[index] if index < len(PARAMETERS) else None  # past the end: the enumeration's end

    def get_set(self, request: Mapping[str, Any], state: CtrlState) -> tuple[dict[str, Any], ControllerSettings | None]:
        """(the response, the new running settings or None) for a GetSet request in controller state ``state``."""
        p = self.find(request)
        if p is None:
            return EMPTY_RESPONSE, None
        ((field, raw),) = dict(request.get("value") or EMPTY).items()
        current = getattr(self.configured, p.name)
        if field == "empty":  # a get
            return response(p, current), None
        try:
            value = self._set(p, field, raw, state)
        except Refused as exc:
            self.events.append(f"parameter {p.name}: set refused, keeps {current!r}: {exc}")
            return response(p, current), None
        if value == current:
            return response(p, current), None
        configured = replace(self.configured, **{p.name: value})
        if p.change == CHANGE_RESTART:
            self.configured = configured
            self.events.append(
                f"parameter {p.name} = {value!r} (running {getattr(self.running, p.name)!r}): takes effect at the "
                "next start, once saved (ExecuteOpcode SAVE)"
            )
            return response(p, value), None
        self.configured, self.running = configured, replace(self.running, **{p.name: value})
        self.events.append(f"parameter {p.name} = {value!r} (was {current!r}): in effect from the next tick")
        return response(p, value), self.running

    def _set(self, p: Parameter, field: str, raw: Any, state: CtrlState) -> Any:
        """The value a set request asks for, checked as the TOML's values are; ``Refused`` saying why not."""
        key = p.key
        if field != VALUE_FIELD[key.kind]:
            raise Refused(f"a {field} for a {p.type} parameter (type mismatch)")
        if key.kind is str:
            try:
                value: Any = bytes(raw).decode("utf-8")
            except UnicodeDecodeError:
                raise Refused("the string is not UTF-8") from None
        elif key.kind is bool:
            value = bool(raw)
        elif key.kind is float:
            value = float(raw)
            for same in (getattr(self.configured, p.name), key.low, key.high):  # float32 on the wire (docstring)
                if math.isfinite(same) and _f32(same) == value:
                    value = float(same)
                    break
        else:
            value = int(raw)
        try:
            value = config.check(p.name, value)
            config.validate(replace(self.configured, **{p.name: value}))
            config.validate(replace(self.running, **{p.name: value}))
        except ConfigError as exc:
            raise Refused(str(exc)) from None
        if p.change == CHANGE_IDLE and state not in IDLE_STATES and value != getattr(self.configured, p.name):
            raise Refused(f"it changes only in DISARMED or ARMED (the law is rebuilt), not in {state.name}")
        return value

    # -- ExecuteOpcode ----------------------------------------------------------------------------------------------
    def execute_opcode(self, opcode: object) -> StateAction | None:
        """The state file action of an ExecuteOpcode (``save`` / ``erase``, the link's names of the DSDL's opcodes),
        None for an opcode this node does not know (answered not ok)."""
        if opcode == "save":
            return StateAction("save", self.state_text())
        if opcode == "erase":
            return StateAction("erase")
        self.events.append(f"ExecuteOpcode: opcode {opcode!r} unknown, nothing done")
        return None

    def saved(self) -> dict[str, Any]:
        """The parameters SAVE keeps: those whose configured value differs from the start's configuration."""
        return {
            p.name: getattr(self.configured, p.name)
            for p in PARAMETERS
            if getattr(self.configured, p.name) != getattr(self.base, p.name)
        }

    def state_text(self) -> str:
        """The state file's content (JSON: Python's ``json`` writes an infinite limit as ``Infinity``)."""
        doc = {"format": STATE_FORMAT, "version": STATE_VERSION, "parameters": self.saved()}
        return json.dumps(doc, indent=2) + "\n"


# --- the state file at start-up ------------------------------------------------------------------------------------


def state_directory(settings: ControllerSettings, environ: Mapping[str, str]) -> Path | None:
    """Where the state file lives: ``[controller] state_dir`` (``--state-dir``), else systemd's
    ``$STATE_DIRECTORY`` (its first entry: systemd separates several with colons), else None (SAVE refused)."""
    if settings.state_dir:
        return Path(settings.state_dir)
    env = environ.get("STATE_DIRECTORY", "").split(":")[0]
    return Path(env) if env else None


def parse_state(text: str, source: str) -> dict[str, Any]:
    """The parameters a state file holds, each checked as a TOML value is; ``ConfigError`` (one line, naming the
    file) on anything else."""
    fix = "fix it or delete it to start from the configuration alone"
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"state file {source} is not valid JSON ({exc}): {fix}") from None
    if not isinstance(doc, dict) or doc.get("format") != STATE_FORMAT or not isinstance(doc.get("parameters"), dict):
        raise ConfigError(f"state file {source} is not a {STATE_FORMAT!r} file: {fix}")
    if doc.get("version") != STATE_VERSION:
        raise ConfigError(f"state file {source} has version {doc.get('version')!r}, not {STATE_VERSION}: {fix}")
    out = {}
    for name, value in doc["parameters"].items():
        try:
            lookup(name)
            out[name] = config.check(name, value)
        except ConfigError as exc:
            raise ConfigError(f"state file {source}: {exc}; {fix}") from None
    return out


def table() -> list[dict[str, Any]]:
    """The parameter list as rows (``duav controller --print-params --json``, the docs' table)."""
    rows = []
    for p in PARAMETERS:
        row = {
            "index": p.index,
            "name": p.name,
            "type": p.type,
            "default": p.default,
            "min": p.min,
            "max": p.max,
            "unit": p.unit,
            "change": p.change,
            "allowed": p.key.allowed(),
            "doc": p.doc,
        }
        rows.append(row)
    return rows
