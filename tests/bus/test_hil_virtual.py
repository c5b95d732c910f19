"""The HIL on the embedded virtual bus (one process, no kernel CAN): lockstep equals the simulator."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from hil.busmetrics import score_log
from hil.orchestrate import HilRun, run_hil
from hil.plant import plant_params
from hil.sim import simulate

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(("reference", "law"), [("c", "tde-ismc"), ("d", "smc"), ("b", "tde-ismc")])
def test_lockstep_on_virtual_bus_equals_sim_wire(tmp_path: Path, reference: str, law: str) -> None:
    result = run_hil(
        HilRun(
            interface="virtual", reference=reference, law=law, lockstep=True, duration_s=0.5, log=tmp_path / "run.log"
        )
    )
    report, log = result.report, result.log
    rec = simulate(law, [reference], plant_params("paper"), duration_s=0.5, wire=True)[0]
    m = rec.metrics("measured")
    assert report.samples == len(rec.t_s) == 500
    assert report.rmse_measured == pytest.approx(m.rmse, rel=1e-9)
    assert report.itae_measured == pytest.approx(m.itae, rel=1e-9)
    assert report.control_tv == pytest.approx(m.control_tv, rel=1e-9)
    assert report.e2e_errors == {}
    assert "TRACKING" in report.controller_states
    assert log == tmp_path / "run.log" and result.log_error is None


def test_duav_hil_without_an_interface_runs_on_the_virtual_bus_where_the_channel_is_no_can_link() -> None:
    """The default a user gets on a machine without SocketCAN (this one, CI): no --interface, the embedded bus."""
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "duav",
            "hil",
            "--channel",
            "duavnone0",
            "--law",
            "tde-ismc",
            "--lockstep",
            "--duration",
            "0.1",
            "--json",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    doc = json.loads(out.stdout)
    assert doc["interface"] == "virtual" and doc["samples"] == 100


def test_the_default_interface_is_socketcan_where_python_can_finds_the_channel_up(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import can

    from hil.orchestrate import default_interface

    monkeypatch.setattr(
        can, "detect_available_configs", lambda interfaces: [{"interface": "socketcan", "channel": "can0"}]
    )
    assert default_interface("can0") == "socketcan"
    assert default_interface("vcan0") == "virtual"


def test_duav_hil_json_metrics_and_decode_cli(tmp_path: Path) -> None:
    log = tmp_path / "run.log"
    cli = [sys.executable, "-m", "duav"]
    out = subprocess.run(
        [
            *cli,
            "hil",
            "--law",
            "tde-ismc",
            "--interface",
            "virtual",
            "--lockstep",
            "--duration",
            "0.2",
            "--json",
            "--log",
            str(log),
            "--plot",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    hil = json.loads(out.stdout)
    assert hil["samples"] == 200 and hil["lockstep"] is True and (tmp_path / "hil_tracking.png").stat().st_size > 0
    met = subprocess.run([*cli, "metrics", str(log), "--json"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert met.returncode == 0, met.stderr
    assert {k: v for k, v in json.loads(met.stdout).items()} == {
        k: v
        for k, v in hil.items()
        if k
        not in (
            "interface",
            "law",
            "reference",
            "fault",
            "actuators",
            "attitude",
            "log",
            "log_error",
        )
    }
    dec = subprocess.run([*cli, "decode", str(log)], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert dec.returncode == 0 and "RUDDER_CMD" in dec.stdout and "ok" in dec.stdout
    bad = subprocess.run(
        [*cli, "metrics", str(tmp_path / "missing.log")], capture_output=True, text=True, cwd=ROOT, timeout=60
    )
    assert bad.returncode == 2 and "does not exist" in bad.stderr


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf", ".csv", ".trc"])
def test_duav_hil_log_writes_every_format_and_keeps_the_report(tmp_path: Path, suffix: str) -> None:
    """Issue 10 item 15: every format python-can's Logger writes by suffix, from duav hil --log on the virtual bus;
    each file, read back by python-can, scores the same run."""
    log = tmp_path / f"run{suffix}"
    cli = [sys.executable, "-m", "duav"]
    out = subprocess.run(
        [
            *cli,
            "hil",
            "--law",
            "tde-ismc",
            "--interface",
            "virtual",
            "--lockstep",
            "--duration",
            "0.1",
            "--json",
            "--log",
            str(log),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    hil = json.loads(out.stdout)
    assert hil["log"] == str(log) and hil["log_error"] is None and hil["samples"] == 100
    again = score_log(log)
    assert (again.samples, again.rmse_measured, again.control_tv) == (
        hil["samples"],
        hil["rmse_measured"],
        hil["control_tv"],
    )


def test_a_failing_log_writer_keeps_the_report(tmp_path: Path) -> None:
    """A log that cannot be written is a named error (rc 1) after the report, not a lost run."""
    blocked = tmp_path / "file"
    blocked.write_text("")
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "duav",
            "hil",
            "--law",
            "smc",
            "--interface",
            "virtual",
            "--lockstep",
            "--duration",
            "0.05",
            "--log",
            str(blocked / "run.blf"),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert out.returncode == 1
    assert "RMSE" in out.stdout and "samples 50" in out.stdout
    assert f"cannot write {blocked / 'run.blf'}" in out.stderr and "Traceback" not in out.stderr


def test_duav_hil_runs_the_paper_law_beside_the_smooth_one(tmp_path: Path) -> None:
    """By default duav hil runs TDE-ISMC and tde-ismc-smooth in turn; --plot adds their rudder commands side by side."""
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "duav",
            "hil",
            "--interface",
            "virtual",
            "--lockstep",
            "--plant",
            "realistic",
            "--duration",
            "2",
            "--json",
            "--log",
            str(tmp_path / "run.log"),
            "--plot",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    docs = json.loads(out.stdout)
    assert [d["law"] for d in docs] == ["tde-ismc", "tde-ismc-smooth"]
    assert [Path(d["log"]).name for d in docs] == ["run-tde-ismc.log", "run-tde-ismc-smooth.log"]
    paper, smooth = (d["control_tv"] for d in docs)
    assert smooth <= 0.5 * paper, (paper, smooth)
    for law, d in zip(("tde-ismc", "tde-ismc-smooth"), docs, strict=True):
        want = simulate(law, ["c"], plant_params("realistic"), duration_s=2.0, wire=True)[0].metrics("measured")
        assert d["rmse_measured"] == pytest.approx(want.rmse, rel=1e-9)
        assert d["control_tv"] == pytest.approx(want.control_tv, rel=1e-9)
    names = sorted(p.name for p in tmp_path.glob("*.png"))
    assert names == ["hil_rudders.png", "hil_tracking_tde-ismc-smooth.png", "hil_tracking_tde-ismc.png"]


def test_duav_hil_and_duav_sim_wire_of_the_same_run_print_the_same_figures_under_the_same_keys() -> None:
    """One name per quantity (issue 28): every key the two ``--json`` documents share means the same thing, so the
    lockstep run on the bus and ``duav sim --wire`` of it give the same value under it; the error of the yaw the IMU
    reports is ``*_measured`` in both, and the bare ``rmse`` (the true yaw, which never crosses the bus) is sim's
    alone."""
    run = ["--law", "tde-ismc-smooth", "--reference", "c", "--duration", "0.5", "--plant", "realistic", "--json"]

    def duav(*argv: str) -> dict:
        out = subprocess.run(
            [sys.executable, "-m", "duav", *argv], capture_output=True, text=True, cwd=ROOT, timeout=300
        )
        assert out.returncode == 0, out.stderr[-2000:]
        return json.loads(out.stdout)

    hil = duav("hil", "--interface", "virtual", "--lockstep", *run)  # one law: one document
    (sim,) = duav("sim", "--wire", *run)["results"]
    shared = {k for k in set(hil) & set(sim) if isinstance(hil[k], float)}
    assert shared >= {
        "rmse_measured",
        "itae_measured",
        "iae_measured",
        "max_abs_error_measured",
        "control_tv",
        "horizon_s",
    }, shared
    for key in sorted(shared):
        assert hil[key] == pytest.approx(sim[key], rel=1e-9), key
    assert "rmse" in sim and "rmse" not in hil and sim["rmse"] != pytest.approx(sim["rmse_measured"], rel=1e-9)
