"""What the tests' DroneCAN clients send, made by the ``dronecan`` package alone (never this project's codec)."""

from __future__ import annotations

import can
from dronecan import transport as dt


def service_request(
    payload: object, transfer_id: int, source: int, dest: int, priority: int | None = None
) -> list[can.Message]:
    """The frames of a service request from node ``source`` to node ``dest``, serialised by ``dronecan``'s own
    ``Transfer.to_frames`` (``priority``: its default when None), as python-can messages (29-bit ids)."""
    extra = {} if priority is None else {"transfer_priority": priority}
    frames = dt.Transfer(
        transfer_id=transfer_id,
        source_node_id=source,
        dest_node_id=dest,
        service_not_message=True,
        request_not_response=True,
        payload=payload,
        **extra,
    ).to_frames()
    return [can.Message(arbitration_id=f.message_id, data=bytes(f.bytes), is_extended_id=True) for f in frames]
