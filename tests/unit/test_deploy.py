"""The deployment files in ``deploy/``: the systemd unit passes ``systemd-analyze verify`` without a word, broken
copies of it do not, the unit keeps the decisions that verify cannot see, networkd reads ``80-can0.network``
without a complaint, and ``controller.toml`` is exactly the configuration's keys and defaults.

``systemd-analyze verify`` checks that ExecStart='s program exists, and /opt/duav/bin/duav exists only on an
installed companion computer. So verify runs with ``--root`` on a temporary tree holding this machine's own
unit directory (sysinit.target and friends, which verify loads), the unit under test, and a stub executable at
the unit's ExecStart path. The stub comes from the pristine unit, so a broken copy whose ExecStart names
another program still fails.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import threading
from dataclasses import fields
from pathlib import Path

import pytest

from firmware_py import config

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
UNIT = DEPLOY / "duav-controller.service"
NETWORK = DEPLOY / "80-can0.network"
CONTROLLER_TOML = DEPLOY / "controller.toml"
SYSTEMD_ANALYZE = shutil.which("systemd-analyze") or "/usr/bin/systemd-analyze"
NETWORKD = "/lib/systemd/systemd-networkd"
HOST_UNIT_DIRS = (Path("/usr/lib/systemd/system"), Path("/lib/systemd/system"))


def _require(program: str) -> None:
    """CI machines have systemd installed: missing there is a failure, elsewhere (a laptop) a skip."""
    if not Path(program).exists():
        message = f"{program} is not installed (Debian package systemd)"
        if os.environ.get("CI"):
            pytest.fail(message, pytrace=False)
        pytest.skip(message)


def parse(text: str) -> list[tuple[str, str, str, int]]:
    """(section, key, value, line number) of every assignment in a systemd-style file, in order."""
    entries: list[tuple[str, str, str, int]] = []
    section = ""
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        assert not line.endswith("\\"), f"line {number}: continuation lines are not used in deploy/ files"
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, sep, value = line.partition("=")
        assert sep, f"line {number}: {raw!r} is neither a section, a comment nor an assignment"
        entries.append((section, key.strip(), value.strip(), number))
    return entries


def values(text: str, section: str, key: str) -> list[str]:
    return [v for s, k, v, _ in parse(text) if (s, k) == (section, key)]


def exec_programs(text: str) -> list[str]:
    """The programs of all Exec*= lines, without systemd's prefixes (-@:+!|)."""
    return [v.split()[0].lstrip("-@:+!|") for _, k, v, _ in parse(text) if k.startswith("Exec") and v]


def verify(tmp_path: Path, unit_text: str, stub_programs: list[str]) -> tuple[int, str]:
    """``systemd-analyze verify`` of ``unit_text`` in a private root; returns (exit status, what it printed)."""
    root = tmp_path / "root"
    for host_dir in {d.resolve() for d in HOST_UNIT_DIRS if d.is_dir()}:
        shutil.copytree(host_dir, root / host_dir.relative_to("/"), symlinks=True, dirs_exist_ok=True)
    for program in stub_programs:
        stub = root / program.lstrip("/")
        stub.parent.mkdir(parents=True, exist_ok=True)
        stub.write_text("#!/bin/sh\nexit 0\n")
        stub.chmod(0o755)
    unit = root / "etc/systemd/system" / UNIT.name
    unit.parent.mkdir(parents=True, exist_ok=True)
    unit.write_text(unit_text)
    # --recursive-errors=no: judge this unit, not the host's; --man=no: no man-db needed for Documentation=.
    proc = subprocess.run(
        [SYSTEMD_ANALYZE, "verify", f"--root={root}", "--man=no", "--recursive-errors=no", str(unit)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "SYSTEMD_LOG_LEVEL": "info", "SYSTEMD_LOG_COLOR": "0"},
    )
    return proc.returncode, (proc.stdout + proc.stderr).strip()


