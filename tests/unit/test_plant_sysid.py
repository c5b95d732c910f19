"""The flight computer's excitation request (``duav plant --sysid``): SYSID_CMD at its cycle for the duration."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from firmware_py.control.excitation import Excitation
from firmware_py.wire import dbc
from firmware_py.wire.messages import Law, SysidCmd, SysidSignal
from hil.plant import plant_params
from hil.plant_core import SYSID_REQUEST_ID, PlantCore, sysid_request

ROOT = Path(__file__).resolve().parents[2]


def test_the_request_stands_from_its_start_for_its_duration_at_the_dbc_cycle() -> None:
    e = Excitation("multisine", 3.0, 0.1, 8.0, 1.5)
    core = PlantCore(plant_params("paper"), "c", Law.SMC, dt_s=0.001, sysid=e, sysid_start_s=0.25)
    sent = [k for k in range(3000) for m in core.periodic(k) if isinstance(m, SysidCmd)]
    every = round(dbc.cycle_time_s("SYSID_CMD") / 0.001)
    assert every == 100 and sent == list(range(250, 1750, every))
    (msg,) = [m for m in core.periodic(250) if isinstance(m, SysidCmd)]
    assert msg == SysidCmd(SYSID_REQUEST_ID, SysidSignal.MULTISINE, 3.0, 0.1, 8.0, 1.5)


def test_without_sysid_no_request_is_sent() -> None:
    core = PlantCore(plant_params("paper"), "c", Law.SMC, dt_s=0.001)
    assert not [m for k in range(2000) for m in core.periodic(k) if isinstance(m, SysidCmd)]


def test_sysid_request_reads_the_spec_and_its_start() -> None:
    assert sysid_request("chirp:amplitude_deg=4,start_s=2.5") == (Excitation("chirp", 4.0, 0.05, 5.0, 20.0), 2.5)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("none", "the flight computer requests an excitation: choose chirp, multisine or prbs"),
        ("chirp:amplitude_deg=11", r"amplitude_deg = 11 is outside \[0.01, 10.23\] \(the range of SYSID_AMPLITUDE\)"),
        ("chirp:f_start_hz=0.001", r"f_start_hz = 0.001 is outside \[0.01, 40.95\] \(the range of SYSID_F_START\)"),
        ("chirp:f_end_hz=50", r"f_end_hz = 50 is outside \[0.01, 40.95\] \(the range of SYSID_F_END\)"),
        ("prbs:duration_s=500", r"duration_s = 500 is outside \[0.1, 409.5\] \(the range of SYSID_DURATION\)"),
        ("chirp:start_s=-1", r"start_s = -1 is outside \[0, 1e\+07\] s"),
        ("chirp:f_start_hz=6", r"sysid 'chirp:f_start_hz=6': excitation f_start_hz = 6 is above f_end_hz = 5"),
    ],
)
def test_a_request_outside_the_contract_is_refused_naming_the_field(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        sysid_request(text)


@pytest.mark.parametrize("command", ["plant", "hil"])
def test_a_bad_sysid_flag_is_a_one_line_error_exit_2(command: str) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "duav", command, "--sysid", "chirp:amplitude_deg=20"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert out.returncode == 2
    assert out.stderr.strip() == (
        f"duav {command}: error: sysid 'chirp:amplitude_deg=20': amplitude_deg = 20 is outside [0.01, 10.23] (the "
        "range of SYSID_AMPLITUDE)"
    )
