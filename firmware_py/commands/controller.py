"""``duav controller``, and ``python -m firmware_py`` (the same flags): the controller alone.

Bus flags are python-can's own (``can.cli.add_bus_arguments``: ``--interface``, ``--channel``, ``--bitrate``,
``--bus-kwargs`` ...); the defaults are SocketCAN on ``vcan0``. Every other flag overrides the TOML key of the
same name (``firmware_py.config``), checked against that key's unit and range.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import can.cli

from firmware_py.argtypes import config_key, number
from firmware_py.commands import open_bus, setup_logging
from firmware_py.wire.messages import LAW_NAMES

HELP = "run the fixed-rate controller task on a CAN bus"
DESCRIPTION = (
    "The yaw controller as it runs on a companion computer: reads YAW_FEEDBACK, YAW_SETPOINT and CTRL_CMD, "
    "sends RUDDER_CMD every tick and CTRL_STATUS every 20 ms. Flags override the TOML file (its keys, units and "
    "ranges: firmware_py/config.py). SIGINT, SIGTERM and SIGHUP stop it cleanly: neutral rudders, a final "
    "CTRL_STATUS, a summary."
)
MAX_DURATION_S = 1e7  # about 116 days: beyond this --duration is surely a typo; omit it to run until signalled


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("controller", help=HELP, description=DESCRIPTION, conflict_handler="resolve")
    add_arguments(p)
    p.set_defaults(func=_do_controller)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The controller's flags (the parser needs ``conflict_handler="resolve"``: see ``--timing``)."""
    can.cli.add_bus_arguments(p)
    p.set_defaults(interface="socketcan", channel="vcan0")
    p.add_argument("--rate-hz", type=config_key("rate_hz"), metavar="HZ", help="control rate [Hz] (default: 1000)")
    p.add_argument(
        "--law",
        type=config_key("law"),
        metavar="|".join(LAW_NAMES),
        help="control law until a CTRL_CMD says otherwise (default: tde-ismc-smooth)",
    )
    # python-can's --timing is the CAN bit timing; on SocketCAN that belongs to the link (ip link), so this
    # flag takes the name for the task's timing, the configuration key of the same name
    p.add_argument(
        "--timing",
        dest="task_timing",
        type=config_key("timing"),
        metavar="timer|feedback",
        help="timer: own real-time deadlines; feedback: one step per valid YAW_FEEDBACK (lockstep)",
    )
    p.add_argument(
        "--feedback-timeout-ms",
        type=config_key("feedback_timeout_ms"),
        metavar="MS",
        help="feedback timeout before FAILSAFE [ms] (default: 20)",
    )
    p.add_argument(
        "--rudder-limit-deg",
        type=config_key("rudder_limit_deg"),
        metavar="DEG",
        help="rudder deflection limit [deg] (default: 35)",
    )
    p.add_argument(
        "--rudder-rate-limit-deg-s",
        type=config_key("rudder_rate_limit_deg_s"),
        metavar="DEG_S",
        help="rudder slew-rate limit [deg/s], or inf (default: 400)",
    )
    p.add_argument(
        "--plan-references",
        type=config_key("plan_references"),
        metavar="none|a|b|c|d|all",
        help="generated references whose tde-preview plans are made at start-up, before READY=1 (others: "
        "off the task when selected, taken up plan_latency_s later) (default: none)",
    )
    add_wire_arguments(p)
    p.add_argument(
        "--node-id",
        type=config_key("node_id"),
        metavar="N",
        help="this controller's DroneCAN node id, 1..127 (default: 10)",
    )
    p.add_argument(
        "--state-dir",
        type=config_key("state_dir"),
        metavar="DIR",
        help="directory of the parameter state file (parameters.json: what a DroneCAN ExecuteOpcode SAVE wrote, "
        "applied over the TOML at start; flags still override it) (default: [controller] state_dir, else "
        "$STATE_DIRECTORY, which systemd's StateDirectory= sets, else none: SAVE is refused)",
    )
    p.add_argument(
        "--print-params",
        nargs="*",
        metavar="NAME",
        help="print the DroneCAN bus parameters (uavcan.protocol.param.GetSet: index, name, type, default, range, "
        "when a change takes effect), all of them or those NAMEd, and exit (2 naming an unknown NAME)",
    )
    p.add_argument("--json", action="store_true", help="with --print-params: the list as JSON")
    p.add_argument("--autostart", action="store_true", help="arm and track at boot without waiting for CTRL_CMD")
    p.add_argument(
        "--sysid",
        type=sysid_spec,
        metavar="SIGNAL[:FIELD=VALUE,...]",
        help="an excitation the controller starts itself, once, after start_s of TRACKING (the [sysid] "
        "keys): SIGNAL chirp, multisine, prbs or none; FIELDs amplitude_deg, f_start_hz, f_end_hz, "
        "duration_s, start_s (defaults 5, 0.05, 5, 20, 1), e.g. chirp:amplitude_deg=5,duration_s=20",
    )
    p.add_argument(
        "--duration",
        type=number(0, MAX_DURATION_S, low_open=True, unit="s"),
        metavar="S",
        help=f"stop after S seconds, at most {MAX_DURATION_S:g} (default: run until signalled)",
    )
    p.add_argument("--config", metavar="FILE.toml", help="TOML configuration file")
    p.add_argument(
        "--check-config",
        metavar="FILE.toml",
        help="check FILE (with the flags given), print the "
        "effective settings with their units and exit: 0 if valid, 2 naming the key and its range if not",
    )
    p.add_argument(
        "--check-install",
        action="store_true",
        help="check that deploy/duav-controller.service can run "
        "this interpreter (not under /home, /root or /run/user, which its ProtectHome= hides) and exit: 0 "
        "if so, 1 naming the path if not; with --check-config FILE, check FILE too",
    )
    p.add_argument(
        "--print-config",
        action="store_true",
        help="print the commented configuration file (every key with its unit, range and default) and exit",
    )
    p.add_argument("--verbose", action="store_true", help="debug logging")


