"""Closed-loop simulation and ``duav sim``: determinism, the paper's comparison, JSON, wire, plots, errors."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from duav import main
from firmware_py.control.quantise import quantise
from firmware_py.control.references import get_reference
from firmware_py.wire.messages import LAW_NAMES
from hil import metrics, report
from hil.faults import Faults
from hil.plant import plant_params
from hil.sim import FLOAT_BATCH_MAX, RunRecord, closed_loop, on_floats, sim_settings, simulate

DATA = Path(__file__).resolve().parents[1] / "data"
RESULT_KEYS = {"reference", "law", "rmse", "itae", "iae", "max_abs_error", "control_tv", "diverged"}


@pytest.fixture(scope="module")
def full_sweep() -> dict[tuple[str, str], RunRecord]:
    """The default comparison: paper profile, both laws, references a-d, 20 s each."""
    out = {}
    for law in ("tde-ismc", "smc"):
        for r in simulate(law, ["a", "b", "c", "d"], plant_params("paper")):
            out[(law, r.reference)] = r
    return out


@pytest.mark.parametrize("law", ["tde-ismc", "smc"])
def test_repeated_runs_are_bit_identical(law: str) -> None:
    params = plant_params("realistic")
    a = simulate(law, ["a", "d"], params, duration_s=1.0)
    b = simulate(law, ["a", "d"], params, duration_s=1.0)
    for x, y in zip(a, b, strict=True):
        for f in ("yaw_ref_deg", "yaw_meas_deg", "yaw_true_deg", "rudder_deg", "saturated"):
            np.testing.assert_array_equal(getattr(x, f), getattr(y, f))


def test_batched_equals_one_reference_at_a_time() -> None:
    both = simulate("tde-ismc", ["b", "c"], plant_params("paper"), duration_s=1.0)
    alone = simulate("tde-ismc", ["c"], plant_params("paper"), duration_s=1.0)[0]
    np.testing.assert_array_equal(both[1].rudder_deg, alone.rudder_deg)
    np.testing.assert_array_equal(both[1].yaw_true_deg, alone.yaw_true_deg)


def test_tde_ismc_beats_smc_on_a_c_d(full_sweep: dict[tuple[str, str], RunRecord]) -> None:
    for ref in "acd":
        tde, smc = full_sweep[("tde-ismc", ref)].metrics(), full_sweep[("smc", ref)].metrics()
        assert tde.rmse < smc.rmse, ref
        assert tde.itae < smc.itae, ref
    assert full_sweep[("smc", "d")].metrics().rmse > 10.0  # SMC is "unable to track" (d)
    assert not any(r.diverged for r in full_sweep.values())


def test_reference_b_relation_as_measured(full_sweep: dict[tuple[str, str], RunRecord]) -> None:
    """Documents a DISAGREEMENT with the paper's Table 1: on (b) the faithful TDE-ISMC has the lower RMSE
    but the HIGHER ITAE than SMC (lead's run: TDE RMSE 18.70 ITAE 3697; SMC RMSE 19.48 ITAE 3403)."""
    tde, smc = full_sweep[("tde-ismc", "b")].metrics(), full_sweep[("smc", "b")].metrics()
    assert tde.rmse < smc.rmse
    assert tde.itae > smc.itae
    assert tde.rmse == pytest.approx(18.70, abs=0.01) and smc.rmse == pytest.approx(19.48, abs=0.01)


def test_true_and_measured_yaw_agree_on_the_paper_plant(full_sweep: dict[tuple[str, str], RunRecord]) -> None:
    r = full_sweep[("tde-ismc", "a")]
    np.testing.assert_array_equal(r.yaw_meas_deg, r.yaw_true_deg)  # actuator lag, no IMU effects
    assert r.metrics("true") == r.metrics("measured")


def test_sensor_lag_is_scored_on_the_true_yaw() -> None:
    """Issue 10 item 11: with the lag on the sensor the headline must score the vehicle, not the filtered IMU
    (which, linear blocks commuting, scored exactly the actuator-lag run)."""
    sensor = simulate("tde-ismc", ["c"], plant_params("paper", lag_placement="sensor"), duration_s=5.0)[0]
    actuator = simulate("tde-ismc", ["c"], plant_params("paper"), duration_s=5.0)[0]
    # what the old headline showed: the same figure (up to rounding) as the actuator lag
    assert sensor.metrics("measured").rmse == pytest.approx(actuator.metrics("measured").rmse, rel=1e-9)
    assert sensor.metrics("true").rmse != sensor.metrics("measured").rmse
    true_error = sensor.yaw_ref_deg - sensor.yaw_true_deg
    assert sensor.metrics().rmse == pytest.approx(float(np.sqrt(np.mean(true_error**2))), rel=1e-12)
    row = report.result_rows([sensor])[0]
    assert row["rmse"] == sensor.metrics("true").rmse and row["rmse_measured"] == sensor.metrics("measured").rmse


def test_json_cli_schema() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "duav", "sim", "--json", "--duration", "2"],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    )
    doc = json.loads(out.stdout)  # exactly one JSON object: json.loads rejects trailing data
    assert isinstance(doc, dict)
    assert {"results", "paper", "units"} <= set(doc)
    assert len(doc["results"]) == 8
    assert {(r["law"], r["reference"]) for r in doc["results"]} == {
        (law, ref) for law in ("tde-ismc", "smc") for ref in "abcd"
    }
    for row in doc["results"]:
        assert set(row) >= RESULT_KEYS
        assert row["diverged"] is False
        assert row["horizon_s"] == pytest.approx(2.0)
        assert isinstance(row["rmse"], float) and row["rmse"] >= 0
    assert doc["paper"]["tde-ismc"]["a"] == {"rmse": 0.5223, "itae": 0.0254}
    assert doc["paper"]["smc"]["d"] == {"rmse": 37.5185, "itae": 2.0241}
    assert doc["units"]["rmse"].startswith("deg")


