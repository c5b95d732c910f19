"""``duav sim``: run the paper's comparison and present it (table, JSON, PNG figures)."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TextIO

from firmware_py.config import ControllerSettings
from firmware_py.control.references import REFERENCES
from hil.metrics import UNITS
from hil.plant import PlantParams
from hil.progress import Progress
from hil.sim import RunRecord, simulate

# The paper's Tables 1 and 2 (RMSE and ITAE per reference and law).
PAPER = {
    "tde-ismc": {"a": (0.5223, 0.0254), "b": (0.5226, 0.0252), "c": (1.0319, 0.0465), "d": (4.2562, 0.1311)},
    "smc": {"a": (0.9967, 0.0384), "b": (2.5176, 0.0825), "c": (24.6861, 1.3234), "d": (37.5185, 2.0241)},
}


@dataclass(frozen=True)
class SweepResult:
    records: list[RunRecord]
    wall_s: float
    steps: int

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.wall_s if self.wall_s > 0 else math.inf


def sweep(
    laws: Sequence[str],
    references: Sequence[str],
    params: PlantParams,
    settings: ControllerSettings,
    *,
    duration_s: float | None = None,
    wire: bool = False,
    dt_s: float = 0.001,
    progress: TextIO | None = None,
    reference_source: str = "setpoint",
) -> SweepResult:
    """Each law on all references with unchanged gains; ``progress`` gets a progress bar (or lines in a log).

    ``wall_s`` is the sweep itself: the discretisation's library (``scipy.linalg``, about 0.3 s to import) is loaded
    before the clock starts, as start-up (the whole process is timed from outside)."""
    import scipy.linalg  # noqa: F401  (hil.plant imports it where it discretises, once per process)

    t0 = time.perf_counter()
    records: list[RunRecord] = []
    bar = Progress(progress, "simulating", len(laws))
    for i, law in enumerate(laws):
        records += simulate(
            law,
            references,
            params,
            settings,
            dt_s=dt_s,
            duration_s=duration_s,
            wire=wire,
            progress=bar.part(i, law),
            reference_source=reference_source,
        )
    wall = time.perf_counter() - t0
    return SweepResult(records, wall, sum(len(r.t_s) for r in records))


def _num(x: float) -> float | None:
    return x if math.isfinite(x) else None


def result_rows(records: Sequence[RunRecord]) -> list[dict[str, object]]:
    rows = []
    for r in records:
        m, seen = r.metrics("true"), r.metrics("measured")
        rows.append(
            {
                "reference": r.reference,
                "law": r.law,
                "rmse": _num(m.rmse),
                "itae": _num(m.itae),
                "iae": _num(m.iae),
                "max_abs_error": _num(m.max_abs_error),
                "control_tv": _num(m.control_tv),
                "saturated_share": m.saturated_share,
                "horizon_s": m.horizon_s,
                "rmse_measured": _num(seen.rmse),
                "itae_measured": _num(seen.itae),
                "iae_measured": _num(seen.iae),
                "max_abs_error_measured": _num(seen.max_abs_error),
                "diverged": r.diverged,
            }
        )
    return rows


def as_json(result: SweepResult, settings: dict[str, object]) -> str:
    paper = {law: {ref: {"rmse": v[0], "itae": v[1]} for ref, v in refs.items()} for law, refs in PAPER.items()}
    units = dict(
        UNITS,
        rmse="deg (true yaw)",
        rmse_measured="deg (the yaw the IMU reports: what crosses the bus)",
        itae_measured="deg*s^2 (the yaw the IMU reports)",
        iae_measured="deg*s (the yaw the IMU reports)",
        max_abs_error_measured="deg (the yaw the IMU reports)",
    )
    return json.dumps(
        {
            "results": result_rows(result.records),
            "paper": paper,
            "units": units,
            "settings": settings,
            "benchmark": {"wall_s": result.wall_s, "steps": result.steps, "steps_per_s": result.steps_per_s},
        }
    )


def table(result: SweepResult) -> str:
    head = (
        f"{'ref':3s} {'law':15s} {'RMSE':>9s} {'paper':>8s} {'ITAE':>10s} {'paper':>8s} {'IAE':>9s} "
        f"{'max|e|':>8s} {'ctrl TV':>10s} {'sat':>5s} {'RMSE IMU':>9s}  diverged"
    )
    lines = [head, "-" * len(head)]
    for row in result_rows(result.records):
        p = PAPER.get(str(row["law"]), {}).get(str(row["reference"]))

        def f(x: object, w: int, d: int) -> str:
            return f"{x:{w}.{d}f}" if isinstance(x, float) else f"{'-':>{w}s}"

        lines.append(
            f"{row['reference']!s:3s} {row['law']!s:15s} {f(row['rmse'], 9, 4)} {f(p and p[0], 8, 4)} "
            f"{f(row['itae'], 10, 2)} {f(p and p[1], 8, 4)} {f(row['iae'], 9, 3)} {f(row['max_abs_error'], 8, 3)} "
            f"{f(row['control_tv'], 10, 1)} {row['saturated_share']:5.2f} {f(row['rmse_measured'], 9, 4)}  "
            f"{'YES' if row['diverged'] else 'no'}"
        )
    lines.append(
        "units: RMSE, max|e| deg; ITAE deg*s^2; IAE deg*s; ctrl TV deg (4 rudders); sat = share of samples; "
        "RMSE, ITAE, IAE, max|e| on the true yaw, RMSE IMU on the yaw the IMU reports"
    )
    lines.append(
        f"{len(result.records)} runs, {result.steps} steps in {result.wall_s:.3f} s ({result.steps_per_s:,.0f} steps/s)"
    )
    return "\n".join(lines)


def bounds(records: Sequence[RunRecord], params: PlantParams) -> list[dict[str, object]]:
    """Each run against the bound (``hil.bound``) on its plant, computed at the run's own control TV."""
    from firmware_py.control.references import get_reference
    from hil.bound import ratio, solve

    out = []
    for r in records:
        m = r.metrics()
        b = solve(get_reference(r.reference), params, tv_budget_deg=m.control_tv, horizon_s=m.horizon_s)
        out.append(
            {
                "reference": r.reference,
                "law": r.law,
                "rmse": m.rmse,
                "control_tv": m.control_tv,
                "bound_rmse": b.metrics.rmse,
                "ratio": _num(ratio(m.rmse, b)),
            }
        )
    return out


def bounds_table(rows: Sequence[dict[str, object]]) -> str:
    lines = [
        "each run against the bound at its own control TV (duav bound; exact plant, no noise, no delay):",
        f"{'ref':3s} {'law':15s} {'RMSE':>9s} {'bound':>9s} {'x bound':>8s}",
    ]
    for row in rows:
        ratio = row["ratio"]
        lines.append(
            f"{row['reference']!s:3s} {row['law']!s:15s} {row['rmse']:9.4f} {row['bound_rmse']:9.4f} "
            f"{f'{ratio:7.2f}x' if isinstance(ratio, float) else '      -'}"
        )
    return "\n".join(lines)


def references_table() -> str:
    lines = [
        "| ref | kind | amplitude [deg] | period [s] | frequency [Hz] | ramp [s] | horizon [s] | note |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for s in REFERENCES.values():
        ramp = f"{s.ramp_s:g}" if s.kind == "trapezium" else "-"
        lines.append(
            f"| {s.name} | {s.kind} | {s.amplitude_deg:g} | {s.period_s:g} | {s.frequency_hz:g} | {ramp} | "
            f"{s.horizon_s:g} | {s.description} |"
        )
    return "\n".join(lines)
