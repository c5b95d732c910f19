"""``duav robustness``: Monte Carlo over the true plant (K, Q, P each scaled), the laws unchanged."""

from __future__ import annotations

import argparse
import sys

from firmware_py.argtypes import choices_or_all, number
from firmware_py.control.references import REFERENCE_NAMES
from firmware_py.wire.messages import LAW_NAMES
from hil.commands import add_reference_source
from hil.plant import PLANT_NAMES

HELP = "Monte Carlo robustness: each law on true plants whose K, Q, P are scaled at random"


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "robustness",
        help=HELP,
        description="Draw the true plant's K, Q and P each from U[1 - spread, 1 + spread] times the nominal value "
        "(the controller keeps the nominal model), run the law on every draw, and report how many diverged, the "
        "share of draws that track (RMSE below the reference's own RMS), and percentiles of the RMSE (true yaw), "
        "the control total variation and the saturated share.",
    )
    p.add_argument(
        "--law",
        type=choices_or_all(LAW_NAMES),
        default=["tde-ismc-smooth"],
        help=f"{', '.join(LAW_NAMES)}, a comma list, or all (default: tde-ismc-smooth)",
    )
    p.add_argument("--plant", choices=PLANT_NAMES, default="realistic", help="plant (default: realistic)")
    p.add_argument("--reference", choices=REFERENCE_NAMES, default="c", help="reference (default: c)")
    p.add_argument(
        "--draws", type=number(1, 100000, integer=True), default=200, metavar="N", help="number of draws (default: 200)"
    )
    p.add_argument(
        "--seed",
        type=number(0, 2**32 - 1, integer=True),
        default=0,
        metavar="S",
        help="seed of the draws and of the sensor noise (default: 0)",
    )
    p.add_argument(
        "--spread",
        type=number(0, 0.95, unit="(relative)"),
        default=0.5,
        metavar="X",
        help="half-width of the uniform scale around 1, 0 to 0.95 (default: 0.5, i.e. ±50 %%)",
    )
    add_reference_source(p)
    p.add_argument(
        "--bound",
        action="store_true",
        help="also the RMSE percentiles as multiples of the bound (duav bound) on the nominal plant at the "
        "law's median control TV",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object (a list of them for several laws)")
    p.add_argument("--plot", metavar="DIR", help="write an RMSE histogram per law (robustness_<law>.png) to DIR")
    p.set_defaults(func=_do_robustness)


def _do_robustness(args: argparse.Namespace) -> int:
    import json
    import time
    from pathlib import Path

    import numpy as np

    from hil.progress import Progress
    from hil.robustness import robustness

    bar = Progress(None if args.json and not sys.stderr.isatty() else sys.stderr, "robustness", len(args.law))
    results = []
    for i, law in enumerate(args.law):
        t0 = time.perf_counter()
        results.append(
            robustness(
                law,
                args.plant,
                args.reference,
                draws=args.draws,
                seed=args.seed,
                spread=args.spread,
                progress=bar.part(i, law),
                reference_source=args.reference_source,
            )
        )
        print(f"{law}: {args.draws} draws in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    if args.bound:
        from firmware_py.control.references import get_reference
        from hil.bound import solve
        from hil.plant import plant_params

        for r in results:
            tv = float(np.median(r.control_tv_deg))
            b = solve(get_reference(args.reference), plant_params(args.plant), tv_budget_deg=tv)
            r.bound_rmse_deg = b.metrics.rmse
    if args.json:
        objects = [r.as_dict() for r in results]
        print(json.dumps(objects[0] if len(objects) == 1 else objects))
    else:
        print(
            f"plant {args.plant}, reference {args.reference}, K, Q, P each x U[{1 - args.spread:g}, "
            f"{1 + args.spread:g}], seed {args.seed}; RMSE on the true yaw"
        )
        for r in results:
            print(r.text())
    if args.plot:
        from hil.plots import robustness_histograms

        for path in robustness_histograms(results, Path(args.plot)):
            print(f"wrote {path}", file=sys.stderr)
    return 0
