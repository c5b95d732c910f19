"""Run a command where a real SocketCAN ``vcan0`` exists: natively, or inside one guest kernel.

Most CI machines and many containers run a Linux kernel without SocketCAN (creating an
``AF_CAN`` socket fails with errno 97, ``ip link add type vcan`` says "Unknown device type"),
and they have no usable KVM.  A real ``vcan0`` is still reachable in a guest kernel, tried in this order:

- ``uml``: User-mode Linux (Debian's ``user-mode-linux``), the kernel as an ordinary process whose root is the
  host's filesystem through hostfs.  It boots in about 2 s, runs the guest's code at native speed (system calls
  are the slow part) and sustains real time at ``REALTIME_RATE_HZ["uml"]``.
- ``qemu``: virtme-ng (``vng``) boots Debian's distribution kernel under qemu in pure emulation (TCG), the host's
  filesystem shared over 9p; about 20 s of boot, Python 17-27x slower.  The fallback where UML does not boot.

Either way ONE boot wraps the whole command, e.g. a whole test session::

    python -m testbed.vcan_runner -- python -m pytest -m vcan

Where the kernel has vcan (a developer laptop), the command runs natively instead.

This module uses only the standard library at import time, so it can run before the
project's dependencies are installed.  Exit codes: the command's own code is returned
unchanged; 125 (``RUNNER_FAILURE``) means the runner itself failed (no kernel, apt failed,
VM timed out, VM died before the command finished, ...).
"""

from __future__ import annotations

import argparse
import errno
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import sysconfig
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO

CHANNEL = "vcan0"
#: A second link beside vcan0, so that the vcan tests can run two lockstep pairs at once, each on its own link
#: (the TCG guest has two vCPUs, and a lockstep pair, waiting on its frames, keeps about one of them busy).
SECOND_CHANNEL = "vcan1"
RUNNER_FAILURE = 125
#: Debian packages the VM path needs (qemu, a distribution kernel with modules, busybox for
#: the initramfs, can-utils for cansend/candump inside the guest).
APT_PACKAGES = ("qemu-system-x86", "linux-image-amd64", "busybox-static", "can-utils")
#: Debian packages the User-mode Linux path needs (the kernel and its modules; busybox's ``poweroff -f`` ends
#: the guest, whose PID 1 is a shell script; can-utils for cansend/candump).
UML_APT_PACKAGES = ("user-mode-linux", "busybox-static", "can-utils")
UML_MODULES_ROOT = Path("/usr/lib/uml/modules")
#: the CAN modules of the UML kernel, in load order (vcan needs can-dev's symbols), relative to ``<version>/kernel``
UML_MODULES = ("net/can/can.ko", "net/can/can-raw.ko", "drivers/net/can/dev/can-dev.ko", "drivers/net/can/vcan.ko")
UML_MEMORY = "3G"
#: the links of the UML guest: vcan0 alone.  Its kernel has one CPU, so two lockstep pairs at once would only take
#: turns on it (and, on a busy host, stall each other past the plant's answer timeout)
UML_CHANNELS = (CHANNEL,)
#: every socket's receive buffer in the UML guest [bytes] (net.core.rmem_default): about 20 000 CAN frames
UML_RCVBUF_BYTES = 16 * 1024 * 1024
#: seconds the UML guest may take to reach its init script before the runner falls back to qemu
UML_BOOT_TIMEOUT_S = 120.0
#: the guest kinds, best first, and the real-time rate [Hz] of a controller-plant pair each sustains cleanly
#: (measured: docs/ci-guests.md); native is the controller's own rate
GUESTS = ("uml", "qemu")
REALTIME_RATE_HZ = {"native": 1000.0, "uml": 100.0, "qemu": 50.0}
VM_CPUS = 2
VM_MEMORY = "2G"
#: txqueuelen of vcan0 in frames; the default 10 gives ENOBUFS bursts at 1 kHz.
TXQUEUELEN = 1000
#: Line the guest script prints to stderr first; the runner swallows it and reports boot time.
GUEST_UP_MARKER = "@@duav-vcan-runner: guest up@@"
VM_SCRATCH_ROOT = Path("/tmp")
#: TMPDIR inside the guest: a guest-local tmpfs.  The shared /tmp is 9p (qemu) or hostfs (uml), where operations
#: on unlinked-but-open files fail with ENOENT under 9p (breaks tempfile.TemporaryFile, pytest capture).
GUEST_TMPDIR = "/run/duav-tmp"

_IFF_UP = 0x1
_ENV_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


class RunnerError(RuntimeError):
    """A failure of the runner itself (not of the wrapped command); maps to exit code 125."""


