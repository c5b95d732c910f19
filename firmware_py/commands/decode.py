"""``duav decode LOG``: every frame of a CAN log decoded against the DBC, with its E2E verdict."""

from __future__ import annotations

import argparse
import sys

HELP = "decode a candump/asc/blf log with the E2E verdict of every frame"


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "decode",
        help=HELP,
        description="Decode every frame of a CAN log (candump -L .log, "
        ".asc, .blf, ...) against dbc/duav.dbc and print its signals and E2E verdict (ok, "
        "ok (n lost), or the rejection reason).",
    )
    p.add_argument("log", metavar="LOG", help="the log file")
    p.set_defaults(func=_do_decode)


def _do_decode(args: argparse.Namespace) -> int:
    from firmware_py.wire.logdecode import decode_log, format_rows

    try:
        rows, log = decode_log(args.log)
    except ValueError as exc:
        print(f"duav decode: error: {exc}", file=sys.stderr)
        return 2
    if (empty := log.nothing_read()) is not None:
        print(f"duav decode: error: {empty}", file=sys.stderr)
        return 2
    sys.stdout.write(format_rows(rows))
    if log.problems():
        print(f"duav decode: {log.problems()}", file=sys.stderr)
    return 0
