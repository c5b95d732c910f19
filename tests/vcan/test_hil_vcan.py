"""HIL on a real vcan0: controller and plant as separate OS processes, every frame on SocketCAN.

Run through ``python -m testbed.vcan_runner -- python -m pytest -m vcan tests/vcan/test_hil_vcan.py`` (natively
where the kernel has vcan, else inside one guest kernel boot: User-mode Linux, or qemu TCG). A guest's system calls
(UML) or all of its code (TCG) are slower than the host's, so real-time runs there use the rate that guest sustains
cleanly (``REALTIME_RATE_HZ``, measured; docs/ci-guests.md) instead of 1 kHz.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
import pytest

from firmware_py.control.references import evaluate, get_reference
from firmware_py.wire import dbc
from firmware_py.wire.codec import Accepted, Decoder
from firmware_py.wire.messages import CtrlFault, CtrlState, CtrlStatus, RudderCmd, YawFeedback
from hil.busmetrics import score_log
from hil.orchestrate import realtime_feedback_timeout_ms
from testbed import forkserver
from testbed.vcan_runner import REALTIME_RATE_HZ

pytestmark = pytest.mark.vcan
ROOT = Path(__file__).resolve().parents[2]
WHERE = os.environ.get("DUAV_VCAN_WHERE", "native")  # native, uml or qemu: set by the vcan runner
IN_VM = WHERE != "native"
RATE_HZ = REALTIME_RATE_HZ[WHERE]
LOCKSTEP_S = 1.0
ARTIFACTS = ROOT / "out" / "vcan-tests"  # shared with the host (tmp_path lives in the guest's tmpfs)
FEEDBACK_ID, STATUS_ID = dbc.frame_id("YAW_FEEDBACK"), dbc.frame_id("CTRL_STATUS")


def duav(*args: str) -> list[str]:
    return [sys.executable, "-m", "duav", *args]


def hil_json(*args: str, timeout: float = 900, channel: str = "vcan0") -> dict:
    """Run ``duav hil`` on ``channel``; its JSON report plus the nodes' logs (``stderr``)."""
    out = forkserver.run(
        duav("hil", "--interface", "socketcan", "--channel", channel, "--json", *args),
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    doc = json.loads(out.stdout)
    if isinstance(doc, list):  # several laws: one object each
        return [{**d, "stderr": out.stderr} for d in doc]  # type: ignore[return-value]
    return {**doc, "stderr": out.stderr}


def sim_metrics(
    reference: str,
    law: str,
    duration_s: float,
    wire: bool,
    dt_s: float = 0.001,
    plant: str = "paper",
    reference_source: str = "setpoint",
) -> dict:
    """``duav sim --json`` of one run, as a user would type it (through the fork server: this process never pays
    for scipy in the emulated guest); the figures of the measured yaw, what crosses the bus."""
    argv = duav(
        "sim",
        "--json",
        "--reference",
        reference,
        "--law",
        law,
        "--duration",
        str(duration_s),
        "--plant",
        plant,
        "--rate-hz",
        str(1 / dt_s),
        "--reference-source",
        reference_source,
        *(["--wire"] if wire else []),
    )
    out = forkserver.run(argv, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    (row,) = json.loads(out.stdout)["results"]
    return {
        "rmse_measured": row["rmse_measured"],
        "itae_measured": row["itae_measured"],
        "control_tv": row["control_tv"],
        "samples": round(row["horizon_s"] * (1 / dt_s)),
    }


@pytest.fixture(scope="module")
def artifacts() -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS


@contextlib.contextmanager
def watching(channel: str, path: Path) -> Iterator[Path]:
    """``candump -L <channel> > path`` running around the block, as a person watching would run it."""
    with path.open("w") as fh:
        proc = subprocess.Popen(["candump", "-L", channel], stdout=fh)
        time.sleep(0.3)
        try:
            yield path
        finally:
            time.sleep(0.3)
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=10)


@pytest.fixture
def candump(vcan_channel: str, artifacts: Path, request: pytest.FixtureRequest) -> Iterator[Path]:
    """``candump -L vcan0`` running beside the test."""
    with watching(vcan_channel, artifacts / f"{request.node.name.replace('[', '_').replace(']', '')}.candump.log") as p:
        yield p


@dataclass(frozen=True)
class Lockstep:
    """One ``duav hil --lockstep`` run of this module, and its ``duav sim --wire`` twin."""

    reference: str
    law: str
    plant: str = "paper"
    duration_s: float = LOCKSTEP_S
    watched: bool = False  # a person watches it with ``candump -L``
    reference_source: str = "setpoint"


PAPER_RUNS = [
    Lockstep("c", "tde-ismc", watched=True),
    Lockstep("c", "smc"),
    Lockstep("d", "tde-ismc"),
    Lockstep("d", "smc"),
    Lockstep("c", "tde-ismc-smooth"),
    Lockstep("c", "smc-smooth"),
]
# long enough for the paper law's chattering to show (TV ratio 0.43 at 1.5 s, 0.65 at 1.25 s)
REALISTIC_RUNS = {law: Lockstep("c", law, plant="realistic", duration_s=1.5) for law in ("tde-ismc", "tde-ismc-smooth")}
# the preview law plans on a reference the controller generates (CTRL_CMD REFERENCE C), once per process
PREVIEW_RUN = Lockstep("c", "tde-preview", plant="realistic", duration_s=1.5, reference_source="generated")
# the flight case (issue 26): tde-preview on streamed setpoints recognises the sine of (d) and tracks its feasible share
FLIGHT_RUN = Lockstep("d", "tde-preview", plant="realistic", duration_s=1.5)


@dataclass
class LockstepResult:
    got: dict  # duav hil's report
    want: dict  # duav sim --wire's figures
    channel: str
    candump: Path | None


def _run_lockstep(run: Lockstep, channels: queue.Queue[str], artifacts: Path) -> LockstepResult:
    channel = channels.get()  # a link of its own: lockstep pairs on one link would hear each other
    t0 = time.monotonic()
    dump = artifacts / f"lockstep_{run.reference}-{run.law}-{run.plant}.candump.log" if run.watched else None
    try:
        with watching(channel, dump) if dump else contextlib.nullcontext():
            got = hil_json(
                "--lockstep",
                "--plant",
                run.plant,
                "--reference",
                run.reference,
                "--law",
                run.law,
                "--duration",
                str(run.duration_s),
                "--reference-source",
                run.reference_source,
                channel=channel,
            )
    finally:
        channels.put(channel)
    want = sim_metrics(
        run.reference, run.law, run.duration_s, wire=True, plant=run.plant, reference_source=run.reference_source
    )
    print(f"\nlockstep {run.reference}/{run.law}/{run.plant} on {channel}: {time.monotonic() - t0:.1f} s", flush=True)
    return LockstepResult(got, want, channel, dump)


@pytest.fixture(scope="module")
def lockstep_runs(vcan_channels: list[str], artifacts: Path) -> dict[Lockstep, LockstepResult]:
    """Every lockstep run of this module, as many at once as there are vcan links, each pair alone on its link.

    Lockstep carries the exactness and needs no clock, so running two pairs at once changes no figure; the tests
    that need the guest's clock (real time, the plant killed, the link down) run afterwards, alone.
    """
    channels: queue.Queue[str] = queue.Queue()
    for ch in vcan_channels:
        channels.put(ch)
    # the longest first (the preview law plans in its process, the realistic runs are 1.5 s): the last run to start
    # is then a short one, and neither link idles long at the end
    runs = [PREVIEW_RUN, FLIGHT_RUN, *REALISTIC_RUNS.values(), *PAPER_RUNS]
    with ThreadPoolExecutor(max_workers=len(vcan_channels)) as pool:
        futures = {run: pool.submit(_run_lockstep, run, channels, artifacts) for run in runs}
        return {run: f.result() for run, f in futures.items()}


def test_lockstep_of_the_preview_law_on_a_generated_reference_equals_sim(
    lockstep_runs: dict[Lockstep, LockstepResult],
) -> None:
    """tde-preview on vcan0, the controller generating (c) and planning once in its process, equals duav sim --wire
    --reference-source generated, as the other laws equal theirs."""
    res = lockstep_runs[PREVIEW_RUN]
    got, want = res.got, res.want
    print(
        f"\npreview c/tde-preview on {res.channel}: HIL rmse {got['rmse_measured']:.9f} tv {got['control_tv']:.3f}; "
        f"sim --wire rmse {want['rmse_measured']:.9f} tv {want['control_tv']:.3f}"
    )
    assert got["samples"] == want["samples"]
    for key in ("rmse_measured", "itae_measured", "control_tv"):
        assert got[key] == pytest.approx(want[key], rel=1e-6), key
    assert got["e2e_errors"] == {} and "TRACKING" in got["controller_states"]


def test_lockstep_of_the_preview_law_on_streamed_setpoints_equals_sim(
    lockstep_runs: dict[Lockstep, LockstepResult],
) -> None:
    """tde-preview on vcan0 with the reference streamed as YAW_SETPOINT (the flight case: it recognises the sine of
    (d) from the angle, rate and acceleration on the wire) equals duav sim --wire, as the other laws do."""
    res = lockstep_runs[FLIGHT_RUN]
    got, want = res.got, res.want
    print(
        f"\nflight d/tde-preview on {res.channel}: HIL rmse {got['rmse_measured']:.9f} tv {got['control_tv']:.3f}; "
        f"sim --wire rmse {want['rmse_measured']:.9f} tv {want['control_tv']:.3f}"
    )
    assert got["samples"] == want["samples"]
    for key in ("rmse_measured", "itae_measured", "control_tv"):
        assert got[key] == pytest.approx(want[key], rel=1e-6), key
    assert got["e2e_errors"] == {} and "TRACKING" in got["controller_states"]


@pytest.mark.parametrize("run", PAPER_RUNS, ids=[f"{r.reference}-{r.law}" for r in PAPER_RUNS])
def test_lockstep_equals_sim(run: Lockstep, lockstep_runs: dict[Lockstep, LockstepResult]) -> None:
    res = lockstep_runs[run]
    got, want = res.got, res.want
    print(
        f"\n{run.reference}/{run.law} on {res.channel}: HIL rmse {got['rmse_measured']:.9f} "
        f"itae {got['itae_measured']:.9f}; "
        f"sim --wire rmse {want['rmse_measured']:.9f} itae {want['itae_measured']:.9f}"
    )
    assert got["samples"] == want["samples"]
    assert got["rmse_measured"] == pytest.approx(want["rmse_measured"], rel=1e-6)
    assert got["itae_measured"] == pytest.approx(want["itae_measured"], rel=1e-6)
    assert got["control_tv"] == pytest.approx(want["control_tv"], rel=1e-6)
    assert got["e2e_errors"] == {}
    assert "TRACKING" in got["controller_states"]
    # the person watching with candump saw the same run: cantools decodes it and duav metrics scores it the same
    if res.candump is not None:
        dec = forkserver.run(
            [sys.executable, "-m", "cantools", "decode", str(ROOT / "dbc" / "duav.dbc")],
            stdin=res.candump.open(),
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert dec.returncode == 0, dec.stderr[-2000:]
        assert "RUDDER_CMD(" in dec.stdout and "YAW_FEEDBACK(" in dec.stdout and "CTRL_STATUS(" in dec.stdout
        rep = score_log(res.candump).as_dict()
        for key in ("samples", "rmse_measured", "itae_measured", "control_tv", "lockstep"):
            assert rep[key] == got[key], key


def _controller_plant(rate_hz: float, reference: str, duration_s: float, log: Path, extra: tuple[str, ...] = ()):
    ctrl = forkserver.popen(
        duav(
            "controller",
            "--interface",
            "socketcan",
            "--channel",
            "vcan0",
            "--rate-hz",
            str(rate_hz),
            "--rudder-limit-deg",
            "40.95",
            "--rudder-rate-limit-deg-s",
            "inf",
            *extra,
        ),
        stderr=log.open("w"),
        cwd=ROOT,
    )
    return ctrl, duav(
        "plant",
        "--interface",
        "socketcan",
        "--channel",
        "vcan0",
        "--rate-hz",
        str(rate_hz),
        "--reference",
        reference,
        "--duration",
        str(duration_s),
    )


def _wait_for_frame(frame_id: int, what: str, timeout_s: float = 300) -> None:
    """Block until a frame with ``frame_id`` crosses vcan0 (a node is up: imports take tens of s in the VM)."""
    with can.Bus(interface="socketcan", channel="vcan0") as bus:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            m = bus.recv(timeout=0.5)
            if m is not None and m.arbitration_id == frame_id:
                return
    raise AssertionError(f"{what} sent no frame 0x{frame_id:03X} within {timeout_s:g} s")


def _decoded(path: Path) -> list[tuple[float, object]]:
    dec = Decoder()
    out = []
    for fr in can.LogReader(str(path)):
        res = dec.decode_can(fr)
        if isinstance(res, Accepted):
            out.append((fr.timestamp, res.message))
    return out


def test_realtime_run_tracks_within_bound(vcan_channel: str) -> None:
    duration = 6.0
    got = hil_json("--law", "tde-ismc", "--reference", "c", "--rate-hz", str(RATE_HZ), "--duration", str(duration))
    bound = sim_metrics("c", "tde-ismc", duration, wire=True, dt_s=1 / RATE_HZ)
    print(
        f"\nreal time at {RATE_HZ:g} Hz ({WHERE}): RMSE {got['rmse_measured']:.4f} deg "
        f"(lockstep sim at that rate {bound['rmse_measured']:.4f}), "
        f"controller overruns {got['controller_overruns']}, "
        f"latency {got['latency_us']}, rates {got['rates_hz']}"
    )
    # documented bound (README): the exactness is lockstep's; real time must *track*, i.e. at most half the
    # error of not moving at all (the reference's RMS over the run, 6.6 deg: bound 3.3 deg). Measured in the VM:
    # 1.28-1.87 deg on a quiet host, 2.96 deg with the host's second core busy (the guest then loses ticks);
    # the lockstep simulation at the same rate scores 0.72 deg.
    psi_d = evaluate(get_reference("c"), np.arange(0.0, duration, 1 / RATE_HZ))[0]
    assert got["samples"] > 0.8 * duration * RATE_HZ
    assert got["rmse_measured"] <= 0.5 * float(np.sqrt(np.mean(psi_d**2)))


def test_killing_the_plant_failsafe_then_recovery(vcan_channel: str, candump: Path) -> None:
    timeout_ms = realtime_feedback_timeout_ms(RATE_HZ)
    ctrl_log = candump.with_suffix(".controller.txt")
    ctrl, plant_argv = _controller_plant(RATE_HZ, "c", 60.0, ctrl_log, ("--feedback-timeout-ms", str(timeout_ms)))
    try:
        _wait_for_frame(STATUS_ID, "the controller")
        plant = forkserver.popen(plant_argv, cwd=ROOT, stderr=subprocess.DEVNULL)
        _wait_for_frame(FEEDBACK_ID, "the plant")
        time.sleep(3.0)
        plant.kill()  # SIGKILL: no goodbye frames
        plant.wait()
        time.sleep(1.5)
        plant2 = forkserver.popen(plant_argv, cwd=ROOT, stderr=subprocess.DEVNULL)
        _wait_for_frame(FEEDBACK_ID, "the restarted plant")
        time.sleep(3.0)
        plant2.send_signal(signal.SIGTERM)
        assert plant2.wait(timeout=60) == 0
    finally:
        ctrl.send_signal(signal.SIGTERM)
        ctrl.wait(timeout=60)
    err = ctrl_log.read_text()
    assert ctrl.returncode == 0, err[-2000:]
    assert "TRACKING -> FAILSAFE" in err and "FAILSAFE -> TRACKING" in err
    time.sleep(0.5)
    frames = _decoded(candump)
    fb_times = [t for t, m in frames if isinstance(m, YawFeedback)]
    gaps = [(a, b) for a, b in itertools.pairwise(fb_times) if b - a > 1.0]
    assert len(gaps) == 1, "exactly one feedback outage (the kill)"
    last_fb, resumed = gaps[0]
    after = [(t, m) for t, m in frames if last_fb < t < resumed]
    neutral = next(t for t, m in after if isinstance(m, RudderCmd) and m.rudder_deg == (0.0,) * 4)
    period = 1 / RATE_HZ
    print(
        f"\nneutral RUDDER_CMD {1000 * (neutral - last_fb):.1f} ms after the last feedback "
        f"(timeout {timeout_ms:g} ms + one period {1000 * period:g} ms)"
    )
    slack = 0.05 if IN_VM else 0.005  # scheduling slack of the host (documented in the README)
    assert neutral - last_fb <= timeout_ms / 1000 + period + slack
    fs = [m for t, m in after if isinstance(m, CtrlStatus)]
    assert any(m.state == CtrlState.FAILSAFE for m in fs)
    states_after = [m.state for t, m in frames if t > resumed and isinstance(m, CtrlStatus)]
    assert CtrlState.TRACKING in states_after, "recovered and tracking again"
    moving = [m for t, m in frames if t > resumed and isinstance(m, RudderCmd) and m.rudder_deg != (0.0,) * 4]
    assert moving, "the recovered controller commands the rudders again"


INJECTOR = """
import random, signal, sys, time
import can
random.seed(7)
signal.signal(signal.SIGINT, lambda *_: sys.exit(0))
bus = can.Bus(interface="socketcan", channel="vcan0")
end = time.monotonic() + float(sys.argv[1])
feedback_id = int(sys.argv[2])
n_crc = n_stale = 0
while time.monotonic() < end:
    m = bus.recv(timeout=0.5)
    if m is None or m.arbitration_id != feedback_id or random.random() > 0.03:
        continue
    if random.random() < 0.5:
        bad = bytearray(m.data); bad[0] ^= 0x5A
        bus.send(can.Message(arbitration_id=feedback_id, data=bytes(bad), is_extended_id=False)); n_crc += 1
    else:
        bus.send(can.Message(arbitration_id=feedback_id, data=bytes(m.data), is_extended_id=False)); n_stale += 1
print(n_crc, n_stale)
"""


def test_garbage_on_the_bus_is_rejected_and_tracking_continues(vcan_channel: str, artifacts: Path) -> None:
    cangen = subprocess.Popen(["cangen", vcan_channel, "-g", "20", "-I", "r", "-L", "r", "-D", "r"])
    inj = forkserver.popen([sys.executable, "-c", INJECTOR, "600", str(FEEDBACK_ID)], stdout=subprocess.PIPE, text=True)
    try:
        log = artifacts / "garbage.log"
        got = hil_json(
            "--law", "tde-ismc", "--lockstep", "--reference", "c", "--duration", str(LOCKSTEP_S), "--log", str(log)
        )
    finally:
        cangen.send_signal(signal.SIGINT)
        cangen.wait(timeout=10)
        inj.send_signal(signal.SIGINT)
        inj.wait(timeout=10)
    want = sim_metrics("c", "tde-ismc", LOCKSTEP_S, wire=True)
    rejected = got["e2e_errors"]
    print(
        f"\ngarbage: rejections seen in the recording {rejected}; CTRL_STATUS REJECTED_FRAMES "
        f"{got['controller_rejected_frames']}"
    )
    assert rejected.get("UNKNOWN_ID", 0) > 0
    # a replayed feedback frame is STALE_COUNTER if it arrives before the next genuine one, else COUNTER_JUMP
    replays = rejected.get("STALE_COUNTER", 0) + rejected.get("COUNTER_JUMP", 0)
    assert rejected.get("CRC_MISMATCH", 0) > 0 and replays > 0
    assert got["controller_rejected_frames"] > 0
    summary = next(line for line in got["stderr"].splitlines() if "duav.controller INFO summary" in line)
    for reason in ("UNKNOWN_ID", "CRC_MISMATCH"):
        assert reason in summary, summary  # counted by reason in the controller too
    assert "STALE_COUNTER" in summary or "COUNTER_JUMP" in summary, summary
    assert got["rmse_measured"] == pytest.approx(want["rmse_measured"], rel=1e-6), (
        "garbage must not change what the law computes"
    )


def test_lockstep_by_hand_equals_the_simulator(vcan_channel: str, candump: Path) -> None:
    """Issue 10 item 8: the README's two commands, a controller in feedback timing with its default timeouts and
    the plant's servo limits beside ``duav plant --lockstep``, track as the simulator does, without flapping."""
    ctrl_log = candump.with_suffix(".controller.txt")
    ctrl = forkserver.popen(
        duav(
            "controller",
            "--interface",
            "socketcan",
            "--channel",
            "vcan0",
            "--timing",
            "feedback",
            "--rudder-limit-deg",
            "40.95",
            "--rudder-rate-limit-deg-s",
            "inf",
        ),
        stderr=ctrl_log.open("w"),
        cwd=ROOT,
    )
    try:
        plant = forkserver.run(
            duav(
                "plant",
                "--interface",
                "socketcan",
                "--channel",
                "vcan0",
                "--lockstep",
                "--reference",
                "c",
                "--duration",
                str(LOCKSTEP_S),
            ),
            capture_output=True,
            text=True,
            cwd=ROOT,
            timeout=900,
        )
        assert plant.returncode == 0, plant.stderr[-2000:]
    finally:
        ctrl.send_signal(signal.SIGTERM)
        ctrl.wait(timeout=60)
    time.sleep(0.5)
    got = score_log(candump).as_dict()
    want = sim_metrics("c", "tde-ismc", LOCKSTEP_S, wire=True)
    log = ctrl_log.read_text()
    print(
        f"\nby hand: bus rmse {got['rmse_measured']:.9f}, sim --wire {want['rmse_measured']:.9f}; controller states "
        f"{got['controller_states']}"
    )
    assert ctrl.returncode == 0, log[-2000:]
    assert got["samples"] == want["samples"]
    assert got["rmse_measured"] == pytest.approx(want["rmse_measured"], rel=1e-6)
    assert "TRACKING -> FAILSAFE" not in log, "the controller flapped"


def test_smooth_law_halves_the_control_tv_in_lockstep_on_the_realistic_plant(
    lockstep_runs: dict[Lockstep, LockstepResult],
) -> None:
    """Issue 11: in duav hil --lockstep --plant realistic the smooth law's control TV is at most half the paper
    law's, and both equal the simulator."""
    for law, run in REALISTIC_RUNS.items():
        got, want = lockstep_runs[run].got, lockstep_runs[run].want
        assert got["rmse_measured"] == pytest.approx(want["rmse_measured"], rel=1e-6), law
        assert got["control_tv"] == pytest.approx(want["control_tv"], rel=1e-6), law
    paper, smooth = (lockstep_runs[REALISTIC_RUNS[law]].got["control_tv"] for law in ("tde-ismc", "tde-ismc-smooth"))
    print(
        f"\nrealistic lockstep, {REALISTIC_RUNS['tde-ismc'].duration_s:g} s of (c): control TV paper "
        f"{paper:.1f} deg, smooth {smooth:.1f} deg"
    )
    assert smooth <= 0.5 * paper


class _Recorder(threading.Thread):
    """Every frame on vcan0 with its arrival time, through a link that goes down and up (candump exits on ENETDOWN,
    python-can's recv raises: this loop keeps going)."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.frames: list[tuple[float, can.Message]] = []
        self.stop = threading.Event()

    def run(self) -> None:
        with can.Bus(interface="socketcan", channel="vcan0") as bus:
            while not self.stop.is_set():
                try:
                    m = bus.recv(timeout=0.2)
                except (can.CanError, OSError):
                    time.sleep(0.05)
                    continue
                if m is not None:
                    self.frames.append((time.monotonic(), m))


def test_link_down_and_up_under_a_running_controller(vcan_channel: str, artifacts: Path) -> None:
    """Issue 13: ip link set vcan0 down, then up: the controller keeps its rate, reports BUS_ERROR (log and
    CTRL_STATUS), sends nothing it cannot, and tracks again; the plant's servo watchdog holds neutral meanwhile."""
    timeout_ms = realtime_feedback_timeout_ms(RATE_HZ)
    ctrl_log, plant_log = artifacts / "linkdown.controller.txt", artifacts / "linkdown.plant.txt"
    ctrl, plant_argv = _controller_plant(RATE_HZ, "c", 120.0, ctrl_log, ("--feedback-timeout-ms", str(timeout_ms)))
    rec = _Recorder()
    rec.start()
    try:
        _wait_for_frame(STATUS_ID, "the controller")
        plant = forkserver.popen(plant_argv, cwd=ROOT, stderr=plant_log.open("w"))
        _wait_for_frame(FEEDBACK_ID, "the plant")
        time.sleep(3.0)
        started = time.monotonic()
        subprocess.run(["ip", "link", "set", vcan_channel, "down"], check=True)
        down = time.monotonic()
        time.sleep(2.0)
        subprocess.run(["ip", "link", "set", vcan_channel, "up"], check=True)
        up = time.monotonic()
        time.sleep(5.0)
        plant.send_signal(signal.SIGTERM)
        assert plant.wait(timeout=60) == 0, plant_log.read_text()[-2000:]
    finally:
        ctrl.send_signal(signal.SIGTERM)
        ctrl.wait(timeout=60)
        rec.stop.set()
        rec.join(timeout=10)
    err = ctrl_log.read_text()
    assert ctrl.returncode == 0, err[-2000:]
    # it kept its rate through the outage: the summary counts the ticks of the whole run
    ticks = int(re.search(r"summary: ticks (\d+)", err).group(1))  # type: ignore[union-attr]
    assert ticks >= 0.8 * RATE_HZ * (time.monotonic() - started)
    assert "BUS_ERROR" in err and "send of RudderCmd failed" in err
    assert err.count("send of RudderCmd failed") <= 10, "a link down must not flood the log"
    dec = Decoder()
    decoded = [(t, r.message) for t, m in rec.frames if isinstance(r := dec.decode_can(m), Accepted)]
    during = [m for t, m in decoded if down + 0.2 < t < up - 0.2]
    assert during == [], f"{len(during)} frames crossed a link that was down"
    # nothing crossed while the link was down, so the first frames after ``down`` are the first after the link
    # returned (``up`` is read only once ``ip`` has exited, some frames later in the slow guest)
    after = [m for t, m in decoded if t > down + 0.2]
    statuses = [m for m in after if isinstance(m, CtrlStatus)]
    assert statuses and statuses[0].faults & CtrlFault.BUS_ERROR, "the first status after the outage reports it"
    assert CtrlState.TRACKING in [m.state for m in statuses], "tracking again after the link returned"
    assert any(isinstance(m, RudderCmd) and m.rudder_deg != (0.0,) * 4 for m in after)
    neutral = int(re.search(r"watchdog_neutral_steps=(\d+)", plant_log.read_text()).group(1))  # type: ignore
    assert neutral > 0, "the servos held neutral while no command came"
