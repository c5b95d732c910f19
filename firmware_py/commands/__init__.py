"""The subcommands of ``duav`` that the firmware owns, and what every subcommand shares.

Each subcommand is one small module: ``HELP``, ``add_subparser(subparsers)`` and a ``_do_<name>(args)`` that
does the work, importing what it needs only when it runs (so ``duav controller`` never pays for the others).
"""

from __future__ import annotations

import argparse
import logging
import sys

import can
import can.cli


def setup_logging(verbose: bool = False) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        stream=sys.stderr,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )


def open_bus(args: argparse.Namespace) -> can.BusABC:
    """The bus the python-can flags name (``ValueError`` saying why it cannot be opened)."""
    try:
        return can.cli.create_bus_from_namespace(args, receive_own_messages=False)
    except argparse.ArgumentError as exc:
        cause = exc.__cause__ or exc
        raise ValueError(f"cannot open {args.interface} bus {args.channel!r}: {cause}") from None
