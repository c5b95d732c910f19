"""Host tests of testbed.vcan_runner (fast; no VM boot, no vcan needed).

The generated guest script is executed with the host's /bin/sh, with stub ``modprobe``/``ip``
executables, which checks quoting, environment export, cwd and exit-code bookkeeping exactly
as the guest will see them.  Real VM boots are verified by hand (see the runner's docs).
"""

from __future__ import annotations

import json
import os
import shlex
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from testbed import vcan_runner as vr

TRICKY_ARGS = ["a b", "c'd", 'e"f', "$HOME", "`id`", "x;y", "new\nline", "*", ""]


def _stub_bin(tmp_path: Path, rc: int = 0) -> Path:
    """Directory with ``modprobe`` and ``ip`` stubs exiting with ``rc``."""
    bindir = tmp_path / "stubbin"
    bindir.mkdir()
    for name in ("modprobe", "ip"):
        stub = bindir / name
        stub.write_text(f"#!/bin/sh\nexit {rc}\n")
        stub.chmod(0o755)
    return bindir


def _run_script(tmp_path: Path, cmd: list[str] | str, env: dict[str, str], stub_rc: int = 0):
    """Build the guest script for ``cmd`` and run it with sh on the host; return (proc, rc file)."""
    rc_file = tmp_path / "rc"
    workdir = tmp_path / "work dir"
    workdir.mkdir(exist_ok=True)
    script = tmp_path / "guest.sh"
    script.write_text(vr.build_guest_script(cmd, cwd=workdir, env=env, rc_file=rc_file))
    path = f"{_stub_bin(tmp_path, stub_rc)}{os.pathsep}{os.environ['PATH']}"
    proc = subprocess.run(
        ["/bin/sh", str(script)], env={"PATH": path}, capture_output=True, text=True, timeout=30, check=False
    )
    return proc, rc_file


def test_guest_script_quotes_argv(tmp_path: Path) -> None:
    """Every argv element reaches the command unchanged, in the requested cwd."""
    code = "import json, os, sys; print(json.dumps([os.getcwd(), sys.argv[1:]]))"
    proc, rc_file = _run_script(tmp_path, [sys.executable, "-c", code, *TRICKY_ARGS], {})
    assert proc.returncode == 0, proc.stderr
    cwd, argv = json.loads(proc.stdout)
    assert cwd == str(tmp_path / "work dir")
    assert argv == TRICKY_ARGS
    assert rc_file.read_text().strip() == "0"


def test_guest_script_exports_env(tmp_path: Path) -> None:
    """Given env vars (with shell metacharacters) and the DUAV_* markers are exported."""
    tmpdir = tmp_path / "guest tmp"
    env = vr.guest_env(
        {"WEIRD": 'it\'s $x "q" `id`', "TMPDIR": str(tmpdir)}, host={"PATH": "/usr/bin:/bin", "HOME": "/h o"}
    )
    keys = ["WEIRD", "HOME", "DUAV_VCAN_WHERE", "DUAV_IN_VM", "PYTHONUNBUFFERED"]
    code = f"import json, os; print(json.dumps({{k: os.environ.get(k) for k in {keys!r}}}))"
    proc, _ = _run_script(tmp_path, [sys.executable, "-c", code], env)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout) == {
        "WEIRD": 'it\'s $x "q" `id`',
        "HOME": "/h o",
        "DUAV_VCAN_WHERE": "qemu",
        "DUAV_IN_VM": "1",
        "PYTHONUNBUFFERED": "1",
    }
    assert tmpdir.is_dir()


@pytest.mark.parametrize(
    ("cmd", "expected"),
    [
        ([sys.executable, "-c", "raise SystemExit(3)"], 3),
        ("exit 7", 7),
        ("false || exit 42", 42),
        (["sh", "-c", "kill -9 $$"], 137),
    ],
)
def test_guest_script_propagates_exit_code(tmp_path: Path, cmd: list[str] | str, expected: int) -> None:
    """The command's exit code is the script's exit code and is written to the rc file."""
    proc, rc_file = _run_script(tmp_path, cmd, {})
    assert proc.returncode == expected
    assert rc_file.read_text().strip() == str(expected)


def test_guest_script_vcan_setup_failure_is_runner_failure(tmp_path: Path) -> None:
    """If modprobe/ip fail, the command is not run and the code is RUNNER_FAILURE."""
    proc, rc_file = _run_script(tmp_path, ["touch", str(tmp_path / "ran")], {}, stub_rc=1)
    assert proc.returncode == vr.RUNNER_FAILURE
    assert rc_file.read_text().strip() == str(vr.RUNNER_FAILURE)
    assert not (tmp_path / "ran").exists()
    assert "setup failed" in proc.stderr


