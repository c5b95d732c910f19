"""``duav hil``: plant and controller on one bus, the bus recorded, the run scored from the recording.

On ``socketcan`` the two nodes are separate OS processes started through the command a user types (``duav
controller`` and ``duav plant``, as ``python -m duav ...`` of this interpreter), and this process only records
the bus. On ``virtual`` (the embedded default where the kernel has no vcan) the nodes run as threads of this
process on a python-can virtual bus, recorded the same way. Afterwards the recording is decoded and scored
(``hil.busmetrics``): what actually crossed the bus.

The recording is always a candump ``.log`` first (python-can's ``CanutilsLogWriter``: plain text, any channel
name); ``--log FILE`` then gets it in the format of FILE's suffix, written by python-can's ``Logger`` (``.blf``,
``.asc``, ``.log``, ``.csv``, ``.trc``, ...). The frames carry the bus's name (``vcan0``, ``virtual``) as their
channel, which every writer takes (the BLF writer needs a small channel number: it finds none in ``virtual`` and
uses its default, 1). A writer that fails costs the file, never the run's report.
"""

from __future__ import annotations

import importlib
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import can

from firmware_py import config
from firmware_py.wire import dbc
from hil.busmetrics import BusReport, score_log
from hil.plant import PLANTS

#: A drop-in for ``subprocess.Popen`` that starts the nodes, as ``module:function`` (unset: ``subprocess.Popen``).
#: The test bed names its fork server here (``testbed.forkserver:popen``), so that the nodes of a ``duav hil`` in the
#: emulated guest are forks of a warm interpreter; the harness itself knows no test machinery.
LAUNCHER_ENV = "DUAV_LAUNCHER"


def launcher() -> Callable[..., subprocess.Popen]:  # type: ignore[type-arg]
    """What starts the node processes: ``$DUAV_LAUNCHER`` (``module:function``), else ``subprocess.Popen``."""
    spec = os.environ.get(LAUNCHER_ENV, "").strip()
    if not spec:
        return subprocess.Popen
    module, _, name = spec.partition(":")
    try:
        return getattr(importlib.import_module(module), name)  # type: ignore[no-any-return]
    except (ImportError, AttributeError) as exc:
        raise RuntimeError(f"{LAUNCHER_ENV}={spec!r} names no importable function: {exc}") from None


def realtime_feedback_timeout_ms(rate_hz: float) -> float:
    """The controller's default 20 ms feedback timeout, but never below 5 periods (slow rates, the VM)."""
    return max(20.0, 5000.0 / rate_hz)


@dataclass
class HilRun:
    interface: str = "virtual"
    channel: str = "vcan0"
    reference: str = "c"
    reference_source: str = "setpoint"
    law: str = "tde-ismc"
    plant: str = "paper"
    lockstep: bool = False
    duration_s: float | None = None
    rate_hz: float = 1000.0
    faults: list[str] = field(default_factory=list)
    log: Path | None = None
    startup_timeout_s: float = 120.0
    sysid: str | None = None  # the flight computer's excitation request (duav plant --sysid)
    config: Path | None = None  # the controller's configuration file (duav controller --config)
    actuators: str | None = None  # the wire profile of the servos' link (None: the configuration's, dbc)
    attitude: str | None = None  # the wire profile of the feedback's link (None: the configuration's, dbc)


def controller_settings(run: HilRun) -> config.ControllerSettings:
    """The controller of a HIL run: its configuration file if any, with the plant's servo limits (within the
    RUDDER_CMD range), the run's law, rate and timing over it.

    In lockstep (feedback timing) the default timeouts count simulated periods, so they stand; in real time the
    feedback timeout is at least five periods (slow rates, the emulated VM). A reference the controller generates is
    the flight's configured one: its plan is made before READY=1 (``plan_references``), as ``duav sim`` makes it.
    """
    servo = PLANTS[run.plant]
    return config.build(
        run.config,
        law=run.law,
        rate_hz=run.rate_hz,
        timing="feedback" if run.lockstep else "timer",
        feedback_timeout_ms=None if run.lockstep else realtime_feedback_timeout_ms(run.rate_hz),
        rudder_limit_deg=min(servo.rudder_limit_deg, dbc.signal_range("RUDDER_CMD", "RUDDER_1")[1]),
        rudder_rate_limit_deg_s=servo.rudder_rate_limit_deg_s,
        actuators=run.actuators,
        attitude=run.attitude,
        plan_references=run.reference if run.reference_source == "generated" else None,
    )


