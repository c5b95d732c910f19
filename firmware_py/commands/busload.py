"""``duav busload``: the worst-case bus load of the contract at a given schedule and bit rate."""

from __future__ import annotations

import argparse

from firmware_py.argtypes import number

HELP = "worst-case bus load of the contract at a given rate and bit rate"


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "busload",
        help=HELP,
        description="Worst-case bus load (bit stuffing included) of "
        "every message of dbc/duav.dbc at its DBC cycle time, or at the rates given.",
    )
    p.add_argument(
        "--rate-hz",
        type=number(0, 100000, low_open=True, unit="Hz"),
        metavar="HZ",
        help="control rate: YAW_FEEDBACK and RUDDER_CMD (default: their DBC cycle time, 1000)",
    )
    p.add_argument(
        "--setpoint-rate-hz",
        type=number(0, 100000, low_open=True, unit="Hz"),
        metavar="HZ",
        help="YAW_SETPOINT rate (default: the control rate)",
    )
    p.add_argument(
        "--plant-status-hz",
        type=number(0, 100000, low_open=True, unit="Hz"),
        metavar="HZ",
        help="PLANT_STATUS rate (default: its DBC cycle time)",
    )
    p.add_argument(
        "--bitrate",
        type=number(1000, 1e7, unit="bit/s", integer=True),
        metavar="BIT_S",
        help="bit rate [bit/s] (default: the DBC's Baudrate, 1000000)",
    )
    p.add_argument(
        "--actuators",
        choices=("dbc", "dronecan"),
        default="dbc",
        help="the servos' link: RUDDER_CMD at the control rate, or one DroneCAN ArrayCommand at "
        "--actuator-rate-hz (default: dbc)",
    )
    p.add_argument(
        "--attitude",
        choices=("dbc", "dronecan"),
        default="dbc",
        help="the feedback's link: YAW_FEEDBACK at the control rate, or the AHRS's ahrs.Solution at "
        "--ahrs-rate-hz (default: dbc)",
    )
    p.add_argument(
        "--actuator-rate-hz",
        type=number(0, 100000, low_open=True, unit="Hz"),
        metavar="HZ",
        help="ArrayCommand rate (default: the [dronecan] actuator_rate_hz default, 400)",
    )
    p.add_argument(
        "--ahrs-rate-hz",
        type=number(0, 100000, low_open=True, unit="Hz"),
        default=200.0,
        metavar="HZ",
        help="ahrs.Solution rate of the AHRS node (default: 200)",
    )
    p.add_argument(
        "--servo-status-hz",
        type=number(0, 100000, unit="Hz"),
        default=10.0,
        metavar="HZ",
        help="actuator.Status rate of each of the four servos (default: 10, AP_Periph's)",
    )
    p.set_defaults(func=_do_busload)


def _do_busload(args: argparse.Namespace) -> int:
    from firmware_py.wire import busload

    rates = busload.nominal_rates(args.rate_hz, args.setpoint_rate_hz, args.plant_status_hz)
    bitrate = args.bitrate or busload.DEFAULT_BITRATE_BPS
    print(f"control at {rates['RUDDER_CMD']:g} Hz, setpoint at {rates['YAW_SETPOINT']:g} Hz, bit rate {bitrate} bit/s")
    if args.actuators == "dbc" and args.attitude == "dbc":
        print(busload.format_table(rates, bitrate))
        return 0
    from firmware_py.config import ControllerSettings

    transfers: dict[str, float] = {}
    if args.actuators == "dronecan":
        del rates["RUDDER_CMD"]
        transfers["ArrayCommand"] = args.actuator_rate_hz or ControllerSettings().actuator_rate_hz
        transfers["actuator.Status"] = 4 * args.servo_status_hz
    if args.attitude == "dronecan":
        del rates["YAW_FEEDBACK"]
        transfers["ahrs.Solution"] = args.ahrs_rate_hz
    print(f"DroneCAN: actuators {args.actuators}, attitude {args.attitude} (29-bit frames, multi-frame transfers)")
    print(busload.dronecan_table(rates, transfers, bitrate))
    return 0