def test_guest_script_sets_up_vcan0_first() -> None:
    """The script loads vcan, creates and raises vcan0 and vcan1 with txqueuelen 1000 before the command."""
    text = vr.build_guest_script(["true"], cwd=Path("/w"), env={}, rc_file=Path("/tmp/r"))
    for ch in ("vcan0", "vcan1"):
        for part in (
            "modprobe vcan",
            f"ip link add dev {ch} type vcan",
            f"ip link set up {ch}",
            f"ip link set {ch} txqueuelen 1000",
        ):
            assert part in text
    assert text.index("txqueuelen") < text.index("cd /w")


def test_guest_script_rejects_bad_env_names() -> None:
    """Names that are not shell identifiers cannot be exported and are refused."""
    with pytest.raises(vr.RunnerError):
        vr.build_guest_script(["true"], cwd=Path("/w"), env={"A;rm -rf /": "x"}, rc_file=Path("/r"))


def test_guest_env_puts_interpreter_first() -> None:
    """PATH starts with the interpreter's bin dir, without duplicates; env overrides host."""
    bindir = str(Path(sys.executable).parent)
    env = vr.guest_env({"HOME": "/other"}, host={"PATH": f"/usr/bin:{bindir}:/bin", "HOME": "/root"})
    assert env["PATH"].split(os.pathsep) == [bindir, "/usr/bin", "/bin"]
    assert env["HOME"] == "/other"
    assert "PYTHONPATH" not in env


def test_vng_argv(tmp_path: Path) -> None:
    """vng runs TCG with 9p, 2 CPUs, 2G, deduplicated rwdirs and a short --exec."""
    script = tmp_path / "dir with space" / "guest.sh"
    nested = tmp_path / "sub"
    nested.mkdir()
    argv = vr.build_vng_argv(Path("/x/vng"), Path("/boot/vmlinuz-1"), script, [tmp_path, nested, tmp_path])
    assert argv[:3] == ["/x/vng", "-r", "/boot/vmlinuz-1"]
    for flag in ("--disable-kvm", "--force-9p"):
        assert flag in argv
    assert argv[argv.index("--cpus") + 1] == "2"
    assert argv[argv.index("--memory") + 1] == "2G"
    rwdirs = [argv[i + 1] for i, a in enumerate(argv) if a == "--rwdir"]
    assert rwdirs == [str(tmp_path.resolve())]
    assert shlex.split(argv[argv.index("--exec") + 1]) == ["/bin/sh", str(script)]


def _fake_boot(tmp_path: Path, versions: list[str]) -> Path:
    """A fake /boot with ``vmlinuz-<v>`` files plus some distractors."""
    boot = tmp_path / "boot"
    boot.mkdir()
    for v in versions:
        (boot / f"vmlinuz-{v}").write_bytes(b"\0")
        (boot / f"config-{v}").write_text("")
    (boot / "vmlinuz-99-dir").mkdir()
    return boot


def test_find_kernel_picks_newest(tmp_path: Path) -> None:
    """Version-aware: 6.1.0-58 beats 6.1.0-9 and 5.10; directories are ignored."""
    boot = _fake_boot(tmp_path, ["5.10.0-30-amd64", "6.1.0-9-amd64", "6.1.0-58-amd64"])
    assert vr.find_kernel(boot, modules_dir=None) == boot / "vmlinuz-6.1.0-58-amd64"


def test_find_kernel_prefers_installed_modules(tmp_path: Path) -> None:
    """A kernel whose /lib/modules/<ver> exists wins over a newer one without modules."""
    boot = _fake_boot(tmp_path, ["6.1.0-9-amd64", "6.1.0-58-amd64"])
    mods = tmp_path / "modules"
    (mods / "6.1.0-9-amd64").mkdir(parents=True)
    assert vr.find_kernel(boot, modules_dir=mods) == boot / "vmlinuz-6.1.0-9-amd64"
    assert vr.find_kernel(boot, modules_dir=tmp_path / "none") == boot / "vmlinuz-6.1.0-58-amd64"


def test_find_kernel_none(tmp_path: Path) -> None:
    """No vmlinuz at all gives None."""
    assert vr.find_kernel(_fake_boot(tmp_path, []), modules_dir=None) is None


def _direct_af_can_error() -> OSError | None:
    """Create an AF_CAN raw socket directly; return the error or None."""
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        return exc
    return None


