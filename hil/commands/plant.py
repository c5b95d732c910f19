"""``duav plant``: the vehicle, IMU, servos and flight computer on a CAN bus (the controller's HIL partner)."""

from __future__ import annotations

import argparse

import can.cli

from firmware_py.argtypes import config_key, number
from firmware_py.commands.controller import add_wire_arguments
from firmware_py.control.references import REFERENCE_NAMES
from firmware_py.wire.messages import LAW_NAMES
from hil.commands import add_reference_source
from hil.plant import PLANT_NAMES

HELP = "simulate the vehicle, IMU, servos and flight computer on a CAN bus (the HIL partner)"
MAX_DURATION_S = 1e7


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "plant",
        help=HELP,
        description="Everything on the bus except the controller. Faults (combinable, --fault NAME=VALUE): "
        "drop=P (feedback drop probability), delay=MS, stuck=I:DEG (rudder I 1..4 frozen), noise=T0:DUR:STD "
        "(yaw-rate noise burst, deg/s), kscale=X qscale=X pscale=X (true model = X * nominal), "
        "silence=T0:DUR (no feedback). Exits 0 after --duration or on SIGINT/SIGTERM/SIGHUP.",
    )
    add_arguments(p)
    p.set_defaults(func=_do_plant)


def add_arguments(p: argparse.ArgumentParser) -> None:
    can.cli.add_bus_arguments(p)
    p.set_defaults(interface="socketcan", channel="vcan0")
    p.add_argument(
        "--rate-hz",
        type=number(1, 10000, unit="Hz"),
        default=1000.0,
        metavar="HZ",
        help="simulation rate [Hz] (default: 1000)",
    )
    p.add_argument(
        "--lockstep", action="store_true", help="be the time master: wait for the RUDDER_CMD answering each feedback"
    )
    p.add_argument("--plant", choices=PLANT_NAMES, default="paper", help="plant (default: paper)")
    p.add_argument("--reference", choices=REFERENCE_NAMES, default="c", help="reference (default: c)")
    p.add_argument("--law", choices=LAW_NAMES, default="tde-ismc", help="law requested by CTRL_CMD (default: tde-ismc)")
    add_reference_source(p)
    p.add_argument(
        "--duration",
        type=number(0, MAX_DURATION_S, low_open=True, unit="s"),
        metavar="S",
        help="simulated seconds (default: the reference's horizon)",
    )
    p.add_argument(
        "--setpoint-every",
        type=number(1, 1000, integer=True),
        metavar="N",
        help="send YAW_SETPOINT every N samples (default: 1 in lockstep; 2 in real time, which keeps "
        "the worst-case bus load under 40 %% at 1 kHz)",
    )
    p.add_argument("--fault", action="append", default=[], metavar="NAME=VALUE", help="inject a fault (repeatable)")
    p.add_argument(
        "--sysid",
        metavar="SIGNAL[:FIELD=VALUE,...]",
        help="the flight computer requests this excitation (SYSID_CMD) from start_s s of tracking for its "
        "duration: SIGNAL chirp, multisine or prbs; FIELDs amplitude_deg, f_start_hz, f_end_hz, duration_s, "
        "start_s (defaults 5, 0.05, 5, 20, 1), e.g. chirp:amplitude_deg=5,f_start_hz=0.05,f_end_hz=5,"
        "duration_s=20",
    )
    add_wire_arguments(p)
    p.add_argument(
        "--config",
        metavar="FILE.toml",
        help="the controller's configuration file: its [wire] and "
        "[dronecan] keys (node and actuator ids, command type) are the plant's too",
    )
    p.add_argument(
        "--rudder-limit-deg",
        type=config_key("rudder_limit_deg"),
        metavar="DEG",
        help="the controller's rudder limit [deg]: a UNITLESS ArrayCommand's full deflection (default: "
        "the configuration's, 35)",
    )
    p.add_argument("--verbose", action="store_true", help="debug logging")


def _do_plant(args: argparse.Namespace) -> int:
    from firmware_py.commands import open_bus, setup_logging
    from firmware_py.wire.messages import law_by_name
    from hil import faults
    from hil.plant import plant_params
    from hil.plant_core import PlantCore, sysid_request
    from hil.plant_node import PlantNode

    fault_set = faults.parse(args.fault)
    sysid, sysid_start_s = sysid_request(args.sysid) if args.sysid else (None, 0.0)  # ValueError: one line, exit 2
    setup_logging(args.verbose)
    core = PlantCore(
        plant_params(args.plant),
        args.reference,
        law_by_name(args.law),
        dt_s=1.0 / args.rate_hz,
        lockstep=args.lockstep,
        duration_s=args.duration,
        faults=fault_set,
        setpoint_every=args.setpoint_every or (1 if args.lockstep else 2),
        sysid=sysid,
        sysid_start_s=sysid_start_s,
        reference_source=args.reference_source,
    )
    from pathlib import Path

    from firmware_py import config
    from firmware_py.endpoint import dronecan_link

    wire = config.build(
        Path(args.config) if args.config else None,
        actuators=args.actuators,
        attitude=args.attitude,
        rudder_limit_deg=args.rudder_limit_deg,
        timing="feedback" if args.lockstep else "timer",
    )
    node = PlantNode(open_bus(args), core, link=dronecan_link("plant", wire))
    node.install_signal_handlers()
    node.run()
    return 0
