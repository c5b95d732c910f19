"""The board install's guard (issue 30): every run-time dependency of the controller, at its pin, has an arm64
route, either a wheel the registry has (``testbed/arm64-wheels.txt``, verified against the registry by
``python3 -m testbed wheelhouse --arch arm64``) or a build rule (``testbed.wheelhouse.BUILD_RULES``). Offline and
fast: it reads pyproject.toml, constraints.txt, the table and the installed packages' metadata."""

from __future__ import annotations

import pytest

from testbed import wheelhouse as wh

TABLE = wh.read_table(wh.TABLE.read_text())
PINS = wh.read_pins(wh.CONSTRAINTS.read_text())
ROOTS = wh.project_dependencies(wh.PYPROJECT.read_text())


def closure(
    roots: list[str] = ROOTS, pins: dict[str, str] = PINS, requires=wh.installed_requires, machine: str = "aarch64"
) -> wh.Closure:
    return wh.runtime_closure(roots, pins, requires, TABLE.get, machine)


def test_every_runtime_dependency_of_this_checkout_has_an_arm64_route():
    found = wh.current_closure()
    assert found.problems == []
    assert wh.route_problems(found.versions, TABLE, wh.BUILD_RULES) == []
    # the closure is the controller's, not the harness's: the firmware's libraries in, the HIL's and tests' out
    assert {"numpy", "python-can", "cantools", "autosar-e2e", "hdrhistogram", "daqp", "bitstruct"} <= set(
        found.versions
    )
    assert not {"scipy", "matplotlib", "clarabel", "pytest", "hypothesis"} & set(found.versions)
    assert found.versions["numpy"] == PINS["numpy"]


def test_a_new_dependency_without_a_route_fails():
    fake = {"zstandard": []}
    roots = [*ROOTS, "zstandard>=0.23"]
    found = closure(roots, {**PINS, "zstandard": "0.23.0"}, lambda n: fake.get(n, wh.installed_requires(n)))
    problems = wh.route_problems(found.versions, TABLE, wh.BUILD_RULES)
    assert len(problems) == 1 and problems[0].startswith("zstandard==0.23.0: no arm64 wheel known")


def test_a_new_dependency_that_is_not_installed_or_not_pinned_fails():
    found = closure([*ROOTS, "zstandard>=0.23"])
    assert any(p.startswith("zstandard (required by pyproject.toml): pinned neither") for p in found.problems)
    found = closure([*ROOTS, "zstandard>=0.23"], {**PINS, "zstandard": "0.23.0"})
    assert any(p.startswith("zstandard (required by pyproject.toml): not installed") for p in found.problems)


def test_a_pin_moved_to_a_version_not_known_to_have_an_arm64_wheel_fails():
    found = closure(pins={**PINS, "numpy": "2.9.0"})
    assert found.problems == []
    problems = wh.route_problems(found.versions, TABLE, wh.BUILD_RULES)
    assert problems == [p for p in problems if p.startswith("numpy==2.9.0: no arm64 wheel known (the table has")]
    assert len(problems) == 1


def test_a_new_transitive_dependency_fails():
    """cantools growing a requirement is caught as well as pyproject.toml growing one."""

    def requires(name: str) -> list[str] | None:
        if name == "cantools":
            return [*(wh.installed_requires(name) or []), "lz4>=4"]
        return [] if name == "lz4" else wh.installed_requires(name)

    found = closure(pins={**PINS, "lz4": "4.4.4"}, requires=requires)
    problems = wh.route_problems(found.versions, TABLE, wh.BUILD_RULES)
    assert [p.split(":")[0] for p in problems] == ["lz4==4.4.4"]


def test_a_build_rule_covers_its_package_at_any_pin():
    found = closure(pins={**PINS, "autosar-e2e": "1.1.0"})
    assert found.versions["autosar-e2e"] == "1.1.0"
    assert wh.route_problems(found.versions, TABLE, wh.BUILD_RULES) == []
    del_rule = {k: v for k, v in wh.BUILD_RULES.items() if k != "autosar-e2e"}
    assert [p.split(":")[0] for p in wh.route_problems(found.versions, TABLE, del_rule)] == ["autosar-e2e==1.1.0"]


@pytest.mark.parametrize(
    ("marker", "kept"),
    [
        ('; sys_platform == "win32"', False),
        ('; platform_machine == "aarch64"', True),
        ('; python_version < "3.10"', False),
        ('; extra == "plot"', False),
    ],
)
def test_markers_are_those_of_the_board(marker, kept):
    found = closure(
        [*ROOTS, "zstandard>=0.23" + marker],
        {**PINS, "zstandard": "0.23.0"},
        lambda n: [] if n == "zstandard" else wh.installed_requires(n),
    )
    assert ("zstandard" in found.versions) is kept


def test_a_pin_that_breaks_a_requirement_is_reported():
    found = closure(pins={**PINS, "numpy": "1.20.0"})
    assert any(p.startswith("numpy==1.20.0 does not satisfy numpy>=1.26") for p in found.problems)


@pytest.mark.parametrize(
    ("filename", "machine", "fits"),
    [
        ("numpy-2.4.6-cp311-cp311-manylinux_2_27_aarch64.manylinux_2_28_aarch64.whl", "aarch64", True),
        ("numpy-2.4.6-cp311-cp311-manylinux_2_27_x86_64.manylinux_2_28_x86_64.whl", "aarch64", False),
        ("numpy-2.4.6-cp312-cp312-manylinux_2_27_aarch64.whl", "aarch64", False),
        ("autosar_e2e-1.0.0-cp311-abi3-manylinux1_x86_64.whl", "x86_64", True),
        ("autosar_e2e-1.0.0-cp311-cp311-linux_aarch64.whl", "aarch64", True),
        ("cantools-45.1.0-py3-none-any.whl", "aarch64", True),
        ("pbr-7.1.3-py2.py3-none-any.whl", "x86_64", True),
    ],
)
def test_wheel_fits_the_board(filename, machine, fits):
    assert wh.wheel_fits(filename, machine) is fits


def test_the_platform_tags_stop_at_debian_12s_glibc():
    tags = wh.platform_tags("aarch64")
    assert "manylinux_2_36_aarch64" in tags and "manylinux_2_37_aarch64" not in tags
    assert "manylinux2014_aarch64" in tags and "linux_aarch64" in tags


def test_pip_sees_neither_this_machines_pip_config_nor_its_find_links(monkeypatch):
    """A local find-links or constraint must not stand in for the registry, nor slip into the --no-index install."""
    monkeypatch.setenv("PIP_FIND_LINKS", "/opt/wheels")
    monkeypatch.setenv("PIP_CONSTRAINT", "/etc/xdg/pip/constraints.txt")
    monkeypatch.setenv("PIP_CERT", "/etc/ssl/certs/ca-certificates.crt")
    env = wh.pip_env()
    assert "PIP_FIND_LINKS" not in env and "PIP_CONSTRAINT" not in env
    assert env["PIP_CERT"] == "/etc/ssl/certs/ca-certificates.crt"
    assert env["PIP_CONFIG_FILE"] == wh.os.devnull