def test_diverging_run_is_reported_not_raised() -> None:
    # SMC on a plant whose rudder effectiveness has the opposite sign (k_scale = -10): |yaw| > 1e6 in 4 s
    recs = simulate("smc", ["a"], plant_params("paper"), duration_s=4.0, faults=Faults(k_scale=-10.0))
    assert recs[0].diverged
    assert np.nanmax(np.abs(recs[0].yaw_true_deg)) > 1e6
    doc = json.loads(report.as_json(report.SweepResult(recs, 1.0, 4000), {}))
    assert doc["results"][0]["diverged"] is True
    # the same configuration over 1 s stays below the threshold and is not flagged
    assert not simulate("smc", ["a"], plant_params("paper"), duration_s=1.0, faults=Faults(k_scale=-10.0))[0].diverged


def test_wire_quantises() -> None:
    rec = simulate("tde-ismc", ["a"], plant_params("paper"), duration_s=0.5, wire=True)[0]
    np.testing.assert_array_equal(quantise(rec.yaw_meas_deg, 0.0001), rec.yaw_meas_deg)
    np.testing.assert_array_equal(quantise(rec.rudder_deg, 0.01), rec.rudder_deg)
    np.testing.assert_array_equal(quantise(rec.yaw_ref_deg, 0.001), rec.yaw_ref_deg)
    assert np.all(np.abs(rec.rudder_deg) <= 40.95)
    plain = simulate("tde-ismc", ["a"], plant_params("paper"), duration_s=0.5)[0]
    assert not np.array_equal(quantise(plain.yaw_meas_deg, 0.0001), plain.yaw_meas_deg)


def test_plot_writes_sixteen_pngs(tmp_path, capsys) -> None:
    assert main(["sim", "--duration", "0.2", "--json", "--plot", str(tmp_path)]) == 0
    pngs = sorted(tmp_path.glob("*.png"))
    assert len(pngs) == 16
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)
    json.loads(capsys.readouterr().out)


@pytest.mark.parametrize(
    "args",
    [
        ["--reference", "x"],
        ["--duration", "-1"],
        ["--duration", "abc"],
        ["--law", "pid"],
        ["--tde-filter", "-1"],
        ["--plant", "windy"],
    ],
)
def test_bad_cli_input_exits_2(args: list[str], capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["sim", *args])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "error" in err and args[0] in err


def test_bad_cli_input_subprocess() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "duav", "sim", "--reference", "x"], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 2
    assert "--reference" in out.stderr and out.stdout == ""


def test_sim_settings_are_the_controllers_with_the_plants_servo_limits() -> None:
    s = sim_settings(plant_params("paper"))
    assert s.tde_filter_s == 1.0 and s.rudder_limit_deg == float("inf") and s.rudder_rate_limit_deg_s == float("inf")
    r = sim_settings(plant_params("realistic"))
    assert (r.rudder_limit_deg, r.rudder_rate_limit_deg_s) == (35.0, 400.0)


