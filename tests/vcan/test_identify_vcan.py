"""duav identify on a real vcan0 (issue 20): controller and plant as separate OS processes in lockstep, the flight
computer requesting a 20 s chirp of 5 deg while tde-ismc-smooth tracks, ``candump -L vcan0`` watching beside the run;
the model fitted from that candump log meets the acceptance on the realistic plant.

Run through ``python -m testbed.vcan_runner -- python -m pytest -m vcan tests/vcan/test_identify_vcan.py``. In the
TCG guest Python is 17-27x slower than on the host, so the run is at 50 Hz (1100 lockstep steps: about half a minute
there; the chirp's 5 Hz is a fifth of the Nyquist frequency); the realistic plant's one-sample transport delay is then
20 ms, and the fit's tolerances are the issue's. The fit runs once, on candump's log: that duav hil's own .blf is the
same run is checked frame by frame here, and that a .blf gives the same estimate, on the host
(tests/bus/test_identify_hil.py).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from firmware_py.wire import dbc
from firmware_py.wire.logread import CanLog
from hil.plant import PLANTS
from testbed import forkserver
from tests.vcan.test_hil_vcan import ROOT, duav, hil_json, watching

pytestmark = pytest.mark.vcan
RATE_HZ = 50.0
SYSID = "chirp:amplitude_deg=5,f_start_hz=0.05,f_end_hz=5,duration_s=20,start_s=1"
TOLERANCE = {"k": 0.03, "q": 0.15, "p": 0.15, "rudder_lag_s": 0.05}
ARTIFACTS = ROOT / "out" / "vcan-tests"


def identify_json(log: Path) -> dict:
    out = forkserver.run(duav("identify", str(log), "--json"), capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout)


def test_identify_from_a_candump_log_of_a_lockstep_excitation_run_on_vcan0(vcan_channel: str) -> None:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    dump, recorded = ARTIFACTS / "identify.candump.log", ARTIFACTS / "identify.blf"
    with watching(vcan_channel, dump):
        got = hil_json(
            "--lockstep",
            "--plant",
            "realistic",
            "--law",
            "tde-ismc-smooth",
            "--reference",
            "c",
            "--rate-hz",
            str(RATE_HZ),
            "--duration",
            "22",
            "--sysid",
            SYSID,
            "--log",
            str(recorded),
            timeout=1800,
            channel=vcan_channel,
        )
    assert got["samples"] == 22 * RATE_HZ and got["e2e_errors"] == {} and got["frames"]["SYSID_CMD"] == 200
    doc = identify_json(dump)
    p = PLANTS["realistic"]
    truth = {"k": p.k_deg_s2_per_deg, "q": p.q_per_s, "p": p.p_per_s2, "rudder_lag_s": p.lag_time_constant_s}
    print(
        f"\nidentified on vcan0 at {RATE_HZ:g} Hz from candump -L: "
        + ", ".join(
            f"{n} {doc[n]['value']:.6g} ± {doc[n]['stderr']:.2g} ({100 * (doc[n]['value'] / v - 1):+.3f} %)"
            for n, v in truth.items()
        )
        + f", delay {doc['delay_samples']}, validation {doc['validation']}",
        flush=True,
    )
    for name, value in truth.items():
        assert abs(doc[name]["value"] / value - 1) <= TOLERANCE[name], (name, doc[name])
    assert doc["delay_samples"] == p.transport_delay_samples and doc["lockstep"] is True
    assert doc["dt_s"] == pytest.approx(1 / RATE_HZ)

    # duav hil's own recording (.blf, python-can's writer) is the same run: the same frames in timestamp order (the
    # order duav identify reads them in: two sockets on a two-vCPU guest may receive two senders' frames in turns)
    def frames(path: Path) -> list[tuple[int, bytes]]:
        return [
            (m.arbitration_id, bytes(m.data))
            for m in sorted(CanLog(path), key=lambda m: m.timestamp)
            if m.arbitration_id in (dbc.frame_id("RUDDER_CMD"), dbc.frame_id("YAW_FEEDBACK"))
        ]

    watched = frames(dump)
    assert frames(recorded) == watched and len(watched) >= 2 * 22 * RATE_HZ