def test_unit_passes_systemd_analyze_verify_silently(tmp_path: Path) -> None:
    _require(SYSTEMD_ANALYZE)
    text = UNIT.read_text()
    status, output = verify(tmp_path, text, exec_programs(text))
    assert (status, output) == (0, ""), f"systemd-analyze verify said (exit {status}):\n{output}"


BROKEN = {
    "misspelled key": ("WatchdogSec=1s", "WatchdgSec=1s", "Unknown key"),
    "misspelled section": ("[Service]", "[Servic]", "Unknown section"),
    "bad restart value": ("Restart=on-failure", "Restart=on-falure", "restart specifier"),
    "bad time span": ("WatchdogSec=1s", "WatchdogSec=1x", "Failed to parse"),
    "bad address family": ("RestrictAddressFamilies=AF_CAN", "RestrictAddressFamilies=AF_CAM", "address family"),
    "bad syscall group": ("SystemCallFilter=@system-service", "SystemCallFilter=@system-servic", "group"),
    "bad service type": ("Type=notify", "Type=notfy", "service type"),
    "missing program": ("ExecStart=/opt/duav/bin/duav ", "ExecStart=/opt/duav/bin/duavv ", "not executable"),
}


@pytest.mark.parametrize("name", BROKEN)
def test_verify_rejects_a_broken_copy_of_the_unit(tmp_path: Path, name: str) -> None:
    """The check above is only worth something if verify speaks up about typos; these prove it does."""
    _require(SYSTEMD_ANALYZE)
    good, bad, expected = BROKEN[name]
    text = UNIT.read_text()
    broken, count = re.subn(f"^{re.escape(good)}", lambda _: bad, text, flags=re.MULTILINE)
    assert count == 1, f"no line of the unit starts with {good!r} exactly once: update this mutation"
    status, output = verify(tmp_path, broken, exec_programs(text))
    assert output, f"systemd-analyze verify said nothing about a unit with {bad!r} (exit {status})"
    assert expected in output, output


def test_unit_keeps_the_decisions_verify_cannot_see() -> None:
    """Valid settings that would break the controller (verify accepts all of them)."""
    text = UNIT.read_text()
    one = lambda section, key: values(text, section, key)  # noqa: E731
    assert one("Service", "Type") == ["notify"]
    (exec_start,) = one("Service", "ExecStart")
    assert exec_start.split()[:2] == ["/opt/duav/bin/duav", "controller"]
    assert "--config /etc/duav/controller.toml" in exec_start
    assert one("Service", "Restart") == ["on-failure"]
    # the bus the task opens is the device the unit is bound to (`duav controller` alone would open vcan0)
    channel = exec_start.split("--channel ")[1].split()[0]
    assert "--interface socketcan" in exec_start
    assert one("Unit", "BindsTo") == [f"sys-subsystem-net-devices-{channel}.device"]
    assert f"sys-subsystem-net-devices-{channel}.device" in one("Unit", "After")
    assert values(NETWORK.read_text(), "Match", "Name") == [channel]
    watchdog = one("Service", "WatchdogSec")
    assert len(watchdog) == 1 and watchdog[0] not in ("0", "infinity"), "the watchdog must be on"
    # PrivateNetwork= would give the task an empty network namespace: no can0 in it.
    assert one("Service", "PrivateNetwork") in ([], ["no"], ["false"])
    # RestrictRealtime= refuses SCHED_FIFO, which the config's real-time keys ask for.
    assert one("Service", "RestrictRealtime") in ([], ["no"], ["false"])
    families = " ".join(one("Service", "RestrictAddressFamilies")).split()
    assert {"AF_CAN", "AF_UNIX"} <= set(families), "AF_CAN for the bus, AF_UNIX for $NOTIFY_SOCKET"
    assert not families or not families[0].startswith("~"), "an allow list, not a deny list"
    # One source of truth for real-time policy: the config chooses, the unit only permits (LimitRTPRIO=).
    assert one("Service", "CPUSchedulingPolicy") == [] and one("Service", "LimitRTPRIO")
    assert one("Service", "CapabilityBoundingSet") == [""], "no capabilities: the rlimits are enough"


