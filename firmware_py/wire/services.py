"""DroneCAN service transfers as the controller core sees them: a request in, a response out (pure data).

The DroneCAN link (``firmware_py.wire.profile``) turns a complete, verified request transfer addressed to this node
into a ``ServiceRequest`` (the request decoded by the codec generated from the DSDL, a ``dict`` of its fields) and
a ``ServiceResponse`` back into the frames of the response transfer; the core in between never sees a frame, and
this module imports neither the ``dronecan`` package nor the codec, so the core stays importable without them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

GET_SET = "uavcan.protocol.param.GetSet"
EXECUTE_OPCODE = "uavcan.protocol.param.ExecuteOpcode"


@dataclass(frozen=True)
class Client:
    """Where a response goes: the requesting node, the request's transfer id (the response repeats it) and
    priority."""

    node_id: int
    transfer_id: int
    priority: int


@dataclass(frozen=True)
class ServiceRequest:
    """A service request to this node: the DSDL full name of the service and the request's fields."""

    service: str
    request: dict[str, Any]
    client: Client


@dataclass(frozen=True)
class ServiceResponse:
    """The response to ``client``: the service's DSDL full name and the response's fields."""

    service: str
    response: dict[str, Any]
    client: Client
