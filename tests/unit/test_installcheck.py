"""``duav controller --check-install`` (issue 19): the unit's ProtectHome=/DynamicUser= hide an interpreter that lives
in a home directory, and every start then fails with 203/EXEC; the check says so before anything is enabled."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

import duav
from firmware_py import installcheck

SYSTEM = {"executable": "/usr/bin/python3.11", "prefix": "/opt/duav", "base_prefix": "/usr"}


def test_a_venv_of_the_system_python_is_fine() -> None:
    assert installcheck.problem(**SYSTEM) is None


@pytest.mark.parametrize(
    ("where", "paths"),
    [
        (
            "/root",
            {
                "executable": "/root/.pyenv/versions/3.11.7/bin/python3.11",
                "base_prefix": "/root/.pyenv/versions/3.11.7",
            },
        ),
        ("/home", {"base_prefix": "/home/pilot/miniconda3"}),
        ("/run/user", {"prefix": "/run/user/1000/venv"}),
    ],
)
def test_an_interpreter_under_a_home_directory_is_named(where: str, paths: dict[str, str]) -> None:
    message = installcheck.problem(**{**SYSTEM, **paths})
    assert message is not None and "\n" not in message
    assert f"lives under {where}," in message and "203/EXEC" in message and "/usr/bin/python3 -m venv" in message


def test_a_name_that_only_starts_like_a_home_directory_is_not_one() -> None:
    assert installcheck.problem(**{**SYSTEM, "base_prefix": "/homebrew/python", "prefix": "/rootfs/venv"}) is None


def test_symlinks_are_resolved(tmp_path: Path) -> None:
    """A venv's bin/python3 is a symlink: what counts is where it leads (a venv in /opt made from pyenv's Python)."""
    link = tmp_path / "python3"
    link.symlink_to("/root/.pyenv/versions/3.11.7/bin/python3.11")
    message = installcheck.problem(**{**SYSTEM, "executable": str(link)})
    assert message is not None and "/root/.pyenv/versions/3.11.7/bin/python3.11 lives under /root" in message


def _check_install(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], paths: dict[str, str], *extra: str
) -> tuple[int, str, str]:
    monkeypatch.setattr(sys, "executable", paths["executable"])
    monkeypatch.setattr(sys, "prefix", paths["prefix"])
    monkeypatch.setattr(sys, "base_prefix", paths["base_prefix"])
    code = duav.main(["controller", "--check-install", *extra])
    out, err = capsys.readouterr()
    return code, out, err


def test_check_install_fails_in_one_line_under_root(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    paths = {**SYSTEM, "executable": "/root/.pyenv/versions/3.11.7/bin/python3.11"}
    code, out, err = _check_install(monkeypatch, capsys, paths)
    assert (code, out) == (1, "")
    assert err.startswith("duav controller: error: the interpreter /root/") and err.count("\n") == 1


def test_check_install_passes_for_the_system_python(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, err = _check_install(monkeypatch, capsys, SYSTEM)
    assert (code, err) == (0, "")
    assert out.startswith("install: /usr/bin/python3.11") and out.count("\n") == 1


def test_check_install_with_check_config_checks_both(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    good = Path(__file__).resolve().parents[2] / "deploy" / "controller.toml"
    code, out, _ = _check_install(monkeypatch, capsys, SYSTEM, "--check-config", str(good))
    assert code == 0 and out.startswith("install: ") and "[controller] rate_hz = 1000.0 Hz" in out
    bad = tmp_path / "bad.toml"
    bad.write_text("[controller]\nrate_hz = -5\n")
    code, out, err = _check_install(monkeypatch, capsys, SYSTEM, "--check-config", str(bad))
    assert code == 2 and out.startswith("install: ") and "[controller] rate_hz = -5: allowed range" in err
    # a bad interpreter is reported first, and the config is not even read
    code, out, err = _check_install(
        monkeypatch, capsys, {**SYSTEM, "base_prefix": "/home/u/py"}, "--check-config", str(bad)
    )
    assert (code, out) == (1, "") and "lives under /home" in err
