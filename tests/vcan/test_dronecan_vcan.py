"""The DroneCAN profile on a real vcan0, checked by a node made of the ``dronecan`` package (issue 27's acceptance).

``duav hil --interface socketcan --lockstep --actuators dronecan --attitude dronecan --log run.log`` starts the
controller and the plant as separate OS processes on vcan0; this process is node 100 on the same link, built from
the ``dronecan`` package alone: its socket is a python-can socketcan bus (``dronecan.make_node`` on python-can ≥ 4.4
fails, /work/shared/design/dronecan-notes.md), its requests are ``dronecan.transport.Transfer.to_frames``, and
everything it hears is assembled by ``dronecan.transport.TransferManager`` and decoded by the package's DSDL code.
None of this project's DroneCAN codec is on the client's side.

During the lockstep run the client collects every ArrayCommand and NodeStatus, calls GetNodeInfo, reads k_sigma
with GetSet, sets it to 5, is refused -1 (the old value comes back) and SAVEs. Afterwards:

* the ArrayCommands it heard are, one for one, the rudders the run's record (``--log``) holds;
* the record, replayed frame by frame through the pure ``ControllerCore`` as the controller's feedback loop takes
  it (what the controller received, in order, the client's requests included), commands exactly the recorded
  rudders; without the client's requests it commands the same rudders up to the step where the set took effect
  and different ones after it (the change is what changed the controller);
* a second ``duav hil`` with the same ``[controller] state_dir`` starts with k_sigma = 5 (GetSet reads it, the
  controller logs the state file, and its rudders are the pure core's with k_sigma = 5 from the start).

Lockstep (the plant is the time master) makes the run deterministic at any guest speed; the client must only keep
up with the bus, so its receive thread stores raw frames and decodes them after the run.
"""

from __future__ import annotations

import dataclasses
import json
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import can
import dronecan
import pytest
from dronecan import transport as dt

from firmware_py.controller import ControllerCore
from firmware_py.endpoint import dronecan_link
from firmware_py.params import STATE_FILE
from firmware_py.wire import dbc
from firmware_py.wire.codec import Accepted, Decoder
from firmware_py.wire.messages import RudderCmd
from hil.orchestrate import HilRun, controller_settings
from testbed import forkserver
from tests.dronecan_client import service_request

pytestmark = pytest.mark.vcan
ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "out" / "vcan-tests"
CONTROLLER, CLIENT = 10, 100  # the controller's default node id; the client's
P = dronecan.uavcan.protocol.param
ARRAY_COMMAND = "uavcan.equipment.actuator.ArrayCommand"
NODE_STATUS = "uavcan.protocol.NodeStatus"
CONTROLLER_DBC = {dbc.frame_id("CTRL_STATUS"), dbc.frame_id("RUDDER_CMD")}  # what the controller sends on the DBC
REFERENCE, LAW = "c", "tde-ismc"
RUN_S, RESTART_S = 2.5, 0.5  # simulated seconds: NodeStatus at 1 Hz of the controller's (simulated) clock
# each frame costs several system calls of the guest (UML: ~45 lockstep steps/s at 1 kHz with ~10 frames a step):
# 100 Hz keeps the run short; the DroneCAN path is the same at any rate
RATE_HZ = 100.0
NEW_K_SIGMA = 5.0


