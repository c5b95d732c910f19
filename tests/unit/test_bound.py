"""duav bound (issue 21): the best held command for a reference on the exact plant, a lower bound on every law."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from firmware_py.control.references import get_reference
from hil import bound
from hil.plant import plant_params
from hil.sim import simulate

ROOT = Path(__file__).resolve().parents[2]
REALISTIC = plant_params("realistic")


@pytest.mark.parametrize(
    ("ref", "tv", "want"), [("a", 1544.1, 0.79), ("b", 898.2, 8.61), ("c", 584.4, 0.34), ("d", 2939.3, 8.71)]
)
def test_the_bound_of_the_issue(ref: str, tv: float, want: float) -> None:
    """Issue 21's table: the bound at tde-ismc-smooth's TV (as measured when the issue was written, 2 decimals)."""
    b = bound.solve(get_reference(ref), REALISTIC, tv_budget_deg=tv)
    assert b.metrics.rmse == pytest.approx(want, abs=0.015)  # the issue printed 2 decimals (b: 8.621 here)
    assert b.metrics.control_tv <= tv * (1 + 1e-6)
    assert np.max(np.abs(b.command_deg)) <= 35.0 + 1e-6
    assert np.max(np.abs(np.diff(np.r_[0.0, b.command_deg]))) <= 400.0 * 0.01 + 1e-6  # one 10 ms block's slew


def test_a_tighter_budget_never_tracks_better() -> None:
    spec = get_reference("c")
    rmse = [bound.solve(spec, REALISTIC, tv_budget_deg=tv).metrics.rmse for tv in (150.0, 300.0, 600.0, None)]
    assert all(a >= b - 1e-9 for a, b in itertools.pairwise(rmse)), rmse
    assert rmse[0] > 1.5 * rmse[-1]  # the budget binds


@pytest.mark.parametrize("law", ["tde-ismc-smooth", "tde-preview"])
def test_no_law_beats_the_bound_at_its_own_tv(law: str) -> None:
    """A lower bound indeed: on the plant the bound assumes (ideal sensor), each law's RMSE is above the bound
    computed at that law's own control TV, the preview law's too though it knows the reference as well."""
    ideal = bound.ideal_sensor(REALISTIC)
    (run,) = simulate(law, ["c"], ideal, reference_source="generated")
    m = run.metrics()
    b = bound.solve(get_reference("c"), ideal, tv_budget_deg=m.control_tv)
    assert b.metrics.rmse <= m.rmse and bound.ratio(m.rmse, b) >= 1.0


def test_bad_input_is_refused() -> None:
    with pytest.raises(ValueError, match="TV budget"):
        bound.solve(get_reference("c"), REALISTIC, tv_budget_deg=0.0)
    with pytest.raises(ValueError, match="whole number"):
        bound.solve(get_reference("c"), REALISTIC, block_s=0.0105)


def test_duav_bound_json_and_errors(tmp_path: Path) -> None:
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "duav",
            "bound",
            "--reference",
            "d",
            "--tv-budget",
            "1000",
            "--law",
            "tde-ismc-smooth",
            "--json",
            "--plot",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    doc = json.loads(out.stdout)
    (row,) = doc["bounds"]
    assert row["reference"] == "d" and row["tv_budget_deg"] == 1000.0 and row["control_tv_deg"] <= 1000.0 + 1e-3
    assert row["not_moving_rmse_deg"] == pytest.approx(30 / np.sqrt(2), rel=1e-3)
    (law,) = row["laws"]
    assert law["law"] == "tde-ismc-smooth" and law["ratio"] == pytest.approx(
        law["rmse_deg"] / law["bound_at_tv_rmse_deg"]
    )
    assert law["worse_than_not_moving"] is True  # the smooth law on (d): saturated and half a period behind
    assert (tmp_path / "bound_d.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = subprocess.run(
        [sys.executable, "-m", "duav", "bound", "--tv-budget", "-3"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert bad.returncode == 2 and "--tv-budget" in bad.stderr
