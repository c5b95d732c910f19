"""``duav identify`` as a user types it: the JSON keys, the figures, the configuration it writes (which the
controller accepts), the one-line refusals (exit 2), and the acceptance campaign's output."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.unit.sysid_logs import excitation_run, frames_of, write_candump

#: one xdist worker runs this module, so that its logs (a lockstep excitation run) are made once, not once per worker
pytestmark = pytest.mark.xdist_group("test_identify_cli")

ROOT = Path(__file__).resolve().parents[2]
TRUE = {"k": -0.501 * 0.8, "q": -0.46975 * 1.25, "p": -0.1905 * 0.9, "rudder_lag_s": 1.3}


def duav(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "duav", *args], capture_output=True, text=True, cwd=ROOT, timeout=timeout
    )


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A lockstep excitation run of a true plant (K x 0.8, Q x 1.25, P x 0.9, T_delta 1.3 s, delay 2) at 200 Hz as
    a candump log, and the same run with what identify needs taken away."""
    d = tmp_path_factory.mktemp("identify")
    traj, dt = excitation_run(k_scale=0.8, q_scale=1.25, p_scale=0.9, lag_s=1.3, delay=2)
    return {
        "run": write_candump(frames_of(traj, dt, preroll=20), d / "run.log"),
        "no_sysid": write_candump(frames_of(traj, dt, sysid_from_s=None), d / "no_sysid.log"),
        "no_cmd": write_candump(frames_of(traj, dt, commands=False), d / "no_cmd.log"),
        "short": write_candump(frames_of(traj, dt, sysid_from_s=1.0, sysid_until_s=1.5)[:1500], d / "short.log"),
        "dir": d,
    }


def test_json_has_every_key_of_the_issue_and_the_estimate_is_the_true_plant(logs: dict[str, Path]) -> None:
    out = duav("identify", str(logs["run"]), "--json")
    assert out.returncode == 0, out.stderr[-2000:]
    doc = json.loads(out.stdout)
    for name in ("k", "q", "p", "rudder_lag_s"):
        assert set(doc[name]) == {"value", "stderr"} and doc[name]["stderr"] > 0
        assert abs(doc[name]["value"] - TRUE[name]) < 5 * doc[name]["stderr"], name
    assert doc["delay_samples"] == 2 and isinstance(doc["delay_samples"], int)
    assert doc["yaw_noise_deg"] == pytest.approx(0.01, rel=0.1)
    assert doc["yaw_rate_noise_deg_s"] == pytest.approx(0.05, rel=0.1)
    assert doc["validation"]["vaf_yaw_rate_pct"] > 99.0 and doc["validation"]["samples"] > 0
    assert doc["lockstep"] is True and doc["dt_s"] == pytest.approx(0.005) and doc["poorly_identified"] == []


def test_the_text_report_the_figures_and_a_configuration_the_controller_accepts(logs: dict[str, Path]) -> None:
    config, plots = logs["dir"] / "from_log.toml", logs["dir"] / "plots"
    out = duav("identify", str(logs["run"]), "--plot", str(plots), "--write-config", str(config))
    assert out.returncode == 0, out.stderr[-2000:]
    assert "T_delta" in out.stdout and "validation on the" in out.stdout and "NOT IDENTIFIED" not in out.stdout
    for name in ("identify_output.png", "identify_frequency.png"):
        assert (plots / name).stat().st_size > 10000
    check = duav("controller", "--check-config", str(config))
    assert check.returncode == 0, check.stderr
    effective = dict(
        line.split(" = ", 1) for line in check.stdout.splitlines()[1:] if " = " in line and line.startswith("[")
    )
    assert effective["[smooth] feedback_delay_samples"] == "2"
    assert float(effective["[model] k_deg_s2_per_deg"].split()[0]) == pytest.approx(TRUE["k"], rel=0.01)
    assert float(effective["[smooth] rudder_lag_s"].split()[0]) == pytest.approx(TRUE["rudder_lag_s"], rel=0.01)


@pytest.mark.parametrize(
    ("log", "message"),
    [
        ("no_sysid", "has no excitation: no CTRL_STATUS reports SYSID_ACTIVE"),
        ("no_cmd", "has no RUDDER_CMD: the rudder commands sent are needed"),
        ("short", "is too short: the excitation (0.5 s of SYSID_ACTIVE) and the tracking around it spans"),
    ],
)
def test_a_log_it_cannot_use_is_one_line_naming_what_is_missing_exit_2(
    logs: dict[str, Path], log: str, message: str
) -> None:
    out = duav("identify", str(logs[log]))
    assert out.returncode == 2 and out.stdout == ""
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"duav identify: error: {logs[log]} {message}"), out.stderr


def test_a_log_with_no_readable_frame_is_named_as_such_exit_2(tmp_path: Path) -> None:
    """As duav metrics and duav decode say it: the file and its first unreadable line, not a message it lacks."""
    bad = tmp_path / "bad.log"
    bad.write_text("garbage\nmore garbage\n")
    out = duav("identify", str(bad))
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr.startswith(f"duav identify: error: {bad}: no readable CAN frame (line 1: ")
    assert len(out.stderr.strip().splitlines()) == 1, out.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((), "give a LOG to identify (or --monte-carlo N)"),
        (("missing.log",), "log file missing.log does not exist"),
        (
            ("x.log", "--monte-carlo", "3"),
            "--monte-carlo runs on the simulator: give no LOG, --write-config or --plot with it",
        ),
    ],
)
def test_usage_errors_are_one_line_exit_2(args: tuple[str, ...], message: str) -> None:
    out = duav("identify", *args)
    assert out.returncode == 2 and out.stderr.strip() == f"duav identify: error: {message}"


def test_the_acceptance_campaign_prints_one_json_object(tmp_path: Path) -> None:
    """``--monte-carlo 0``: the nominal plant alone, the whole pipeline (the full campaign is a benchmark)."""
    out = duav("identify", "--monte-carlo", "0", "--json", timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    doc = json.loads(out.stdout)
    s = doc["summary"]
    assert s["plants"] == 1 and len(doc["results"]) == 1 and doc["excitation"]["duration_s"] == 20.0
    assert set(s["passed"]) == {"k", "q", "p", "rudder_lag_s", "delay_samples", "rmse_a", "rmse_c"}
    assert s["passed_all"] == 1 and s["delay_exact"] == 1
    assert s["worst_relative_error"]["k"] < 0.03 and s["rmse_ratio"]["a"]["max"] < 1.1
