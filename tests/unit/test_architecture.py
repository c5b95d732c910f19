"""The arrows point one way: the import contracts of pyproject.toml hold, and the controller runs alone."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
HEAVY = ("scipy", "matplotlib")


def imported_modules(argv: list[str]) -> set[str]:
    """Every module a real process of ``argv`` imports (``python -X importtime``), the process run for real."""
    proc = subprocess.run(
        [sys.executable, "-X", "importtime", *argv], capture_output=True, text=True, cwd=ROOT, timeout=120
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return {m.group(1).strip() for m in re.finditer(r"^import time:\s+\d+ \|\s+\d+ \|\s+(.+)$", proc.stderr, re.M)}


def test_the_import_contracts_hold() -> None:
    lint = shutil.which("lint-imports")
    assert lint, "import-linter is a test dependency (pip install -e .[test])"
    proc = subprocess.run([lint, str(ROOT / "pyproject.toml")], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:]
    contracts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]
    assert len(contracts) >= 6  # the firmware, the harness against the test bed, the layers, laws, models, cycles
    assert f"{len(contracts)} kept, 0 broken" in proc.stdout


@pytest.mark.parametrize("entry", [["-m", "firmware_py"], ["-m", "duav", "controller"]])
def test_the_controller_process_imports_no_harness_and_no_heavy_library(entry: list[str]) -> None:
    modules = imported_modules(
        [*entry, "--interface", "virtual", "--channel", "arch", "--duration", "0.05", "--autostart"]
    )
    assert "firmware_py.node" in modules  # it did run the controller
    hil = sorted(m for m in modules if m == "hil" or m.startswith("hil."))
    assert hil == [], hil
    assert not [m for m in modules if m.split(".")[0] in HEAVY]


def test_duav_help_lists_every_command_and_each_has_help() -> None:
    from duav import COMMANDS

    out = subprocess.run([sys.executable, "-m", "duav", "--help"], capture_output=True, text=True, check=True).stdout
    for name in COMMANDS:
        assert re.search(rf"^\s+{name}\b", out, re.M), name
        sub = subprocess.run([sys.executable, "-m", "duav", name, "--help"], capture_output=True, text=True)
        assert sub.returncode == 0 and f"usage: duav {name}" in sub.stdout, name


def _first_party_imports(path: Path) -> list[tuple[int, str]]:
    """Every first-party module ``path`` imports, at any depth (the lazy imports inside functions included)."""
    import ast

    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found += [(node.lineno, node.module)] + [(node.lineno, f"{node.module}.{a.name}") for a in node.names]
    return [(line, name) for line, name in found if name.split(".")[0] in ("firmware_py", "hil", "duav")]


def test_every_import_of_the_wheel_names_a_module_or_name_that_exists() -> None:
    """A subcommand imports its modules only when it runs, so a lazy import of a module that moved away (the VM
    runner, out of hil/) fails only in the one command that reaches it: every such import is resolved here."""
    import importlib
    import importlib.util

    def exists(name: str) -> bool:
        try:
            if importlib.util.find_spec(name) is not None:
                return True
        except ModuleNotFoundError:  # its parent is missing, or a module, not a package
            pass
        parent, _, attr = name.rpartition(".")  # ``from pkg.mod import name``: a name of the module
        return bool(parent) and exists(parent) and hasattr(importlib.import_module(parent), attr)

    paths = [ROOT / "duav.py", *sorted((ROOT / "firmware_py").rglob("*.py")), *sorted((ROOT / "hil").rglob("*.py"))]
    missing = [
        f"{path.relative_to(ROOT)}:{line}: {name}"
        for path in paths
        for line, name in _first_party_imports(path)
        if not exists(name)
    ]
    assert missing == [], missing
