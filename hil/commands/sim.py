"""``duav sim``: the paper's comparison without a bus (Tables 1-2, Figs. 3-18), as a table, JSON or figures."""

from __future__ import annotations

import argparse
import sys

from firmware_py.argtypes import choices_or_all, number
from firmware_py.commands.controller import add_wire_arguments
from firmware_py.control.references import REFERENCE_NAMES
from firmware_py.wire.messages import LAW_NAMES
from hil.commands import add_reference_source
from hil.plant import PLANT_NAMES

HELP = "simulate the laws on the paper's references without a bus (Tables 1–2, Figs. 3–18)"
PAPER_LAWS = ("tde-ismc", "smc")
DT_S = 0.001
MAX_DURATION_S = 3600.0  # one simulated hour: 3.6 M samples per run, about 30 MB of history per reference


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sim",
        help=HELP,
        description="Run the laws with unchanged gains on the references (a)-(d) and print RMSE, ITAE, IAE, "
        "max |e|, control total variation and saturated share beside the paper's Tables 1-2.",
    )
    p.add_argument(
        "--reference",
        type=choices_or_all(REFERENCE_NAMES),
        default=list(REFERENCE_NAMES),
        help="a, b, c, d, a comma list, or all (default: all)",
    )
    p.add_argument(
        "--law",
        type=choices_or_all(LAW_NAMES),
        default=list(PAPER_LAWS),
        help=f"{', '.join(LAW_NAMES)}, a comma list, or all (default: the paper's {', '.join(PAPER_LAWS)})",
    )
    p.add_argument("--plant", choices=PLANT_NAMES, default="paper", help="plant (default: paper)")
    p.add_argument(
        "--duration",
        type=number(DT_S, MAX_DURATION_S, unit="s"),
        metavar="S",
        help=f"horizon in s, from one sample ({DT_S:g}) to {MAX_DURATION_S:g} (default: each reference's own)",
    )
    p.add_argument(
        "--lag", choices=("actuator", "sensor", "none"), help="where the 1/(s+1) lag sits (default: actuator)"
    )
    p.add_argument(
        "--tde-filter",
        type=number(0, 1000, unit="s"),
        metavar="S",
        help="TDE estimate low-pass time constant in s; 0 = eq. (6) literally (default: 1.0)",
    )
    p.add_argument(
        "--gain-units",
        choices=("rad", "deg"),
        default="rad",
        help="read the paper's switching gains K_sigma, K_dot in rad/s² (default) or deg/s²",
    )
    p.add_argument(
        "--rate-hz",
        type=number(1, 10000, unit="Hz"),
        default=1 / DT_S,
        metavar="HZ",
        help=f"sample rate of the controller and the plant (default: {1 / DT_S:g}, the paper's 1 ms)",
    )
    p.add_argument(
        "--wire",
        action="store_true",
        help="apply the CAN resolutions exactly as the codec does (what a lockstep HIL run sees)",
    )
    add_reference_source(p)
    add_wire_arguments(p)
    p.add_argument(
        "--bound",
        action="store_true",
        help="also each run's RMSE as a multiple of the bound at its own control TV (duav bound; a QP per "
        "run, about a second each)",
    )
    p.add_argument("--plot", metavar="DIR", help="write the PNG figures (tracking, error, rudder_cmd) to DIR")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object instead of the table")
    p.set_defaults(func=_do_sim)


def _do_sim(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from firmware_py.control.laws import paper_gains
    from hil import report
    from hil.plant import plant_params
    from hil.sim import sim_settings

    params = plant_params(args.plant, **({"lag_placement": args.lag} if args.lag else {}))
    tde_gains, smc_gains = paper_gains(args.gain_units)
    overrides = {"k_sigma": tde_gains.k_sigma, "k_dot": smc_gains.k_dot}
    if args.tde_filter is not None:
        overrides["tde_filter_s"] = args.tde_filter
    for link in ("actuators", "attitude"):  # the DroneCAN profile's float16 (with --wire)
        if getattr(args, link) is not None:
            overrides[link] = getattr(args, link)
    settings = sim_settings(params, **overrides)
    result = report.sweep(
        args.law,
        args.reference,
        params,
        settings,
        duration_s=args.duration,
        wire=args.wire,
        dt_s=1 / args.rate_hz,
        progress=None if args.json else sys.stderr,
        reference_source=args.reference_source,
    )
    described = {
        "plant": args.plant,
        "lag": params.lag_placement,
        "lag_time_constant_s": params.lag_time_constant_s,
        "tde_filter_s": settings.tde_filter_s,
        "gain_units": args.gain_units,
        "wire": args.wire,
        "actuators": settings.actuators,
        "attitude": settings.attitude,
        "dt_s": 1 / args.rate_hz,
        "reference_source": args.reference_source,
    }
    against = report.bounds(result.records, params) if args.bound else None
    if args.json:
        doc = json.loads(report.as_json(result, described))
        if against is not None:
            doc["bounds"] = against
        print(json.dumps(doc))
    else:
        print(report.table(result))
        if against is not None:
            print(report.bounds_table(against))
    if args.plot:
        from hil.plots import sim_figures

        written = sim_figures(result.records, Path(args.plot))
        print(f"wrote {len(written)} figures to {args.plot}", file=sys.stderr)
    return 0
