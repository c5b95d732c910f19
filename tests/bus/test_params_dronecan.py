"""Parameters on the bus, end to end on python-can's virtual bus: ``duav controller`` (its own command line, state
file included) runs as a DroneCAN node in lockstep, and a client made of the ``dronecan`` package's message classes,
transport and DSDL serialisation (none of this project's codec: only the flight computer's DBC frames come from
the project's encoder) reads a gain with GetSet, sets it (the commanded rudders change from the next step as the
pure core predicts), is refused an out-of-range value, SAVEs, and sees the saved value after a new start; ERASE
removes the state file."""

from __future__ import annotations

import itertools
import json
import logging
import os
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path

import can
import dronecan
import pytest
from dronecan import transport as dt

from firmware_py import config
from firmware_py.commands import controller as controller_command
from firmware_py.controller import ControllerCore
from firmware_py.params import STATE_FILE
from firmware_py.wire.codec import Accepted, Encoder
from firmware_py.wire.messages import CtrlCmd, FeedbackStatus, Law, ModeReq, Reference, YawFeedback
from firmware_py.wire.services import Client as ReplyTo
from firmware_py.wire.services import ServiceRequest
from tests.dronecan_client import service_request

P = dronecan.uavcan.protocol.param
NODE, CLIENT = 42, 100
VALID = FeedbackStatus.YAW_VALID | FeedbackStatus.YAW_RATE_VALID
ARRAY_COMMAND = "uavcan.equipment.actuator.ArrayCommand"
_channels = itertools.count()


def feedback(k: int) -> YawFeedback:
    return YawFeedback(0.003 * k, 1.0, VALID)