class Client:
    """Node 100 of the ``dronecan`` package on a socketcan bus. A thread keeps every frame of the link (raw: the
    lockstep pair does not wait for this process); service responses to node 100 are assembled as they come."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="socketcan", channel=channel, receive_own_messages=False)
        for opt in (getattr(socket, "SO_RCVBUFFORCE", 33), socket.SO_RCVBUF):  # room for a burst (root: FORCE)
            try:
                self.bus.socket.setsockopt(socket.SOL_SOCKET, opt, 8 << 20)
                break
            except OSError:
                continue
        self.frames: list[tuple[int, bytes]] = []
        self.responses: list[dt.Transfer] = []
        self._rx = dt.TransferManager()
        self._cond = threading.Condition()
        self.tid = 0
        self.stopping = False
        self.thread = threading.Thread(target=self._receive, daemon=True)
        self.thread.start()

    def _receive(self) -> None:
        while not self.stopping:
            f = self.bus.recv(0.1)
            if f is None or not f.is_extended_id or f.is_error_frame:
                continue
            can_id, data = f.arbitration_id, bytes(f.data)
            self.frames.append((can_id, data))
            # a service frame (bit 7) addressed to node 100 (bits 14-8), a response (request bit 15 clear)
            if can_id & 0x80 and (can_id >> 8) & 0x7F == CLIENT and not can_id & 0x8000:
                got = self._rx.receive_frame(dt.Frame(can_id, data))
                if got:
                    t = dt.Transfer()
                    t.from_frames(got)
                    with self._cond:
                        self.responses.append(t)
                        self._cond.notify_all()

    def request(self, payload: object, timeout_s: float = 20.0) -> object:
        """A service request to the controller, by ``dronecan``'s ``Transfer.to_frames``; its response."""
        tid = self.tid
        self.tid = (tid + 1) % 32
        for msg in service_request(payload, tid, CLIENT, CONTROLLER):
            self.bus.send(msg)
        name = payload._type.full_name  # type: ignore[attr-defined]

        def mine(t: dt.Transfer) -> bool:
            return t.transfer_id == tid and t.payload._type.full_name == name and t.source_node_id == CONTROLLER

        with self._cond:
            assert self._cond.wait_for(lambda: any(map(mine, self.responses)), timeout_s), f"no {name} response"
            got = next(t for t in self.responses if mine(t))
        assert not got.request_not_response and got.dest_node_id == CLIENT
        return got.payload

    def wait_for(self, want: Callable[[int, bytes], bool], what: str, timeout_s: float = 120.0) -> None:
        end, seen = time.monotonic() + timeout_s, 0
        while time.monotonic() < end:
            frames = self.frames[seen:]
            if any(want(i, d) for i, d in frames):
                return
            seen += len(frames)
            time.sleep(0.005)
        raise AssertionError(f"{what}: not on the bus within {timeout_s:g} s")

    def transfers(self, source: int, type_name: str) -> list[dt.Transfer]:
        """Every transfer of ``type_name`` from ``source`` in what the thread kept, by ``dronecan``'s transport."""
        rx, out = dt.TransferManager(), []
        for can_id, data in self.frames:
            if can_id & 0x7F != source or can_id & 0x80:
                continue
            got = rx.receive_frame(dt.Frame(can_id, data))
            if got:
                t = dt.Transfer()
                t.from_frames(got)
                if t.payload._type.full_name == type_name:
                    out.append(t)
        return out

    def close(self) -> None:
        self.stopping = True
        self.thread.join(5)
        self.bus.shutdown()


def hil(run: HilRun) -> subprocess.Popen[str]:
    argv = [
        *(sys.executable, "-m", "duav", "hil", "--interface", "socketcan", "--channel", run.channel, "--lockstep"),
        *("--actuators", "dronecan", "--attitude", "dronecan", "--reference", run.reference, "--law", run.law),
        *("--rate-hz", str(run.rate_hz), "--duration", str(run.duration_s), "--config", str(run.config)),
        *("--log", str(run.log), "--json"),
    ]
    return forkserver.popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)


def finish(proc: subprocess.Popen[str]) -> tuple[dict, str]:
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-3000:]
    return json.loads(out), err


def is_tracking_command(can_id: int, data: bytes) -> bool:
    """A last frame of an ArrayCommand transfer (type 1010) from the controller with a non-zero first command."""
    return (can_id >> 8) & 0xFFFF == 1010 and can_id & 0x7F == CONTROLLER and len(data) > 2 and any(data[:-1])


def is_node_status_after_start(can_id: int, data: bytes) -> bool:
    """The controller's NodeStatus (type 341, one frame) with uptime_sec >= 1: it has run one (simulated) second."""
    return (can_id >> 8) & 0xFFFF == 341 and can_id & 0x7F == CONTROLLER and int.from_bytes(data[:4], "little") >= 1


def recorded(path: Path, settings) -> tuple[list[can.Message], list[tuple[float, ...]]]:
    """The record's frames, and its ArrayCommands as the project reads them (the plant's link: rudders in deg)."""
    frames = list(can.LogReader(str(path)))
    link = dronecan_link("plant", settings)
    rudders = []
    for f in frames:
        if f.is_extended_id and f.arbitration_id & 0x7F == CONTROLLER and not f.arbitration_id & 0x80:
            got = link.take(f.arbitration_id, f.data)
            if isinstance(got, Accepted) and isinstance(got.message, RudderCmd):
                rudders.append(got.message.rudder_deg)
    return frames, rudders


def from_controller(f: can.Message) -> bool:
    if f.is_extended_id:
        return f.arbitration_id & 0x7F == CONTROLLER  # a message's or a service transfer's source node
    return f.arbitration_id in CONTROLLER_DBC


