"""Typed CAN messages of the duav contract (``dbc/duav.dbc``).

One frozen dataclass per DBC message; field names carry their unit
(``_deg``, ``_deg_s``, ``_deg_s2``, ``_s``, ``_us``).  Enumerations are
``IntEnum`` whose values equal the DBC ``VAL_`` raw values; bit fields are
``IntFlag`` whose bits equal the bits documented in the DBC ``CM_`` comments.

The E2E CRC and alive counter are *not* fields: they belong to the transport
(``firmware_py.codec.Encoder`` owns the counter), not to the application.

``REGISTRY`` is the single mapping class <-> DBC message name <-> frame id;
``tests/test_dbc.py`` checks it against the DBC.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import NamedTuple


class ModeReq(IntEnum):
    """``CTRL_CMD.MODE_REQ``: mode requested by the flight computer."""

    DISARM = 0
    ARM = 1
    TRACK = 2


class Law(IntEnum):
    """``CTRL_CMD.LAW`` / ``CTRL_STATUS.LAW``: control law."""

    TDE_ISMC = 0
    SMC = 1


class Profile(IntEnum):
    """``CTRL_CMD.PROFILE``: reference profile."""

    SETPOINT = 0
    TRAP_A = 1
    TRAP_B = 2
    SINE_C = 3
    SINE_D = 4


class CtrlState(IntEnum):
    """``CTRL_STATUS.STATE``: controller state machine."""

    BOOT = 0
    DISARMED = 1
    ARMED = 2
    TRACKING = 3
    FAILSAFE = 4


class CtrlFault(IntFlag):
    """``CTRL_STATUS.FAULTS`` bit field (bits 5..7 reserved)."""

    FEEDBACK_TIMEOUT = 1 << 0
    E2E_ERROR = 1 << 1
    OVERRUN = 1 << 2
    SATURATED = 1 << 3
    BUS_ERROR = 1 << 4


class PlantFault(IntFlag):
    """``PLANT_STATUS.ACTIVE_FAULTS`` bit field (bits 6..7 reserved)."""

    DROP = 1 << 0
    DELAY = 1 << 1
    STUCK_RUDDER = 1 << 2
    NOISE_BURST = 1 << 3
    MODEL_SCALE = 1 << 4
    FEEDBACK_SILENCE = 1 << 5


class FeedbackStatus(IntFlag):
    """``YAW_FEEDBACK.YAW_FEEDBACK_STATUS`` validity bits (bits 2..3 reserved)."""

    YAW_VALID = 1 << 0
    YAW_RATE_VALID = 1 << 1


@dataclass(frozen=True, slots=True)
class CtrlCmd:
    """0x050 ``CTRL_CMD``: flight computer -> controller, on change + 10 Hz."""

    mode_req: ModeReq
    law: Law
    profile: Profile


@dataclass(frozen=True, slots=True)
class YawFeedback:
    """0x100 ``YAW_FEEDBACK``: IMU -> controller, 1 ms."""

    yaw_deg: float
    yaw_rate_deg_s: float
    status: FeedbackStatus


@dataclass(frozen=True, slots=True)
class RudderCmd:
    """0x101 ``RUDDER_CMD``: controller -> rudder servos 1..4, 1 ms."""

    rudder_deg: tuple[float, float, float, float]


@dataclass(frozen=True, slots=True)
class YawSetpoint:
    """0x110 ``YAW_SETPOINT``: flight computer -> controller, 1..10 ms."""

    yaw_ref_deg: float
    yaw_rate_ref_deg_s: float
    yaw_acc_ref_deg_s2: float


@dataclass(frozen=True, slots=True)
class CtrlStatus:
    """0x300 ``CTRL_STATUS``: controller -> all, 20 ms.  Counters saturate (sender's job)."""

    state: CtrlState
    faults: CtrlFault
    law: Law
    overruns: int
    max_lateness_us: int
    rejected_frames: int
    yaw_error_deg: float


@dataclass(frozen=True, slots=True)
class PlantStatus:
    """0x301 ``PLANT_STATUS``: plant node -> all, 20..100 ms."""

    sim_time_s: float
    active_faults: PlantFault
    lockstep: bool
    plant_step: int


Message = CtrlCmd | YawFeedback | RudderCmd | YawSetpoint | CtrlStatus | PlantStatus


class MessageKind(NamedTuple):
    """One row of the registry: Python class, DBC message name, 11-bit frame id."""

    cls: type
    name: str
    frame_id: int


REGISTRY: tuple[MessageKind, ...] = (
    MessageKind(CtrlCmd, "CTRL_CMD", 0x050),
    MessageKind(YawFeedback, "YAW_FEEDBACK", 0x100),
    MessageKind(RudderCmd, "RUDDER_CMD", 0x101),
    MessageKind(YawSetpoint, "YAW_SETPOINT", 0x110),
    MessageKind(CtrlStatus, "CTRL_STATUS", 0x300),
    MessageKind(PlantStatus, "PLANT_STATUS", 0x301),
)

BY_CLASS: dict[type, MessageKind] = {k.cls: k for k in REGISTRY}
BY_NAME: dict[str, MessageKind] = {k.name: k for k in REGISTRY}
BY_FRAME_ID: dict[int, MessageKind] = {k.frame_id: k for k in REGISTRY}


def kind_of(message: Message | type | str) -> MessageKind:
    """Registry row of a message instance, a message class or a DBC message name."""
    if isinstance(message, str):
        return BY_NAME[message]
    cls = message if isinstance(message, type) else type(message)
    return BY_CLASS[cls]
