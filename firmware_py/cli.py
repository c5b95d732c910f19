"""``duav``: the command line. A thin shell: it parses, validates and wires; the work is in the modules."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from firmware_py.laws import LAW_NAMES

REFERENCE_CHOICES = ("a", "b", "c", "d")


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value > 0 or value != value or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def _non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


def _choices_or_all(choices: Sequence[str]):  # noqa: ANN202
    def parse(text: str) -> list[str]:
        if text == "all":
            return list(choices)
        items = [t.strip() for t in text.split(",") if t.strip()]
        bad = [t for t in items if t not in choices]
        if bad or not items:
            raise argparse.ArgumentTypeError(f"choose from {', '.join(choices)} or all (comma-separated), got {text!r}")
        return items
    return parse


def add_sim(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sim",
        help="simulate both laws on the paper's references without a bus (Tables 1–2, Figs. 3–18)",
        description="Run TDE-ISMC and SMC with unchanged gains on the references (a)-(d) and print RMSE, "
        "ITAE, IAE, max |e|, control total variation and saturated share beside the paper's Tables 1-2.",
    )
    p.add_argument("--reference", type=_choices_or_all(REFERENCE_CHOICES), default=list(REFERENCE_CHOICES),
                   help="a, b, c, d, a comma list, or all (default: all)")
    p.add_argument("--law", type=_choices_or_all(LAW_NAMES), default=list(LAW_NAMES),
                   help="tde-ismc, smc or all (default: all)")
    p.add_argument("--plant", choices=("paper", "realistic"), default="paper", help="plant profile (default: paper)")
    p.add_argument("--duration", type=_positive, metavar="S", help="horizon in s (default: each reference's own)")
    p.add_argument("--lag", choices=("actuator", "sensor", "none"), help="where the 1/(s+1) lag sits (default: actuator)")
    p.add_argument("--tde-filter", type=_non_negative, metavar="S",
                   help="TDE estimate low-pass time constant in s; 0 = eq. (6) literally (default: 1.0)")
    p.add_argument("--gain-units", choices=("rad", "deg"), default="rad",
                   help="read the paper's switching gains K_sigma, K_dot in rad/s² (default) or deg/s²")
    p.add_argument("--wire", action="store_true",
                   help="apply the CAN resolutions exactly as the codec does (what a lockstep HIL run sees)")
    p.add_argument("--plot", metavar="DIR", help="write the PNG figures (tracking, error, rudder_cmd) to DIR")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object instead of the table")
    p.set_defaults(func=run_sim)


def run_sim(args: argparse.Namespace) -> int:
    from pathlib import Path

    from firmware_py.laws import paper_gains
    from firmware_py.safety import RudderLimits
    from hil import report
    from hil.plant import profile
    from hil.sim import ControllerConfig

    overrides = {"lag_placement": args.lag} if args.lag else {}
    params = profile(args.plant, **overrides)
    limits = RudderLimits(params.rudder_limit_deg, params.rudder_rate_limit_deg_s)
    tde_gains, smc_gains = paper_gains(args.gain_units)
    controller = ControllerConfig(limits=limits, tde_ismc_gains=tde_gains, smc_gains=smc_gains,
                                  **({"tde_filter_s": args.tde_filter} if args.tde_filter is not None else {}))
    result = report.sweep(args.law, args.reference, params, controller, duration_s=args.duration,
                          wire=args.wire, progress=None if args.json else sys.stderr)
    settings = {"plant": args.plant, "lag": params.lag_placement, "lag_time_constant_s": params.lag_time_constant_s,
                "tde_filter_s": controller.tde_filter_s, "gain_units": args.gain_units, "wire": args.wire,
                "dt_s": 0.001}
    if args.json:
        print(report.as_json(result, settings))
    else:
        print(report.table(result))
    if args.plot:
        written = report.plot(result.records, Path(args.plot))
        print(f"wrote {len(written)} figures to {args.plot}", file=sys.stderr)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="duav",
        description="Yaw controller of a single ducted-fan UAV (TDE-ISMC / SMC) as a CAN-bus actuator "
        "controller, with a hardware-in-the-loop plant node.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    add_sim(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ValueError as exc:
        print(f"duav {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
