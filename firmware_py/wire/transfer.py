"""DroneCAN (UAVCAN v0) transport over classic CAN: 29-bit identifiers, tail bytes, multi-frame transfers.

Pure functions and one small receiver state machine; no bus, no clock. The data types and their signatures come
from ``firmware_py.wire.dsdl`` (the DSDL); the transfer CRC is CRC-16-CCITT (poly 0x1021, init 0xFFFF, the
standard library's ``binascii.crc_hqx``) over the data type signature (8 bytes, little-endian), then the payload.

Identifier (29 bits): priority 28-24; a message: data type id 23-8, bit 7 = 0, source node 6-0; a service: data
type id 23-16, request 15, destination 14-8, bit 7 = 1, source 6-0; an anonymous message (source 0): a 14-bit
discriminator in 23-10 and the type id's two low bits in 9-8.

Tail byte (the last byte of every frame): start of transfer 7, end of transfer 6, toggle 5 (0 on the first frame,
alternating), transfer id 4-0 (the sender's counter per data type, modulo 32). A transfer of more than 7 payload
bytes is split over frames of 7 payload bytes + tail, the first two bytes of the first frame being the transfer
CRC (little-endian).
"""

from __future__ import annotations

import binascii
from collections.abc import Mapping
from enum import Enum
from typing import NamedTuple

FRAME_PAYLOAD = 7  # classic CAN: 8 data bytes, one of them the tail byte
TRANSFER_ID_MODULO = 32
START, END, TOGGLE = 0x80, 0x40, 0x20
PRIORITY_HIGHEST, PRIORITY_HIGH, PRIORITY_MEDIUM, PRIORITY_LOW, PRIORITY_LOWEST = 0, 8, 16, 24, 31


def message_id(priority: int, data_type_id: int, source: int) -> int:
    """The 29-bit identifier of a message transfer from node ``source`` (1..127)."""
    return (priority & 0x1F) << 24 | (data_type_id & 0xFFFF) << 8 | (source & 0x7F)


def service_id(priority: int, data_type_id: int, request: bool, dest: int, source: int) -> int:
    """The 29-bit identifier of a service request (``request``) or response from ``source`` to ``dest``."""
    return (
        (priority & 0x1F) << 24
        | (data_type_id & 0xFF) << 16
        | int(request) << 15
        | (dest & 0x7F) << 8
        | 0x80
        | (source & 0x7F)
    )


class Header(NamedTuple):  # built once per transfer received: a tuple, made in C
    """What a 29-bit identifier says (``dest`` and ``request``: services only)."""

    priority: int
    data_type_id: int
    is_service: bool
    request: bool
    source: int
    dest: int

    @classmethod
    def of(cls, can_id: int) -> Header:
        source = can_id & 0x7F
        if can_id & 0x80:
            return cls(
                (can_id >> 24) & 0x1F, (can_id >> 16) & 0xFF, True, bool(can_id & 0x8000), source, (can_id >> 8) & 0x7F
            )
        if source == 0:  # anonymous: only the type id's two low bits are on the wire
            return cls((can_id >> 24) & 0x1F, (can_id >> 8) & 0x3, False, False, 0, 0)
        return cls((can_id >> 24) & 0x1F, (can_id >> 8) & 0xFFFF, False, False, source, 0)


def transfer_crc(crc_seed: int, payload: bytes | bytearray) -> int:
    """The transfer CRC of a multi-frame transfer: CRC-16-CCITT continued from ``crc_seed`` (the CRC of the data
    type signature) over the payload."""
    return binascii.crc_hqx(payload, crc_seed)


def frames(payload: bytes | bytearray, transfer_id: int, crc_seed: int) -> list[bytes]:
    """The data bytes of each CAN frame of one transfer (tail byte last; a multi-frame transfer starts with the
    transfer CRC). All frames share one identifier."""
    tid = transfer_id % TRANSFER_ID_MODULO
    if len(payload) <= FRAME_PAYLOAD:
        return [bytes(payload) + bytes((START | END | tid,))]
    crc = transfer_crc(crc_seed, payload)
    data = bytes((crc & 0xFF, crc >> 8)) + bytes(payload)
    out, toggle, last = [], 0, len(data) - 1
    for k in range(0, len(data), FRAME_PAYLOAD):
        tail = (START if k == 0 else 0) | (END if k + FRAME_PAYLOAD > last else 0) | toggle | tid
        out.append(data[k : k + FRAME_PAYLOAD] + bytes((tail,)))
        toggle ^= TOGGLE
    return out


