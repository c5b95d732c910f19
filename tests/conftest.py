"""Shared pytest fixtures.  The ``vcan`` marker itself is declared in pyproject.toml."""

from __future__ import annotations

import os

# The harness's linear algebra is tiny (4x4 matrix exponentials): OpenBLAS threads only wait for a busy core (the
# systemd phase's VM runs beside the host tests), 200 times slower; ``duav`` sets the same for its own processes.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from testbed import forkserver
from testbed.vcan_runner import CHANNEL, SECOND_CHANNEL, bind_error

# --------------------------------------------------------------------------- fork servers (issue 9)
_FORKSERVERS = pytest.StashKey[list[forkserver.ServerHandle]]()


def pytest_configure(config: pytest.Config) -> None:
    """Under the vcan runner, start the session's fork servers before collection (their preload overlaps it).

    Every ``python -m``/``-c`` that the vcan tests and ``duav hil`` start (through ``testbed.forkserver``) is
    then a fork of a warm interpreter: a real, separate process, without the 8-30 s of imports each one
    costs in the TCG guest.  The controller (``-m firmware_py``, ``-m duav controller``) goes to a server
    that preloads the firmware alone, so the controller process still holds no harness and no scipy;
    the rest to one that preloads everything.  A ``DUAV_FORKSERVER`` already set (e.g. ``off``) is kept.
    """
    if not os.environ.get("DUAV_VCAN_WHERE") or forkserver.ENV_VAR in os.environ:
        return
    root = Path(__file__).resolve().parent.parent
    handles = [
        forkserver.start_server(
            preload=forkserver.FIRMWARE_PRELOAD,
            cwd=root,
            wait_listening=False,
            project_packages=forkserver.FIRMWARE_PACKAGES,
            wait_ready=False,
        ),
        forkserver.start_server(cwd=root, wait_listening=False, wait_ready=False),
    ]
    config.stash[_FORKSERVERS] = handles
    try:
        for handle in handles:
            handle.wait_listening(timeout=300)
    except forkserver.ForkServerError as exc:
        print(f"fork servers unavailable, Python processes start cold: {exc}", file=sys.stderr)
        return
    firmware, everything = handles
    os.environ[forkserver.ENV_VAR] = forkserver.route_value(
        everything, {"-m firmware_py": firmware, "-m duav controller": firmware}
    )
    from hil.orchestrate import LAUNCHER_ENV  # here, not at the top: only a vcan session pays its imports

    os.environ[LAUNCHER_ENV] = "testbed.forkserver:popen"  # duav hil starts its nodes through the servers too


def pytest_unconfigure(config: pytest.Config) -> None:
    for handle in config.stash.get(_FORKSERVERS, []):
        handle.stop()
    if config.stash.get(_FORKSERVERS, None):
        os.environ.pop(forkserver.ENV_VAR, None)
        os.environ.pop("DUAV_LAUNCHER", None)


# --------------------------------------------------------------------------- the codec built inside the test (issue 31)


@pytest.fixture
def fresh_codec() -> Iterator[None]:
    """The codec's specs (``codec.specs()``, ``specs_by_id()``: ``functools.cache``) built inside the test that uses
    them, not once per process at collection.  mutmut runs every mutant in a fork of the process that collected and
    ran the clean tests, so a cached spec there was built by the unmutated ``_spec`` / ``_layout`` /
    ``_raw_interval``: an ``Encoder()`` or ``Decoder()`` of the real DBC would never see a mutant of the generation.
    Building the specs costs about 1.5 ms."""
    from firmware_py.wire import codec

    codec.specs.cache_clear()
    codec.specs_by_id.cache_clear()
    yield
    codec.specs.cache_clear()
    codec.specs_by_id.cache_clear()


# --------------------------------------------------------------------------- vcan
VCAN_HOWTO = "vcan tests must run through `python -m testbed.vcan_runner -- python -m pytest -m vcan`"


@pytest.fixture(scope="session")
def vcan_channel() -> str:
    """Name of a working SocketCAN channel ("vcan0"); FAILS (not skips) the test without one.

    The whole vcan session is meant to run inside one runner invocation (natively or in one
    virtme-ng VM boot), which creates vcan0 before pytest starts.
    """
    err = bind_error(CHANNEL)
    if err is not None:
        pytest.fail(f"no working {CHANNEL} in this kernel ({err}); {VCAN_HOWTO}", pytrace=False)
    return CHANNEL


@pytest.fixture(scope="session")
def vcan_channels(vcan_channel: str) -> list[str]:
    """The vcan links the session may use at once: vcan0 (required), and vcan1 where it binds too.

    Runs that need the bus to themselves but not the clock (lockstep) go two at a time, one per link: the TCG guest
    has two vCPUs, and a lockstep pair keeps about one of them busy.
    """
    return [vcan_channel, *([] if bind_error(SECOND_CHANNEL) else [SECOND_CHANNEL])]
