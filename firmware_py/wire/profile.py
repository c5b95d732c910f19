"""The DroneCAN wire profile of the controller's links (pure: frames in, frames out, no bus, no clock).

Actuators: the four rudders as one ``uavcan.equipment.actuator.ArrayCommand`` (``ActuatorCommander``), the servos'
``uavcan.equipment.actuator.Status`` back (``ServoStatusReceiver``). Attitude: yaw and yaw rate from
``uavcan.equipment.ahrs.Solution`` (``AttitudeReceiver``). The plant's side of the same links (``servo_status``,
``ahrs_solution``) is here too, so both ends share one codec. Data types, ids and layouts: ``firmware_py.wire.dsdl``
(the DSDL); frames: ``firmware_py.wire.transfer``.

The controller's values stay the DBC's (``RudderCmd`` in degrees, ``YawFeedback`` in degrees and deg/s); this
module converts at the edge:

* UNITLESS command: ``delta / full_deflection_deg`` in [-1, 1] (what AP_Periph servo nodes accept); POSITION:
  radians. The rudders arrive already limited (deflection, slew, neutral on stop, failsafe: the controller's safety
  layer), so the wire carries exactly what the DBC path would, rounded to float16.
* yaw from the quaternion (x, y, z, w): ``psi = atan2(2 (w z + x y), 1 - 2 (y^2 + z^2))``, unwrapped against the
  previous accepted yaw (the DBC's YAW is continuous over turns); yaw rate: ``angular_velocity[2]`` (body z).

DroneCAN has no end-to-end protection; what it has is used: the transfer CRC, toggle and start/end bits
(``transfer.Reassembler``), and the transfer id as the alive counter, with the DBC path's receiver semantics
(``codec.MAX_DELTA_COUNTER``: a repeated transfer id is stale, a step of 2..3 counts the lost transfers, a larger
jump is refused once and resynchronises). Plausibility: finite values, a unit quaternion (within
``QUATERNION_NORM_TOLERANCE``, float16 rounding being far inside it), yaw and yaw rate within the DBC's ranges.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from firmware_py.wire import dbc, dsdl, transfer
from firmware_py.wire.codec import MAX_DELTA_COUNTER, Accepted, Rejected, RejectReason
from firmware_py.wire.messages import CtrlStatus, FeedbackStatus, RudderCmd, YawFeedback
from firmware_py.wire.services import EXECUTE_OPCODE, GET_SET, Client, ServiceRequest, ServiceResponse

ARRAY_COMMAND = "uavcan.equipment.actuator.ArrayCommand"
ACTUATOR_STATUS = "uavcan.equipment.actuator.Status"
AHRS_SOLUTION = "uavcan.equipment.ahrs.Solution"
_COMMAND = dsdl.constants("uavcan.equipment.actuator.Command")
COMMAND_TYPES = {"unitless": int(_COMMAND["COMMAND_TYPE_UNITLESS"]), "position": int(_COMMAND["COMMAND_TYPE_POSITION"])}
QUATERNION_NORM_TOLERANCE = 0.01
_YAW_RANGE = dbc.signal_range("YAW_FEEDBACK", "YAW")
_YAW_RATE_RANGE = dbc.signal_range("YAW_FEEDBACK", "YAW_RATE")
_VALID = FeedbackStatus(3)  # YAW_VALID | YAW_RATE_VALID


def _check_node_id(node_id: int, what: str) -> None:
    if not isinstance(node_id, int) or not 1 <= node_id <= 127:
        raise ValueError(f"{what} node id {node_id!r} outside 1..127")


@dataclass
class ActuatorCommander:
    """``RudderCmd`` -> the frames of one ArrayCommand from node ``node_id`` (its transfer id counts modulo 32)."""

    node_id: int
    actuator_ids: tuple[int, int, int, int] = (1, 2, 3, 4)
    command_type: str = "unitless"
    full_deflection_deg: float = 35.0
    priority: int = transfer.PRIORITY_HIGH
    transfer_id: int = 0
    _type: dsdl.DataType = field(init=False, repr=False)
    _can_id: int = field(init=False, repr=False)

    def __post_init__(self) -> None:
        _check_node_id(self.node_id, "controller")
        if len(self.actuator_ids) != 4 or len(set(self.actuator_ids)) != 4:
            raise ValueError(f"four distinct actuator ids needed, got {list(self.actuator_ids)}")
        if not all(isinstance(a, int) and 0 <= a <= 255 for a in self.actuator_ids):
            raise ValueError(f"actuator ids are uint8 (0..255), got {list(self.actuator_ids)}")
        if self.command_type not in COMMAND_TYPES:
            raise ValueError(f"command type {self.command_type!r}: choose one of {', '.join(COMMAND_TYPES)}")
        if not self.full_deflection_deg > 0:
            raise ValueError(f"full deflection {self.full_deflection_deg!r} deg must be positive")
        self._type = dsdl.data_type(ARRAY_COMMAND)
        self._can_id = transfer.message_id(self.priority, self._type.data_type_id, self.node_id)
        self._code = COMMAND_TYPES[self.command_type]
        self._scale = 1.0 / self.full_deflection_deg if self.command_type == "unitless" else math.pi / 180.0

    @property
    def can_id(self) -> int:
        return self._can_id

    def command_values(self, cmd: RudderCmd) -> list[float]:
        """The four command values before float16 rounding (unitless or rad)."""
        return [d * self._scale for d in cmd.rudder_deg]

    def frames(self, cmd: RudderCmd) -> list[bytes]:
        """The frames (data bytes, all with ``can_id``) of the next ArrayCommand; advances the transfer id."""
        payload = self._type.message.encode(
            {
                "commands": [  # type: ignore[union-attr]
                    {"actuator_id": a, "command_type": self._code, "command_value": d * self._scale}
                    for a, d in zip(self.actuator_ids, cmd.rudder_deg, strict=True)
                ]
            }
        )
        out = transfer.frames(payload, self.transfer_id, self._type.crc_seed)
        self.transfer_id = (self.transfer_id + 1) % transfer.TRANSFER_ID_MODULO
        return out

    def rudder_deg(self, commands: Sequence[dict[str, object]]) -> tuple[float, ...]:
        """The rudders (deg) a decoded ArrayCommand carries for this commander's actuators (the inverse)."""
        by_id = {c["actuator_id"]: c for c in commands}
        return tuple(float(by_id[a]["command_value"]) / self._scale for a in self.actuator_ids)  # type: ignore


