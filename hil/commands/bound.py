"""``duav bound``: the best command any controller could send for a reference, and each law as a multiple of it."""

from __future__ import annotations

import argparse
import sys

from firmware_py.argtypes import choices_or_all, number
from firmware_py.control.references import REFERENCE_NAMES
from firmware_py.wire.messages import LAW_NAMES
from hil.commands import add_reference_source
from hil.plant import PLANT_NAMES

HELP = "the lower bound: the best command for a reference under the servo's limits, and laws against it"


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "bound",
        help=HELP,
        description="Solve, as a quadratic programme on the exact plant, the best rudder command for a reference "
        "known in advance (the command held for 10 ms, the servo's deflection and slew limits, the rudder lag; the "
        "IMU noise, the feedback delay and the wire are left out: a lower bound), and print its RMSE, control TV "
        "and saturated share. With --law, each law is simulated and shown as a multiple of the bound computed at "
        "the law's own control TV.",
    )
    p.add_argument("--plant", choices=PLANT_NAMES, default="realistic", help="plant (default: realistic)")
    p.add_argument(
        "--reference",
        type=choices_or_all(REFERENCE_NAMES),
        default=list(REFERENCE_NAMES),
        help="a, b, c, d, a comma list, or all (default: all)",
    )
    p.add_argument(
        "--tv-budget",
        type=number(1e-3, 1e9, unit="deg"),
        metavar="DEG",
        help="hold the bound's control TV (four rudders) to at most DEG (default: no budget)",
    )
    p.add_argument(
        "--law",
        type=choices_or_all(LAW_NAMES),
        default=[],
        help="simulate these laws (a comma list, or all) and show each against the bound at its own TV",
    )
    add_reference_source(p, "generated")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", metavar="DIR", help="write bound_<ref>.png (yaw and command, the laws beside) to DIR")
    p.set_defaults(func=_do_bound)


def _do_bound(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    import numpy as np

    from firmware_py.control.references import evaluate, get_reference
    from hil.bound import ratio, solve
    from hil.plant import plant_params
    from hil.progress import Progress
    from hil.sim import simulate

    params = plant_params(args.plant)
    bar = Progress(
        None if args.json and not sys.stderr.isatty() else sys.stderr,
        "bound",
        len(args.reference) * (1 + 2 * len(args.law)),
    )
    rows: list[dict[str, object]] = []
    step = 0
    for ref in args.reference:
        spec = get_reference(ref)
        t = np.arange(round(spec.horizon_s / 0.001)) * 0.001
        still = float(np.sqrt(np.mean(np.square(evaluate(spec, t)[0]))))  # the RMSE of not moving at all
        bound = solve(spec, params, plant=args.plant, tv_budget_deg=args.tv_budget)
        bar.part(step, f"bound ({ref})")(1.0)
        step += 1
        row: dict[str, object] = {**bound.as_dict(), "not_moving_rmse_deg": still, "laws": []}
        runs = []
        for law in args.law:
            (run,) = simulate(
                law, [spec], params, reference_source=args.reference_source, progress=bar.part(step, f"{law} ({ref})")
            )
            step += 1
            m = run.metrics()
            at_tv = solve(spec, params, plant=args.plant, tv_budget_deg=m.control_tv)
            bar.part(step, f"bound at {law}'s TV ({ref})")(1.0)
            step += 1
            row["laws"].append(
                {
                    "law": law,
                    "rmse_deg": m.rmse,
                    "control_tv_deg": m.control_tv,  # type: ignore[union-attr]
                    "saturated_share": m.saturated_share,
                    "bound_at_tv_rmse_deg": at_tv.metrics.rmse,
                    "ratio": ratio(m.rmse, at_tv),
                    "worse_than_not_moving": m.rmse > still,
                }
            )
            runs.append(run)
        rows.append(row)
        if args.plot:
            from hil.plots import bound_figure

            print(f"wrote {bound_figure(bound, runs, Path(args.plot))}", file=sys.stderr)
    if args.json:
        print(json.dumps({"plant": args.plant, "reference_source": args.reference_source, "bounds": rows}))
        return 0
    print(
        f"plant {args.plant}: the best 10 ms-held command, exact plant, servo limits, no noise, no delay "
        f"({'no TV budget' if args.tv_budget is None else f'TV budget {args.tv_budget:g} deg'})"
    )
    print(f"{'ref':4s}{'RMSE bound':>11s}{'ctrl TV':>10s}{'sat':>6s}{'not moving':>12s}")
    for row in rows:
        print(
            f"{row['reference']:4s}{row['rmse_deg']:11.3f}{row['control_tv_deg']:10.0f}"
            f"{row['saturated_share']:6.2f}{row['not_moving_rmse_deg']:12.2f}"
        )
    if args.law:
        print(f"\nlaws ({args.reference_source} reference), each against the bound at its own control TV:")
        print(f"{'ref':4s}{'law':18s}{'RMSE':>9s}{'ctrl TV':>9s}{'sat':>6s}{'bound@TV':>10s}{'ratio':>8s}")
        for row in rows:
            for lw in row["laws"]:  # type: ignore[attr-defined]
                flag = "  worse than not moving" if lw["worse_than_not_moving"] else ""
                print(
                    f"{row['reference']:4s}{lw['law']:18s}{lw['rmse_deg']:9.3f}{lw['control_tv_deg']:9.0f}"
                    f"{lw['saturated_share']:6.2f}{lw['bound_at_tv_rmse_deg']:10.3f}{lw['ratio']:7.2f}x{flag}"
                )
    print("units: RMSE deg (true yaw); ctrl TV deg (four rudders); sat: share of samples a limit held the command")
    return 0