@pytest.mark.parametrize("path", [UNIT, NETWORK], ids=lambda p: p.name)
def test_every_setting_says_why(path: Path) -> None:
    lines = path.read_text().splitlines()
    for section, key, _, number in parse(path.read_text()):
        above = lines[number - 2].strip() if number >= 2 else ""
        assert above.startswith("#"), f"{path.name}:{number}: [{section}] {key}= has no comment line above it"


def test_network_file_sets_can0_at_one_megabit_with_bus_off_restart() -> None:
    text = NETWORK.read_text()
    assert values(text, "Match", "Name") == ["can0"]
    assert values(text, "CAN", "BitRate") == ["1000000"]
    restart = values(text, "CAN", "RestartSec")
    assert len(restart) == 1 and restart[0] not in ("0", "0ms", "0s"), "bus-off must restart automatically"
    assert values(text, "Link", "RequiredForOnline") == ["no"], "a CAN link never becomes 'online'"


def networkd_complaints(tmp_path: Path, text: str) -> list[str]:
    """Start systemd-networkd in fresh network and mount namespaces with only ``text`` as its configuration;
    return what it logged about the file. It parses .network files before it enumerates links, so its
    "Enumeration completed" ends the wait. Nothing outside the namespaces is touched."""
    src = tmp_path / NETWORK.name
    src.write_text(text)
    script = (
        "mount -t tmpfs tmpfs /etc/systemd && mkdir /etc/systemd/network && "
        f"cp {src} /etc/systemd/network/ && mount -t tmpfs tmpfs /run && mkdir /run/systemd && "
        f"exec {NETWORKD}"
    )
    proc = subprocess.Popen(
        ["unshare", "--mount", "--net", "--propagation", "private", "sh", "-c", script],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "SYSTEMD_LOG_TARGET": "console", "SYSTEMD_LOG_LEVEL": "info"},
    )
    assert proc.stdout is not None
    killer = threading.Timer(60, proc.kill)  # a networkd that never gets there must not hang the suite
    killer.start()
    lines: list[str] = []
    try:
        for line in proc.stdout:
            lines.append(line.rstrip())
            if "Enumeration completed" in line:
                break
    finally:
        killer.cancel()
        proc.terminate()
        proc.wait(timeout=30)
    if any("unshare failed" in line or "Operation not permitted" in line for line in lines):
        pytest.skip(f"cannot make namespaces here: {lines}")
    assert any("Enumeration completed" in line for line in lines), f"networkd did not finish starting: {lines}"
    return [line for line in lines if NETWORK.name in line]


def test_networkd_reads_the_network_file_without_complaint(tmp_path: Path) -> None:
    _require(NETWORKD)
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        pytest.skip("needs root and unshare(1) for private network and mount namespaces")
    text = NETWORK.read_text()
    assert networkd_complaints(tmp_path, text) == []
    # ... and the same networkd does complain about a broken copy, so the silence above means something.
    broken = text.replace("BitRate=", "BitRat=").replace("RestartSec=100ms", "RestartSec=100mz")
    complaints = networkd_complaints(tmp_path, broken)
    assert any("Unknown key 'BitRat'" in c for c in complaints), complaints
    assert any("100mz" in c for c in complaints), complaints


COMMENTED_ASSIGNMENT = re.compile(r"^# ([a-z][a-z0-9_]*) = ", re.MULTILINE)


def test_controller_toml_as_shipped_is_the_defaults() -> None:
    assert config.load_toml(CONTROLLER_TOML) == {}, "every key ships commented out"
    assert config.build(CONTROLLER_TOML) == config.ControllerSettings()