class DronecanClient:
    """Node 100 made of the dronecan package: requests by ``Transfer.to_frames``, everything received assembled by
    its ``TransferManager`` and decoded by its DSDL code; the flight computer's DBC frames beside it."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.rx = dt.TransferManager()
        self.dbc = Encoder()
        self.tid = 0
        self.inbox: list[dt.Transfer] = []

    def send_dbc(self, msg: object) -> None:
        self.bus.send(self.dbc.encode_can(msg))  # type: ignore[arg-type]

    def request(self, payload: object) -> None:
        for msg in service_request(payload, self.tid, CLIENT, NODE):
            self.bus.send(msg)
        self.tid = (self.tid + 1) % 32

    def wait(self, want: Callable[[dt.Transfer], bool], timeout_s: float = 10.0) -> dt.Transfer | None:
        end = time.monotonic() + timeout_s
        while True:
            for k, t in enumerate(self.inbox):
                if want(t):
                    return self.inbox.pop(k)
            if time.monotonic() > end:
                return None
            frame = self.bus.recv(0.05)
            if frame is None or not frame.is_extended_id:
                continue
            frames = self.rx.receive_frame(dt.Frame(frame.arbitration_id, bytes(frame.data)))
            if frames:
                t = dt.Transfer()
                t.from_frames(frames)
                self.inbox.append(t)

    def step(self, k: int) -> float:
        """Feedback ``k`` in, the rudder (deg: UNITLESS times the 35 deg limit) of the step it triggers out."""
        self.send_dbc(feedback(k))
        got = self.wait(lambda t: not t.service_not_message and t.payload._type.full_name == ARRAY_COMMAND)
        assert got is not None, f"no ArrayCommand after feedback {k}"
        assert got.source_node_id == NODE
        return got.payload.commands[0].command_value * 35.0

    def answer(self, service: str) -> object:
        got = self.wait(lambda t: t.service_not_message and t.payload._type.full_name == service)
        assert got is not None, f"no {service} response"
        assert not got.request_not_response and got.dest_node_id == CLIENT and got.source_node_id == NODE
        return got.payload

    def ask(self, payload: object, k: int) -> tuple[object, float]:
        """A request, then feedback ``k``: in lockstep the response goes out with the step after the request."""
        self.request(payload)
        rudder = self.step(k)
        return self.answer(payload._type.full_name), rudder  # type: ignore[attr-defined]

    def get_set(self, name: str, k: int, value: object | None = None) -> tuple[object, float]:
        return self.ask(P.GetSet.Request(name=name) if value is None else P.GetSet.Request(name=name, value=value), k)

    def up(self) -> None:
        """Feedback until the controller (starting in another thread) answers one: its bus is open; then forget
        what the warm-up brought."""
        for _ in range(400):
            self.send_dbc(feedback(0))
            if self.wait(lambda t: t.payload._type.full_name == ARRAY_COMMAND, 0.05) is not None:
                self.wait(lambda t: False, 0.2)
                self.inbox.clear()
                return
        raise AssertionError("the controller never answered")

    def close(self) -> None:
        self.bus.shutdown()


def run_controller(argv: list[str], script: Callable[[DronecanClient], None], channel: str) -> None:
    """``python -m firmware_py ARGV`` in this (the main) thread, ``script`` beside it on a client; SIGTERM stops
    the controller when the script is done (its stop handlers are the process's: put back afterwards)."""
    client = DronecanClient(channel)
    failure: list[BaseException] = []

    def drive() -> None:
        try:
            client.up()
            script(client)
        except BaseException as exc:
            failure.append(exc)
        finally:
            os.kill(os.getpid(), signal.SIGTERM)

    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    thread = threading.Thread(target=drive, daemon=True)
    try:
        thread.start()
        rc = controller_command.main(argv)
    finally:
        for s, handler in saved.items():
            signal.signal(s, handler)
        thread.join(10)
        client.close()
    if failure:
        raise failure[0]
    assert rc == 0


def argv(channel: str, state_dir: Path) -> list[str]:
    return [
        "--interface",
        "virtual",
        "--channel",
        channel,
        "--timing",
        "feedback",
        "--law",
        "tde-ismc",
        "--actuators",
        "dronecan",
        "--node-id",
        str(NODE),
        "--state-dir",
        str(state_dir),
        "--duration",
        "120",
    ]


def twin(change_after: int | None, steps: int) -> list[float]:
    """The rudders the pure core commands for the script's feedback, k_sigma set to 5 after step ``change_after``."""
    core = ControllerCore(config.build(law="tde-ismc", actuators="dronecan", timing="feedback"), start_s=0.0)
    core.on_frame(Accepted(CtrlCmd(ModeReq.TRACK, Law.TDE_ISMC, Reference.C)), 0.0)
    out = []
    for k in range(steps):
        now = (k + 1) * 0.001
        core.on_frame(Accepted(feedback(k)), now)
        out.append(core.tick(now).rudder_deg)
        if k == change_after:
            request = {"index": 0, "value": {"real_value": 5.0}, "name": b"k_sigma"}
            core.on_frame(Accepted(ServiceRequest("uavcan.protocol.param.GetSet", request, ReplyTo(1, 0, 0))), now)
    return out


def test_getset_changes_the_rudders_refuses_out_of_range_and_save_survives_a_restart(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    channel = f"test-params-{next(_channels)}"
    default_k_sigma = config.ControllerSettings().k_sigma
    seen: dict[str, object] = {}
    before, after = 150, 150

    def first_run(c: DronecanClient) -> None:
        c.send_dbc(CtrlCmd(ModeReq.TRACK, Law.TDE_ISMC, Reference.C))
        got, r0 = c.get_set("k_sigma", 0)  # tracking starts with this step
        seen["get"] = (bytes(got.name).decode(), got.value.real_value, got.default_value.real_value)
        seen["min_max"] = (got.min_value.real_value, got.max_value.real_value)
        rudders = [r0] + [c.step(k) for k in range(1, before)]
        got, r = c.get_set("k_sigma", before, P.Value(real_value=5.0))  # served between steps 149 and 150
        seen["set"] = got.value.real_value
        rudders += [r] + [c.step(k) for k in range(before + 1, before + after)]
        seen["rudders"] = rudders
        k = before + after
        seen["refused"] = c.get_set("k_sigma", k, P.Value(real_value=-1.0))[0].value.real_value
        got = c.get_set("no_such_parameter", k + 1, P.Value(real_value=1.0))[0]
        seen["unknown"] = (bytes(got.name), dronecan.get_active_union_field(got.value))
        save = P.ExecuteOpcode.Request(opcode=P.ExecuteOpcode.Request().OPCODE_SAVE)
        seen["save"] = c.ask(save, k + 2)[0].ok  # the file is written before that step, answered with it

    with caplog.at_level(logging.INFO, logger="duav.controller"):
        run_controller(argv(channel, tmp_path), first_run, channel)
    assert seen["get"] == ("k_sigma", pytest.approx(default_k_sigma, rel=1e-7), seen["get"][2])
    assert seen["get"][2] == pytest.approx(default_k_sigma, rel=1e-7)  # type: ignore[index]
    assert seen["min_max"] == (0.0, 1e6)
    assert seen["set"] == 5.0 and seen["refused"] == 5.0 and seen["save"] is True
    assert seen["unknown"] == (b"", "empty") or seen["unknown"][1] is None  # type: ignore[index]
    # the commanded rudders follow the pure core with the change after step 149, not the core without it
    rudders = seen["rudders"]
    changed, unchanged = twin(before - 1, before + after), twin(None, before + after)
    assert rudders == pytest.approx(changed, abs=0.02)  # float16 UNITLESS: a step of 35 * 2**-11 deg at most
    assert max(abs(a - b) for a, b in zip(rudders[before:], unchanged[before:], strict=True)) > 10.0
    assert rudders[:before] == pytest.approx(unchanged[:before], abs=0.02)
    log = caplog.text
    assert "parameter k_sigma = 5.0 (was 46.40958140559668): in effect from the next tick" in log
    assert "parameter k_sigma: set refused, keeps 5.0: [gains] k_sigma = -1.0: allowed range is" in log
    assert "GetSet: no parameter 'no_such_parameter'" in log
    assert "ExecuteOpcode SAVE (parameters saved: k_sigma = 5.0): done" in log
    state = json.loads((tmp_path / STATE_FILE).read_text())
    assert state["parameters"] == {"k_sigma": 5.0}

    # a new start: the state file is applied over the (empty) configuration; ERASE removes it
    caplog.clear()

    def second_run(c: DronecanClient) -> None:
        seen["restarted"] = c.get_set("k_sigma", 0)[0].value.real_value
        seen["erase"] = c.ask(P.ExecuteOpcode.Request(opcode=P.ExecuteOpcode.Request().OPCODE_ERASE), 1)[0].ok

    with caplog.at_level(logging.INFO, logger="duav.controller"):
        run_controller(argv(channel, tmp_path), second_run, channel)
    assert seen["restarted"] == 5.0 and seen["erase"] is True
    assert f"state file {tmp_path / STATE_FILE} applied: k_sigma = 5.0" in caplog.text
    assert not (tmp_path / STATE_FILE).exists()


def test_a_bad_state_file_stops_the_start_with_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / STATE_FILE).write_text('{"format": "duav parameters", "version": 1, "parameters": {"k_sigma": -2}}')
    rc = controller_command.main([*argv("unused", tmp_path), "--check-config", os.devnull])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err
    assert err.startswith(f"python -m firmware_py: error: state file {tmp_path / STATE_FILE}: [gains] k_sigma = -2")
