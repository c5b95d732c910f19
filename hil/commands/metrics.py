"""``duav metrics LOG``: the report of ``duav hil`` from any recording of a run (e.g. ``candump -L``)."""

from __future__ import annotations

import argparse

from firmware_py.argtypes import number

HELP = "score a recorded run from its candump log"


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "metrics", help=HELP, description="The same report as duav hil, from any candump -L log of a run."
    )
    p.add_argument(
        "log", metavar="LOG", help="candump -L log (or .asc, .blf, .csv, .trc); exit 2 if it holds no readable frame"
    )
    p.add_argument(
        "--rate-hz",
        type=number(1, 10000, unit="Hz"),
        default=1000.0,
        metavar="HZ",
        help="the run's rate [Hz] (default: 1000)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_do_metrics)


def _do_metrics(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from hil.busmetrics import score_log

    report = score_log(Path(args.log), args.rate_hz)  # a log without one readable frame: ValueError, exit 2
    print(json.dumps(report.as_dict()) if args.json else report.text())
    return 0
