"""Every user-facing error is one line naming the input and what is allowed, rc 2 (1 for a runtime failure),
never a traceback (issue 10 items 2-5); and what users may type is taken."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def duav(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "duav", *args], capture_output=True, text=True, cwd=ROOT, timeout=120)


def one_line_error(proc: subprocess.CompletedProcess[str], *names: str, rc: int = 2) -> None:
    assert proc.returncode == rc, proc.stderr
    assert "Traceback" not in proc.stderr
    error = [line for line in proc.stderr.splitlines() if "error" in line]
    assert len(error) == 1, proc.stderr
    for name in names:
        assert name in error[0], (name, error[0])


def test_rudder_rate_limit_takes_a_number() -> None:
    """Item 2: --rudder-rate-limit refused every number but inf."""
    for value in ("100", "400.5", "inf"):
        proc = duav(
            "controller",
            "--interface",
            "virtual",
            "--channel",
            "x",
            "--duration",
            "0.2",
            "--rudder-rate-limit-deg-s",
            value,
        )
        assert proc.returncode == 0, proc.stderr
    one_line_error(duav("controller", "--rudder-rate-limit-deg-s", "-3"), "rudder_rate_limit_deg_s", "(0, inf]")
    one_line_error(duav("controller", "--rudder-rate-limit-deg-s", "fast"), "rudder_rate_limit_deg_s", "number")


@pytest.mark.parametrize(
    ("content", "names"),
    [
        (None, ("is a directory",)),
        (b"\x00\xff\xfe\x81", ("is not UTF-8", "c.toml")),
        (b"controller = 5\n", ("controller = 5", "must be a section [controller]", "c.toml")),
        (b"[controller]\nrate_hz = \n", ("is not valid TOML", "c.toml")),
        (b"[limits]\nrate_hz = 100\n", ("unknown key 'rate_hz' in [limits]", "belongs in [controller]")),
        (b"[gains]\nk_i = -1\n", ("[gains] k_i = -1", "[0, 1e+06]")),
        (b"[controller]\nrecovery_frames = 2.5\n", ("recovery_frames", "whole number")),
        (b'[controller]\nrate_hz = "fast"\n', ("rate_hz", "must be a number")),
        (b"[other]\nx = 1\n", ("unknown section [other]",)),
    ],
)
def test_bad_config_files_are_named(tmp_path: Path, content: bytes | None, names: tuple[str, ...]) -> None:
    """Items 3 and 5: a directory, a binary file, a value where a section belongs, and every refusal of the
    loader name the file or key and what is allowed."""
    path = tmp_path if content is None else tmp_path / "c.toml"
    if content is not None:
        path.write_bytes(content)
    one_line_error(duav("controller", "--interface", "virtual", "--channel", "x", "--config", str(path)), *names)


def test_missing_config_file_is_named(tmp_path: Path) -> None:
    one_line_error(duav("controller", "--config", str(tmp_path / "nope.toml")), "nope.toml", "does not exist")


@pytest.mark.parametrize(
    ("args", "names"),
    [
        (("--duration", "0.0004"), ("--duration", "[0.001, 3600] s")),
        (("--duration", "1e12"), ("--duration", "[0.001, 3600] s")),
        (("--duration", "nan"), ("--duration",)),
        (("--tde-filter", "inf"), ("--tde-filter",)),
    ],
)
def test_sim_duration_is_bounded(args: tuple[str, ...], names: tuple[str, ...]) -> None:
    """Item 3: --duration 0.0004 was an IndexError, 1e12 a 7 PiB allocation."""
    one_line_error(duav("sim", *args), *names)


@pytest.mark.parametrize(
    "fault",
    [
        "silence=nan:1",
        "silence=0:nan",
        "noise=nan:1:1",
        "noise=0:1:inf",
        "drop=nan",
        "delay=inf",
        "kscale=nan",
        "stuck=2:nan",
        "silence=-1:1",
        "noise=0:1e9:1",
    ],
)
def test_fault_fields_must_be_finite_and_in_range(fault: str) -> None:
    """Item 4: NaN and inf in fault specs were taken."""
    for command in ("plant", "hil"):
        one_line_error(duav(command, "--interface", "virtual", "--fault", fault), f"fault {fault.split('=')[0]}")


def test_the_hil_plant_and_controller_numbers_are_bounded() -> None:
    one_line_error(duav("hil", "--rate-hz", "0"), "--rate-hz")
    one_line_error(duav("plant", "--setpoint-every", "1.5"), "--setpoint-every", "whole number")
    one_line_error(duav("controller", "--duration", "-1"), "--duration")
