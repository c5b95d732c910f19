"""The README's test command: it counts what pytest reports, from pytest's own closing line, and times its phases."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from testbed.bootstrap import phase_line, run_pytest, tally


def test_tally_reads_the_closing_line_of_a_real_pytest_run(tmp_path: Path) -> None:
    """A pytest session with two passes, a failure and a skip: the tally is what pytest itself said."""
    (tmp_path / "test_sample.py").write_text(
        "import pytest\n"
        "def test_a(): pass\n"
        "def test_b(): pass\n"
        "def test_c(): assert False\n"
        "@pytest.mark.skip(reason='x')\n"
        "def test_d(): pass\n"
    )
    # --color=yes: what pytest prints where its stdout is a terminal, as on the UML guest's console
    for options in ([], ["-q"], ["-q", "--color=yes"]):
        out = subprocess.run(
            [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", *options, str(tmp_path)],
            capture_output=True,
            text=True,
            cwd=tmp_path,
            timeout=120,
        )
        counts = [c for line in out.stdout.splitlines() if (c := tally(line)) is not None]
        assert counts == [{"passed": 2, "failed": 1, "skipped": 1}], out.stdout[-1500:]


def test_run_pytest_streams_and_counts(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "test_one.py").write_text("def test_a(): pass\n")
    seen: dict = {}
    code, counts = run_pytest(
        [
            sys.executable,
            "-c",
            "print('[vcan_runner] qemu guest booted in 14.5 s, real time at "
            "50 Hz; running the command in the guest');"
            "import pytest, sys; sys.exit(pytest.main(['-q', '-p', 'no:cacheprovider', "
            f"{str(tmp_path)!r}]))",
        ],
        seen,
    )
    assert code == 0 and counts == {"passed": 1} and seen == {"guest": "qemu", "vm_boot_s": 14.5, "realtime_hz": 50.0}
    assert "1 passed" in capsys.readouterr().out  # streamed through


@pytest.mark.parametrize("line", ["vcan round trip (vm, 200 frames) us: p50=571", "....  [100%]", "12 passed"])
def test_other_lines_are_not_counted(line: str) -> None:
    assert tally(line) is None


def test_phase_line() -> None:
    uml = {
        "install_s": 12.2,
        "host_tests_s": 80.4,
        "guest": "uml",
        "vm_boot_s": 2.4,
        "realtime_hz": 100.0,
        "vcan_phase_s": 150.0,
    }
    assert phase_line(uml) == (
        "phases: install 12 s, host tests 80 s, uml guest boot 2 s, vcan tests 148 s at 100 Hz real time"
    )
    assert "guest boot - (vcan0 native), vcan tests 100 s at 1000 Hz" in phase_line(
        {"vcan_phase_s": 100.0, "guest": "native", "realtime_hz": 1000.0}
    )
    with_systemd = {
        "install_s": 4,
        "host_tests_s": 123,
        "systemd_s": 401.4,
        "guest": "qemu",
        "vm_boot_s": 16,
        "realtime_hz": 50.0,
        "vcan_phase_s": 230,
    }
    assert phase_line(with_systemd) == (
        "phases: install 4 s, host tests 123 s, systemd 401 s, qemu guest boot 16 s, vcan tests 214 s at 50 Hz real "
        "time"
    )
    assert "systemd 401 s (beside the checks and the host tests), qemu guest boot" in phase_line(
        {**with_systemd, "systemd_beside": 1.0}
    )
    assert "host tests 123 s, systemd 111 s (uml, 100 Hz), qemu guest boot" in phase_line(
        {**with_systemd, "systemd_s": 111.2, "systemd_guest": "uml", "systemd_hz": 100.0}
    )
    # the site's build: beside the systemd phase by default, before the host tests with --systemd-beside
    assert "ruff 9 s, host tests 123 s, systemd 401 s, docs 150 s (beside the systemd phase), qemu" in phase_line(
        {**with_systemd, "checks_s": 9.2, "docs_s": 150.3, "docs_beside": 1.0}
    )
    assert "ruff 9 s, docs 150 s, host tests 123 s, systemd 401 s (beside the checks" in phase_line(
        {**with_systemd, "checks_s": 9.2, "docs_s": 150.3, "systemd_beside": 1.0}
    )


@pytest.mark.parametrize(
    ("line", "seen"),
    [
        (
            "[vcan_runner] uml guest booted in 2.4 s, real time at 100 Hz; running the command in the guest",
            {"guest": "uml", "vm_boot_s": 2.4, "realtime_hz": 100.0},
        ),
        (
            "[vcan_runner] vcan0 is native, real time at 1000 Hz; running in /w",
            {"guest": "native", "realtime_hz": 1000.0},
        ),
        (
            "[systemd] unit /w/deploy/duav-controller.service; guest uml at 100 Hz; prepare 21 s, boot to the test "
            "20 s, guest total 90 s; evidence in /w/out/systemd",
            {"systemd_guest": "uml", "systemd_hz": 100.0},
        ),
    ],
)
def test_run_pytest_reads_where_vcan0_came_from(line: str, seen: dict, capsys: pytest.CaptureFixture[str]) -> None:
    """The runner's own log line gives the phase line its guest, boot time and rate (one source: the runner)."""
    got: dict = {}
    code, _ = run_pytest([sys.executable, "-c", f"print({line!r})"], got)
    assert code == 0 and got == seen