def controller_argv(run: HilRun) -> list[str]:
    """``duav controller`` for this run."""
    s = controller_settings(run)
    return [
        sys.executable,
        "-m",
        "duav",
        "controller",
        "--interface",
        run.interface,
        "--channel",
        run.channel,
        "--law",
        run.law,
        "--rate-hz",
        str(run.rate_hz),
        "--timing",
        s.timing,
        "--feedback-timeout-ms",
        str(s.feedback_timeout_ms),
        "--rudder-limit-deg",
        str(s.rudder_limit_deg),
        "--rudder-rate-limit-deg-s",
        "inf" if math.isinf(s.rudder_rate_limit_deg_s) else str(s.rudder_rate_limit_deg_s),
        "--plan-references",
        s.plan_references,
        "--actuators",
        s.actuators,
        "--attitude",
        s.attitude,
        *(["--config", str(run.config)] if run.config is not None else []),
    ]


def plant_argv(run: HilRun) -> list[str]:
    """``duav plant`` for this run."""
    argv = [
        sys.executable,
        "-m",
        "duav",
        "plant",
        "--interface",
        run.interface,
        "--channel",
        run.channel,
        "--reference",
        run.reference,
        "--reference-source",
        run.reference_source,
        "--law",
        run.law,
        "--plant",
        run.plant,
        "--rate-hz",
        str(run.rate_hz),
    ]
    if run.lockstep:
        argv.append("--lockstep")
    if run.duration_s is not None:
        argv += ["--duration", str(run.duration_s)]
    for f in run.faults:
        argv += ["--fault", f]
    if run.sysid is not None:
        argv += ["--sysid", run.sysid]
    s = controller_settings(run)
    argv += [
        "--actuators",
        s.actuators,
        "--attitude",
        s.attitude,
        "--rudder-limit-deg",
        str(s.rudder_limit_deg),
        *(["--config", str(run.config)] if run.config is not None else []),
    ]
    return argv


