"""``duav``: the command line, and the composition root that wires the firmware and the HIL harness.

It lives above both packages: ``firmware_py`` (what runs on a companion computer) never imports ``hil``, and this
module imports a subcommand's module only when that subcommand runs, so ``duav controller`` loads the firmware
alone (no HIL harness, no scipy, no matplotlib), exactly like ``python -m firmware_py``. Each subcommand is one
small module with ``add_subparser`` and a ``_do_<name>`` function (the cantools pattern).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence
from importlib import metadata

#: subcommand -> the module that implements it, in the order ``duav --help`` lists them
COMMANDS = {
    "sim": "hil.commands.sim",
    "controller": "firmware_py.commands.controller",
    "plant": "hil.commands.plant",
    "hil": "hil.commands.hil",
    "robustness": "hil.commands.robustness",
    "bound": "hil.commands.bound",
    "identify": "hil.commands.identify",
    "metrics": "hil.commands.metrics",
    "decode": "firmware_py.commands.decode",
    "busload": "firmware_py.commands.busload",
    "contract": "firmware_py.commands.contract",
    "bench": "hil.commands.bench",
}


HIL_EXTRA = ("scipy", "matplotlib")  # what `pip install duav[hil]` adds for the harness


def version() -> str:
    """The installed distribution's version (``pyproject.toml``'s, through the package metadata)."""
    try:
        return metadata.version("duav")
    except metadata.PackageNotFoundError:  # run from a checkout that was never installed
        return "unknown (not installed: pip install .)"


def build_parser(names: Sequence[str] = tuple(COMMANDS)) -> argparse.ArgumentParser:
    """The parser with the subcommands ``names`` (all of them for ``duav --help``)."""
    parser = argparse.ArgumentParser(
        prog="duav",
        description="Yaw controller of a single ducted-fan UAV (TDE-ISMC / SMC) as a CAN-bus actuator "
        "controller, with a hardware-in-the-loop plant node.",
    )
    parser.add_argument(
        "--version",
        action="version",
        version=f"duav {version()}",
        help="print the installed version (the package metadata) and exit",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in names:
        importlib.import_module(COMMANDS[name]).add_subparser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    # The harness's linear algebra is tiny (4x4 matrix exponentials, (B, 4, 3) products): BLAS threads only add waits
    # for a busy core (measured: scipy's expm of the ZOH 0.04 ms alone, 7.6 ms with both cores busy). Before numpy or
    # scipy load their OpenBLAS; a value set by the caller wins.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser([command] if command in COMMANDS else list(COMMANDS))
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ValueError as exc:  # bad input the parser could not see (a config file, a fault spec, a bus)
        print(f"duav {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader went away (duav ... | head): nothing more to say, to no one
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except ModuleNotFoundError as exc:
        if exc.name not in HIL_EXTRA:
            raise
        print(
            f"duav {args.command}: error: this command needs {exc.name}, part of the HIL extra: "
            "pip install 'duav[hil]' (a controller-only install has what duav controller needs)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
