"""``duav hil``: a hardware-in-the-loop run, plant and controller on one bus, recorded and scored."""

from __future__ import annotations

import argparse
import sys

from firmware_py.argtypes import choices_or_all, number
from firmware_py.commands.controller import add_wire_arguments
from firmware_py.control.references import REFERENCE_NAMES
from firmware_py.wire.messages import LAW_NAMES
from hil.commands import add_reference_source
from hil.plant import PLANT_NAMES

HELP = "hardware-in-the-loop run: plant and controller on one bus, recorded and scored"
DEFAULT_LAWS = ("tde-ismc", "tde-ismc-smooth")


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "hil",
        help=HELP,
        description="Start the plant and the controller (separate OS processes on socketcan; threads of this "
        "process on the virtual bus), record every frame, stop both cleanly, then decode the recording and "
        "report RMSE, ITAE, control TV, frame counts and rates, E2E errors, feedback->command latency and "
        "the controller states seen. Default interface: socketcan where --channel is a CAN link that is up "
        "(ip link), else the embedded virtual bus.",
    )
    p.add_argument(
        "--interface",
        choices=("socketcan", "virtual"),
        help="bus (default: socketcan if --channel is a CAN link that is up, else virtual)",
    )
    p.add_argument("--channel", default="vcan0", help="socketcan channel (default: vcan0)")
    p.add_argument("--reference", choices=REFERENCE_NAMES, default="c", help="reference (default: c)")
    p.add_argument(
        "--law",
        type=choices_or_all(LAW_NAMES),
        default=list(DEFAULT_LAWS),
        help=f"{', '.join(LAW_NAMES)}, a comma list (one run each, in turn), or all (default: the paper's "
        f"law beside the smooth one, {','.join(DEFAULT_LAWS)})",
    )
    add_reference_source(p)
    p.add_argument("--plant", choices=PLANT_NAMES, default="paper", help="plant (default: paper)")
    p.add_argument(
        "--lockstep", action="store_true", help="plant is the time master (deterministic; equals duav sim --wire)"
    )
    p.add_argument(
        "--rate-hz", type=number(1, 10000, unit="Hz"), default=1000.0, metavar="HZ", help="rate [Hz] (default: 1000)"
    )
    p.add_argument(
        "--duration",
        type=number(0, 3600, low_open=True, unit="s"),
        metavar="S",
        help="simulated seconds, at most 3600 (default: the reference's horizon)",
    )
    p.add_argument(
        "--fault", action="append", default=[], metavar="NAME=VALUE", help="plant fault (see duav plant --help)"
    )
    p.add_argument(
        "--sysid",
        metavar="SIGNAL[:FIELD=VALUE,...]",
        help="the flight computer requests this excitation (see duav plant --help), e.g. "
        "chirp:amplitude_deg=5,f_start_hz=0.05,f_end_hz=5,duration_s=20; record it with --log for "
        "duav identify",
    )
    add_wire_arguments(p)
    p.add_argument(
        "--config",
        metavar="FILE.toml",
        help="the controller's configuration file (duav controller "
        "--config; e.g. one written by duav identify --write-config); the run's law, rate, timing and the "
        "plant's servo limits override it",
    )
    p.add_argument(
        "--log",
        metavar="FILE",
        help="keep the bus recording here, in the format of its suffix: .log "
        "(candump -L), .asc, .blf, .csv, .trc (python-can's writers); with several laws, FILE gets each "
        "law's name before its suffix",
    )
    p.add_argument(
        "--json", action="store_true", help="print one JSON object with the figures (a list of them for several laws)"
    )
    p.add_argument(
        "--plot",
        metavar="DIR",
        help="write hil_tracking.png (hil_tracking_<law>.png for several laws) "
        "and, for several laws, hil_rudders.png (their rudder commands side by side) to DIR",
    )
    p.set_defaults(func=_do_hil)


def _do_hil(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from firmware_py.commands import setup_logging
    from hil import faults
    from hil.orchestrate import HilRun, controller_settings, default_interface, run_hil

    faults.parse(args.fault)  # refuse bad faults before starting anything
    if args.sysid:
        from hil.plant_core import sysid_request

        sysid_request(args.sysid)  # and a bad excitation request
    if args.config:
        from firmware_py import config

        config.build(Path(args.config))  # refuse a bad configuration before starting anything
    interface = args.interface or default_interface(args.channel)
    setup_logging()
    several = len(args.law) > 1
    results, code = [], 0
    for law in args.law:
        log = Path(args.log) if args.log else None
        if log is not None and several:
            log = log.with_name(f"{log.stem}-{law}{log.suffix}")
        run = HilRun(
            interface=interface,
            channel=args.channel,
            reference=args.reference,
            reference_source=args.reference_source,
            law=law,
            plant=args.plant,
            lockstep=args.lockstep,
            duration_s=args.duration,
            rate_hz=args.rate_hz,
            faults=args.fault,
            log=log,
            sysid=args.sysid,
            config=Path(args.config) if args.config else None,
            actuators=args.actuators,
            attitude=args.attitude,
        )
        print(
            f"duav hil: {interface}{' ' + args.channel if interface == 'socketcan' else ''}, reference "
            f"{args.reference}, law {law}, plant {args.plant}, {'lockstep' if args.lockstep else 'real time'}",
            file=sys.stderr,
        )
        result = run_hil(run)
        results.append((law, controller_settings(run), result))
        if not args.json:
            print(f"law {law}, recording: {result.log}")
            print(result.report.text())
        if result.log_error:
            print(f"duav hil: error: {result.log_error}", file=sys.stderr)
            code = 1
    if args.json:
        docs = [
            {
                "interface": interface,
                "law": law,
                "reference": args.reference,
                "fault": args.fault,
                "actuators": settings.actuators,  # the flag's, or the configuration's
                "attitude": settings.attitude,
                "log": str(r.log),
                "log_error": r.log_error,
                **r.report.as_dict(),
            }
            for law, settings, r in results
        ]
        print(json.dumps(docs if several else docs[0]))
    if args.plot:
        from hil.plots import bus_figure, rudder_comparison

        for law, _, r in results:
            name = f"hil_tracking_{law}.png" if several else "hil_tracking.png"
            print(f"wrote {bus_figure(r.report, Path(args.plot), name, law)}", file=sys.stderr)
        if several:
            path = rudder_comparison([(law, r.report) for law, _, r in results], Path(args.plot))
            print(f"wrote {path}", file=sys.stderr)
    return code
