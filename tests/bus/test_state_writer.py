"""A SAVE's file work never runs inside a tick (issue 27: "nothing slow runs inside the task"): the node hands it to
its state file's writer thread and answers the client once the file is on the disk; in feedback timing (lockstep)
the tick waits for it, so that the reply's tick is reproducible."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import can
import dronecan
import pytest

from firmware_py import config, node
from firmware_py.node import ControllerNode
from firmware_py.params import STATE_FILE
from firmware_py.wire import transfer
from tests.dronecan_client import service_request

NODE_ID, CLIENT_ID = 42, 100
EXECUTE_OPCODE = dronecan.uavcan.protocol.param.ExecuteOpcode
SLOW_WRITE_S = 0.3


def save_request_frames() -> list[can.Message]:
    """ExecuteOpcode SAVE from the client to the controller, serialised by the dronecan package itself."""
    save = EXECUTE_OPCODE.Request(opcode=EXECUTE_OPCODE.Request().OPCODE_SAVE)
    return service_request(save, 7, CLIENT_ID, NODE_ID, transfer.PRIORITY_MEDIUM)


def is_reply(msg: can.Message) -> bool:
    """The controller's ExecuteOpcode response to the client (any priority)."""
    want = transfer.service_id(0, EXECUTE_OPCODE.default_dtid, False, CLIENT_ID, NODE_ID)
    return msg.is_extended_id and msg.arbitration_id & 0xFFFFFF == want


@pytest.mark.parametrize("timing", ["timer", "feedback"])
def test_a_slow_save_never_stalls_a_tick_and_is_answered_once_written(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, timing: str
) -> None:
    written: list[float] = []
    ticks: list[float] = []
    during: dict[str, object] = {}

    def slow_write(state_dir, action):  # type: ignore[no-untyped-def]
        during["thread"], during["ticks_before"] = threading.get_ident(), len(ticks)
        time.sleep(SLOW_WRITE_S)  # an fsync on a slow SD card
        during["ticks_after"] = len(ticks)
        written.append(time.monotonic())
        return original(state_dir, action)

    original = node.write_state
    monkeypatch.setattr(node, "write_state", slow_write)
    channel = f"state-writer-{timing}"
    settings = config.build(actuators="dronecan", node_id=NODE_ID, timing=timing)
    ctrl = ControllerNode(can.Bus(interface="virtual", channel=channel), settings, state_dir=tmp_path)
    client = can.Bus(interface="virtual", channel=channel)
    for msg in save_request_frames():
        client.send(msg)
    t, reply_at = 0.0, None
    t0 = time.monotonic()
    while reply_at is None and time.monotonic() - t0 < 5.0:
        t += settings.period_s
        ctrl.drain(t)
        ctrl.step(t)
        ticks.append(t)
        while (msg := client.recv(timeout=0.0)) is not None:
            if is_reply(msg):
                reply_at = time.monotonic()
        time.sleep(settings.period_s)
    ctrl.shutdown()
    client.shutdown()
    assert reply_at is not None, "no ExecuteOpcode response within 5 s"
    assert written and reply_at >= written[0], "answered before the file was written"
    assert (tmp_path / STATE_FILE).exists()
    assert during["thread"] != threading.get_ident()  # the file work is never on the task's thread
    if timing == "timer":  # and the task kept ticking while the file was written
        assert during["ticks_after"] > during["ticks_before"]  # type: ignore[operator]
    else:  # lockstep: the tick that took the request waited for the file
        assert during["ticks_after"] == during["ticks_before"]
