"""Issue 11's acceptance on the realistic plant: each smooth law against the paper law of its family, in one run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from hil import report
from hil.plant import plant_params
from hil.robustness import robustness
from hil.sim import sim_settings

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def realistic() -> dict[tuple[str, str], dict]:
    params = plant_params("realistic")
    result = report.sweep(
        ["tde-ismc", "smc", "tde-ismc-smooth", "smc-smooth"], list("abcd"), params, sim_settings(params)
    )
    return {(r["law"], r["reference"]): r for r in report.result_rows(result.records)}


@pytest.mark.parametrize(("smooth", "paper"), [("tde-ismc-smooth", "tde-ismc"), ("smc-smooth", "smc")])
def test_smooth_laws_meet_the_targets(realistic: dict, smooth: str, paper: str) -> None:
    for ref, sat_max, rmse_factor in (("a", 0.05, 1.0), ("c", 0.05, 1.0), ("b", 0.10, 1.05)):
        new, old = realistic[(smooth, ref)], realistic[(paper, ref)]
        assert new["saturated_share"] <= sat_max, (smooth, ref, new["saturated_share"])
        assert new["rmse"] <= rmse_factor * old["rmse"], (smooth, ref, new["rmse"], old["rmse"])
        # halving the TV is the measure against TDE-ISMC; paper SMC sits pinned at the limits, so there its TV
        # understates its chattering and the smooth law must merely not exceed it
        tv_max = 0.5 * old["control_tv"] if paper == "tde-ismc" else old["control_tv"]
        assert new["control_tv"] <= tv_max, (smooth, ref, new["control_tv"], old["control_tv"])
    assert not any(realistic[(law, ref)]["diverged"] for law in (smooth, paper) for ref in "abcd")


def test_paper_laws_chatter_at_the_limits_as_the_issue_measured(realistic: dict) -> None:
    """The starting point: the paper laws hold the rudders at a limit (nearly) all the time."""
    for ref in "abc":
        assert realistic[("tde-ismc", ref)]["saturated_share"] > 0.99
        assert realistic[("smc", ref)]["saturated_share"] > 0.98


@pytest.mark.parametrize(
    ("law", "seed"), [("tde-ismc-smooth", 0), ("tde-ismc-smooth", 3), ("tde-ismc-smooth", 7), ("smc-smooth", 0)]
)
def test_robustness_of_the_smooth_laws(law: str, seed: int) -> None:
    """200 draws of K, Q, P each in [0.5, 1.5] x nominal: none diverges, all track, p95 RMSE <= 2 deg, on every
    seed tried (README: seeds 0-4)."""
    r = robustness(law, "realistic", "c", draws=200, seed=seed, spread=0.5).as_dict()
    assert r["diverged"] == 0 and r["tracking_share"] == 1.0
    assert r["rmse"]["p95"] <= 2.0, r["rmse"]  # type: ignore[index]


def test_duav_robustness_json_and_plot(tmp_path: Path) -> None:
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "duav",
            "robustness",
            "--law",
            "tde-ismc-smooth,smc",
            "--draws",
            "8",
            "--json",
            "--plot",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    docs = json.loads(out.stdout)
    assert [d["law"] for d in docs] == ["tde-ismc-smooth", "smc"]
    keys = {
        "law",
        "plant",
        "reference",
        "draws",
        "seed",
        "spread",
        "diverged",
        "tracking_share",
        "rmse",
        "control_tv",
        "saturated_share",
    }
    for d in docs:
        assert set(d) == keys and set(d["rmse"]) == {"p5", "p50", "p95", "max"} and d["draws"] == 8
        assert set(d["control_tv"]) == set(d["saturated_share"]) == {"p50", "p95"}
    assert sorted(p.name for p in tmp_path.glob("*.png")) == ["robustness_smc.png", "robustness_tde-ismc-smooth.png"]
    bad = subprocess.run(
        [sys.executable, "-m", "duav", "robustness", "--spread", "1.5"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert bad.returncode == 2 and "--spread" in bad.stderr