def test_native_state_consistent_with_socket_probe() -> None:
    """Without AF_CAN: "unavailable" with the errno in the reason; with it: a valid state."""
    err = _direct_af_can_error()
    probe = vr.probe_native_vcan()
    assert vr.native_vcan_state() == probe.state
    if err is not None:
        assert probe.state == "unavailable"
        assert f"Errno {err.errno}" in probe.reason
    else:
        assert probe.state in ("up", "creatable", "unavailable")


def test_pump_swallows_marker_only() -> None:
    """The guest-up marker line is removed and signalled; all other bytes pass unchanged."""
    r, w = os.pipe()
    out_r, out_w = os.pipe()
    up = threading.Event()
    payload = b"early\n" + vr.GUEST_UP_MARKER.encode() + b"\nlate partial"
    with open(r, "rb") as src, open(out_w, "wb") as dst:
        t = threading.Thread(target=vr._pump, args=(src, dst, up))
        t.start()
        os.write(w, payload)
        os.close(w)
        t.join(timeout=5)
    with open(out_r, "rb") as res:
        assert res.read() == b"early\nlate partial"
    assert up.is_set()


def test_ensure_vm_tooling_quick_when_present(monkeypatch: pytest.MonkeyPatch) -> None:
    """With everything present no installer runs (no apt-get update)."""
    monkeypatch.setattr(vr, "missing_apt_packages", list)
    monkeypatch.setattr(vr, "find_vng", lambda: Path("/x/vng"))
    monkeypatch.setattr(vr, "find_kernel", lambda: Path("/boot/vmlinuz-1"))

    def boom(*_a: object, **_k: object) -> None:
        raise AssertionError("installer must not run")

    monkeypatch.setattr(vr, "_run_streamed", boom)
    assert vr.ensure_vm_tooling() == vr.VmTooling(Path("/x/vng"), Path("/boot/vmlinuz-1"))


