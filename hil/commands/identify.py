"""``duav identify``: the vehicle's model of eq. (1) from a recorded excitation run, and the controller configured
from it; ``--monte-carlo N``: the acceptance campaign on seeded true plants."""

from __future__ import annotations

import argparse
import sys

from firmware_py.argtypes import number

HELP = "identify K, Q, P, the rudder lag, the feedback delay and the IMU noise from a recorded excitation run"


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "identify",
        help=HELP,
        description="Fit eq. (1) (psi'' = K delta + Q psi' + P psi, summed over the four rudders, delta the rudder "
        "command through the lag 1/(T_delta s + 1)) to the RUDDER_CMD sent and the YAW_FEEDBACK received in LOG "
        "(candump -L .log, .asc, .blf, .trc, .csv): output error with scipy.optimize.least_squares on the exact "
        "zero-order-hold model, the integer feedback delay searched; each parameter with its standard error, the "
        "IMU noise, and the variance accounted for of the predicted yaw rate on held-out blocks. The window: the "
        "excitation CTRL_STATUS reports (SYSID_ACTIVE, e.g. from duav hil --sysid ... --log run.log) and the "
        "tracking around it, or the whole log when it has no CTRL_STATUS. A log without an excitation, without "
        "RUDDER_CMD or YAW_FEEDBACK, or too short is refused (exit 2) naming what is missing.",
    )
    p.add_argument("log", nargs="?", metavar="LOG", help="the recording (not with --monte-carlo)")
    p.add_argument(
        "--rate-hz",
        type=number(0, 100000, low_open=True, unit="Hz"),
        metavar="HZ",
        help="sample rate (default: from PLANT_STATUS in lockstep, else from the feedback timestamps)",
    )
    p.add_argument(
        "--max-delay",
        type=number(0, 100, integer=True),
        default=10,
        metavar="N",
        help="largest feedback delay searched [samples] (default: 10)",
    )
    p.add_argument(
        "--json",
        action="store_true",
        help="print one JSON object: k, q, p, rudder_lag_s (each value "
        "and stderr), delay_samples, yaw_noise_deg, yaw_rate_noise_deg_s, validation, ...",
    )
    p.add_argument(
        "--plot",
        metavar="DIR",
        help="write identify_output.png (measured against predicted yaw and "
        "yaw rate, held-out blocks shaded) and identify_frequency.png (the identified frequency response "
        "beside the one measured from the log) to DIR",
    )
    p.add_argument(
        "--write-config",
        metavar="FILE.toml",
        help="write a controller configuration with the nominal "
        "model ([model]) and the smooth laws' design inputs ([smooth]) from the estimate (duav controller "
        "--check-config FILE checks it, --config FILE flies with it)",
    )
    p.add_argument(
        "--monte-carlo",
        type=number(0, 10000, integer=True),
        metavar="N",
        help="instead of a log: the acceptance campaign on the simulator, the nominal realistic plant and N "
        "seeded true plants (K, Q, P x U[0.5, 1.5], T_delta in [0.5, 2] s, delay 0..3), each identified "
        "from a 20 s chirp while tracking, then tde-ismc-smooth configured from the estimate against the "
        "same law configured from the true plant on references (a) and (c)",
    )
    p.add_argument(
        "--seed",
        type=number(0, 2**32 - 1, integer=True),
        default=0,
        metavar="S",
        help="seed of the drawn plants and their noise (default: 0)",
    )
    p.set_defaults(func=_do_identify)


def _do_identify(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from hil.progress import Progress

    if args.monte_carlo is not None:
        if args.log or args.write_config or args.plot:
            raise ValueError("--monte-carlo runs on the simulator: give no LOG, --write-config or --plot with it")
        from hil.identify_montecarlo import monte_carlo

        bar = Progress(None if args.json and not sys.stderr.isatty() else sys.stderr, "identify", 1)
        campaign = monte_carlo(args.monte_carlo, args.seed, progress=bar.part(0, "monte carlo"))
        print(json.dumps(campaign.as_dict()) if args.json else campaign.text())
        return 0
    if not args.log:
        raise ValueError("give a LOG to identify (or --monte-carlo N)")
    from firmware_py.wire.logread import CanLog
    from hil.identify import config_text, identify

    log = CanLog(Path(args.log))
    try:
        est = identify(log, args.rate_hz, args.max_delay, name=str(args.log))
    except ValueError:
        if (empty := log.nothing_read()) is not None:
            raise ValueError(empty) from None  # what is wrong is the file, not a message missing from it
        raise
    if log.problems():
        est.notes.append(log.problems())
    if args.write_config:
        text = config_text(est, args.log)  # ConfigError (exit 2) when an estimate leaves its key's range
        dest = Path(args.write_config)
        try:
            dest.parent.mkdir(parents=True, exist_ok=True)
            dest.write_text(text, encoding="utf-8")
        except OSError as exc:
            print(f"duav identify: error: cannot write {dest}: {exc}", file=sys.stderr)
            return 1
        print(f"wrote {dest}", file=sys.stderr)
    print(json.dumps(est.as_dict()) if args.json else est.text())
    if args.plot:
        from hil.plots import identify_figures

        for path in identify_figures(est, Path(args.plot)):
            print(f"wrote {path}", file=sys.stderr)
    return 0
