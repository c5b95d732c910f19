"""Shared pytest fixtures.  The ``vcan`` marker itself is declared in pyproject.toml."""

from __future__ import annotations

import socket

import pytest

# --------------------------------------------------------------------------- vcan
VCAN_CHANNEL = "vcan0"
VCAN_HOWTO = "vcan tests must run through `python -m hil.vcan_runner -- python -m pytest -m vcan`"


def _vcan_bind_error(channel: str) -> str | None:
    """Return why an AF_CAN raw socket cannot bind to ``channel``, or None if it can."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no socket.AF_CAN"
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock:
            sock.bind((channel,))
    except OSError as exc:
        return f"[Errno {exc.errno}] {exc.strerror}"
    return None


@pytest.fixture(scope="session")
def vcan_channel() -> str:
    """Name of a working SocketCAN channel ("vcan0"); FAILS (not skips) the test without one.

    The whole vcan session is meant to run inside one runner invocation (natively or in one
    virtme-ng VM boot), which creates vcan0 before pytest starts.
    """
    err = _vcan_bind_error(VCAN_CHANNEL)
    if err is not None:
        pytest.fail(f"no working {VCAN_CHANNEL} in this kernel ({err}); {VCAN_HOWTO}", pytrace=False)
    return VCAN_CHANNEL