# A figure of the sweep is a sum over 20 000 samples of numpy, scipy (the ZOH's matrix exponential) and libm
# arithmetic. Another CPU takes other vector paths through the same BLAS and libm calls, another release rounds a
# last bit differently, and each such bit travels through the closed loop: measured between an older Intel machine
# and an AMD EPYC with newer numpy and scipy, the figures differ by 1e-15 to 1e-14 relative (e.g. 0.8704736885975197
# against 0.8704736885975122). The tolerance sits five orders above that and five below the 4 printed decimals.
RECORDING_REL = 1e-9
# The saturated share counts samples where a limit changed a command by more than half a wire quantum; a command
# within rounding of that edge may count on one machine and not on another: one sample of 20 000 either way.
SATURATED_SHARE_ABS = 1 / 20_000


@pytest.mark.parametrize(
    ("name", "kwargs"), [("paper", {}), ("wire", {"wire": True}), ("realistic", {"plant": "realistic"})]
)
def test_the_paper_sweep_equals_its_recording(name: str, kwargs: dict) -> None:
    """Every figure of the sweep is the one recorded before the architecture change, within ``RECORDING_REL`` (what
    another CPU and other library releases make of the same arithmetic); what is exact by construction (the
    horizon, whether a run diverged) is compared exactly."""
    recording = json.loads((DATA / f"sweep_{name}.json").read_text())
    params = plant_params(kwargs.get("plant", "paper"))
    result = report.sweep(
        ["tde-ismc", "smc"], list("abcd"), params, sim_settings(params), wire=kwargs.get("wire", False)
    )
    rows = report.result_rows(result.records)
    assert len(rows) == len(recording["results"]) == 8
    for got, want in zip(rows, recording["results"], strict=True):
        assert (got["reference"], got["law"]) == (want["reference"], want["law"])
        # the recording scored the measured yaw, with the true yaw's RMSE beside it
        assert got["rmse_measured"] == pytest.approx(want["rmse"], rel=RECORDING_REL)
        assert got["itae_measured"] == pytest.approx(want["itae"], rel=RECORDING_REL)
        assert got["rmse"] == pytest.approx(want["rmse_true"], rel=RECORDING_REL)
        assert got["control_tv"] == pytest.approx(want["control_tv"], rel=RECORDING_REL)
        assert got["saturated_share"] == pytest.approx(want["saturated_share"], abs=SATURATED_SHARE_ABS)
        assert (got["horizon_s"], got["diverged"]) == (want["horizon_s"], want["diverged"])
        if name == "paper":  # no IMU effects (quantisation, noise, delay): the true and the measured yaw are the same
            for key in ("itae", "iae", "max_abs_error"):
                assert got[key] == pytest.approx(want[key], rel=RECORDING_REL), key


def test_the_recording_tolerance_would_see_a_real_change() -> None:
    """The tolerance is no blanket: the smallest change a user could see in the table (a gain 0.1 % off) moves the
    figures by far more than ``RECORDING_REL``."""
    recording = json.loads((DATA / "sweep_paper.json").read_text())
    params = plant_params("paper")
    settings = sim_settings(params)
    nudged = report.sweep(["tde-ismc"], ["c"], params, replace(settings, k_n=settings.k_n * 1.001))
    got = report.result_rows(nudged.records)[0]
    want = next(r for r in recording["results"] if (r["reference"], r["law"]) == ("c", "tde-ismc"))
    assert got["rmse_measured"] != pytest.approx(want["rmse"], rel=RECORDING_REL)


def test_literal_eq6_is_a_bounded_relay_limit_cycle_at_5_hz() -> None:
    """Issue 10 item 12: eq. (6) to the letter does not oscillate with growing amplitude; its sign term drives a
    bounded relay limit cycle at about 5.03 Hz, amplitude about 1.24e5 deg (the README's account)."""
    rec = simulate(
        "tde-ismc", ["c"], plant_params("paper"), sim_settings(plant_params("paper"), tde_filter_s=0.0), duration_s=20.0
    )[0]
    u = rec.rudder_deg[:, 0]
    late, later = np.abs(u[12000:16000]).max(), np.abs(u[16000:20000]).max()
    assert later == pytest.approx(late, rel=0.01)  # settled, not growing
    assert later == pytest.approx(1.236e5, rel=0.02)
    spectrum = np.abs(np.fft.rfft(u[10000:] - u[10000:].mean()))
    f = np.fft.rfftfreq(10000, rec.dt_s)[int(np.argmax(spectrum))]
    assert 4.95 <= f <= 5.1, f
    page = (Path(__file__).resolve().parents[2] / "docs" / "paper.md").read_text()
    assert "growing amplitude" not in page and "bounded, not growing" in page