def test_runner_failure_is_125(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """A tooling failure gives RUNNER_FAILURE, distinct from the command's own code."""

    def fail() -> vr.VmTooling:
        raise vr.RunnerError("no /boot/vmlinuz-* kernel found")

    monkeypatch.setattr(vr, "ensure_vm_tooling", fail)
    assert vr.run_with_vcan(["true"], cwd=tmp_path, timeout_s=5, guest="qemu") == vr.RUNNER_FAILURE
    assert vr.run_with_vcan(["true"], cwd=tmp_path, timeout_s=5, guest="no-such") == vr.RUNNER_FAILURE


def _fake_uml_modules(root: Path, version: str, missing: str | None = None) -> Path:
    for m in vr.UML_MODULES:
        if m != missing:
            (root / version / "kernel" / m).parent.mkdir(parents=True, exist_ok=True)
            (root / version / "kernel" / m).write_bytes(b"")
    return root


def test_find_uml_takes_the_newest_complete_module_tree(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The newest tree holding all four CAN modules wins, in load order; an incomplete one does not count."""
    monkeypatch.setattr(vr.shutil, "which", lambda name: "/usr/bin/linux.uml" if name == "linux.uml" else None)
    root = _fake_uml_modules(tmp_path, "6.1.9")
    _fake_uml_modules(root, "6.1.176")
    _fake_uml_modules(root, "6.2.1", missing="drivers/net/can/vcan.ko")
    tools = vr.find_uml(root)
    assert tools is not None and tools.kernel == Path("/usr/bin/linux.uml")
    assert [m.name for m in tools.modules] == ["can.ko", "can-raw.ko", "can-dev.ko", "vcan.ko"]
    assert all(m.is_relative_to(root / "6.1.176") for m in tools.modules)
    assert vr.find_uml(tmp_path / "none") is None


def test_uml_init_loads_the_modules_in_order_then_runs_and_powers_off() -> None:
    """PID 1 mounts what a process needs, loads can, can-raw, can-dev, vcan in that order, brings up vcan0 alone
    with txqueuelen 1000 before the command, records its code in the host file and ends with poweroff -f."""
    mods = [Path(f"/m/{n}.ko") for n in ("can", "can-raw", "can-dev", "vcan")]
    text = vr.build_uml_init(["true"], cwd=Path("/w"), env={"A": "b"}, rc_file=Path("/var/tmp/x/rc"), modules=mods)
    assert text.startswith("#!/bin/sh\n")
    for mount in ("mount -t proc proc /proc", "mount -t sysfs sysfs /sys", "mount -t tmpfs tmpfs /run"):
        assert mount in text
    assert "tmpfs /tmp" not in text, "a checkout under the host's /tmp must stay visible"
    idx = [text.index(f"insmod {m}") for m in mods]
    assert idx == sorted(idx)
    assert "ip link add dev vcan0 type vcan" in text and "vcan1" not in text
    assert idx[-1] < text.index("txqueuelen 1000") < text.index("cd /w") < text.index("export A=b")
    assert 'echo "$rc" > /var/tmp/x/rc' in text
    assert text.rstrip().endswith("exec busybox poweroff -f")


def test_uml_argv_boots_the_host_root_through_hostfs(tmp_path: Path) -> None:
    tools = vr.UmlTooling(Path("/usr/bin/linux.uml"), ())
    argv = vr.build_uml_argv(tools, tmp_path / "init.sh", tmp_path)
    assert argv[0] == "/usr/bin/linux.uml"
    for arg in (
        "mem=3G",
        "rootfstype=hostfs",
        "rootflags=/",
        "rw",
        f"init={tmp_path / 'init.sh'}",
        f"uml_dir={tmp_path}",
        "con0=null,fd:1",
        "con1=null,fd:2",
    ):
        assert arg in argv


def _no_native(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    ran: list[str] = []
    monkeypatch.setattr(vr, "ensure_vcan_native", lambda channel=vr.CHANNEL: False)
    monkeypatch.setattr(vr, "_run_vm", lambda *a, **k: ran.append("qemu") or 5)
    return ran


def test_a_uml_guest_that_does_not_boot_falls_back_to_qemu(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    ran = _no_native(monkeypatch)

    def no_boot(*_a: object) -> int:
        ran.append("uml")
        raise vr.GuestDidNotBoot("ptrace refused")

    monkeypatch.setattr(vr, "_run_uml", no_boot)
    assert vr.run_with_vcan(["true"], cwd=tmp_path, timeout_s=5) == 5
    assert ran == ["uml", "qemu"]
    ran.clear()
    assert vr.run_with_vcan(["true"], cwd=tmp_path, timeout_s=5, guest="uml") == vr.RUNNER_FAILURE
    assert ran == ["uml"], "a named guest has no fallback"


def test_a_uml_guest_that_dies_under_the_command_is_not_run_again(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """Once the command started, its failure is the answer: running it a second time in qemu would hide it."""
    ran = _no_native(monkeypatch)

    def died(*_a: object) -> int:
        ran.append("uml")
        raise vr.RunnerError("the uml guest ended before the command finished")

    monkeypatch.setattr(vr, "_run_uml", died)
    monkeypatch.setattr(vr, "find_uml", lambda: vr.UmlTooling(Path("/usr/bin/linux.uml"), ()))
    assert vr.run_with_vcan(["true"], cwd=tmp_path, timeout_s=5) == vr.RUNNER_FAILURE
    assert ran == ["uml"]


def test_native_path_exit_code_and_env(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """Natively the command's code is returned and DUAV_VCAN_WHERE=native is exported."""
    monkeypatch.setattr(vr, "ensure_vcan_native", lambda channel=vr.CHANNEL: True)
    out = tmp_path / "where"
    rc = vr.run_with_vcan(
        f'printf %s "$DUAV_VCAN_WHERE $X" > {shlex.quote(str(out))}; exit 4', cwd=tmp_path, timeout_s=10, env={"X": "y"}
    )
    assert rc == 4
    assert out.read_text() == "native y"


def test_native_timeout_is_125(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """A command exceeding the timeout is killed and gives RUNNER_FAILURE."""
    monkeypatch.setattr(vr, "ensure_vcan_native", lambda channel=vr.CHANNEL: True)
    assert vr.run_with_vcan(["sleep", "30"], cwd=tmp_path, timeout_s=0.5) == vr.RUNNER_FAILURE


def test_cli_parsing() -> None:
    """``--`` is stripped from CMD; a missing CMD is a usage error."""
    args = vr._parse_args(["--force-vm", "--timeout", "60", "--", "python", "-m", "pytest", "--", "x"])
    assert args.force_vm and args.timeout == 60.0
    assert args.cmd == ["python", "-m", "pytest", "--", "x"]
    with pytest.raises(SystemExit):
        vr._parse_args([])


def test_cli_usage_error_is_125() -> None:
    """A missing CMD is a runner failure (125), not the command's code."""
    assert vr.main([]) == vr.RUNNER_FAILURE


def test_cli_check_runs(capsys: pytest.CaptureFixture[str]) -> None:
    """``--check`` reports the source of vcan0 and returns 0 (ready) or 125."""
    assert vr.main(["--check"]) in (0, vr.RUNNER_FAILURE)
    assert "vcan0 would come from:" in capsys.readouterr().out
