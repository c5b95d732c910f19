"""Bus load: Davis et al. (2007) worst-case frame length and the nominal HIL schedule."""

from __future__ import annotations

import subprocess
import sys

import pytest

from duav import main
from firmware_py.wire.busload import bus_load, frame_bits_worst_case, nominal_load, nominal_rates


@pytest.mark.parametrize(("dlc", "bits"), [(0, 55), (1, 65), (4, 95), (8, 135)])
def test_worst_case_frame_bits(dlc: int, bits: int) -> None:
    # 47 + 8*dlc + floor((34 + 8*dlc - 1) / 4), 3-bit IFS included in the 47
    assert frame_bits_worst_case(dlc) == bits
    assert frame_bits_worst_case(dlc, stuffing=False) == 47 + 8 * dlc


@pytest.mark.parametrize("dlc", [-1, 9])
def test_invalid_dlc(dlc: int) -> None:
    with pytest.raises(ValueError):
        frame_bits_worst_case(dlc)


def test_bus_load_sums_messages_and_scales_with_bitrate() -> None:
    assert bus_load({"YAW_FEEDBACK": 1000}) == pytest.approx(0.135)
    assert bus_load({"YAW_FEEDBACK": 1000, "RUDDER_CMD": 500}) == pytest.approx(1500 * 135 / 1e6)
    assert bus_load({"YAW_FEEDBACK": 1000}, bitrate_bps=500_000) == pytest.approx(0.27)
    with pytest.raises(KeyError):
        bus_load({"NO_SUCH_MESSAGE": 1.0})


def test_nominal_schedule() -> None:
    rates = nominal_rates()
    assert rates == {
        "YAW_FEEDBACK": 1000,
        "RUDDER_CMD": 1000,
        "YAW_SETPOINT": 1000,
        "CTRL_STATUS": 50,
        "PLANT_STATUS": 50,
        "CTRL_CMD": 10,
    }


def test_full_rate_worst_case_is_just_above_the_goal() -> None:
    # 3110 frames/s * 135 bits = 41.985 % of 1 Mbit/s: the 40 % goal is NOT met in the worst case
    assert nominal_load() == pytest.approx(3110 * 135 / 1e6)
    assert nominal_load() > 0.40
    assert nominal_load(plant_status_hz=10) == pytest.approx(3070 * 135 / 1e6)


def test_bus_load_within_40_percent_at_1khz_control() -> None:
    assert nominal_load(stuffing=False) <= 0.40  # 1 kHz everything, no stuff bits: 34.5 %
    assert nominal_load(setpoint_rate_hz=500) <= 0.40  # 1 kHz control loop, 2 ms setpoints: 35.2 %
    assert nominal_load(setpoint_rate_hz=850, plant_status_hz=10) <= 0.40


def test_cli_prints_table(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["busload"]) == 0
    text = capsys.readouterr().out
    assert "41.98" in text and "ABOVE the 40% goal" in text and "bit rate 1000000" in text
    assert main(["busload", "--setpoint-rate-hz", "500", "--plant-status-hz", "10"]) == 0
    assert "34.70" in capsys.readouterr().out
    proc = subprocess.run(
        [sys.executable, "-m", "duav", "busload", "--bitrate", "500000"], capture_output=True, text=True, check=True
    )
    assert "83.97" in proc.stdout
    bad = subprocess.run([sys.executable, "-m", "duav", "busload", "--rate-hz", "nan"], capture_output=True, text=True)
    assert bad.returncode == 2 and "--rate-hz" in bad.stderr and "Traceback" not in bad.stderr