class TransferFault(Enum):
    """Why the receiver dropped a frame or a transfer."""

    EMPTY_FRAME = "EMPTY_FRAME"  # no tail byte
    NO_START = "NO_START"  # a continuation frame with no transfer under way
    TRANSFER_ID = "TRANSFER_ID"  # a continuation frame of another transfer
    TOGGLE = "TOGGLE"  # a frame lost or repeated inside a transfer
    CRC_MISMATCH = "CRC_MISMATCH"
    UNKNOWN_TYPE = "UNKNOWN_TYPE"  # a multi-frame transfer of a type whose signature is not known: unverifiable


class Transfer(NamedTuple):
    """One complete transfer: its identifier, what it says, its transfer id and payload (CRC removed)."""

    can_id: int
    header: Header
    transfer_id: int
    payload: bytes
    frames: int


class Dropped(NamedTuple):
    """A frame (or the transfer it ended) the receiver refused."""

    can_id: int
    fault: TransferFault


class Reassembler:
    """Receives DroneCAN frames and returns complete, verified transfers (tail byte, toggle, transfer id, CRC).

    One session per 29-bit identifier (data type, source, destination and priority): a start frame opens it (a
    transfer under way is abandoned and counted as a fault), continuation frames must carry its transfer id and
    the alternate toggle; the end frame closes it and, for a multi-frame transfer, the CRC over the signature of the
    data type (``crc_seeds``: (data type id, is a service) -> seed) must match. What a transfer *means* (its
    transfer-id sequence across transfers, its freshness) is the endpoint's business.
    """

    def __init__(self, crc_seeds: Mapping[tuple[int, bool], int]) -> None:
        self._seeds = dict(crc_seeds)
        self._sessions: dict[int, tuple[int, int, bytearray, int]] = {}  # can_id -> (tid, next toggle, data, frames)

    def reset(self) -> None:
        self._sessions.clear()

    def feed(self, can_id: int, data: bytes | bytearray) -> Transfer | Dropped | None:
        """One frame in; a complete transfer, a refusal, or None (a transfer continues)."""
        if not data:
            return Dropped(can_id, TransferFault.EMPTY_FRAME)
        tail = data[-1]
        tid = tail & 0x1F
        if tail & START:
            abandoned = self._sessions.pop(can_id, None)
            if tail & END:
                if tail & TOGGLE:
                    return Dropped(can_id, TransferFault.TOGGLE)
                return Transfer(can_id, Header.of(can_id), tid, bytes(data[:-1]), 1)
            if tail & TOGGLE:
                return Dropped(can_id, TransferFault.TOGGLE)
            self._sessions[can_id] = (tid, TOGGLE, bytearray(data[:-1]), 1)
            return None if abandoned is None else Dropped(can_id, TransferFault.NO_START)
        session = self._sessions.get(can_id)
        if session is None:
            return Dropped(can_id, TransferFault.NO_START)
        expected_tid, toggle, buf, count = session
        if tid != expected_tid:
            del self._sessions[can_id]
            return Dropped(can_id, TransferFault.TRANSFER_ID)
        if (tail & TOGGLE) != toggle:
            del self._sessions[can_id]
            return Dropped(can_id, TransferFault.TOGGLE)
        buf += data[:-1]
        if not tail & END:
            self._sessions[can_id] = (tid, toggle ^ TOGGLE, buf, count + 1)
            return None
        del self._sessions[can_id]
        header = Header.of(can_id)
        seed = self._seeds.get((header.data_type_id, header.is_service))
        if seed is None:
            return Dropped(can_id, TransferFault.UNKNOWN_TYPE)
        if len(buf) < 2 or transfer_crc(seed, buf[2:]) != buf[0] | buf[1] << 8:
            return Dropped(can_id, TransferFault.CRC_MISMATCH)
        return Transfer(can_id, header, tid, bytes(buf[2:]), count + 1)
