"""The harness's subcommands (``duav sim``, ``plant``, ``hil``, ``robustness``, ``bound``, ``identify``, ``metrics``,
``bench``), each a module with ``add_subparser`` and its ``_do_<name>``; the flags several of them share are here."""

from __future__ import annotations

import argparse

from firmware_py.control.references import REFERENCE_SOURCES


def add_reference_source(p: argparse.ArgumentParser, default: str = "setpoint") -> None:
    """``--reference-source setpoint|generated``: how the controller gets the reference, one meaning everywhere."""
    p.add_argument(
        "--reference-source",
        choices=REFERENCE_SOURCES,
        default=default,
        help="setpoint: the flight computer sends the reference as YAW_SETPOINT, a sample at a time; "
        "generated: its CTRL_CMD names the reference (REFERENCE A-D) and the controller generates it, "
        "known ahead, which tde-preview plans on (the setpoints still go on the bus, for the record) "
        f"(default: {default})",
    )
