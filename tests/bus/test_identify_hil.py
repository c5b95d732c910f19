"""duav identify end to end on the plant node (lockstep on the virtual bus): the flight computer requests a 20 s
chirp of 5 deg while tde-ismc-smooth tracks, the bus is recorded, the model is fitted from the recording alone
(issue 20's acceptance on the nominal realistic plant), and the controller flies the configuration written from it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from firmware_py import config
from firmware_py.wire.codec import Accepted, Decoder
from firmware_py.wire.logread import CanLog
from firmware_py.wire.messages import CtrlStatus, RudderCmd
from hil.plant import PLANTS

#: one xdist worker runs this module, so that its recording (a HIL run on the bus) is made once, not once per worker
pytestmark = pytest.mark.xdist_group("test_identify_hil")

ROOT = Path(__file__).resolve().parents[2]
SYSID = "chirp:amplitude_deg=5,f_start_hz=0.05,f_end_hz=5,duration_s=20,start_s=1"
TOLERANCE = {"k": 0.03, "q": 0.15, "p": 0.15, "rudder_lag_s": 0.05}


def duav(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    out = subprocess.run(
        [sys.executable, "-m", "duav", *args], capture_output=True, text=True, cwd=ROOT, timeout=timeout
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return out


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    log = tmp_path_factory.mktemp("identify-hil") / "run.log"
    duav(
        "hil",
        "--interface",
        "virtual",
        "--lockstep",
        "--law",
        "tde-ismc-smooth",
        "--plant",
        "realistic",
        "--reference",
        "c",
        "--duration",
        "22",
        "--sysid",
        SYSID,
        "--log",
        str(log),
        "--json",
    )
    return log


def test_the_excitation_ran_on_the_bus_within_its_limits(recording: Path) -> None:
    dec = Decoder()
    active, commands = [], []  # the commands sent while the last CTRL_STATUS said SYSID_ACTIVE
    for frame in CanLog(recording):
        res = dec.decode_can(frame)
        if isinstance(res, Accepted) and isinstance(res.message, CtrlStatus):
            active.append(res.message.sysid_active)
        if isinstance(res, Accepted) and isinstance(res.message, RudderCmd) and active and active[-1]:
            commands.append(res.message.rudder_deg[0])
    status_period_s = 0.02
    assert sum(active) * status_period_s == pytest.approx(20.0, abs=2 * status_period_s)  # CTRL_STATUS showed it
    u = np.asarray(commands)
    limit, slew = PLANTS["realistic"].rudder_limit_deg, PLANTS["realistic"].rudder_rate_limit_deg_s * 1e-3
    assert len(u) == pytest.approx(20000, abs=40)
    assert np.max(np.abs(u)) <= limit and np.max(np.abs(np.diff(u))) <= slew + 1e-9
    assert np.ptp(u) > 2 * 5.0 * 0.5  # the rudders moved with it


def test_the_model_identified_from_the_recording_meets_the_acceptance(recording: Path) -> None:
    doc = json.loads(duav("identify", str(recording), "--json").stdout)
    p = PLANTS["realistic"]
    truth = {"k": p.k_deg_s2_per_deg, "q": p.q_per_s, "p": p.p_per_s2, "rudder_lag_s": p.lag_time_constant_s}
    for name, value in truth.items():
        assert abs(doc[name]["value"] / value - 1) <= TOLERANCE[name], (name, doc[name])
    assert doc["delay_samples"] == p.transport_delay_samples
    assert doc["yaw_noise_deg"] == pytest.approx(p.yaw_noise_std_deg, rel=0.05)
    assert doc["yaw_rate_noise_deg_s"] == pytest.approx(p.yaw_rate_noise_std_deg_s, rel=0.05)
    assert doc["validation"]["vaf_yaw_rate_pct"] > 99.9 and doc["poorly_identified"] == []


def test_the_same_run_as_a_blf_gives_the_same_estimate(recording: Path, tmp_path: Path) -> None:
    """duav identify reads python-can's binary writer as it reads candump: the recording rewritten as the .blf
    that ``duav hil --log run.blf`` keeps gives the candump's estimate (the other formats' reading: test_logdecode)."""
    import can

    blf = tmp_path / "run.blf"
    with can.Logger(str(blf)) as writer:
        for msg in CanLog(recording):
            writer.on_message_received(msg)
    base, doc = (json.loads(duav("identify", str(log), "--json").stdout) for log in (recording, blf))
    for name in ("k", "q", "p", "rudder_lag_s"):
        assert doc[name]["value"] == pytest.approx(base[name]["value"], rel=1e-6), name
    assert doc["delay_samples"] == base["delay_samples"]


def test_the_controller_flies_the_configuration_written_from_the_recording(recording: Path, tmp_path: Path) -> None:
    """--write-config, --check-config accepts it, and duav hil --config runs the controller process with it: it
    tracks, and its commands are not the default configuration's (the model it flies is the estimate)."""
    written = tmp_path / "identified.toml"
    duav("identify", str(recording), "--write-config", str(written))
    assert "valid" in duav("controller", "--check-config", str(written)).stdout
    settings = config.build(written)
    assert settings.k_deg_s2_per_deg != config.ControllerSettings().k_deg_s2_per_deg
    runs = {}
    for name, extra in (("identified", ["--config", str(written)]), ("default", [])):
        log = tmp_path / f"{name}.log"
        runs[name] = json.loads(
            duav(
                "hil",
                "--interface",
                "virtual",
                "--lockstep",
                "--law",
                "tde-ismc-smooth",
                "--plant",
                "realistic",
                "--reference",
                "c",
                "--duration",
                "5",
                "--log",
                str(log),
                "--json",
                *extra,
            ).stdout
        )
        runs[name]["commands"] = [
            r.message.rudder_deg[0]
            for r in map(Decoder().decode_can, CanLog(log))
            if isinstance(r, Accepted) and isinstance(r.message, RudderCmd)
        ]
    identified, default = runs["identified"], runs["default"]
    assert "TRACKING" in identified["controller_states"] and identified["samples"] == 5000
    # it tracks as well as the nominal plant's
    assert identified["rmse_measured"] == pytest.approx(default["rmse_measured"], rel=0.1)
    assert identified["commands"] != default["commands"]
