"""``duav``: the command line. A thin shell: it parses, validates and wires; the work is in the modules."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from firmware_py.laws import LAW_NAMES

REFERENCE_CHOICES = ("a", "b", "c", "d")


def _number(*, allow_zero: bool):
    """A finite float > 0 (or >= 0 with ``allow_zero``); argparse reports anything else."""
    bound = ">= 0" if allow_zero else "> 0"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not (value >= 0 if allow_zero else value > 0) or value == float("inf"):
            raise argparse.ArgumentTypeError(f"must be a finite number {bound}, got {text}")
        return value
    return parse


_positive = _number(allow_zero=False)
_non_negative = _number(allow_zero=True)


def _choices_or_all(choices: Sequence[str]):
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
    p.add_argument("--lag", choices=("actuator", "sensor", "none"),
                   help="where the 1/(s+1) lag sits (default: actuator)")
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


def add_bus_args(p: argparse.ArgumentParser, default_interface: str = "socketcan") -> None:
    p.add_argument("--interface", default=default_interface,
                   help=f"python-can interface: socketcan, virtual, ... (default: {default_interface})")
    p.add_argument("--channel", default="vcan0", help="bus channel, e.g. vcan0 or can0 (default: vcan0)")
    p.add_argument("--bitrate", type=int, default=1_000_000, help="bit rate [bit/s] (default: 1000000)")


def open_bus(args: argparse.Namespace):
    import can

    kwargs = {"receive_own_messages": False}
    if args.interface not in ("socketcan", "virtual"):
        kwargs["bitrate"] = args.bitrate
    try:
        return can.Bus(interface=args.interface, channel=args.channel, **kwargs)
    except (OSError, can.CanError, ValueError, ImportError) as exc:
        raise ValueError(f"cannot open {args.interface} bus {args.channel!r}: {exc}") from None


def setup_logging(verbose: bool = False) -> None:
    import logging

    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")


def add_controller(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "controller",
        help="run the fixed-rate controller task on a CAN bus",
        description="The yaw controller as it runs on a companion computer: reads YAW_FEEDBACK, "
        "YAW_SETPOINT and CTRL_CMD, sends RUDDER_CMD every tick and CTRL_STATUS every 20 ms. Flags override "
        "the TOML file (see firmware_py/config.py for its keys and ranges). SIGINT/SIGTERM stop it cleanly.",
    )
    add_bus_args(p)
    p.add_argument("--rate-hz", type=float, help="control rate [Hz] (default: 1000)")
    p.add_argument("--law", choices=LAW_NAMES, help="control law until a CTRL_CMD says otherwise (default: tde-ismc)")
    p.add_argument("--timing", choices=("timer", "feedback"),
                   help="timer: own real-time deadlines; feedback: one step per valid YAW_FEEDBACK (lockstep)")
    p.add_argument("--feedback-timeout-ms", type=float, help="feedback timeout before FAILSAFE [ms] (default: 20)")
    p.add_argument("--rudder-limit", type=float, metavar="DEG", help="rudder deflection limit [deg] (default: 35)")
    p.add_argument("--rudder-rate-limit", metavar="DEG_S", help="rudder rate limit [deg/s] or inf (default: 400)")
    p.add_argument("--autostart", action="store_true", help="arm and track at boot without waiting for CTRL_CMD")
    p.add_argument("--duration", type=_positive, metavar="S",
                   help="stop after S seconds (default: run until signalled)")
    p.add_argument("--config", metavar="FILE.toml", help="TOML configuration file")
    p.add_argument("--verbose", action="store_true", help="debug logging")
    p.set_defaults(func=run_controller)


def run_controller(args: argparse.Namespace) -> int:
    from pathlib import Path

    from firmware_py import config
    from firmware_py.node import ControllerNode

    settings = config.build(
        Path(args.config) if args.config else None,
        rate_hz=args.rate_hz, law=args.law, timing=args.timing, feedback_timeout_ms=args.feedback_timeout_ms,
        rudder_deg=args.rudder_limit, rudder_rate_deg_s=args.rudder_rate_limit,
    )
    setup_logging(args.verbose)
    node = ControllerNode(open_bus(args), settings, autostart=args.autostart)
    node.install_signal_handlers()
    node.run(settings.timing, args.duration)
    return 0


def add_decode(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("decode", help="decode a candump/asc/blf log with the E2E verdict of every frame",
                       description="Decode every frame of a CAN log (candump -L .log, .asc, .blf) against "
                       "dbc/duav.dbc and print its signals and E2E verdict (ok, ok (n lost), or the reason).")
    p.add_argument("log", metavar="LOG", help="the log file")
    p.set_defaults(func=lambda a: __import__("firmware_py.logdecode", fromlist=["main_decode"]).main_decode(a.log))


def add_busload(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("busload", help="worst-case bus load of the contract at a given rate and bit rate")
    p.add_argument("--rate-hz", type=_positive, default=1000.0, help="control rate [Hz] (default: 1000)")
    p.add_argument("--bitrate", type=int, default=1_000_000, help="bit rate [bit/s] (default: 1000000)")
    p.set_defaults(func=run_busload)


def run_busload(args: argparse.Namespace) -> int:
    from firmware_py import busload

    rates = busload.nominal_rates(args.rate_hz, args.rate_hz)
    print(f"control at {args.rate_hz:g} Hz, setpoint at {args.rate_hz:g} Hz, bit rate {args.bitrate} bit/s")
    print(busload.format_table(rates, args.bitrate))
    return 0


def add_plant(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "plant",
        help="simulate the vehicle, IMU, servos and flight computer on a CAN bus (the HIL partner)",
        description="Everything on the bus except the controller. Faults (combinable, --fault NAME=VALUE): "
        "drop=P (feedback drop probability), delay=MS, stuck=I:DEG (rudder I 1..4 frozen), noise=T0:DUR:STD "
        "(yaw-rate noise burst, deg/s), kscale=X qscale=X pscale=X (true model = X * nominal), "
        "silence=T0:DUR (no feedback). Exits 0 after --duration or on SIGINT/SIGTERM.",
    )
    add_bus_args(p)
    p.add_argument("--rate-hz", type=_positive, default=1000.0, help="simulation rate [Hz] (default: 1000)")
    p.add_argument("--lockstep", action="store_true",
                   help="be the time master: wait for the RUDDER_CMD answering each feedback")
    p.add_argument("--plant", choices=("paper", "realistic"), default="paper", help="plant profile (default: paper)")
    p.add_argument("--reference", choices=REFERENCE_CHOICES, default="c", help="reference (default: c)")
    p.add_argument("--law", choices=LAW_NAMES, default="tde-ismc", help="law requested by CTRL_CMD (default: tde-ismc)")
    p.add_argument("--duration", type=_positive, metavar="S",
                   help="simulated seconds (default: the reference's horizon)")
    p.add_argument("--setpoint-every", type=int, metavar="N",
                   help="send YAW_SETPOINT every N samples (default: 1 in lockstep; 2 in real time, which keeps "
                   "the worst-case bus load under 40 %% at 1 kHz)")
    p.add_argument("--fault", action="append", default=[], metavar="NAME=VALUE", help="inject a fault (repeatable)")
    p.add_argument("--verbose", action="store_true", help="debug logging")
    p.set_defaults(func=run_plant)


def run_plant(args: argparse.Namespace) -> int:
    import signal

    from hil import faults
    from hil.plant import profile
    from hil.plant_node import PlantNode

    fault_set = faults.parse(args.fault)
    setup_logging(args.verbose)
    node = PlantNode(open_bus(args), profile(args.plant), args.reference, args.law, rate_hz=args.rate_hz,
                     lockstep=args.lockstep, duration_s=args.duration, faults=fault_set,
                     setpoint_every=args.setpoint_every or (1 if args.lockstep else 2))

    def stop(_signum: int, _frame: object) -> None:
        node.stopping = True
    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    node.run()
    return 0


def add_hil(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "hil",
        help="hardware-in-the-loop run: plant and controller on one bus, recorded and scored",
        description="Start the plant and the controller (separate OS processes on socketcan; threads of this "
        "process on the virtual bus), record every frame, stop both cleanly, then decode the recording and "
        "report RMSE, ITAE, control TV, frame counts and rates, E2E errors, feedback->command latency and "
        "the controller states seen. Default interface: socketcan on vcan0 where the kernel has vcan, else "
        "the embedded virtual bus.",
    )
    p.add_argument("--interface", choices=("socketcan", "virtual"),
                   help="bus (default: socketcan if vcan0, else virtual)")
    p.add_argument("--channel", default="vcan0", help="socketcan channel (default: vcan0)")
    p.add_argument("--reference", choices=REFERENCE_CHOICES, default="c", help="reference (default: c)")
    p.add_argument("--law", choices=LAW_NAMES, default="tde-ismc", help="law (default: tde-ismc)")
    p.add_argument("--plant", choices=("paper", "realistic"), default="paper", help="plant profile (default: paper)")
    p.add_argument("--lockstep", action="store_true",
                   help="plant is the time master (deterministic; equals duav sim --wire)")
    p.add_argument("--rate-hz", type=_positive, default=1000.0, help="rate [Hz] (default: 1000)")
    p.add_argument("--duration", type=_positive, metavar="S",
                   help="simulated seconds (default: the reference's horizon)")
    p.add_argument("--fault", action="append", default=[], metavar="NAME=VALUE",
                   help="plant fault (see duav plant --help)")
    p.add_argument("--log", metavar="FILE", help="keep the bus recording here (.log candump, .asc, .blf)")
    p.add_argument("--json", action="store_true", help="print one JSON object with the figures")
    p.add_argument("--plot", metavar="DIR", help="write hil_tracking.png from the recording to DIR")
    p.set_defaults(func=run_hil_cmd)


def run_hil_cmd(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from hil import faults
    from hil.orchestrate import HilRun, default_interface, run_hil
    from hil.plot_bus import plot_report

    faults.parse(args.fault)  # refuse bad faults before starting anything
    interface = args.interface or default_interface()
    setup_logging()
    run = HilRun(interface=interface, channel=args.channel, reference=args.reference, law=args.law,
                 plant=args.plant, lockstep=args.lockstep, duration_s=args.duration, rate_hz=args.rate_hz,
                 faults=args.fault, log=Path(args.log) if args.log else None)
    print(f"duav hil: {interface}{' ' + args.channel if interface == 'socketcan' else ''}, reference "
          f"{args.reference}, law {args.law}, plant {args.plant}, {'lockstep' if args.lockstep else 'real time'}",
          file=sys.stderr)
    report, log_path = run_hil(run)
    if args.plot:
        print(f"wrote {plot_report(report, Path(args.plot))}", file=sys.stderr)
    if args.json:
        print(json.dumps({"interface": interface, "log": str(log_path), **report.as_dict()}))
    else:
        print(f"recording: {log_path}")
        print(report.text())
    return 0


def add_metrics(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("metrics", help="score a recorded run from its candump log",
                       description="The same report as duav hil, from any candump -L log of a run.")
    p.add_argument("log", metavar="LOG", help="candump -L log (or .asc/.blf)")
    p.add_argument("--rate-hz", type=_positive, default=1000.0, help="the run's rate [Hz] (default: 1000)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run_metrics)


def run_metrics(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from hil.busmetrics import score_log

    report = score_log(Path(args.log), args.rate_hz)
    print(json.dumps(report.as_dict()) if args.json else report.text())
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="duav",
        description="Yaw controller of a single ducted-fan UAV (TDE-ISMC / SMC) as a CAN-bus actuator "
        "controller, with a hardware-in-the-loop plant node.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    add_sim(sub)
    add_controller(sub)
    add_decode(sub)
    add_busload(sub)
    add_plant(sub)
    add_hil(sub)
    add_metrics(sub)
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