def add_wire_arguments(p: argparse.ArgumentParser) -> None:
    """``--actuators`` and ``--attitude``: the wire profile of each link (the ``[wire]`` keys; default: the
    configuration's, dbc)."""
    p.add_argument(
        "--actuators",
        type=config_key("actuators"),
        metavar="dbc|dronecan",
        help="the rudder servos' link: dbc (RUDDER_CMD) or dronecan (one actuator.ArrayCommand of the four "
        "rudders, the [dronecan] keys) (default: dbc)",
    )
    p.add_argument(
        "--attitude",
        type=config_key("attitude"),
        metavar="dbc|dronecan",
        help="the yaw feedback's link: dbc (YAW_FEEDBACK) or dronecan (ahrs.Solution) (default: dbc)",
    )


def sysid_spec(text: str) -> dict[str, object]:
    """``--sysid SPEC`` as the ``[sysid]`` keys it sets (each checked against its range by ``config.build``)."""
    from firmware_py.control.excitation import parse_spec

    try:
        spec = parse_spec(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return {f"sysid_{name}": value for name, value in spec.items()}


def _do_controller(args: argparse.Namespace) -> int:
    """Build the settings, open the bus, run until the duration ends or a stop signal arrives."""
    import logging
    import os
    from pathlib import Path

    from firmware_py import config, installcheck, params, realtime
    from firmware_py.endpoint import install_stop_handlers
    from firmware_py.node import ControllerNode
    from firmware_py.sdnotify import Notifier

    if args.print_config:
        sys.stdout.write(config.render_toml())
        return 0
    if args.print_params is not None:
        return _print_params(args.print_params, args.json)
    if args.check_install:
        if (problem := installcheck.problem()) is not None:
            print(f"duav controller: error: {problem}", file=sys.stderr)
            return 1
        print(f"install: {installcheck.summary()}")
        if not args.check_config:
            return 0
    file = args.check_config or args.config
    flags = dict(
        rate_hz=args.rate_hz,
        law=args.law,
        timing=args.task_timing,
        feedback_timeout_ms=args.feedback_timeout_ms,
        rudder_limit_deg=args.rudder_limit_deg,
        rudder_rate_limit_deg_s=args.rudder_rate_limit_deg_s,
        plan_references=args.plan_references,
        actuators=args.actuators,
        attitude=args.attitude,
        node_id=args.node_id,
        state_dir=args.state_dir,
        **(args.sysid or {}),
    )
    # the start's configuration (defaults, TOML, flags), then the same with the state file over the TOML
    base = config.build(Path(file) if file else None, **flags)
    state_dir = params.state_directory(base, os.environ)
    saved = _read_state(state_dir)
    try:
        settings = config.build(Path(file) if file else None, state=saved, **flags) if saved else base
    except config.ConfigError as exc:
        raise config.ConfigError(f"{exc} (with the state file {state_dir / params.STATE_FILE})") from None
    if args.check_config:
        print(f"{args.check_config}: valid; the effective settings:")
        print(config.describe(settings))
        return 0
    setup_logging(args.verbose)
    if saved:
        logging.getLogger("duav.controller").info(
            "state file %s applied: %s",
            state_dir / params.STATE_FILE,  # type: ignore[operator]
            ", ".join(f"{k} = {getattr(settings, k)!r}" for k in saved),
        )
    try:
        for done in realtime.apply(settings):
            logging.getLogger("duav.controller").info("real time: %s", done)
    except realtime.RealtimeError as exc:
        print(f"duav controller: error: {exc}", file=sys.stderr)
        return 1
    # stop signals are taken from here on: one that arrives while the bus opens must not skip the neutral frame
    early: list[object] = []
    node: ControllerNode | None = None
    install_stop_handlers(lambda sig: node.stop(sig) if node is not None else early.append(sig))
    notifier = Notifier.from_environment(unset_environment=True)  # a no-op outside systemd
    node = ControllerNode(
        open_bus(args), settings, autostart=args.autostart, notifier=notifier, base=base, state_dir=state_dir
    )
    for sig in early:
        node.stop(sig)
    node.run(settings.timing, args.duration)
    return 0


def _read_state(state_dir: object) -> dict[str, object]:
    """The parameters of the state file in ``state_dir`` (none if there is no directory or no file yet)."""
    from pathlib import Path

    from firmware_py import config, params

    if state_dir is None:
        return {}
    path = Path(state_dir) / params.STATE_FILE  # type: ignore[arg-type]
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        return {}
    except OSError as exc:
        raise config.ConfigError(f"state file {path} cannot be read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise config.ConfigError(f"state file {path} is not UTF-8 text: fix it or delete it") from None
    return params.parse_state(text, str(path))


def _print_params(names: list[str], as_json: bool) -> int:
    """``--print-params [NAME ...]``."""
    import json

    from firmware_py import config, params

    try:
        wanted = [params.lookup(n).index for n in names]
    except config.ConfigError as exc:
        print(f"duav controller: error: {exc}", file=sys.stderr)
        return 2
    rows = [r for r in params.table() if not wanted or r["index"] in wanted]
    if as_json:
        print(json.dumps(rows, indent=2))
        return 0
    for r in rows:  # the range as the configuration states it (an open bound included)
        print(f"{r['index']:3d} {r['name']:<24} {r['type']:<7} {r['default']!s:>17}  {r['change']:<8}  {r['allowed']}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m firmware_py``: the controller alone."""
    parser = argparse.ArgumentParser(prog="python -m firmware_py", description=DESCRIPTION, conflict_handler="resolve")
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return _do_controller(args)
    except ValueError as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 2