def _wait_for_frame(bus_reader: can.BufferedReader, frame_id: int, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        msg = bus_reader.get_message(timeout=0.2)
        if msg is not None and msg.arbitration_id == frame_id:
            return True
    return False


def _stop(proc: subprocess.Popen, name: str, timeout_s: float = 30.0) -> int:  # type: ignore[type-arg]
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        print(f"{name} did not stop within {timeout_s:g} s after SIGTERM; killed", file=sys.stderr)
        return proc.wait()


class _Recorder(can.Listener):
    """Writes every frame to a candump log, with the bus's name as its channel."""

    def __init__(self, path: Path, channel: str) -> None:
        self.writer = can.CanutilsLogWriter(str(path))
        self.channel = channel

    def on_message_received(self, msg: can.Message) -> None:
        msg.channel = self.channel
        self.writer.on_message_received(msg)

    def stop(self) -> None:
        self.writer.stop()


def run_socketcan(run: HilRun, log_path: Path) -> None:
    bus = can.Bus(interface="socketcan", channel=run.channel, receive_own_messages=False)
    reader = can.BufferedReader()
    logger = _Recorder(log_path, run.channel)
    notifier = can.Notifier(bus, [logger, reader])
    popen = launcher()
    controller = popen(controller_argv(run))
    plant = None
    try:
        if run.lockstep:  # the plant arms the controller itself once both are up: start both at once
            plant = popen(plant_argv(run))
        elif not _wait_for_frame(reader, dbc.frame_id("CTRL_STATUS"), run.startup_timeout_s):
            raise RuntimeError(f"the controller sent no CTRL_STATUS within {run.startup_timeout_s:g} s")
        else:
            print("controller up; starting the plant", file=sys.stderr)
            plant = popen(plant_argv(run))
        horizon = run.duration_s or 30.0
        code = plant.wait(timeout=run.startup_timeout_s + 200 * horizon)
        if code != 0:
            raise RuntimeError(f"the plant node exited with code {code}")
    finally:
        if plant is not None and plant.poll() is None:
            _stop(plant, "plant")
        code = _stop(controller, "controller")
        time.sleep(0.2)  # let the final frames reach the logger
        notifier.stop()
        logger.stop()
        bus.shutdown()
    if code != 0:
        raise RuntimeError(f"the controller exited with code {code}")


def run_virtual(run: HilRun, log_path: Path) -> None:
    from firmware_py.node import ControllerNode
    from firmware_py.wire.messages import law_by_name
    from hil import faults as faults_mod
    from hil.plant_core import PlantCore, sysid_request
    from hil.plant_node import PlantNode

    channel = f"duav-{os.getpid()}-{time.monotonic_ns()}"
    rec = can.Bus(interface="virtual", channel=channel)
    logger = _Recorder(log_path, "virtual")
    notifier = can.Notifier(rec, [logger])
    ctrl = ControllerNode(can.Bus(interface="virtual", channel=channel), controller_settings(run))
    ctrl_thread = threading.Thread(target=ctrl.run, args=(ctrl.settings.timing,), name="controller", daemon=True)
    ctrl_thread.start()
    sysid, sysid_start_s = sysid_request(run.sysid) if run.sysid is not None else (None, 0.0)
    core = PlantCore(
        PLANTS[run.plant],
        run.reference,
        law_by_name(run.law),
        dt_s=1.0 / run.rate_hz,
        lockstep=run.lockstep,
        duration_s=run.duration_s,
        faults=faults_mod.parse(run.faults),
        setpoint_every=1 if run.lockstep else 2,
        sysid=sysid,
        sysid_start_s=sysid_start_s,
        reference_source=run.reference_source,
    )
    from firmware_py.endpoint import dronecan_link

    plant = PlantNode(can.Bus(interface="virtual", channel=channel), core, link=dronecan_link("plant", ctrl.settings))
    try:
        if not run.lockstep:
            time.sleep(0.05)  # the controller thread is up at once; let it send its first status
        plant.run()
    finally:
        ctrl.stopping = True
        ctrl_thread.join(timeout=10)
        time.sleep(0.05)
        notifier.stop()
        logger.stop()
        rec.shutdown()


def write_log(recording: Path, dest: Path) -> None:
    """The candump ``recording`` as ``dest``, in the format python-can's ``Logger`` picks by its suffix."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    if dest.suffix.lower() == ".log":
        shutil.copyfile(recording, dest)
        return
    with can.LogReader(str(recording)) as reader, can.Logger(str(dest)) as writer:
        for frame in reader:
            writer.on_message_received(frame)


@dataclass
class HilResult:
    report: BusReport
    log: Path  # the recording: ``--log FILE`` if it was written, else the candump log of the run (kept in /tmp)
    log_error: str | None = None  # why ``--log FILE`` could not be written (the report is kept)


def run_hil(run: HilRun) -> HilResult:
    recording = Path(tempfile.mkdtemp(prefix="duav-hil-")) / "run.log"
    (run_socketcan if run.interface == "socketcan" else run_virtual)(run, recording)
    result = HilResult(score_log(recording, run.rate_hz, controller_settings(run).rudder_limit_deg), recording)
    if run.log is not None:
        try:
            write_log(recording, run.log)
            result.log = run.log
            shutil.rmtree(recording.parent)  # written where asked: the temporary copy would only pile up
        except Exception as exc:  # any writer failure: the report stands, the error is named
            result.log_error = (
                f"cannot write {run.log}: {type(exc).__name__}: {exc} (the run's candump log is {recording})"
            )
    return result


def default_interface(channel: str) -> str:
    """socketcan where ``channel`` is a CAN link that is up (python-can's own detection, ``ip -json link``), else
    the embedded virtual bus. Nothing is created here: making vcan0 needs root and is the user's (or the README
    demo's) step."""
    import can

    up = {c["channel"] for c in can.detect_available_configs(interfaces=["socketcan"])}
    return "socketcan" if channel in up else "virtual"