# --- the representation chosen by the batch ----------------------------------------------------------------------


def test_small_batches_run_on_floats_and_large_ones_on_arrays() -> None:
    assert on_floats(1) and on_floats(8) and on_floats(FLOAT_BATCH_MAX - 1)
    assert not on_floats(FLOAT_BATCH_MAX) and not on_floats(200)
    assert not on_floats(1, Faults(stuck_rudder=2))  # the four channels differ: the arrays' four-channel state


@pytest.mark.parametrize("law", LAW_NAMES)
@pytest.mark.parametrize(("plant", "wire"), [("paper", False), ("paper", True), ("realistic", False)])
def test_the_float_loop_equals_the_array_loop(law: str, plant: str, wire: bool) -> None:
    """The same law, limits and plant on floats (one vehicle per loop) and on arrays (the batch): the same figures
    within the recording's tolerance (the arrays' matrix products round differently in the last bit), the same
    commands where nothing rounds differently. Per-run true plants and the realistic IMU noise included."""
    params = plant_params(plant)
    specs = [get_reference(r) for r in "abcd"]
    faults = Faults(
        k_scale=np.array([1.0, 0.7, 1.3, 1.0]),
        q_scale=np.array([1.0, 1.2, 0.8, 1.0]),
        p_scale=np.array([1.0, 0.9, 1.1, 1.4]),
    )
    args = (law, specs, params, sim_settings(params))
    kw = {"n_steps": 3000, "wire": wire, "faults": faults}
    floats, arrays = closed_loop(*args, floats=True, **kw), closed_loop(*args, floats=False, **kw)  # type: ignore
    for b in range(4):
        got = metrics.compute(
            floats.yaw_ref_deg[:, b] - floats.yaw_meas_deg[:, b],
            floats.rudder_deg[:, b, None],
            floats.saturated[:, b],
            0.001,
        )
        want = metrics.compute(
            arrays.yaw_ref_deg[:, b] - arrays.yaw_meas_deg[:, b],
            arrays.rudder_deg[:, b, None],
            arrays.saturated[:, b],
            0.001,
        )
        for key, value in want.as_dict().items():
            assert getattr(got, key) == pytest.approx(value, rel=RECORDING_REL, abs=1e-12), (b, key)
    np.testing.assert_array_equal(floats.yaw_ref_deg, arrays.yaw_ref_deg)
    np.testing.assert_allclose(floats.yaw_true_deg, arrays.yaw_true_deg, rtol=1e-9, atol=1e-9)
    assert floats.saturated.dtype == arrays.saturated.dtype == np.bool_


def test_a_stuck_rudder_runs_on_arrays_and_a_diverging_run_on_floats_is_reported() -> None:
    stuck = simulate("tde-ismc", ["c"], plant_params("paper"), duration_s=0.5, faults=Faults(stuck_rudder=0))
    assert not stuck[0].diverged
    unlimited = plant_params("realistic", rudder_limit_deg=math.inf, rudder_rate_limit_deg_s=math.inf)
    diverged = simulate("smc", ["a"], unlimited, duration_s=4.0, faults=Faults(k_scale=-10.0))
    assert diverged[0].diverged  # on floats, through the realistic IMU


def test_the_crossover_benchmark_times_both_representations() -> None:
    """``duav bench --crossover``'s rows (a benchmark: only their shape is checked, never a time)."""
    from hil import bench

    rows = bench.crossover(sizes=(1, 3), laws=("smc",), plants=("paper",), n_steps=20, repeats=1)
    assert [(r["plant"], r["law"], r["batch"]) for r in rows] == [("paper", "smc", 1), ("paper", "smc", 3)]
    assert all(
        r["floats_us_per_step"] > 0 and r["arrays_us_per_step"] > 0 and r["arrays_over_floats"] > 0 for r in rows
    )