def test_a_command_beside_the_host_tests_is_counted_and_timed(capsys: pytest.CaptureFixture[str]) -> None:
    """Its output is held back until collected, then shown whole; its closing line is tallied; its time is its own
    run's, not the wait for it."""
    from testbed.bootstrap import Beside

    beside = Beside(
        [
            sys.executable,
            "-c",
            "import time; print('[systemd] PASSED x: y'); time.sleep(0.3); "
            "print('[systemd] unit u; guest qemu at 50 Hz; prepare 1 s'); "
            "print('7 passed, 1 failed in 0.3s'); raise SystemExit(1)",
        ]
    )
    assert capsys.readouterr().out == ""
    beside.waiter.join()  # it has ended ...
    time.sleep(0.2)  # ... and is collected later: the time stays its own run's
    waited = time.monotonic() - beside.t0
    seen: dict = {}
    code, counts, elapsed = beside.collect(seen)
    assert (code, counts) == (1, {"passed": 7, "failed": 1})
    assert seen == {"systemd_guest": "qemu", "systemd_hz": 50.0}
    assert 0 < elapsed < waited and "[systemd] PASSED x: y" in capsys.readouterr().out


def test_the_lock_pins_every_dependency_of_the_project() -> None:
    """constraints.txt names an exact version for each library pyproject.toml asks for, in the base install and in
    every extra, so that the README's commands install what the suite was last green with."""
    import re as _re
    import tomllib

    from testbed.bootstrap import ALL_EXTRAS, CONSTRAINTS

    project = tomllib.loads((CONSTRAINTS.parent / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    assert set(ALL_EXTRAS.split(",")) == set(extras)
    wanted = [*project["dependencies"], *(d for ds in extras.values() for d in ds)]
    names = {_re.split(r"[<>=!~\[ ;]", d, maxsplit=1)[0].lower().replace("_", "-") for d in wanted} - {"duav"}
    pins = {
        line.split("==")[0].lower().replace("_", "-"): line.split("==")[1]
        for line in CONSTRAINTS.read_text().splitlines()
        if "==" in line and not line.startswith("#")
    }
    assert names <= set(pins), names - set(pins)
    assert all(_re.fullmatch(r"[\w.+!-]+", v) for v in pins.values())


def test_lock_text_keeps_the_pins_and_leaves_the_project_out() -> None:
    from testbed.bootstrap import lock_text

    text = lock_text("numpy==2.4.6\nduav==0.1.0\nScipy==1.17.1\n-e git+x#egg=duav\ncantools==45.1.0\n", "Python 3.11.7")
    pins = [line for line in text.splitlines() if not line.startswith("#")]
    assert pins == ["cantools==45.1.0", "numpy==2.4.6", "Scipy==1.17.1"]
    assert "python3 -m testbed lock" in text and "Python 3.11.7" in text