def replay(frames: list[can.Message], settings, base=None, keep: Callable[[can.Message], bool] = lambda f: True):
    """The record through the pure core as ``ControllerNode.run_feedback`` takes the bus: every frame the controller
    received, in the record's order, stamped with the next step's time; a valid feedback is a step. A recorded
    ArrayCommand with no step of the replay before it is one of the controller's own ticks (the plant not up yet,
    ``stall_timeout_s``): ticked too. SAVE / ERASE are done (their outcome is only the response). The rudders of
    every step, in deg."""
    core = ControllerCore(settings, start_s=0.0, base=base)
    link = dronecan_link("controller", settings)
    dbc_decoder = Decoder()
    period, sim_s, out, commands_seen = settings.period_s, 0.0, [], 0

    def step() -> None:
        nonlocal sim_s
        sim_s += period
        for action, request in core.state_actions:
            core.on_state_done(action, request, None)
        core.state_actions = []
        report = core.tick(sim_s)
        (rudders,) = (m.rudder_deg for m in report.sent if isinstance(m, RudderCmd))
        assert len(set(rudders)) == 1  # all four alike
        out.append(rudders[0])

    for f in frames:
        if from_controller(f):
            if f.is_extended_id and (f.arbitration_id >> 8) & 0xFFFF == 1010 and f.data[-1] & 0x40:  # a last frame
                commands_seen += 1
                if commands_seen > len(out):
                    step()
            continue
        if not keep(f):
            continue
        got = link.take(f.arbitration_id, f.data) if f.is_extended_id else dbc_decoder.decode_can(f)
        if got is not None and core.on_frame(got, sim_s + period) is not None:
            step()
    return out


def from_client(f: can.Message) -> bool:
    return f.is_extended_id and f.arbitration_id & 0x7F == CLIENT


