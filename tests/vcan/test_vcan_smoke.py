"""Smoke test of a real SocketCAN vcan0: python-can buses, can-utils, round-trip timing.

Run through the runner (natively or inside one virtme-ng VM boot)::

    python -m testbed.vcan_runner -- python -m pytest -m vcan -q tests/test_vcan_smoke.py
"""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from collections.abc import Iterator

import can
import pytest

pytestmark = pytest.mark.vcan

N_RTT_FRAMES = 200
RECV_TIMEOUT_S = 2.0
CANDUMP_WAIT_S = 20.0  # generous: processes start slowly in an emulated guest


@pytest.fixture
def bus_pair(vcan_channel: str) -> Iterator[tuple[can.BusABC, can.BusABC]]:
    """Two independent socketcan buses on the same vcan channel (tx, rx)."""
    tx = can.Bus(interface="socketcan", channel=vcan_channel)
    rx = can.Bus(interface="socketcan", channel=vcan_channel)
    try:
        yield tx, rx
    finally:
        tx.shutdown()
        rx.shutdown()


def _recv_id(bus: can.BusABC, arbitration_id: int, timeout_s: float) -> can.Message | None:
    """Receive until a frame with ``arbitration_id`` arrives or ``timeout_s`` (s) passes."""
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        msg = bus.recv(timeout=left)
        if msg is not None and msg.arbitration_id == arbitration_id:
            return msg
    return None


def test_where(vcan_channel: str, capsys: pytest.CaptureFixture[str]) -> None:
    """Report where vcan0 came from (native or vm) — informative only."""
    with capsys.disabled():
        print(f"\nvcan channel {vcan_channel}, where={os.environ.get('DUAV_VCAN_WHERE', 'unknown')}")


def test_python_can_send_recv(bus_pair: tuple[can.BusABC, can.BusABC]) -> None:
    """Frames sent on one bus arrive on the other with the same id, flags and data."""
    tx, rx = bus_pair
    frames = [
        can.Message(arbitration_id=0x123, data=bytes.fromhex("DEADBEEF"), is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDE01, data=bytes(range(8)), is_extended_id=True),
        can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False),
    ]
    for sent in frames:
        tx.send(sent)
        got = _recv_id(rx, sent.arbitration_id, RECV_TIMEOUT_S)
        assert got is not None, f"frame 0x{sent.arbitration_id:X} not received"
        assert got.is_extended_id == sent.is_extended_id
        assert bytes(got.data) == bytes(sent.data)


def _cansend_until_dumped(dump: subprocess.Popen[str], channel: str) -> None:
    """Send 123#DEADBEEF with cansend every 0.2 s until ``candump -n 1`` exits (or time out)."""
    deadline = time.monotonic() + CANDUMP_WAIT_S
    while dump.poll() is None and time.monotonic() < deadline:
        subprocess.run(["cansend", channel, "123#DEADBEEF"], check=True, timeout=10)
        try:
            dump.wait(timeout=0.2)
        except subprocess.TimeoutExpired:
            continue


def test_candump_captures_cansend(bus_pair: tuple[can.BusABC, can.BusABC], vcan_channel: str) -> None:
    """``candump -L`` beside python-can sees a ``cansend`` frame, and so does python-can."""
    # a vcan test never skips: without can-utils it fails (the runner installs them)
    assert shutil.which("candump") and shutil.which("cansend"), "can-utils (candump, cansend) are not installed"
    _, rx = bus_pair
    dump = subprocess.Popen(["candump", "-L", "-n", "1", vcan_channel], stdout=subprocess.PIPE, text=True)
    try:
        _cansend_until_dumped(dump, vcan_channel)
    finally:
        if dump.poll() is None:
            dump.kill()
        out, _ = dump.communicate(timeout=10)
    assert f"{vcan_channel} 123#DEADBEEF" in out, f"candump output: {out!r}"
    got = _recv_id(rx, 0x123, RECV_TIMEOUT_S)
    assert got is not None and bytes(got.data) == bytes.fromhex("DEADBEEF")


def _percentile(sorted_vals: list[float], q: float) -> float:
    """Nearest-rank percentile ``q`` (0..100) of an ascending list."""
    idx = min(len(sorted_vals) - 1, max(0, round(q / 100 * (len(sorted_vals) - 1))))
    return sorted_vals[idx]


def test_round_trip_percentiles(bus_pair: tuple[can.BusABC, can.BusABC], capsys: pytest.CaptureFixture[str]) -> None:
    """Print send→recv latency percentiles (µs) of N_RTT_FRAMES frames; not asserted (noisy)."""
    tx, rx = bus_pair
    rtts_us: list[float] = []
    for k in range(N_RTT_FRAMES):
        msg = can.Message(arbitration_id=0x321, data=k.to_bytes(2, "little"), is_extended_id=False)
        t0 = time.perf_counter()
        tx.send(msg)
        got = _recv_id(rx, 0x321, RECV_TIMEOUT_S)
        rtts_us.append((time.perf_counter() - t0) * 1e6)
        assert got is not None and bytes(got.data) == bytes(msg.data)
    rtts_us.sort()
    where = os.environ.get("DUAV_VCAN_WHERE", "unknown")
    stats = ", ".join(f"p{q}={_percentile(rtts_us, q):.0f}" for q in (50, 90, 99))
    with capsys.disabled():
        print(f"\nvcan round trip ({where}, {N_RTT_FRAMES} frames) µs: {stats}, max={rtts_us[-1]:.0f}")