class _Sequence:
    """The transfer id as an alive counter (the DBC receiver's semantics, modulo 32)."""

    def __init__(self) -> None:
        self.last: int | None = None  # the reference: the transfer id last accepted
        self.jump: int | None = None  # the transfer id of the last COUNTER_JUMP since then

    def check(self, tid: int) -> tuple[RejectReason | None, int]:
        if self.last is None:
            self.last = tid
            return None, 0
        modulo = transfer.TRANSFER_ID_MODULO
        delta = (tid - self.last) % modulo
        if delta == 0:
            return RejectReason.STALE_COUNTER, 0
        if delta > MAX_DELTA_COUNTER:
            step = None if self.jump is None else (tid - self.jump) % modulo
            if step == 0:
                return RejectReason.STALE_COUNTER, 0
            if step != 1:  # the reference stays: a replayed old transfer must not cost the genuine one after it
                self.jump = tid
                return RejectReason.COUNTER_JUMP, 0
            delta = 1  # the transfer after the jump: resynchronised
        self.last, self.jump = tid, None
        return None, delta - 1


def quaternion_yaw_deg(x: float, y: float, z: float, w: float) -> float:
    """The yaw (deg, in (-180, 180]) of the unit quaternion x, y, z, w (z-y-x Tait-Bryan angles)."""
    return math.degrees(math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


class AttitudeReceiver:
    """29-bit frames -> ``YawFeedback`` from the AHRS node (``ahrs_node_id``; None: any source).

    ``feed`` returns ``Accepted(YawFeedback)`` on a complete, verified, plausible Solution, ``Rejected`` on a refused
    frame or transfer (the reasons are the DBC path's, so the controller counts them alike), None while a transfer
    is under way or for another data type. Counters: ``transfers``, ``rejected``, ``lost``."""

    def __init__(self, ahrs_node_id: int | None = None) -> None:
        if ahrs_node_id is not None:
            _check_node_id(ahrs_node_id, "AHRS")
        self.ahrs_node_id = ahrs_node_id
        self._type = dsdl.data_type(AHRS_SOLUTION)
        self._rx = transfer.Reassembler({(self._type.data_type_id, False): self._type.crc_seed})
        self._sequences: dict[int, _Sequence] = {}
        self._yaw_deg: float | None = None
        self.transfers = self.rejected = self.lost = 0

    def _refuse(self, reason: RejectReason, can_id: int, detail: str) -> Rejected:
        self.rejected += 1
        return Rejected(reason, can_id, detail)

    def feed(self, can_id: int, data: bytes | bytearray) -> Accepted | Rejected | None:
        source = can_id & 0x7F  # (the identifier's fields by mask: this runs for every frame of the feedback)
        if can_id & 0x80 or (can_id >> 8) & 0xFFFF != self._type.data_type_id or source == 0:
            return None
        if self.ahrs_node_id is not None and source != self.ahrs_node_id:
            return None
        got = self._rx.feed(can_id, data)
        if got is None:
            return None
        if isinstance(got, transfer.Dropped):
            reason = (
                RejectReason.CRC_MISMATCH
                if got.fault is transfer.TransferFault.CRC_MISMATCH
                else RejectReason.MALFORMED
            )
            return self._refuse(reason, can_id, f"ahrs.Solution transfer: {got.fault.value}")
        sequence = self._sequences.get(source) or self._sequences.setdefault(source, _Sequence())
        problem, lost = sequence.check(got.transfer_id)
        if problem is not None:
            return self._refuse(problem, can_id, f"ahrs.Solution transfer id {got.transfer_id}")
        try:
            value = self._type.message.decode(got.payload)  # type: ignore[union-attr]
        except ValueError as exc:
            return self._refuse(RejectReason.MALFORMED, can_id, str(exc))
        x, y, z, w = value["orientation_xyzw"]
        rate_deg_s = math.degrees(value["angular_velocity"][2])
        if not all(math.isfinite(v) for v in (x, y, z, w, rate_deg_s)):
            return self._refuse(RejectReason.NOT_FINITE, can_id, "ahrs.Solution: not finite")
        norm = math.sqrt(x * x + y * y + z * z + w * w)
        if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
            return self._refuse(
                RejectReason.OUT_OF_RANGE,
                can_id,
                f"ahrs.Solution: |q| = {norm:.4f}, not a unit quaternion (tolerance {QUATERNION_NORM_TOLERANCE})",
            )
        yaw = quaternion_yaw_deg(x, y, z, w)
        if self._yaw_deg is not None:  # unwrap: the nearest turn to the last accepted yaw
            yaw = self._yaw_deg + (yaw - self._yaw_deg + 180.0) % 360.0 - 180.0
        if not _YAW_RANGE[0] <= yaw <= _YAW_RANGE[1] or not _YAW_RATE_RANGE[0] <= rate_deg_s <= _YAW_RATE_RANGE[1]:
            return self._refuse(
                RejectReason.OUT_OF_RANGE,
                can_id,
                f"ahrs.Solution: yaw {yaw:.3f} deg or rate {rate_deg_s:.3f} deg/s outside the YAW_FEEDBACK ranges",
            )
        self._yaw_deg = yaw
        self.transfers += 1
        self.lost += lost
        return Accepted(YawFeedback(yaw, rate_deg_s, _VALID), lost, can_id)


@dataclass
class ServoStatusReceiver:
    """``actuator.Status`` from the servos: decoded, counted, the last position (rad; NaN where not reported) per
    actuator id of ``actuator_ids``."""

    actuator_ids: tuple[int, ...] = (1, 2, 3, 4)
    received: int = 0
    rejected: int = 0
    positions_rad: dict[int, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._type = dsdl.data_type(ACTUATOR_STATUS)
        self._rx = transfer.Reassembler({(self._type.data_type_id, False): self._type.crc_seed})

    def feed(self, can_id: int, data: bytes | bytearray) -> dict[str, object] | None:
        header = transfer.Header.of(can_id)
        if header.is_service or header.data_type_id != self._type.data_type_id:
            return None
        got = self._rx.feed(can_id, data)
        if got is None:
            return None
        if isinstance(got, transfer.Dropped):
            self.rejected += 1
            return None
        try:
            value = self._type.message.decode(got.payload)  # type: ignore[union-attr]
        except ValueError:
            self.rejected += 1
            return None
        self.received += 1
        if value["actuator_id"] in self.actuator_ids:
            self.positions_rad[value["actuator_id"]] = value["position"]  # type: ignore[index]
        return value


# --- the plant's side of the links ------------------------------------------------------------------------


def servo_status(
    node_id: int, actuator_id: int, position_deg: float, transfer_id: int, priority: int = transfer.PRIORITY_MEDIUM
) -> tuple[int, list[bytes]]:
    """(identifier, frames) of one servo's ``actuator.Status`` (position in rad; force, speed unknown: NaN)."""
    _check_node_id(node_id, "servo")
    t = dsdl.data_type(ACTUATOR_STATUS)
    payload = t.message.encode(
        {
            "actuator_id": actuator_id,
            "position": math.radians(position_deg),  # type: ignore
            "force": math.nan,
            "speed": math.nan,
            "power_rating_pct": t.constants["POWER_RATING_PCT_UNKNOWN"],
        }
    )
    return transfer.message_id(priority, t.data_type_id, node_id), transfer.frames(payload, transfer_id, t.crc_seed)


def ahrs_solution(
    node_id: int,
    yaw_deg: float,
    yaw_rate_deg_s: float,
    transfer_id: int,
    timestamp_us: int = 0,
    priority: int = transfer.PRIORITY_HIGH,
) -> tuple[int, list[bytes]]:
    """(identifier, frames) of the AHRS node's ``ahrs.Solution`` for a yaw-only attitude (no covariances)."""
    _check_node_id(node_id, "AHRS")
    t = dsdl.data_type(AHRS_SOLUTION)
    half = math.radians(yaw_deg) / 2.0
    payload = t.message.encode(
        {  # type: ignore[union-attr]
            "timestamp": {"usec": timestamp_us},
            "orientation_xyzw": [0.0, 0.0, math.sin(half), math.cos(half)],
            "angular_velocity": [0.0, 0.0, math.radians(yaw_rate_deg_s)],
            "linear_acceleration": [0.0, 0.0, 0.0],
        }
    )
    return transfer.message_id(priority, t.data_type_id, node_id), transfer.frames(payload, transfer_id, t.crc_seed)


# --- one node's DroneCAN side, behind its bus endpoint ----------------------------------------------------


CONTROLLER, PLANT = "controller", "plant"


@dataclass
class LinkSettings:
    """Which of a node's links speak DroneCAN and how (the controller's ``[wire]`` and ``[dronecan]`` keys).

    ``actuator_every``: ArrayCommands per tick (``actuator_rate_hz / rate_hz``, at most 1; 1 in feedback timing).
    The plant's nodes: the AHRS is ``ahrs_node_id`` (0 on the controller's side: any), servo k is
    ``servo_node_id + k``, each answering the ArrayCommand with its ``actuator.Status`` every ``status_every``
    commands (its position: the command it last received, the HIL's servos having no encoder of their own)."""

    actuators: bool = False
    attitude: bool = False
    node_id: int = 10
    ahrs_node_id: int = 0
    actuator_ids: tuple[int, int, int, int] = (1, 2, 3, 4)
    command_type: str = "unitless"
    full_deflection_deg: float = 35.0
    actuator_every: float = 1.0
    servo_node_id: int = 40
    status_every: int = 100
    node_status_every: int = 50  # CTRL_STATUS per NodeStatus (1 Hz at the DBC's 20 ms)
    unique_id: bytes = b""
    version: tuple[int, int] = (0, 0)

    @property
    def any(self) -> bool:
        return self.actuators or self.attitude


class DroneCanLink:
    """The DroneCAN side of a node's endpoint: ``frames(msg)`` is None for a message the DBC carries, else the
    (identifier, data) frames that replace it (possibly none: a command between two actuator sends); ``take``
    turns a 29-bit frame into the DBC path's ``Accepted``/``Rejected`` of the message it stands for, or None (a
    transfer under way, or nothing this node consumes).

    The controller: ``RudderCmd`` out as ArrayCommand (at ``actuator_every``; a neutral command that follows a
    non-neutral one goes out at once, so neutral on stop or failsafe is never held back), ``ahrs.Solution`` in as
    ``YawFeedback``, ``actuator.Status`` in, counted. The plant: ``YawFeedback`` out as the AHRS node's Solution
    (and the servos' Status), ArrayCommand in as ``RudderCmd``."""

    def __init__(self, role: str, settings: LinkSettings) -> None:
        if role not in (CONTROLLER, PLANT):
            raise ValueError(f"role {role!r}: controller or plant")
        self.role, self.settings = role, settings
        s = settings
        controller_id = s.node_id
        self.commander = ActuatorCommander(controller_id, s.actuator_ids, s.command_type, s.full_deflection_deg)
        self.attitude = AttitudeReceiver(s.ahrs_node_id or None)
        self.servo_status = ServoStatusReceiver(s.actuator_ids)
        self._phase = 1.0 - s.actuator_every  # the first command goes out at once
        self._last_neutral = True
        self._ahrs_tid = 0
        self._status_tid = [0, 0, 0, 0]
        self._commands_seen = 0
        self._last_rudder_deg: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
        array = dsdl.data_type(ARRAY_COMMAND)
        self._array = array
        self._solution_id = dsdl.data_type(AHRS_SOLUTION).data_type_id
        self._array_rx = transfer.Reassembler({(array.data_type_id, False): array.crc_seed})
        self._array_sequence = _Sequence()
        self.commands_sent = self.commands_held = self.commands_received = self.commands_rejected = 0
        if role == PLANT and s.attitude:
            _check_node_id(s.ahrs_node_id, "AHRS")
        self.node = NodeServices(s.node_id, s.node_status_every, s.unique_id, s.version) if role == CONTROLLER else None

    # -- out ----------------------------------------------------------------------------------------------------
    def frames(self, msg: object) -> list[tuple[int, bytes]] | None:
        s = self.settings
        if self.role == CONTROLLER and s.actuators and type(msg) is RudderCmd:
            return self._command(msg)
        if self.role == PLANT and s.attitude and type(msg) is YawFeedback:
            can_id, frames = ahrs_solution(s.ahrs_node_id, msg.yaw_deg, msg.yaw_rate_deg_s, self._ahrs_tid)
            self._ahrs_tid = (self._ahrs_tid + 1) % transfer.TRANSFER_ID_MODULO
            return [(can_id, f) for f in frames]
        if type(msg) is ServiceResponse and self.node is not None:
            return self.node.response(msg)
        return None

    def _command(self, cmd: RudderCmd) -> list[tuple[int, bytes]]:
        neutral = not any(cmd.rudder_deg)
        self._phase += self.settings.actuator_every
        due = self._phase >= 1.0 - 1e-9 or (neutral and not self._last_neutral)
        if not due:
            self.commands_held += 1
            return []
        self._phase = min(self._phase - 1.0, 1.0) if self._phase >= 1.0 - 1e-9 else 0.0
        self._last_neutral = neutral
        self.commands_sent += 1
        return [(self.commander.can_id, f) for f in self.commander.frames(cmd)]

    def after(self, msg: object) -> list[tuple[int, bytes]]:
        """Frames to send after ``msg`` (the controller: its NodeStatus with a CTRL_STATUS when due, and the service
        responses waiting)."""
        node = self.node
        if node is None:
            return []
        out = node.after_status(msg.state, msg.faults) if type(msg) is CtrlStatus else []  # type: ignore[attr-defined]
        if node.pending:
            out, node.pending = out + node.pending, []
        return out

    def final(self, cmd: RudderCmd) -> list[tuple[int, bytes]]:
        """The frames of ``cmd`` now, whatever the send rate (the neutral command on stop)."""
        self._phase = 1.0
        return self._command(cmd)

    # -- in -----------------------------------------------------------------------------------------------------
    def take(self, can_id: int, data: bytes | bytearray) -> Accepted | Rejected | None:
        s = self.settings
        message_type = -1 if can_id & 0x80 else (can_id >> 8) & 0xFFFF  # a service: no message type
        if self.role == CONTROLLER:
            if message_type == -1:
                return self.node.take(can_id, data)  # type: ignore[union-attr]
            if s.attitude and message_type == self._solution_id:
                return self.attitude.feed(can_id, data)
            if s.actuators:
                self.servo_status.feed(can_id, data)
            return None
        if s.actuators and message_type == self._array.data_type_id and can_id & 0x7F == s.node_id:
            return self._array_command(can_id, data)
        return None

    def _array_command(self, can_id: int, data: bytes | bytearray) -> Accepted | Rejected | None:
        got = self._array_rx.feed(can_id, data)
        if got is None:
            return None
        if isinstance(got, transfer.Dropped):
            self.commands_rejected += 1
            reason = (
                RejectReason.CRC_MISMATCH
                if got.fault is transfer.TransferFault.CRC_MISMATCH
                else RejectReason.MALFORMED
            )
            return Rejected(reason, can_id, f"ArrayCommand transfer: {got.fault.value}")
        problem, lost = self._array_sequence.check(got.transfer_id)
        if problem is not None:
            self.commands_rejected += 1
            return Rejected(problem, can_id, f"ArrayCommand transfer id {got.transfer_id}")
        try:
            commands = self._array.message.decode(got.payload)["commands"]  # type: ignore[union-attr]
            rudders = self.commander.rudder_deg(commands)
        except (ValueError, KeyError) as exc:
            self.commands_rejected += 1
            return Rejected(RejectReason.MALFORMED, can_id, f"ArrayCommand: {exc!r}")
        if not all(math.isfinite(r) for r in rudders):
            self.commands_rejected += 1
            return Rejected(RejectReason.NOT_FINITE, can_id, "ArrayCommand: not finite")
        self.commands_received += 1
        self._last_rudder_deg = rudders
        return Accepted(RudderCmd(rudders), lost, can_id)  # type: ignore[arg-type]

    def servo_statuses(self) -> list[tuple[int, bytes]]:
        """The plant's servos' Status frames, every ``status_every`` commands received (else none)."""
        self._commands_seen += 1
        if self.role != PLANT or not self.settings.actuators or self._commands_seen % self.settings.status_every:
            return []
        out = []
        for k, (actuator, position) in enumerate(zip(self.settings.actuator_ids, self._last_rudder_deg, strict=True)):
            can_id, frames = servo_status(self.settings.servo_node_id + k, actuator, position, self._status_tid[k])
            self._status_tid[k] = (self._status_tid[k] + 1) % transfer.TRANSFER_ID_MODULO
            out += [(can_id, f) for f in frames]
        return out


def link_for(role: str, settings: Any, *, ahrs_node_id: int = 30, servo_node_id: int = 40) -> DroneCanLink:
    """A node's DroneCAN link from the controller's ``[wire]`` and ``[dronecan]`` keys (a ``ControllerSettings``).
    The plant plays the AHRS (``ahrs_node_id``, unless the controller names one) and the four servos
    (``servo_node_id`` + 0..3); UNITLESS full deflection is the controller's ``rudder_limit_deg``; the actuator
    rate applies in timer timing (every step answers in feedback timing)."""
    every = 1.0 if settings.timing == "feedback" else min(1.0, settings.actuator_rate_hz / settings.rate_hz)
    major, minor, *_ = [*(int(p) if p.isdigit() else 0 for p in _package_version().split(".")), 0, 0]
    return DroneCanLink(
        role,
        LinkSettings(
            actuators=settings.actuators == "dronecan",
            attitude=settings.attitude == "dronecan",
            node_id=settings.node_id,
            ahrs_node_id=settings.ahrs_node_id if role == CONTROLLER else (settings.ahrs_node_id or ahrs_node_id),
            actuator_ids=settings.actuator_ids,
            command_type=settings.command_type,
            full_deflection_deg=settings.rudder_limit_deg,
            actuator_every=every,
            servo_node_id=servo_node_id,
            node_status_every=max(1, round(1000.0 / settings.status_period_ms)),
            unique_id=unique_id(settings.node_id),
            version=(major, minor),
        ),
    )


def _package_version() -> str:
    import importlib.metadata

    try:
        return importlib.metadata.version("duav")
    except importlib.metadata.PackageNotFoundError:
        return "0.0"


def unique_id(node_id: int) -> bytes:
    """GetNodeInfo's 16-byte unique id: this machine (``/etc/machine-id``, else its MAC address) and the node id,
    through SHA-256 (stable across restarts, different per machine and per node)."""
    import hashlib
    import uuid
    from pathlib import Path

    try:
        machine = Path("/etc/machine-id").read_text().strip()
    except OSError:
        machine = ""
    return hashlib.sha256(f"{machine or uuid.getnode()}:{node_id}".encode()).digest()[:16]


class DroneCanObserver:
    """Reads the DroneCAN profile's frames in a recording (``duav metrics``, ``duav decode``): every ArrayCommand
    as the ``RudderCmd`` it carries (its commands in array order; UNITLESS scaled by ``full_deflection_deg``),
    every ahrs.Solution as ``YawFeedback``, with the receivers' checks; ``take`` returns (DSDL short name or
    '', the result or None while a transfer is under way)."""

    def __init__(self, full_deflection_deg: float = 35.0) -> None:
        self.full_deflection_deg = full_deflection_deg
        types = dsdl.profile()
        self._names = {(t.data_type_id, t.is_service): name.rpartition(".")[2] for name, t in types.items()}
        self._rx = transfer.Reassembler({(t.data_type_id, t.is_service): t.crc_seed for t in types.values()})
        self._attitude: dict[int, AttitudeReceiver] = {}
        self._array = types[ARRAY_COMMAND]
        self._solution = types[AHRS_SOLUTION]

    def take(self, can_id: int, data: bytes | bytearray) -> tuple[str, Accepted | Rejected | None]:
        header = transfer.Header.of(can_id)
        name = self._names.get((header.data_type_id, header.is_service), "")
        if not header.is_service and header.data_type_id == self._solution.data_type_id and header.source:
            rx = self._attitude.setdefault(header.source, AttitudeReceiver(header.source))
            return name, rx.feed(can_id, data)
        got = self._rx.feed(can_id, data)
        if got is None:
            return name, None
        if isinstance(got, transfer.Dropped):
            reason = (
                RejectReason.CRC_MISMATCH
                if got.fault is transfer.TransferFault.CRC_MISMATCH
                else RejectReason.MALFORMED
            )
            return name, Rejected(reason, can_id, f"DroneCAN transfer: {got.fault.value}")
        if header.is_service or header.data_type_id != self._array.data_type_id:
            return name, None
        try:
            commands = self._array.message.decode(got.payload)["commands"]  # type: ignore[union-attr]
        except ValueError as exc:
            return name, Rejected(RejectReason.MALFORMED, can_id, str(exc))
        unitless = COMMAND_TYPES["unitless"]
        rudders = tuple(
            c["command_value"] * (self.full_deflection_deg if c["command_type"] == unitless else 180.0 / math.pi)
            for c in commands[:4]
        )
        if len(rudders) != 4:
            return name, Rejected(RejectReason.MALFORMED, can_id, f"ArrayCommand of {len(rudders)} commands")
        return name, Accepted(RudderCmd(rudders), 0, can_id)  # type: ignore[arg-type]


# --- the controller as a DroneCAN node: NodeStatus, GetNodeInfo ----------------------------------------------

NODE_STATUS = "uavcan.protocol.NodeStatus"
GET_NODE_INFO = "uavcan.protocol.GetNodeInfo"
NODE_NAME = "org.duav.yaw_controller"


def node_health_mode(state: int, faults: int) -> tuple[str, str, int, int]:
    """(health, mode, sub_mode, vendor_specific_status_code) of the controller's NodeStatus: BOOT is
    INITIALIZATION, every other state OPERATIONAL; FAILSAFE is health ERROR, an active fault outside FAILSAFE
    (saturated, an overrun, an id conflict ...) WARNING, else OK; sub_mode is CTRL_STATUS.STATE, the vendor code
    CTRL_STATUS.FAULTS (the DBC's values)."""
    from firmware_py.wire.messages import CtrlState

    mode = "MODE_INITIALIZATION" if state == CtrlState.BOOT else "MODE_OPERATIONAL"
    health = "HEALTH_ERROR" if state == CtrlState.FAILSAFE else "HEALTH_WARNING" if faults else "HEALTH_OK"
    return health, mode, int(state) & 0x7, int(faults) & 0xFFFF


#: ExecuteOpcode's opcodes by their DSDL value, named as ``firmware_py.params`` knows them (OPCODE_SAVE: "save")
OPCODES = {
    int(v): k.removeprefix("OPCODE_").lower()
    for k, v in dsdl.constants(EXECUTE_OPCODE).items()
    if k.startswith("OPCODE_")
}


class NodeServices:
    """NodeStatus every ``status_every`` CTRL_STATUS (1 Hz), the answer to GetNodeInfo requests addressed to
    ``node_id`` (name, software version, a unique id; into ``pending`` until the next send), and the parameter
    services' requests to it as ``ServiceRequest`` for the core (their ``ServiceResponse`` back: ``response``)."""

    def __init__(self, node_id: int, status_every: int, unique_id: bytes, version: tuple[int, int]) -> None:
        _check_node_id(node_id, "controller")
        self.node_id, self.status_every = node_id, max(1, status_every)
        self.unique_id, self.version = unique_id[:16].ljust(16, b"\0"), version
        self._status = dsdl.data_type(NODE_STATUS)
        self._info = dsdl.data_type(GET_NODE_INFO)
        self._services = {t.data_type_id: t for t in map(dsdl.data_type, (GET_NODE_INFO, GET_SET, EXECUTE_OPCODE))}
        self._rx = transfer.Reassembler({(t.data_type_id, True): t.crc_seed for t in self._services.values()})
        self._statuses = 0
        self._tid = 0
        self._last: dict[str, int] = {
            "uptime_sec": 0,
            "health": 0,
            "mode": 1,
            "sub_mode": 0,
            "vendor_specific_status_code": 0,
        }
        self.pending: list[tuple[int, bytes]] = []
        self.info_requests = 0
        self.service_requests = 0  # GetSet and ExecuteOpcode requests handed to the core
        self.malformed_requests = 0

    def _node_status(self, state: int, faults: int) -> dict[str, int]:
        c = self._status.constants
        health, mode, sub_mode, vendor = node_health_mode(state, faults)
        return {
            "uptime_sec": self._statuses // self.status_every,
            "health": int(c[health]),
            "mode": int(c[mode]),
            "sub_mode": sub_mode,
            "vendor_specific_status_code": vendor,
        }

    def after_status(self, state: int, faults: int) -> list[tuple[int, bytes]]:
        """Called with every CTRL_STATUS sent: the NodeStatus frame when one is due."""
        due = self._statuses % self.status_every == 0
        self._last = self._node_status(state, faults)
        self._statuses += 1
        if not due:
            return []
        payload = self._status.message.encode(self._last)  # type: ignore[union-attr]
        can_id = transfer.message_id(transfer.PRIORITY_LOW, self._status.data_type_id, self.node_id)
        frames = transfer.frames(payload, self._tid, self._status.crc_seed)
        self._tid = (self._tid + 1) % transfer.TRANSFER_ID_MODULO
        return [(can_id, f) for f in frames]

    def take(self, can_id: int, data: bytes | bytearray) -> Accepted | None:
        """A service frame: a GetNodeInfo request to this node is answered (into ``pending``); a complete GetSet or
        ExecuteOpcode request to it is ``Accepted(ServiceRequest)`` (its request decoded by the generated codec;
        ExecuteOpcode's opcode by its name in ``OPCODES``, an unknown one as its number)."""
        if not can_id & 0x80 or not can_id & 0x8000 or (can_id >> 8) & 0x7F != self.node_id:
            return None
        service = self._services.get((can_id >> 16) & 0xFF)
        if service is None:
            return None
        got = self._rx.feed(can_id, data)
        if not isinstance(got, transfer.Transfer):
            return None
        client = Client(got.header.source, got.transfer_id, got.header.priority)
        if service is not self._info:
            try:
                request = service.request.decode(got.payload)  # type: ignore[union-attr]
            except ValueError:
                self.malformed_requests += 1
                return None
            if service.name == EXECUTE_OPCODE:
                request["opcode"] = OPCODES.get(request["opcode"], request["opcode"])
            self.service_requests += 1
            return Accepted(ServiceRequest(service.name, request, client), 0, can_id)  # type: ignore[arg-type]
        self.info_requests += 1
        major, minor = self.version
        payload = self._info.response.encode(
            {  # type: ignore[union-attr]
                "status": self._last,
                "software_version": {"major": major, "minor": minor},
                "hardware_version": {"unique_id": self.unique_id},
                "name": NODE_NAME.encode(),
            }
        )
        self.pending += self._frames(self._info, payload, client)
        return None

    def _frames(self, service: dsdl.DataType, payload: bytes, client: Client) -> list[tuple[int, bytes]]:
        reply = transfer.service_id(client.priority, service.data_type_id, False, client.node_id, self.node_id)
        return [(reply, f) for f in transfer.frames(payload, client.transfer_id, service.crc_seed)]

    def response(self, msg: ServiceResponse) -> list[tuple[int, bytes]]:
        """The frames of a response the core made (encoded by the generated codec of its service)."""
        service = dsdl.data_type(msg.service)
        return self._frames(service, service.response.encode(msg.response), msg.client)  # type: ignore[union-attr]