def _log(msg: str) -> None:
    """Print one progress line to stderr."""
    print(f"[vcan_runner] {msg}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- native vcan


@dataclass(frozen=True)
class VcanProbe:
    """Result of probing the running kernel: ``state`` is "up", "creatable" or "unavailable"."""

    state: str
    reason: str


def _can_socket_error() -> OSError | None:
    """Return the error of creating an AF_CAN raw socket, or None if the kernel supports it."""
    if not hasattr(socket, "AF_CAN"):
        return OSError(errno.EAFNOSUPPORT, "this Python has no socket.AF_CAN")
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        return exc
    return None


def _link_is_up(channel: str) -> bool:
    """True if network interface ``channel`` exists and has IFF_UP set."""
    flags = Path("/sys/class/net") / channel / "flags"
    try:
        return bool(int(flags.read_text().strip(), 16) & _IFF_UP)
    except (OSError, ValueError):
        return False


def _bind_error(channel: str) -> OSError | None:
    """Return the error of binding an AF_CAN raw socket to ``channel``, or None on success."""
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock:
            sock.bind((channel,))
    except OSError as exc:
        return exc
    return None


def bind_error(channel: str) -> OSError | None:
    """Why this process cannot use ``channel`` (no AF_CAN in the kernel or in Python, or the bind fails), or None."""
    return _can_socket_error() or _bind_error(channel)


def _vcan_module_available() -> bool:
    """True if the vcan driver is loaded, built in, or present as a module of this kernel."""
    if Path("/sys/module/vcan").exists():
        return True
    moddir = Path("/lib/modules") / os.uname().release
    try:
        if "/vcan.ko" in (moddir / "modules.builtin").read_text():
            return True
    except OSError:
        pass
    return any((moddir / "kernel/drivers/net/can").glob("vcan.ko*"))


def probe_native_vcan(channel: str = CHANNEL) -> VcanProbe:
    """Probe the running kernel for a usable ``channel`` without changing anything."""
    err = _can_socket_error()
    if err is not None:
        return VcanProbe("unavailable", f"AF_CAN socket: [Errno {err.errno}] {err.strerror}")
    if _link_is_up(channel):
        bind_err = _bind_error(channel)
        if bind_err is None:
            return VcanProbe("up", f"{channel} is up and an AF_CAN raw socket binds to it")
        return VcanProbe("unavailable", f"{channel} is up but bind failed: {bind_err}")
    if os.geteuid() != 0:
        return VcanProbe("unavailable", f"{channel} missing/down and not root (need CAP_NET_ADMIN)")
    if not _vcan_module_available():
        return VcanProbe("unavailable", "kernel has AF_CAN but no vcan driver")
    if shutil.which("ip") is None:
        return VcanProbe("unavailable", "iproute2 'ip' not found")
    return VcanProbe("creatable", f"kernel has vcan; {channel} can be created (root)")


def native_vcan_state() -> str:
    """Return "up", "creatable" or "unavailable" for vcan0 in the running kernel (no changes)."""
    return probe_native_vcan().state


def _run_quiet(argv: Sequence[str]) -> bool:
    """Run a short setup command; return True on exit code 0, log stderr otherwise."""
    res = subprocess.run(argv, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        _log(f"{shlex.join(argv)} failed ({res.returncode}): {res.stderr.strip()}")
    return res.returncode == 0


def ensure_vcan_native(channel: str = CHANNEL) -> bool:
    """Create and bring up ``channel`` in the running kernel if permitted; True if it is usable."""
    probe = probe_native_vcan(channel)
    if probe.state != "creatable":
        return probe.state == "up"
    if not Path("/sys/module/vcan").exists() and shutil.which("modprobe"):
        _run_quiet(["modprobe", "vcan"])
    if not (Path("/sys/class/net") / channel).exists():
        _run_quiet(["ip", "link", "add", "dev", channel, "type", "vcan"])
    _run_quiet(["ip", "link", "set", channel, "txqueuelen", str(TXQUEUELEN)])
    _run_quiet(["ip", "link", "set", "up", channel])
    return probe_native_vcan(channel).state == "up"


# --------------------------------------------------------------------------- VM tooling


@dataclass(frozen=True)
class VmTooling:
    """Paths the VM path needs: the ``vng`` executable and the kernel image to boot."""

    vng: Path
    kernel: Path


def _version_key(text: str) -> tuple[tuple[int, int | str], ...]:
    """Natural sort key: "6.1.0-58-amd64" > "6.1.0-9-amd64" (numeric runs compare as ints)."""
    parts = re.findall(r"\d+|\D+", text)
    return tuple((1, int(p)) if p.isdigit() else (0, p) for p in parts)


def find_kernel(boot_dir: Path = Path("/boot"), modules_dir: Path | None = Path("/lib/modules")) -> Path | None:
    """Return the newest ``vmlinuz-<ver>`` in ``boot_dir`` (preferring ones with modules installed).

    ``modules_dir=None`` disables the preference (any vmlinuz counts).  Returns None if none.
    """
    kernels = [p for p in boot_dir.glob("vmlinuz-*") if p.is_file()]
    if modules_dir is not None:
        with_mods = [p for p in kernels if (modules_dir / p.name.removeprefix("vmlinuz-")).is_dir()]
        kernels = with_mods or kernels
    if not kernels:
        return None
    return max(kernels, key=lambda p: _version_key(p.name.removeprefix("vmlinuz-")))


def find_vng() -> Path | None:
    """Locate ``vng``: the interpreter's bin dir, the scripts paths, then PATH."""
    dirs = [Path(sys.executable).parent, Path(sysconfig.get_path("scripts"))]
    user_scheme = f"{os.name}_user"
    if user_scheme in sysconfig.get_scheme_names():
        dirs.append(Path(sysconfig.get_path("scripts", user_scheme)))
    for d in dirs:
        cand = d / "vng"
        if cand.is_file() and os.access(cand, os.X_OK):
            return cand
    found = shutil.which("vng")
    return Path(found) if found else None


def _busybox_present() -> bool:
    """True if a busybox binary virtme-ng can put into its initramfs is on PATH."""
    return any(shutil.which(n) for n in ("busybox-static", "busybox.static", "busybox"))


def missing_apt_packages() -> list[str]:
    """Return the Debian packages of ``APT_PACKAGES`` whose files are not present."""
    present = {
        "qemu-system-x86": shutil.which("qemu-system-x86_64") is not None,
        "linux-image-amd64": find_kernel() is not None,
        "busybox-static": _busybox_present(),
        "can-utils": bool(shutil.which("cansend") and shutil.which("candump")),
    }
    return [pkg for pkg in APT_PACKAGES if not present[pkg]]


def _run_streamed(argv: Sequence[str], what: str, env: Mapping[str, str] | None = None) -> None:
    """Run an installer with its output on our stderr; raise RunnerError if it fails."""
    _log(f"{what}: {shlex.join(argv)}")
    res = subprocess.run(argv, stdout=sys.stderr, env=env, check=False)
    if res.returncode != 0:
        raise RunnerError(f"{what} failed with exit code {res.returncode}: {shlex.join(argv)}")


def _apt_install(packages: Sequence[str]) -> None:
    """``apt-get update`` + ``apt-get install -y --no-install-recommends packages`` (noninteractive; sudo if not
    root)."""
    if shutil.which("apt-get") is None:
        raise RunnerError(f"missing {', '.join(packages)} and no apt-get here: install them by hand")
    prefix = [] if os.geteuid() == 0 else ["sudo", "-n"]
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    _run_streamed([*prefix, "apt-get", "update"], "apt-get update", env)
    # recommends would pull in hundreds of MB nobody uses here (speech data among them)
    _run_streamed([*prefix, "apt-get", "install", "-y", "--no-install-recommends", *packages], "apt-get install", env)


def ensure_vm_tooling() -> VmTooling:
    """Install what the VM path needs if missing and return the paths; quick when all is there.

    Debian packages come from apt (``apt-get update`` only when something is missing), and
    virtme-ng from pip with the current interpreter.  Raises RunnerError on failure.
    """
    missing = missing_apt_packages()
    if missing:
        _apt_install(missing)
    if find_vng() is None:
        _run_streamed([sys.executable, "-m", "pip", "install", "virtme-ng"], "pip install virtme-ng")
    vng, kernel = find_vng(), find_kernel()
    if vng is None:
        raise RunnerError("vng not found after 'pip install virtme-ng' (check the scripts dir)")
    if kernel is None:
        raise RunnerError("no /boot/vmlinuz-* kernel found (apt-get install linux-image-amd64)")
    still = missing_apt_packages()
    if still:
        raise RunnerError(f"still missing after apt-get install: {', '.join(still)}")
    return VmTooling(vng=vng, kernel=kernel)


@dataclass(frozen=True)
class UmlTooling:
    """Paths the User-mode Linux path needs: the ``linux.uml`` kernel and its CAN modules, in load order."""

    kernel: Path
    modules: tuple[Path, ...]


def find_uml(modules_root: Path = UML_MODULES_ROOT) -> UmlTooling | None:
    """The ``linux.uml`` on PATH and the newest module tree holding every one of ``UML_MODULES``, or None."""
    found = shutil.which("linux.uml")
    if found is None:
        return None
    trees = [d / "kernel" for d in modules_root.glob("*") if all((d / "kernel" / m).is_file() for m in UML_MODULES)]
    if not trees:
        return None
    newest = max(trees, key=lambda d: _version_key(d.parent.name))
    return UmlTooling(kernel=Path(found), modules=tuple(newest / m for m in UML_MODULES))


def ensure_uml_tooling() -> UmlTooling:
    """Install ``UML_APT_PACKAGES`` if missing (apt) and return the UML paths; quick when all is there."""
    missing = [
        pkg
        for pkg, present in zip(
            UML_APT_PACKAGES,
            (find_uml() is not None, _busybox_present(), bool(shutil.which("cansend") and shutil.which("candump"))),
            strict=True,
        )
        if not present
    ]
    if missing:
        _apt_install(missing)
    tools = find_uml()
    if tools is None:
        raise RunnerError(f"no linux.uml with the CAN modules {', '.join(UML_MODULES)} under {UML_MODULES_ROOT}")
    return tools


# --------------------------------------------------------------------------- guest script


def _prepend_path(first: str, path: str) -> str:
    """Return ``path`` (a PATH string) with directory ``first`` in front, without duplicates."""
    rest = [p for p in path.split(os.pathsep) if p and p != first]
    return os.pathsep.join([first, *rest])


def guest_env(
    env: Mapping[str, str] | None = None, host: Mapping[str, str] | None = None, where: str = "qemu"
) -> dict[str, str]:
    """Environment exported in the guest: host PATH (interpreter bin first), HOME, PYTHONPATH, env.

    ``host`` defaults to ``os.environ``.  Also sets ``PYTHONUNBUFFERED=1`` (guest stdout is a
    virtio port or a console, so Python would otherwise block-buffer and the stream would not be
    live), ``TMPDIR`` = GUEST_TMPDIR (unless ``env`` overrides it),
    ``DUAV_VCAN_WHERE`` = ``where`` (the guest kind) and ``DUAV_IN_VM=1``.
    """
    host = os.environ if host is None else host
    out = {"PATH": _prepend_path(str(Path(sys.executable).parent), host.get("PATH", "/usr/bin:/bin"))}
    for key in ("HOME", "PYTHONPATH", "VIRTUAL_ENV", "LANG", "LC_ALL"):
        if host.get(key):
            out[key] = host[key]
    out["PYTHONUNBUFFERED"] = "1"
    out["TMPDIR"] = GUEST_TMPDIR
    out.update(env or {})
    out.update({"DUAV_VCAN_WHERE": where, "DUAV_IN_VM": "1"})
    return out


def _command_text(cmd: Sequence[str] | str) -> str:
    """Shell text of ``cmd``: a list is quoted with shlex.join, a string is taken as shell code."""
    if isinstance(cmd, str):
        return cmd
    if not cmd:
        raise RunnerError("empty command")
    return shlex.join(cmd)


def _vcan_links_setup(channels: Sequence[str] = (CHANNEL, SECOND_CHANNEL)) -> str:
    """Shell text creating ``channels``, up, with txqueuelen TXQUEUELEN (the driver is loaded already)."""
    return " && ".join(
        f"ip link add dev {ch} type vcan && ip link set up {ch} && ip link set {ch} txqueuelen {TXQUEUELEN}"
        for ch in channels
    )


def _script_body(
    cmd: Sequence[str] | str, *, cwd: Path, env: Mapping[str, str], rc_file: Path, setup: str
) -> list[str]:
    """The guest script's lines shared by both guests: vcan setup, cd, export env, run, record rc in ``$rc``."""
    bad = [k for k in env if not _ENV_KEY.fullmatch(k)]
    if bad:
        raise RunnerError(f"invalid environment variable names: {bad}")
    rc = shlex.quote(str(rc_file))
    return [
        f"echo {shlex.quote(GUEST_UP_MARKER)} >&2",
        f"if ! {{ {setup}; }}; then",
        f"  echo '[vcan_runner] guest: vcan0 setup failed' >&2; echo {RUNNER_FAILURE} > {rc}",
        f"  rc={RUNNER_FAILURE}",
        f"elif ! cd {shlex.quote(str(cwd))}; then",
        f"  echo {RUNNER_FAILURE} > {rc}; rc={RUNNER_FAILURE}",
        "else",
        *(f"  export {k}={shlex.quote(v)}" for k, v in env.items()),
        '  if [ -n "${TMPDIR:-}" ]; then mkdir -p "$TMPDIR"; fi',
        "  (",
        _command_text(cmd),
        "  ) </dev/null",
        "  rc=$?",
        f'  echo "$rc" > {rc}',
        "fi",
    ]


def build_guest_script(cmd: Sequence[str] | str, *, cwd: Path, env: Mapping[str, str], rc_file: Path) -> str:
    """Return the /bin/sh script run in the qemu guest: set up vcan0 and vcan1, cd, export env, run, record rc.

    The command runs in a subshell with stdin from /dev/null, so ``exit N`` in a string command
    still reaches the rc bookkeeping.  Its exit code is written to ``rc_file`` and used as the
    script's own exit code.  vcan setup failures exit with RUNNER_FAILURE.
    """
    body = _script_body(cmd, cwd=cwd, env=env, rc_file=rc_file, setup=f"modprobe vcan && {_vcan_links_setup()}")
    return "\n".join([*body, 'exit "$rc"']) + "\n"


def build_uml_init(
    cmd: Sequence[str] | str, *, cwd: Path, env: Mapping[str, str], rc_file: Path, modules: Sequence[Path]
) -> str:
    """Return the /bin/sh script that is PID 1 of the UML guest (root: the host's filesystem through hostfs).

    It mounts /proc, /sys, /dev (devtmpfs), /dev/shm and /run (tmpfs, the guest's own: TMPDIR is GUEST_TMPDIR in
    it; /tmp stays the host's, where a checkout may live), sends stderr to the
    second console (the host's stderr), loads ``modules`` (the CAN modules, in order) and then does what the
    qemu script does (``build_guest_script``), with vcan0 alone (``UML_CHANNELS``).  It ends
    the guest with ``busybox poweroff -f``: PID 1 must never exit.  The command's exit code reaches the host
    through ``rc_file``, a host file.
    """
    insmod = " && ".join(f"insmod {shlex.quote(str(m))}" for m in modules)
    body = _script_body(cmd, cwd=cwd, env=env, rc_file=rc_file, setup=f"{insmod} && {_vcan_links_setup(UML_CHANNELS)}")
    prologue = [
        "#!/bin/sh",
        "export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
        "exec 2>/dev/tty1",  # con1: the host's stderr (con0, the console, is its stdout)
        "stty -onlcr </dev/console 2>/dev/null; stty -onlcr </dev/tty1 2>/dev/null",  # no CR before each LF
        "mount -t proc proc /proc; mount -t sysfs sysfs /sys",
        "mountpoint -q /dev || mount -t devtmpfs devtmpfs /dev",
        "mkdir -p /dev/shm && mount -t tmpfs tmpfs /dev/shm; mount -t tmpfs tmpfs /run",
        # a recorder (duav hil's, candump) that the one guest CPU serves late must not drop frames: the default
        # 208 KiB of receive buffer hold about 300 CAN frames, a lockstep pair sends that in a fraction of a second
        f"echo {UML_RCVBUF_BYTES} > /proc/sys/net/core/rmem_default",
        f"echo {UML_RCVBUF_BYTES} > /proc/sys/net/core/rmem_max",
    ]
    return "\n".join([*prologue, *body, "sync", "exec busybox poweroff -f"]) + "\n"


def build_uml_argv(
    tools: UmlTooling, init: Path, scratch: Path, *, read_only: bool = False, umid: str = "duav-vcan"
) -> list[str]:
    """Return the argv of ``linux.uml`` booting the host's filesystem (hostfs, read-write, or ``read_only``) with
    ``init`` as PID 1.

    Console 0 is the host's stdout, console 1 its stderr, no other terminals; the kernel's own messages stay
    off the console below errors (``loglevel=3``); UML's control files go to ``scratch``, under ``umid``.
    """
    return [
        str(tools.kernel),
        f"mem={UML_MEMORY}",
        "rootfstype=hostfs",
        "rootflags=/",
        "ro" if read_only else "rw",
        "loglevel=3",
        f"uml_dir={scratch}",
        f"umid={umid}",
        "con=null",
        "con0=null,fd:1",
        "con1=null,fd:2",
        "ssl=null",
        f"init={init}",
    ]


def _dedupe_dirs(dirs: Sequence[Path]) -> list[Path]:
    """Resolve ``dirs`` and drop duplicates and directories nested inside another one."""
    resolved = sorted({d.resolve() for d in dirs}, key=lambda p: len(p.parts))
    kept: list[Path] = []
    for d in resolved:
        if not any(d == k or d.is_relative_to(k) for k in kept):
            kept.append(d)
    return kept


def build_vng_argv(vng: Path, kernel: Path, script: Path, rwdirs: Sequence[Path]) -> list[str]:
    """Return the vng argv booting ``kernel`` under TCG and running ``sh script`` in the guest.

    The guest command on the kernel cmdline stays short (the script lives in a shared file),
    since vng passes it base64-encoded on the 2048-byte x86 kernel command line.
    """
    argv = [str(vng), "-r", str(kernel), "--disable-kvm", "--force-9p"]
    argv += ["--cpus", str(VM_CPUS), "--memory", VM_MEMORY]
    for d in _dedupe_dirs(rwdirs):
        argv += ["--rwdir", str(d)]
    argv += ["--exec", shlex.join(["/bin/sh", str(script)])]
    return argv


# --------------------------------------------------------------------------- process plumbing


def _pump(src: IO[bytes], dst: IO[bytes], on_marker: threading.Event | None, held: list[bytes] | None = None) -> None:
    """Copy ``src`` to ``dst`` chunk by chunk (live); swallow the guest-up marker line if asked.

    Until the marker is seen, only complete lines are forwarded (so the marker can be matched), or kept in
    ``held`` instead where given (a guest's boot chatter, shown only if it does not boot); afterwards bytes are
    copied as they come.
    """
    marker = GUEST_UP_MARKER.encode()
    pending = b""
    while chunk := os.read(src.fileno(), 65536):
        if on_marker is None or on_marker.is_set():
            dst.write(chunk)
        else:
            pending += chunk
            *lines, pending = pending.split(b"\n")
            for line in lines:
                if not on_marker.is_set() and line.rstrip(b"\r") == marker:
                    on_marker.set()
                elif held is not None and not on_marker.is_set():
                    held.append(line)
                else:
                    dst.write(line + b"\n")
            if on_marker.is_set():
                dst.write(pending)
                pending = b""
        dst.flush()
    dst.write(pending)
    dst.flush()


def _group_alive(pgid: int) -> bool:
    """True if any process of process group ``pgid`` still exists."""
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _group_gone_within(proc: subprocess.Popen[bytes], grace_s: float) -> bool:
    """Reap ``proc`` and poll until its process group is empty; True if that took < ``grace_s`` s."""
    deadline = time.monotonic() + grace_s
    while time.monotonic() < deadline:
        proc.poll()
        if not _group_alive(proc.pid):
            return True
        time.sleep(0.05)
    return False


def _kill_group(proc: subprocess.Popen[bytes], grace_s: float = 5.0) -> None:
    """Terminate the whole process group of ``proc`` (vng and its qemu); SIGKILL after ``grace_s``."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break
        if _group_gone_within(proc, grace_s):
            break
    proc.poll()


def _wait(proc: subprocess.Popen[bytes], timeout_s: float, what: str) -> int:
    """Wait for ``proc``; on timeout or Ctrl-C kill its group and raise RunnerError / re-raise."""
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        _kill_group(proc)
        raise RunnerError(f"{what} timed out after {timeout_s:.0f} s (killed)") from None
    except KeyboardInterrupt:
        _kill_group(proc)
        raise


# --------------------------------------------------------------------------- runners


def _run_native(cmd: Sequence[str] | str, cwd: Path, timeout_s: float, env: Mapping[str, str]) -> int:
    """Run ``cmd`` on the host (vcan0 is up); return its exit code."""
    full_env = {**os.environ, **env, "DUAV_VCAN_WHERE": "native"}
    _log(f"vcan0 is native, real time at {REALTIME_RATE_HZ['native']:g} Hz; running in {cwd}")
    proc = subprocess.Popen(cmd, cwd=cwd, env=full_env, shell=isinstance(cmd, str), start_new_session=True)
    return _wait(proc, timeout_s, "command")


def _read_rc(rc_file: Path) -> int | None:
    """Return the integer in ``rc_file`` or None if it is missing or not a number."""
    try:
        return int(rc_file.read_text().strip())
    except (OSError, ValueError):
        return None


def _boot_guest(
    argv: list[str],
    cwd: Path,
    timeout_s: float,
    env: Mapping[str, str],
    kind: str,
    boot_timeout_s: float | None = None,
    hold_boot_output: bool = False,
) -> tuple[int, bool]:
    """Run a guest's host process with its output forwarded live; report the boot time.

    ``hold_boot_output``: the host process's stderr before the guest's script starts is shown only if the script
    never starts.
    Returns its exit code and whether the guest script started (its marker was seen).  With ``boot_timeout_s``
    a guest that has not reached its script by then is killed (the caller falls back to another guest).
    """
    _log(f"booting the {kind} guest…")
    t0 = time.monotonic()
    proc = subprocess.Popen(
        argv,
        cwd=cwd,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    up = threading.Event()
    held: list[bytes] | None = [] if hold_boot_output else None
    pumps = [
        threading.Thread(target=_pump, args=(proc.stdout, sys.stdout.buffer, None), daemon=True),
        threading.Thread(target=_pump, args=(proc.stderr, sys.stderr.buffer, up, held), daemon=True),
    ]
    for t in pumps:
        t.start()
    threading.Thread(target=_report_boot, args=(up, t0, proc, kind, boot_timeout_s), daemon=True).start()
    try:
        return _wait(proc, timeout_s, f"the {kind} guest"), up.is_set()
    finally:
        for t in pumps:
            t.join(timeout=5.0)
        if held and not up.is_set():
            sys.stderr.buffer.write(b"".join(line + b"\n" for line in held))
        _log(f"the {kind} guest finished after {time.monotonic() - t0:.1f} s")


def _report_boot(
    up: threading.Event, t0: float, proc: subprocess.Popen[bytes], kind: str, boot_timeout_s: float | None
) -> None:
    """Log the boot time once the guest script signals it is up; kill a guest not up within ``boot_timeout_s``."""
    while not up.wait(0.2):
        if proc.poll() is not None:
            return
        if boot_timeout_s is not None and time.monotonic() - t0 > boot_timeout_s:
            _log(f"the {kind} guest did not reach its script within {boot_timeout_s:.0f} s: killing it")
            _kill_group(proc)
            return
    _log(
        f"{kind} guest booted in {time.monotonic() - t0:.1f} s, real time at {REALTIME_RATE_HZ[kind]:g} Hz; "
        "running the command in the guest"
    )


def _precompile(cwd: Path) -> None:
    """Byte-compile the checkout's Python files on the host (a second) so that no process in the guest compiles
    them under emulation (tens of seconds there); the site-packages were compiled when pip installed them."""
    res = subprocess.run(
        [sys.executable, "-m", "compileall", "-q", "-x", r"(^|/)(\.git|out|build)/", str(cwd)],
        capture_output=True,
        text=True,
        check=False,
    )
    if res.returncode != 0:
        _log(f"byte-compiling {cwd} failed (the guest compiles instead): {res.stdout.strip()[-300:]}")


def _run_vm(
    cmd: Sequence[str] | str, cwd: Path, timeout_s: float, env: Mapping[str, str], rwdirs: Sequence[Path]
) -> int:
    """Run ``cmd`` inside one virtme-ng boot (qemu TCG); return the command's exit code (125 on VM failure)."""
    tools = ensure_vm_tooling()
    _precompile(cwd)
    with tempfile.TemporaryDirectory(prefix="duav-vcan-", dir=VM_SCRATCH_ROOT) as tmp:
        scratch = Path(tmp)
        rc_file, script = scratch / "rc", scratch / "guest.sh"
        script.write_text(build_guest_script(cmd, cwd=cwd, env=guest_env(env), rc_file=rc_file))
        for d in rwdirs:
            if not d.is_dir():
                _log(f"ignoring rwdir {d}: not a directory")
        dirs = [cwd, VM_SCRATCH_ROOT, *(d for d in rwdirs if d.is_dir())]
        argv = build_vng_argv(tools.vng, tools.kernel, script, dirs)
        vng_env = {**os.environ, "PATH": _prepend_path(str(tools.vng.parent), os.environ.get("PATH", ""))}
        vng_rc, _ = _boot_guest(argv, cwd, timeout_s, vng_env, "qemu")
        rc = _read_rc(rc_file)
    if rc is None:
        raise RunnerError(f"VM ended before the command finished (vng exit code {vng_rc})")
    if rc != vng_rc:
        _log(f"note: vng exit code {vng_rc} differs from the command's {rc}; using {rc}")
    return rc


class GuestDidNotBoot(RunnerError):
    """A guest that never reached its script (the command did not start): the next guest may be tried."""


def _run_uml(cmd: Sequence[str] | str, cwd: Path, timeout_s: float, env: Mapping[str, str]) -> int:
    """Run ``cmd`` inside one User-mode Linux boot; return the command's exit code.

    Raises GuestDidNotBoot if the guest never reached its init script, RunnerError if it died after.
    """
    tools = ensure_uml_tooling()
    _precompile(cwd)
    with tempfile.TemporaryDirectory(prefix="duav-uml-", dir=VM_SCRATCH_ROOT) as tmp:
        scratch = Path(tmp)
        rc_file, init = scratch / "rc", scratch / "init.sh"
        init.write_text(
            build_uml_init(cmd, cwd=cwd, env=guest_env(env, where="uml"), rc_file=rc_file, modules=tools.modules)
        )
        init.chmod(0o755)
        uml_rc, up = _boot_guest(
            build_uml_argv(tools, init, scratch),
            cwd,
            timeout_s,
            dict(os.environ),
            "uml",
            boot_timeout_s=UML_BOOT_TIMEOUT_S,
            hold_boot_output=True,
        )
        rc = _read_rc(rc_file)
    if rc is None and not up:
        raise GuestDidNotBoot(f"the uml guest did not boot (linux.uml exit code {uml_rc})")
    if rc is None:
        raise RunnerError(f"the uml guest ended before the command finished (linux.uml exit code {uml_rc})")
    return rc


def run_with_vcan(
    cmd: Sequence[str] | str,
    *,
    cwd: Path,
    timeout_s: float,
    force_vm: bool = False,
    guest: str = "auto",
    env: Mapping[str, str] | None = None,
    rwdirs: Sequence[Path] = (),
) -> int:
    """Run ``cmd`` where a real vcan0 exists and return its exit code (125 = runner failure).

    Natively if the running kernel has vcan (the link is created if needed, unless ``force_vm`` or a ``guest``
    is named), else inside ONE guest boot: User-mode Linux (``guest="uml"``; hostfs root, the whole host
    filesystem writable), or where it does not boot virtme-ng under qemu TCG (``guest="qemu"``; ``cwd``, /tmp and
    ``rwdirs`` writable).  ``cmd`` is an argv list or a shell string.  ``timeout_s`` (seconds) covers the boot
    too.  The command sees ``DUAV_VCAN_WHERE`` = "native", "uml" or "qemu" (and ``DUAV_IN_VM=1`` in a guest).
    """
    cwd = Path(cwd).resolve()
    if guest not in ("auto", *GUESTS):
        _log(f"error: unknown guest {guest!r} (one of auto, {', '.join(GUESTS)})")
        return RUNNER_FAILURE
    try:
        if not force_vm and guest == "auto" and ensure_vcan_native():
            ensure_vcan_native(SECOND_CHANNEL)  # best effort: without it the tests run one pair at a time
            return _run_native(cmd, cwd, timeout_s, env or {})
        if guest == "auto" and not force_vm:
            _log(f"no native vcan0 ({probe_native_vcan().reason}); using a guest kernel")
        if guest in ("auto", "uml"):
            try:
                return _run_uml(cmd, cwd, timeout_s, env or {})
            except RunnerError as exc:
                if guest == "uml" or (not isinstance(exc, GuestDidNotBoot) and find_uml() is not None):
                    raise
                _log(f"User-mode Linux unavailable ({exc}); falling back to qemu (virtme-ng, TCG)")
        return _run_vm(cmd, cwd, timeout_s, env or {}, [Path(d) for d in rwdirs])
    except RunnerError as exc:
        _log(f"error: {exc}")
        return RUNNER_FAILURE


# --------------------------------------------------------------------------- CLI


def check_report() -> tuple[bool, list[str]]:
    """Return (ready, lines) describing where vcan0 would come from and what tooling exists."""
    probe = probe_native_vcan()
    lines = [f"native vcan0: {probe.state} ({probe.reason})"]
    if probe.state in ("up", "creatable"):
        return True, [*lines, "vcan0 would come from: native"]
    uml = find_uml()
    lines.append(
        f"uml: {uml.kernel} with {uml.modules[0].parents[2]}"
        if uml is not None
        else "uml: MISSING (apt-get install user-mode-linux)"
    )
    missing, vng, kernel = missing_apt_packages(), find_vng(), find_kernel()
    lines += [
        "vcan0 would come from: "
        + ("uml (User-mode Linux), qemu where it does not boot" if uml is not None else "qemu (virtme-ng, TCG)"),
        f"vng: {vng or 'MISSING (pip install virtme-ng)'}",
        f"kernel: {kernel or 'MISSING (apt-get install linux-image-amd64)'}",
        f"missing apt packages of the qemu fallback: {', '.join(missing) or 'none'}",
    ]
    ready = uml is not None or (not missing and vng is not None and kernel is not None)
    lines.append("tooling: ready" if ready else "tooling: incomplete (a run installs it)")
    return ready, lines


_EPILOG = """\
how it works:
  If the running kernel has SocketCAN vcan (e.g. a developer laptop, as root), vcan0 is
  created (modprobe vcan; ip link add dev vcan0 type vcan; txqueuelen 1000) and CMD runs
  natively.  Otherwise (CI, containers: AF_CAN fails with errno 97) CMD runs inside ONE
  guest kernel boot, with vcan0 and vcan1 up and the host's PATH/HOME/PYTHONPATH:
  - uml: User-mode Linux (linux.uml, Debian's user-mode-linux), the host's filesystem as
    its root through hostfs (read-write), its own tmpfs on /tmp; boots in about 2 s and runs
    Python at native speed;
  - qemu: where UML does not boot, virtme-ng boots the Debian kernel in /boot under qemu
    without KVM (TCG): the host filesystem read-only over 9p, the working directory and /tmp
    writable; about 20 s of boot and Python ~20x slower.
  Wrap a whole test session in one boot, e.g.:

      python -m testbed.vcan_runner -- python -m pytest -m vcan

  Missing tooling is installed on first use: apt-get install user-mode-linux busybox-static
  can-utils (uml); qemu-system-x86 linux-image-amd64 busybox-static can-utils and
  pip install virtme-ng (qemu, only when it is needed).
  CMD sees DUAV_VCAN_WHERE=native|uml|qemu (and DUAV_IN_VM=1 in a guest).  Under qemu, /tmp
  is the host's /tmp (shared) but TMPDIR points to a guest-local tmpfs, because 9p cannot
  handle unlinked open files (tempfile.TemporaryFile, pytest's output capture).

exit status: CMD's own exit code; 125 if the runner failed (no kernel, apt/pip failed,
the guest timed out or died before CMD finished).
"""


def _parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    """Parse the CLI arguments (CMD follows ``--``)."""
    parser = argparse.ArgumentParser(
        prog="python -m testbed.vcan_runner",
        description="Run CMD where a real SocketCAN vcan0 exists (natively or in a virtme-ng VM).",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--force-vm", action="store_true", help="use a guest even if vcan is native")
    parser.add_argument(
        "--guest",
        choices=("auto", *GUESTS),
        default="auto",
        help="where vcan0 comes from: auto (native, else uml, else qemu; default), or this guest",
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=1800.0,
        metavar="S",
        help="overall timeout in seconds, boot included (default 1800)",
    )
    parser.add_argument(
        "--check", action="store_true", help="only report where vcan0 would come from and whether tooling is present"
    )
    parser.add_argument("--install", action="store_true", help="only install the VM tooling")
    parser.add_argument("cmd", nargs=argparse.REMAINDER, help="-- CMD ARGS...")
    args = parser.parse_args(argv)
    if args.cmd[:1] == ["--"]:
        args.cmd = args.cmd[1:]
    if not (args.cmd or args.check or args.install):
        parser.error("no command given (use: -- CMD ARGS...)")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; returns the process exit code."""
    try:
        args = _parse_args(argv)
    except SystemExit as exc:  # usage errors are runner failures too; --help exits 0
        return 0 if exc.code in (0, None) else RUNNER_FAILURE
    if args.check:
        ready, lines = check_report()
        print("\n".join(lines))
        return 0 if ready else RUNNER_FAILURE
    if args.install:
        try:
            tools = ensure_vm_tooling()
        except RunnerError as exc:
            _log(f"error: {exc}")
            return RUNNER_FAILURE
        print(f"vng: {tools.vng}\nkernel: {tools.kernel}")
        return 0
    try:
        return run_with_vcan(args.cmd, cwd=Path.cwd(), timeout_s=args.timeout, force_vm=args.force_vm, guest=args.guest)
    except KeyboardInterrupt:
        _log("interrupted (VM/command killed)")
        return 130


if __name__ == "__main__":
    sys.exit(main())