def test_controller_toml_lists_every_key_at_its_default(tmp_path: Path) -> None:
    """Uncommenting every assignment gives every key the configuration knows, in its section, at its default.

    Fails after a key is renamed, added or given a new default in firmware_py/config.py until the file is
    regenerated (proposal/config_keys.py renders it from the key table)."""
    uncommented = tmp_path / "controller.toml"
    uncommented.write_text(COMMENTED_ASSIGNMENT.sub(r"\1 = ", CONTROLLER_TOML.read_text()))
    flat = config.load_toml(uncommented)  # refuses unknown sections and keys, and keys in the wrong section
    assert set(flat) == {f.name for f in fields(config.ControllerSettings)}
    assert config.build(uncommented) == config.ControllerSettings()
    text = CONTROLLER_TOML.read_text()
    for key in flat:  # each key carries its unit or allowed values right above it
        block = text[: text.index(f"# {key} = ")].splitlines()[-2:]
        assert block[0].startswith("# ") and "allowed: " in block[1] and "default: " in block[1], (key, block)


def test_controller_toml_is_the_rendered_key_table() -> None:
    """deploy/controller.toml is `duav controller --print-config`, never typed by hand."""
    assert CONTROLLER_TOML.read_text() == config.render_toml()


def test_check_config_on_the_shipped_file_and_on_a_bad_one(tmp_path: Path) -> None:
    """Issue 13: --check-config on deploy/controller.toml exits 0; on rate_hz = -5 exits 2 naming the key and range."""
    import sys

    ok = subprocess.run(
        [sys.executable, "-m", "duav", "controller", "--check-config", str(CONTROLLER_TOML)],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
    )
    assert ok.returncode == 0, ok.stderr
    assert "[controller] rate_hz = 1000.0 Hz" in ok.stdout and "[limits] rudder_limit_deg = 35.0 deg" in ok.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text("[controller]\nrate_hz = -5\n")
    no = subprocess.run(
        [sys.executable, "-m", "duav", "controller", "--check-config", str(bad)],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
    )
    assert no.returncode == 2 and "[controller] rate_hz = -5" in no.stderr and "[1, 10000] Hz" in no.stderr
    assert "Traceback" not in no.stderr and no.stdout == ""


#: systemd-analyze security's exposure level (0 = fully locked down, 10 = exposed) the unit must not exceed
EXPOSURE_LIMIT = 2.0
EXPOSURE = re.compile(r"Overall exposure level for \S+: (\d+\.\d+) ")


def exposure(path: Path) -> tuple[float, int]:
    """``systemd-analyze security --offline=true`` of a unit file (systemd 252 reviews the file itself, no running
    manager needed): its overall exposure level, and the exit status with ``--threshold`` at EXPOSURE_LIMIT."""
    proc = subprocess.run(
        [
            SYSTEMD_ANALYZE,
            "security",
            "--offline=true",
            f"--threshold={EXPOSURE_LIMIT * 10:.0f}",
            "--no-pager",
            str(path),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "SYSTEMD_LOG_COLOR": "0", "SYSTEMD_COLORS": "0"},
    )
    found = EXPOSURE.search(proc.stdout + proc.stderr)
    assert found, f"no exposure level in systemd-analyze's output (exit {proc.returncode}):\n{proc.stdout[-800:]}"
    return float(found.group(1)), proc.returncode


def test_exposure_stays_at_most_two_and_is_the_one_the_deploy_page_records() -> None:
    _require(SYSTEMD_ANALYZE)
    score, status = exposure(UNIT)
    assert score <= EXPOSURE_LIMIT and status == 0, f"exposure {score} (limit {EXPOSURE_LIMIT}, exit {status})"
    page = (REPO / "docs" / "deploy.md").read_text()
    assert f"exposure level **{score}**" in page, f"docs/deploy.md does not record the exposure level {score}"


def test_exposure_check_sees_a_weaker_unit(tmp_path: Path) -> None:
    """Without the file-system, device, system-call and address-family restrictions the same check fails."""
    _require(SYSTEMD_ANALYZE)
    weak = tmp_path / UNIT.name
    dropped = ("ProtectSystem=", "ProtectHome=", "PrivateDevices=", "SystemCallFilter=", "RestrictAddressFamilies=")
    weak.write_text("\n".join(line for line in UNIT.read_text().splitlines() if not line.startswith(dropped)) + "\n")
    score, status = exposure(weak)
    assert score > EXPOSURE_LIMIT and status != 0, f"exposure {score}, exit {status}"