def test_a_dronecan_node_checks_the_commands_node_services_getset_and_save_on_vcan0(
    vcan_channel: str, tmp_path: Path
) -> None:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    cfg = tmp_path / "controller.toml"
    cfg.write_text(f'[controller]\nstate_dir = "{tmp_path}"\n')
    run = HilRun(
        interface="socketcan",
        channel=vcan_channel,
        reference=REFERENCE,
        law=LAW,
        lockstep=True,
        rate_hz=RATE_HZ,
        duration_s=RUN_S,
        config=cfg,
        log=ARTIFACTS / "dronecan_getset.log",
        actuators="dronecan",
        attitude="dronecan",
    )
    settings = controller_settings(run)
    t0 = time.monotonic()
    client = Client(vcan_channel)
    try:
        proc = hil(run)
        try:
            client.wait_for(is_tracking_command, "an ArrayCommand of the tracking controller")
            client.wait_for(is_node_status_after_start, "a NodeStatus with uptime 1 s")
            t_up = time.monotonic()
            info = client.request(dronecan.uavcan.protocol.GetNodeInfo.Request())
            got = client.request(P.GetSet.Request(name="k_sigma"))
            old = got.value.real_value
            read = (bytes(got.name).decode(), old, got.default_value.real_value, got.max_value.real_value)
            was_set = client.request(P.GetSet.Request(name="k_sigma", value=P.Value(real_value=NEW_K_SIGMA)))
            refused = client.request(P.GetSet.Request(name="k_sigma", value=P.Value(real_value=-1.0)))
            saved = client.request(P.ExecuteOpcode.Request(opcode=P.ExecuteOpcode.Request().OPCODE_SAVE))
            t_done = time.monotonic()
        finally:
            report, err = finish(proc)
        t_run = time.monotonic()
    finally:
        client.close()
    print(
        f"\nrun 1: controller tracking {t_up - t0:.1f} s after the start, the client's requests {t_done - t_up:.2f} s,"
        f" the run {t_run - t0:.1f} s; {len(client.frames)} extended frames heard"
    )

    # the node services, as the dronecan package decodes them
    assert bytes(info.name).decode() == "org.duav.yaw_controller"
    # health WARNING with an active fault (SATURATED, 8: the paper's law chatters at the limit), else OK
    assert info.status.mode == info.status.MODE_OPERATIONAL and info.status.vendor_specific_status_code & ~8 == 0
    healthy = info.status.HEALTH_WARNING if info.status.vendor_specific_status_code else info.status.HEALTH_OK
    assert info.status.health == healthy
    assert info.status.sub_mode == 3 and info.status.uptime_sec >= 1  # CTRL_STATUS.STATE TRACKING
    assert len(bytes(info.hardware_version.unique_id)) == 16 and any(info.hardware_version.unique_id)
    assert read[0] == "k_sigma" and read[1] == pytest.approx(settings.k_sigma, rel=1e-6)
    assert read[2] == pytest.approx(settings.k_sigma, rel=1e-6) and read[3] == 1e6
    assert was_set.value.real_value == NEW_K_SIGMA
    assert refused.value.real_value == NEW_K_SIGMA  # refused: the value in effect comes back
    assert saved.ok is True
    assert json.loads((tmp_path / STATE_FILE).read_text())["parameters"] == {"k_sigma": NEW_K_SIGMA}
    assert f"parameter k_sigma = {NEW_K_SIGMA} (was" in err and "parameter k_sigma: set refused, keeps 5.0" in err

    statuses = client.transfers(CONTROLLER, NODE_STATUS)
    assert len(statuses) == int(RUN_S) + 1, f"{len(statuses)} NodeStatus in {RUN_S:g} simulated s at 1 Hz"
    assert [t.payload.uptime_sec for t in statuses] == list(range(len(statuses)))
    assert statuses[-1].payload.mode == statuses[-1].payload.MODE_OPERATIONAL
    assert statuses[-1].payload.sub_mode == 3  # CTRL_STATUS.STATE: TRACKING

    # every ArrayCommand the controller sent, as the dronecan node heard it, is a rudder command of the record
    frames, rudders = recorded(run.log, settings)
    commands = client.transfers(CONTROLLER, ARRAY_COMMAND)
    heard = [
        tuple(c.command_value * settings.rudder_limit_deg for c in t.payload.commands)  # UNITLESS: ±1 = the limit
        for t in commands
    ]
    assert {c.command_type for t in commands for c in t.payload.commands} == {0}  # UNITLESS
    assert [c.actuator_id for c in commands[0].payload.commands] == [1, 2, 3, 4]
    assert [t.transfer_id for t in commands] == [k % 32 for k in range(len(commands))]
    assert len(heard) == len(rudders) > RUN_S * settings.rate_hz
    assert [v for r in heard for v in r] == pytest.approx([v for r in rudders for v in r], abs=1e-9)

    # the controller behaves as the pure core fed what it received: with the client's set from the step it took
    # effect, without it identically before and differently after
    with_set = replay(frames, settings)
    without = replay(frames, settings, keep=lambda f: not from_client(f))
    commanded = [r[0] for r in rudders[:-1]]  # the last one: the neutral command of the stop
    assert rudders[-1] == (0.0,) * 4
    assert commanded == pytest.approx(with_set[: len(commanded)], abs=0.02)  # float16 UNITLESS: <= 35*2**-11 deg
    change = next((k for k, (a, b) in enumerate(zip(with_set, without, strict=False)) if a != b), None)
    assert change is not None, "the set of k_sigma changed no rudder command"
    diff = max(abs(a - b) for a, b in zip(commanded[change:], without[change:], strict=False))
    print(
        f"run 1: k_sigma set at step {change} of {len(commanded)}; without the set the rudders differ by {diff:.2f} deg"
    )
    assert commanded[:change] == pytest.approx(without[:change], abs=0.02)
    assert diff > 1.0
    assert report["e2e_errors"] == {} and "TRACKING" in report["controller_states"]

    # a restart with the same state directory: the saved k_sigma is in effect from the start
    t1 = time.monotonic()
    run2 = dataclasses.replace(run, duration_s=RESTART_S, log=ARTIFACTS / "dronecan_restart.log")
    client = Client(vcan_channel)
    try:
        proc = hil(run2)
        try:
            client.wait_for(is_tracking_command, "an ArrayCommand of the restarted controller")
            after_restart = client.request(P.GetSet.Request(name="k_sigma")).value.real_value
        finally:
            _, err2 = finish(proc)
    finally:
        client.close()
    print(f"restart: {time.monotonic() - t1:.1f} s; whole test {time.monotonic() - t0:.1f} s")
    assert after_restart == NEW_K_SIGMA
    assert f"applied: k_sigma = {NEW_K_SIGMA}" in err2
    frames2, rudders2 = recorded(run2.log, settings)
    saved_settings = dataclasses.replace(settings, k_sigma=NEW_K_SIGMA)
    commanded2 = [r[0] for r in rudders2[:-1]]
    assert commanded2 == pytest.approx(replay(frames2, saved_settings, base=settings)[: len(commanded2)], abs=0.02)
    default = replay(frames2, settings)[: len(commanded2)]
    assert max(abs(a - b) for a, b in zip(commanded2, default, strict=True)) > 1.0
