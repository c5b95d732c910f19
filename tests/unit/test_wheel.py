"""The installable wheel (issue 13): it carries the contract, installs into a fresh venv without the HIL extra, and
the installed ``duav`` works from any directory."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

#: one xdist worker runs this module, so that its venv (a wheel built and installed: about a minute) is made
#: once, not once per worker
pytestmark = pytest.mark.xdist_group("test_wheel")

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def venv(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    dist, env, src = (tmp_path_factory.mktemp(n) for n in ("dist", "venv", "src"))
    # built from the checkout's files alone: a stale build/ directory (setuptools never empties it) would carry
    # modules that no longer exist into the wheel
    files = (
        subprocess.run(
            ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
            cwd=ROOT,
            capture_output=True,
            check=True,
            timeout=60,
        )
        .stdout.decode()
        .split("\0")
    )
    for name in filter(None, files):
        if (ROOT / name).is_file():
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, src / name)
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(dist), str(src)], check=True, timeout=300
    )
    (wheel,) = dist.glob("duav-*.whl")
    subprocess.run([sys.executable, "-m", "venv", str(env)], check=True, timeout=120)
    subprocess.run(
        [str(env / "bin" / "pip"), "install", "-q", "--disable-pip-version-check", str(wheel)], check=True, timeout=600
    )
    return wheel, env


def test_the_wheel_carries_the_one_dbc(venv: tuple[Path, Path]) -> None:
    wheel, _ = venv
    with zipfile.ZipFile(wheel) as z:
        assert z.read("firmware_py/dbc/duav.dbc") == (ROOT / "dbc" / "duav.dbc").read_bytes()
        assert "duav.py" in z.namelist()


def test_the_wheel_carries_no_test_machinery(venv: tuple[Path, Path]) -> None:
    """A user's install holds the controller and the harness, never the VM runner, the fork server or the bootstrap."""
    wheel, _ = venv
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
    packages = {n.split("/")[0] for n in names if n.endswith(".py")}
    assert packages == {"duav.py", "firmware_py", "hil"}, packages
    assert not [n for n in names if any(w in n for w in ("forkserver", "vcan_runner", "bootstrap", "testbed"))]
    assert "hil/orchestrate.py" in names and "hil/plant.py" in names  # the harness itself is there


def test_the_installed_duav_runs_from_any_directory(venv: tuple[Path, Path], tmp_path: Path) -> None:
    _, env = venv
    duav = env / "bin" / "duav"
    busload = subprocess.run([str(duav), "busload"], capture_output=True, text=True, cwd=tmp_path, timeout=60)
    assert busload.returncode == 0, busload.stderr
    assert "RUDDER_CMD" in busload.stdout and "total" in busload.stdout
    ctrl = subprocess.run(
        [str(duav), "controller", "--interface", "virtual", "--channel", "wheel", "--duration", "0.3", "--autostart"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=60,
    )
    assert ctrl.returncode == 0, ctrl.stderr
    assert "summary: ticks" in ctrl.stderr
    code = "from firmware_py.wire import dbc; print(dbc.dbc_path())"
    where = subprocess.run(
        [str(env / "bin" / "python"), "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=60
    )
    assert str(env) in where.stdout and where.stdout.strip().endswith("firmware_py/dbc/duav.dbc")
    # a controller-only install: the HIL commands say what they miss instead of a traceback
    sim = subprocess.run([str(duav), "sim"], capture_output=True, text=True, cwd=tmp_path, timeout=60)
    assert sim.returncode == 1 and "pip install 'duav[hil]'" in sim.stderr and "Traceback" not in sim.stderr
