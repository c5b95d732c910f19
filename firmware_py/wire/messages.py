"""Typed messages of the CAN contract: one frozen dataclass per DBC message, each field naming its DBC signal.

The class name is the DBC message name in CamelCase (``YawFeedback`` is ``YAW_FEEDBACK``); each field's
metadata names the signal it carries (``signals``: one name, or several for a tuple field), so the mapping
between a message and its frame is written here once and the codec (``firmware_py.wire.codec``) prepares
itself from it. Field names carry their unit (``_deg``, ``_deg_s``, ``_deg_s2``, ``_s``, ``_us``).

Enumerations and bit fields are built from the DBC (its ``VAL_`` tables and ``BitNames`` attributes): their
names and values are the contract's, never typed here. The E2E CRC and alive counter are not fields: they
belong to the transport (the codec's ``Encoder`` owns the counter).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from enum import IntEnum, IntFlag
from typing import Any

from firmware_py.wire import dbc


def _enum(name: str, message: str, signal: str) -> Any:
    return IntEnum(name, dbc.choices(message, signal), module=__name__)


def _flags(name: str, message: str, signal: str) -> Any:
    return IntFlag(name, dbc.bit_names(message, signal), module=__name__)


ModeReq = _enum("ModeReq", "CTRL_CMD", "MODE_REQ")  # DISARM, ARM, TRACK
Law = _enum("Law", "CTRL_CMD", "LAW")  # the control law; its CLI name is law_name(law)
Reference = _enum("Reference", "CTRL_CMD", "REFERENCE")  # SETPOINT or a generated reference A..D
SysidSignal = _enum("SysidSignal", "SYSID_CMD", "SYSID_SIGNAL")  # NONE, CHIRP, MULTISINE, PRBS
CtrlState = _enum("CtrlState", "CTRL_STATUS", "STATE")  # BOOT, DISARMED, ARMED, TRACKING, FAILSAFE
CtrlFault = _flags("CtrlFault", "CTRL_STATUS", "FAULTS")
PlantFault = _flags("PlantFault", "PLANT_STATUS", "ACTIVE_FAULTS")
FeedbackStatus = _flags("FeedbackStatus", "YAW_FEEDBACK", "YAW_FEEDBACK_STATUS")


def law_name(law: Law) -> str:
    """The CLI and configuration name of a law: its DBC choice in lower case with dashes (``tde-ismc``)."""
    return law.name.lower().replace("_", "-")


def law_by_name(name: str) -> Law:
    """The ``Law`` of a CLI name (``ValueError`` naming the choices otherwise)."""
    for law in Law:
        if law_name(law) == name:
            return law
    raise ValueError(f"unknown law {name!r}: choose one of {', '.join(LAW_NAMES)}")


LAW_NAMES: tuple[str, ...] = tuple(law_name(law) for law in Law)


def signals(*names: str) -> dict[str, tuple[str, ...]]:
    """A field's metadata: the DBC signal(s) it carries."""
    return {"signals": names}


@dataclass(frozen=True, slots=True)
class CtrlCmd:
    """Flight computer -> controller, on change and cyclically."""

    mode_req: ModeReq = field(metadata=signals("MODE_REQ"))
    law: Law = field(metadata=signals("LAW"))
    reference: Reference = field(metadata=signals("REFERENCE"))


@dataclass(frozen=True, slots=True)
class SysidCmd:
    """Flight computer -> controller: a system-identification excitation request (contract 1.2), on change and
    cyclically; a new ``request_id`` starts one, NONE stops it."""

    request_id: int = field(metadata=signals("SYSID_REQUEST_ID"))
    signal: SysidSignal = field(metadata=signals("SYSID_SIGNAL"))
    amplitude_deg: float = field(metadata=signals("SYSID_AMPLITUDE"))
    f_start_hz: float = field(metadata=signals("SYSID_F_START"))
    f_end_hz: float = field(metadata=signals("SYSID_F_END"))
    duration_s: float = field(metadata=signals("SYSID_DURATION"))


@dataclass(frozen=True, slots=True)
class YawFeedback:
    """IMU -> controller: measured yaw psi [deg], yaw rate [deg/s] and their validity bits."""

    yaw_deg: float = field(metadata=signals("YAW"))
    yaw_rate_deg_s: float = field(metadata=signals("YAW_RATE"))
    status: FeedbackStatus = field(metadata=signals("YAW_FEEDBACK_STATUS"))


@dataclass(frozen=True, slots=True)
class RudderCmd:
    """Controller -> the four rudder servos [deg]."""

    rudder_deg: tuple[float, float, float, float] = field(
        metadata=signals("RUDDER_1", "RUDDER_2", "RUDDER_3", "RUDDER_4")
    )


@dataclass(frozen=True, slots=True)
class YawSetpoint:
    """Flight computer -> controller: the reference psi_d [deg] and its derivatives [deg/s, deg/s^2]."""

    yaw_ref_deg: float = field(metadata=signals("YAW_REF"))
    yaw_rate_ref_deg_s: float = field(metadata=signals("YAW_RATE_REF"))
    yaw_acc_ref_deg_s2: float = field(metadata=signals("YAW_ACC_REF"))


@dataclass(frozen=True, slots=True)
class CtrlStatus:
    """Controller -> all. Counters saturate at their DBC maximum (the sender's job)."""

    state: CtrlState = field(metadata=signals("STATE"))
    faults: CtrlFault = field(metadata=signals("FAULTS"))
    law: Law = field(metadata=signals("LAW"))
    sysid_active: bool = field(metadata=signals("SYSID_ACTIVE"))
    overruns: int = field(metadata=signals("OVERRUNS"))
    max_lateness_us: int = field(metadata=signals("MAX_LATENESS_US"))
    rejected_frames: int = field(metadata=signals("REJECTED_FRAMES"))
    yaw_error_deg: float = field(metadata=signals("YAW_ERROR"))


@dataclass(frozen=True, slots=True)
class PlantStatus:
    """Plant node (HIL) -> all: simulated time, injected faults, lockstep flag, step counter."""

    sim_time_s: float = field(metadata=signals("SIM_TIME"))
    active_faults: PlantFault = field(metadata=signals("ACTIVE_FAULTS"))
    lockstep: bool = field(metadata=signals("LOCKSTEP"))
    plant_step: int = field(metadata=signals("PLANT_STEP"))


Message = CtrlCmd | SysidCmd | YawFeedback | RudderCmd | YawSetpoint | CtrlStatus | PlantStatus
MESSAGE_TYPES: tuple[type, ...] = (CtrlCmd, SysidCmd, YawFeedback, RudderCmd, YawSetpoint, CtrlStatus, PlantStatus)


def message_name(cls: type) -> str:
    """The DBC name of a message class: its CamelCase name in UPPER_SNAKE_CASE."""
    return re.sub(r"(?<!^)(?=[A-Z])", "_", cls.__name__).upper()
