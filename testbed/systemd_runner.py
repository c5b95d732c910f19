"""The deploy proven under a real systemd: the shipped unit run as PID 1's service in a guest (issues 19, 29).

``python3 -m testbed.systemd_runner [--unit FILE] [--guest auto|uml|qemu]`` boots this machine's own systemd as
PID 1 of a guest whose root file system is the host's, read-only: **User-mode Linux** (``uml``: Debian's
``linux.uml``, hostfs, the guest's code at native speed, about 2 min for the phase) or, where that does not boot,
the Debian kernel under qemu TCG (``qemu``: ``vng --systemd``, 9p, 20-150x slower, about 20 min). It installs the
controller as the README tells a user, runs it as ``deploy/duav-controller.service`` (or FILE) on a vcan can0 beside
a plant node, and judges each step from systemd's own state (``systemctl show``, the journal) and from a capture of
can0:

========================  =================================================================================
``install``               the venv at /opt/duav made from the system Python (not under a home directory),
                          ``duav controller --check-install --check-config /etc/duav/controller.toml`` exit 0
``enable``                the unit and the test's drop-in in /etc/systemd/system, enabled; not started (no can0)
``starts-on-can0``        networkd makes can0 (a test-only ``.netdev`` beside ``deploy/80-can0.network``) and
                          the unit starts by itself: nobody runs ``systemctl start``
``ready``                 READY=1: active/running, StatusText ``TRACKING, law tde-ismc-smooth, <rate> Hz``, no restart
``watchdog``              ``kill -STOP`` of MainPID: the watchdog kills it (SIGABRT, Python's traceback in the
                          journal), systemd restarts it, and it tracks again
``kill``                  ``kill -KILL`` of MainPID: restarted, tracking again
``stop``                  ``systemctl stop``: the last RUDDER_CMD is neutral, a CTRL_STATUS follows it,
                          Result=success
``broken-config``         ``rate_hz = -5`` in the config: five starts, then ``failed``, the config's error line
                          in the journal
========================  =================================================================================

How the UML guest is driven: ``linux.uml ... rootfstype=hostfs rootflags=/ ro init=init.sh``; the init script
loads the CAN modules and overlayfs (``insmod``, in order) and ``exec``s systemd with ``SYSTEMD_GENERATOR_PATH`` in
its environment; the generator below mounts the phase's directory through hostfs (read-write) instead of 9p, and
the venv is the host's copy (hostfs, read-only). Everything else, the steps and the judges, is the same for both
guests.

How the qemu guest is driven (the pitfalls of ``vng --systemd`` here: ``--exec`` is never run, none of virtme's
mounts exist, systemd takes the guest for a container because of the host's ``/.dockerenv`` and so ignores the
kernel command line): the kernel passes ``SYSTEMD_GENERATOR_PATH=...`` (an unknown ``NAME=value`` parameter) to
init's environment, and systemd runs the phase's own generator, alone, from the host's file system (the host's
SysV, getty and fstab generators would only cost boot time under TCG). It writes a tmpfs for /tmp and /var/tmp
(before any ``PrivateTmp=`` service), the 9p mount of the phase's directory (a ``-virtfs`` share of its own,
read-write: never the host's /tmp) and the test's unit, and makes the test's target the default one (nothing of
multi-user.target starts). The guest half (``testbed/systemd_guest.py``) overlays /etc with a tmpfs, mounts a
tmpfs on /opt and the venv at /opt/duav (a second, read-only export), takes the steps and writes the evidence to
the share; the test unit's ``SuccessAction=``/``FailureAction=`` power the guest off. The venv is made on the
host, in a private mount namespace whose /opt is a tmpfs, with the README's own commands (``/usr/bin/python3 -m
venv /opt/duav``, ``/opt/duav/bin/pip install``: the guest has no network, and pip under TCG would take minutes),
then copied into the phase's directory. Nothing stays on the host: the phase's directory (under
``~/.cache/duav-systemd``, visible to the guest's PID 1 where /tmp is not; virtme-ng's own per-run directory goes
into it too) is removed, the evidence is copied to ``out/systemd/``.

The UML guest runs the unit exactly as shipped. Under qemu TCG the emulator's allowances come from the test's
drop-in (``EMULATOR_DROPIN``), never from the unit under test. The rate (``GUEST_RATE_HZ``: 100 Hz in UML, 50 Hz
under TCG, the highest each sustains) and the feedback timeout (5 periods) come from the test's config.

Exit status: 0 when every step passed, 1 when one failed, 125 when the runner itself failed (no tooling, the
wheel or the venv could not be built, no guest booted). The last line is ``N passed, N failed in T s``.
Standard library only.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from testbed import systemd_guest as guest
from testbed.vcan_runner import (
    RUNNER_FAILURE,
    UML_MODULES,
    RunnerError,
    _kill_group,
    build_uml_argv,
    ensure_uml_tooling,
    ensure_vm_tooling,
)

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
UNIT_FILE = DEPLOY / guest.UNIT
OUT = ROOT / "out" / "systemd"
#: the phase's directories: under the home directory, because the guest's /tmp is a tmpfs over the host's
SCRATCH_ROOT = Path.home() / ".cache" / "duav-systemd"
SHARE_TAG = "duavci"
#: the venv's own export, read-only, which the guest mounts at /opt/duav
VENV_TAG = "duavvenv"
GUEST_SHARE = "/run/duavci"
GENERATOR = "duav-ci-generator"
TEST_UNIT = "duav-ci.service"
TEST_TARGET = "duav-ci.target"
SYSTEM_PYTHON = "/usr/bin/python3"
#: one vCPU: the phase runs beside the host tests, and a two-vCPU TCG guest next to a busy host stalls (measured:
#: the unit's `systemctl enable` reload 155 s beside the host tests, 8 s alone; with one vCPU beside them, 11 s)
VM_CPUS = 1
VM_MEMORY = "2G"
STEPS = ("install", "enable", "starts-on-can0", "ready", "watchdog", "kill", "stop", "broken-config")
#: the guests the phase boots, in the order ``--guest auto`` tries them
GUESTS = ("uml", "qemu")
#: the rate of the test's config and of the plant [Hz]: the highest each guest sustains cleanly in real time
#: (the vcan phase's, ``testbed.vcan_runner.REALTIME_RATE_HZ``)
GUEST_RATE_HZ = {"uml": 100, "qemu": 50}
#: the qemu guest's rate, the default of the helpers below
RATE_HZ = GUEST_RATE_HZ["qemu"]
LAW = "tde-ismc-smooth"
#: the overlay module the UML guest loads beside the CAN modules (the guest's /etc is an overlay on hostfs)
UML_OVERLAY_MODULE = "fs/overlayfs/overlay.ko"
#: PID 1 of the guest: this machine's own systemd
SYSTEMD = Path("/lib/systemd/systemd")


def feedback_timeout_ms(rate_hz: float) -> float:
    """The feedback timeout of the test's config: five periods (the rule of ``duav hil`` in real time)."""
    return 5000 / rate_hz


FEEDBACK_TIMEOUT_MS = feedback_timeout_ms(RATE_HZ)
BROKEN_CONFIG = "[controller]\nrate_hz = -5\n"
BROKEN_CONFIG_ERROR = "duav controller: error: [controller] rate_hz = -5: allowed range is [1, 10000] Hz"
START_LIMIT_BURST = guest.START_LIMIT_BURST

#: The test's allowances for qemu TCG, a drop-in beside the unit under test (never a change of the unit):
EMULATOR_DROPIN = """\
# The systemd CI phase's allowances for qemu TCG (testbed/systemd_runner.py), never the shipped unit's.
# Python runs 20-150x slower in the TCG guest than natively: from Starting to READY a start of `duav controller`
# took 9-77 s there (its imports; about 0.5 s natively): three of seven first starts measured took longer than the
# shipped 30 s, as the issue's did.
[Service]
TimeoutStartSec=300s
[Unit]
# The same imports made the five failing starts of a broken config take 37-333 s: within the shipped 60 s window
# the start limit is reached only on a quiet host, and a broken controller would be restarted for ever.
# The burst (5) stays as shipped.
StartLimitIntervalSec=900s
"""

#: Test only: the guest has no CAN hardware, so networkd makes can0 a vcan, which deploy/80-can0.network matches.
TEST_NETDEV = """\
# Test only (testbed/systemd_runner.py): the guest has no CAN controller, so systemd-networkd creates can0 as a
# virtual CAN link; deploy/80-can0.network then matches it by name exactly as it matches a real can0.
[NetDev]
Name=can0
Kind=vcan
"""


def say(text: str) -> None:
    print(f"[systemd_runner] {text}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- what the guest gets


def guest_config(shipped: str, rate_hz: float = RATE_HZ) -> str:
    """The shipped ``controller.toml`` as the user edits it ("uncomment only what differs"): ``rate_hz`` at the
    rate the guest sustains, the feedback timeout at five periods of it."""
    edits = {
        "# rate_hz = 1000.0": f"rate_hz = {rate_hz:.1f}",
        "# feedback_timeout_ms = 20.0": f"feedback_timeout_ms = {feedback_timeout_ms(rate_hz):.1f}",
    }
    for commented, line in edits.items():
        if shipped.count(f"\n{commented}\n") != 1:
            raise RunnerError(f"deploy/controller.toml has no line {commented!r} to uncomment: update the test")
        shipped = shipped.replace(f"\n{commented}\n", f"\n{line}\n")
    return shipped


def share_mount(scratch: Path, kind: str) -> str:
    """The ``[Mount]`` of the phase's share at GUEST_SHARE, read-write: qemu's ``-virtfs`` export (9p), or in the
    UML guest the host's directory itself through hostfs (its root is the host's, read-only)."""
    if kind == "uml":
        return f"What=none\nWhere={GUEST_SHARE}\nType=hostfs\nOptions={scratch}\n"
    return f"What={SHARE_TAG}\nWhere={GUEST_SHARE}\nType=9p\nOptions=trans=virtio,version=9p2000.L,msize=262144\n"


def venv_mount(scratch: Path, kind: str) -> list[str]:
    """The guest's mount of the venv at /opt/duav, read-only: qemu's second export, or the host's copy (hostfs)."""
    if kind == "uml":
        return ["mount", "-t", "hostfs", "-o", f"ro,{scratch / 'opt-duav'}", "none", "/opt/duav"]
    options = "trans=virtio,version=9p2000.L,msize=262144,cache=loose,ro"
    return ["mount", "-t", "9p", "-o", options, VENV_TAG, "/opt/duav"]


def generator_script(scratch: Path, kind: str = "qemu") -> str:
    """The systemd generator the guest's PID 1 runs from the host's file system (``$SYSTEMD_GENERATOR_PATH``).

    It writes into the early directory (``$2``, above /etc/systemd/system): tmpfs mounts for /tmp and /var/tmp,
    the phase's share at GUEST_SHARE (``share_mount``), the test's unit and target, and ``default.target``
    pointing to the target.
    """
    share = GUEST_SHARE
    units = {
        "tmp.mount": "[Unit]\nDescription=/tmp in the guest's memory (the host's is read-only)\n"
        "Before=local-fs.target\n[Mount]\nWhat=tmpfs\nWhere=/tmp\nType=tmpfs\n"
        "Options=mode=1777,nosuid,nodev\n",
        "var-tmp.mount": "[Unit]\nDescription=/var/tmp in the guest's memory (the host's is read-only)\n"
        "Before=local-fs.target\n[Mount]\nWhat=tmpfs\nWhere=/var/tmp\nType=tmpfs\n"
        "Options=mode=1777,nosuid,nodev\n",
        f"{share[1:].replace('/', '-')}.mount": f"[Unit]\nDescription=the systemd CI phase's share ({scratch})\n"
        f"Before=local-fs.target\n[Mount]\n{share_mount(scratch, kind)}",
        TEST_UNIT: "[Unit]\nDescription=duav systemd CI phase (testbed/systemd_guest.py)\n"
        f"RequiresMountsFor={share} /tmp /var/tmp\nAfter=systemd-udevd.service dbus.socket\n"
        "SuccessAction=poweroff-force\nFailureAction=poweroff-force\n"
        f"[Service]\nType=exec\nExecStart={SYSTEM_PYTHON} -u {share}/guest.py {share}\n"
        "StandardOutput=journal+console\nStandardError=journal+console\nTimeoutStartSec=infinity\n",
        TEST_TARGET: "[Unit]\nDescription=duav systemd CI phase\n"
        f"Requires=basic.target {TEST_UNIT}\nAfter=basic.target\n",
    }
    lines = [
        "#!/bin/sh",
        "# The systemd CI phase's generator (testbed/systemd_runner.py): $2 is the early directory.",
        "set -e",
        'early="$2"',
        'mkdir -p "$early/local-fs.target.requires"',
    ]
    for name, text in units.items():
        lines += [f"cat > \"$early/{name}\" <<'EOF'", text.rstrip("\n"), "EOF"]
        if name.endswith(".mount"):
            lines.append(f'ln -sf "../{name}" "$early/local-fs.target.requires/{name}"')
    lines.append(f'ln -sf "{TEST_TARGET}" "$early/default.target"')
    return "\n".join(lines) + "\n"


def checkout_files(root: Path = ROOT) -> list[str]:
    """The checkout's files (tracked and new, never ignored): what the wheel is built from (a stale build/ or
    out/ stays out)."""
    res = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=root,
        capture_output=True,
        check=False,
        timeout=60,
    )
    if res.returncode != 0:
        raise RunnerError(f"git ls-files failed in {root}: {res.stderr.decode().strip()}")
    return [n for n in res.stdout.decode().split("\0") if n and (root / n).is_file()]


def copy_checkout(dest: Path, root: Path = ROOT) -> None:
    for name in checkout_files(root):
        (dest / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(root / name, dest / name)


def _check(argv: list[str], what: str, **kwargs: object) -> None:
    res = subprocess.run(argv, capture_output=True, text=True, check=False, **kwargs)
    if res.returncode != 0:
        raise RunnerError(f"{what} failed ({res.returncode}): {(res.stdout + res.stderr).strip()[-1500:]}")


def build_venv(scratch: Path, wheel: Path, python: str = SYSTEM_PYTHON) -> Path:
    """The README's venv: ``python3 -m venv /opt/duav`` from the system Python, ``/opt/duav/bin/pip install``
    the wheel (pinned by constraints.txt), in a private mount namespace whose /opt is a tmpfs (the host's /opt is
    not touched), then copied to the share. Returns the copy. ``python``: another interpreter instead of the
    system's, to watch the pitfall the README warns of (one under a home directory: 203/EXEC)."""
    if not Path(python).exists():
        raise RunnerError(f"no {python}: apt-get install python3 python3-venv")
    copy = scratch / "opt-duav"
    script = " && ".join(
        [
            "mount -t tmpfs -o mode=0755 tmpfs /opt",
            f"{python} -m venv /opt/duav",
            f"/opt/duav/bin/pip install -q --disable-pip-version-check -c {ROOT / 'constraints.txt'} {wheel}",
            f"cp -a /opt/duav {copy}",
        ]
    )
    unshare = ["unshare", "--mount", "--propagation", "private"]
    if os.geteuid() != 0:
        unshare.insert(1, "--map-root-user")
    _check([*unshare, "sh", "-c", script], "the venv at /opt/duav (in a private mount namespace)", timeout=900)
    return copy


def stage_files(scratch: Path, unit: Path, kind: str = "qemu") -> None:
    """What the guest installs and runs, beside the venv: the unit under test (as it is: the test's allowances are
    a drop-in of their own, for qemu TCG alone: the UML guest runs the shipped unit with nothing relaxed), the
    network file, the test's .netdev and configs at the guest's rate, the guest half, the generator."""
    files = scratch / "files"
    for d in (files, scratch / "generator", scratch / "home"):
        d.mkdir(parents=True, exist_ok=True)
    rate_hz = GUEST_RATE_HZ[kind]
    shutil.copyfile(unit, files / guest.UNIT)
    (files / "emulator.conf").unlink(missing_ok=True)
    if kind == "qemu":
        (files / "emulator.conf").write_text(EMULATOR_DROPIN)
    shutil.copyfile(DEPLOY / "80-can0.network", files / "80-can0.network")
    (files / "70-can0-test.netdev").write_text(TEST_NETDEV)
    (files / "controller.toml").write_text(guest_config((DEPLOY / "controller.toml").read_text(), rate_hz))
    (files / "broken.toml").write_text(BROKEN_CONFIG)
    shutil.copyfile(Path(guest.__file__), scratch / "guest.py")
    spec = {"guest": kind, "rate_hz": rate_hz, "plant": plant_argv(rate_hz), "venv_mount": venv_mount(scratch, kind)}
    (scratch / "spec.json").write_text(json.dumps(spec))
    gen = scratch / "generator" / GENERATOR
    gen.write_text(generator_script(scratch, kind))
    gen.chmod(0o755)


def plant_argv(rate_hz: float = RATE_HZ) -> list[str]:
    """The plant node on can0 in real time at the test's rate, run in the guest from the checkout's copy with this
    interpreter (it has the harness's scipy; the venv under test holds the controller alone)."""
    return [
        sys.executable,
        "-m",
        "duav",
        "plant",
        "--interface",
        "socketcan",
        "--channel",
        "can0",
        "--rate-hz",
        str(rate_hz),
        "--plant",
        "realistic",
        "--reference",
        "c",
        "--law",
        LAW,
        "--duration",
        "86400",
    ]


def prepare(scratch: Path, unit: Path, python: str = SYSTEM_PYTHON, kind: str = "qemu") -> None:
    """Fill the phase's directory: the checkout's copy and its wheel, the venv, the files to install, the guest."""
    t0 = time.monotonic()
    src, dist = scratch / "src", scratch / "dist"
    src.mkdir()
    dist.mkdir()
    copy_checkout(src)
    _check(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(dist), str(src)], "pip wheel", timeout=600
    )
    (wheel,) = dist.glob("duav-*.whl")
    build_venv(scratch, wheel, python)
    _check(
        [sys.executable, "-m", "compileall", "-q", str(src / "firmware_py"), str(src / "hil"), str(src / "duav.py")],
        "byte-compiling the plant's copy",
    )
    stage_files(scratch, unit, kind)
    say(f"prepared {scratch} in {time.monotonic() - t0:.0f} s (wheel {wheel.name}, venv from {python})")


def vng_argv(vng: Path, kernel: Path, scratch: Path) -> list[str]:
    if any(c.isspace() or c in ",:" for c in str(scratch)):
        raise RunnerError(f"{scratch}: the phase's directory must have no blanks, commas or colons (qemu, 9p)")
    return [
        str(vng),
        "-r",
        str(kernel),
        "--disable-kvm",
        "--force-9p",
        "--cpus",
        str(VM_CPUS),
        "--memory",
        VM_MEMORY,
        "--systemd",
        "--append",
        f"SYSTEMD_GENERATOR_PATH={scratch / 'generator'}",
        f"--qemu-opts=-virtfs local,path={scratch},mount_tag={SHARE_TAG},security_model=none,multidevs=remap "
        f"-virtfs local,path={scratch / 'opt-duav'},mount_tag={VENV_TAG},security_model=none,readonly=on,"
        "multidevs=remap",
    ]


def uml_init_script(scratch: Path, modules: list[Path]) -> str:
    """PID 1 of the UML guest until systemd takes over: load the CAN modules (in order) and overlayfs, then
    ``exec`` this machine's systemd with the phase's generator in its environment. systemd takes the guest for a
    container (the host's ``/.dockerenv`` is on its hostfs root) and so ignores the kernel command line; the
    environment is how the qemu guest passes the generator too."""
    lines = [
        "#!/bin/sh",
        "export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
        "mount -t proc proc /proc",
        *(f"insmod {m} || echo 'duav-ci: insmod {m} failed'" for m in modules),
        "umount /proc",  # systemd mounts its own API file systems
        f"exec env SYSTEMD_GENERATOR_PATH={scratch / 'generator'} {SYSTEMD}",
    ]
    return "\n".join(lines) + "\n"


def guest_argv(kind: str, scratch: Path) -> list[str]:
    """The command that boots the phase's guest of ``kind`` (its tooling installed if missing)."""
    if kind == "uml":
        tools = ensure_uml_tooling()
        if not SYSTEMD.exists():
            raise RunnerError(f"no {SYSTEMD}: apt-get install systemd")
        kernel_dir = tools.modules[0].parents[len(Path(UML_MODULES[0]).parts) - 1]
        init = scratch / "init.sh"
        init.write_text(uml_init_script(scratch, [*tools.modules, kernel_dir / UML_OVERLAY_MODULE]))
        init.chmod(0o755)
        # the host's root read-only: the guest's writable places are tmpfs mounts and the phase's share
        return build_uml_argv(tools, init, scratch, read_only=True, umid="duav-systemd")
    tools = ensure_vm_tooling()
    return vng_argv(tools.vng, tools.kernel, scratch)


@dataclass
class Boot:
    rc: int | None
    boot_s: float | None
    total_s: float


BOOTING = {
    "uml": "booting systemd as PID 1 in User-mode Linux (about 20 s to the test's unit)",
    "qemu": "booting systemd as PID 1 in the VM (vng --systemd, TCG: about 30 s to the test's unit)",
}


def boot(argv: list[str], scratch: Path, timeout_s: float, kind: str = "qemu") -> Boot:
    """Run the guest until it powers itself off; the console goes to ``console.log``, the guest's progress lines to
    stderr as they come. ``boot_s``: until the guest half said it was up."""
    say(BOOTING[kind])
    t0 = time.monotonic()
    up: list[float] = []
    env = {**os.environ, "HOME": str(scratch / "home")}  # virtme-ng's per-run directory goes there, not to ~
    with (scratch / "console.log").open("wb") as console:
        proc = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )
        assert proc.stdout is not None

        def pump() -> None:
            for raw in proc.stdout:
                console.write(raw)
                line = re.sub(r"\x1b\[[0-9;]*[A-Za-z]", "", raw.decode("utf-8", "replace")).strip()
                if guest.PREFIX in line:
                    text = line[line.index(guest.PREFIX) + len(guest.PREFIX) :].strip()
                    if not up:
                        up.append(time.monotonic() - t0)
                    say(f"guest {time.monotonic() - t0:5.0f} s: {text}")

        reader = threading.Thread(target=pump, daemon=True)
        reader.start()
        try:
            rc = proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            _kill_group(proc)
            say(f"the VM did not power off within {timeout_s:.0f} s: killed")
            rc = None
        except KeyboardInterrupt:
            _kill_group(proc)
            raise
        reader.join(timeout=10)
    return Boot(rc, up[0] if up else None, time.monotonic() - t0)


# --------------------------------------------------------------------------- judging the evidence


@dataclass(frozen=True)
class Verdict:
    step: str
    ok: bool
    detail: str

    def line(self) -> str:
        return f"{'PASSED' if self.ok else 'FAILED'} {self.step}: {self.detail}"


@dataclass(frozen=True)
class Frame:
    t: float
    frame_id: int
    neutral: bool | None  # RUDDER_CMD only: all four rudders at 0


def read_journal(path: Path) -> list[tuple[float, str, str]]:
    """(time [s], who, message) of each entry of ``journalctl -o json`` (who: its SYSLOG_IDENTIFIER, ``systemd``
    for PID 1's lines about the unit, ``duav`` for the controller's own output)."""
    entries = []
    if not path.exists():
        return entries
    for line in path.read_text(errors="replace").splitlines():
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            continue
        message = entry.get("MESSAGE")
        if isinstance(message, list):  # journald gives non-UTF-8 text as a byte array
            message = bytes(message).decode("utf-8", "replace")
        entries.append(
            (int(entry.get("__REALTIME_TIMESTAMP", 0)) / 1e6, str(entry.get("SYSLOG_IDENTIFIER", "")), str(message))
        )
    return entries


DECODED = re.compile(r"^\s*(\d+\.\d+)\s+([0-9A-F]{3})\s+(\S+)\s+(.*)$")


def parse_decoded(text: str) -> list[Frame]:
    """The controller's frames (RUDDER_CMD 0x101, CTRL_STATUS 0x300) of ``duav decode`` output."""
    frames = []
    for line in text.splitlines():
        m = DECODED.match(line)
        if m is None or m.group(2) not in ("101", "300"):
            continue
        neutral = None
        if m.group(2) == "101":
            rudders = re.search(r"rudder_deg=\(([^)]*)\)", line)
            values = (
                [float(v) for v in rudders.group(1).split(",")]
                if rudders
                else [float(v) for v in re.findall(r"RUDDER_[1-4]=(-?[\d.e+-]+)", line)]
            )
            neutral = len(values) == 4 and all(v == 0.0 for v in values)
        frames.append(Frame(float(m.group(1)), int(m.group(2), 16), neutral))
    return frames


def decode_capture(path: Path) -> list[Frame]:
    """The controller's frames in a ``candump -L`` capture, decoded by the checkout's own ``duav decode``."""
    if not path.exists() or path.stat().st_size == 0:
        return []
    res = subprocess.run(
        [sys.executable, "-m", "duav", "decode", str(path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=False,
        timeout=600,
    )
    return parse_decoded(res.stdout)


def _state(p: dict[str, str] | None) -> str:
    if not p:
        return "no snapshot"
    keys = ("ActiveState", "SubState", "Result", "MainPID", "NRestarts", "StatusText")
    text = " ".join(f"{k}={p.get(k, '?')!r}" if k == "StatusText" else f"{k}={p.get(k, '?')}" for k in keys)
    if p.get("ExecMainStatus", "0") not in ("", "0"):
        text += f" ExecMainStatus={p['ExecMainStatus']}"
    if "outcome" in p:
        text += f" ({p['outcome']} after {p.get('waited_s', '?')} s)"
    return text


def _is_tracking(p: dict[str, str] | None, rate_hz: float = RATE_HZ) -> bool:
    return bool(p) and guest.tracking(p) and bool(status_pattern(rate_hz).match(p.get("StatusText", "")))


#: systemd 252 names the unit and its description: "Starting duav-controller.service - duav yaw controller ..."
STARTING = rf"^Starting ({re.escape(guest.UNIT)} - )?duav yaw controller"
STARTED = rf"^Started ({re.escape(guest.UNIT)} - )?duav yaw controller"


def status_pattern(rate_hz: float) -> re.Pattern[str]:
    """The unit's StatusText while it tracks at the test's rate."""
    return re.compile(rf"^TRACKING( \([A-Z_|]+\))?, law {re.escape(LAW)}, {rate_hz:g} Hz$")


class Evidence:
    """What the guest recorded (``results/``), and the capture decoded."""

    def __init__(self, results: Path, frames: list[Frame] | None = None, rate_hz: float = RATE_HZ) -> None:
        self.rate_hz = rate_hz
        path = results / "steps.json"
        self.steps: dict[str, dict] = {s["name"]: s for s in json.loads(path.read_text())} if path.exists() else {}
        self.journal = read_journal(results / "journal-unit.json")
        self.frames = decode_capture(results / "candump.log") if frames is None else frames

    def window(self, step: dict) -> tuple[float, float]:
        """From the step's start to the next step's (the journal may trail the step's own end a little)."""
        later = [s["t0"] for s in self.steps.values() if s["t0"] > step["t0"]]
        return step["t0"], min(later) if later else step.get("t1", step["t0"]) + 30.0

    def messages(self, step: dict) -> list[str]:
        t0, t1 = self.window(step)
        return [m for t, _, m in self.journal if t0 <= t < t1]

    def said(self, step: dict, n: int = 3) -> str:
        """The last lines the controller itself wrote in the step (its error, its traceback), and systemd's last."""
        t0, t1 = self.window(step)
        own = [m for t, who, m in self.journal if t0 <= t < t1 and who != "systemd" and m.strip()][-n:]
        pid1 = [m for t, who, m in self.journal if t0 <= t < t1 and who == "systemd"][-1:]
        return " | ".join([*own, *pid1]) or "(nothing in the journal)"


def _find(messages: list[str], pattern: str) -> list[str]:
    return [m for m in messages if re.search(pattern, m)]


def _tail(messages: list[str], n: int = 3) -> str:
    lines = [m for m in messages if m.strip()][-n:]
    return " | ".join(lines) if lines else "(nothing in the journal)"


def _command(step: dict, word: str) -> dict:
    return next(
        (c for c in step["commands"] if word in " ".join(c["argv"])), {"argv": [word], "rc": None, "out": "(not run)"}
    )


def judge_install(ev: Evidence, step: dict) -> tuple[bool, str]:
    python = step.get("python", "")
    check = _command(step, "--check-install")
    problems = []
    if not python.startswith("/usr/"):
        problems.append(f"/opt/duav/bin/python3 is {python}, not the system Python")
    if check["rc"] != 0:
        problems.append(f"--check-install --check-config exit {check['rc']}: {check['out'][-400:]}")
    elif f"rate_hz = {float(ev.rate_hz)!r} Hz" not in check["out"]:
        problems.append(f"--check-config does not show the test's rate_hz = {ev.rate_hz}: {check['out'][-300:]}")
    return not problems, "; ".join(problems) or f"venv python -> {python}; --check-install --check-config exit 0"


def judge_enable(ev: Evidence, step: dict) -> tuple[bool, str]:
    after = step["snapshots"].get("after")
    enable, enabled = _command(step, "enable"), _command(step, "is-enabled")
    problems = []
    if enable["rc"] != 0 or enabled["out"] != "enabled":
        problems.append(f"systemctl enable exit {enable['rc']} ({enable['out'][-200:]}), is-enabled {enabled['out']!r}")
    if step.get("can0_before") or not after or after.get("ActiveState") != "inactive":
        problems.append(
            f"before can0 exists the unit must be inactive: can0 {step.get('can0_before')}, {_state(after)}"
        )
    return not problems, "; ".join(problems) or "enabled, inactive while can0 does not exist"


def judge_starts_on_can0(ev: Evidence, step: dict) -> tuple[bool, str]:
    link = _command(step, "link")
    after = step["snapshots"].get("after")
    starting = _find(ev.messages(step), STARTING)
    started_by_us = [c for c in step["commands"] if c["argv"][:2] == ["systemctl", "start"]]
    problems = []
    if link["rc"] != 0 or "vcan" not in link["out"]:
        problems.append(f"no vcan can0: {link['out'][-200:]}")
    if started_by_us:
        problems.append("the test itself ran systemctl start")
    if not starting or not after or after.get("ActiveState") not in ("activating", "active"):
        problems.append(f"the unit did not start when can0 appeared: {_state(after)}")
    return not problems, "; ".join(problems) or f"can0 (vcan) appeared, the unit started by itself: {_state(after)}"


def judge_ready(ev: Evidence, step: dict) -> tuple[bool, str]:
    after = step["snapshots"].get("after")
    messages = ev.messages(step)
    problems = []
    if not _is_tracking(after, ev.rate_hz):
        problems.append(f"not READY and TRACKING: {_state(after)}; journal: {ev.said(step)}")
    elif after.get("NRestarts") != "0":
        problems.append(
            f"restarted on its way to READY: {_state(after)}; journal: "
            f"{_tail(_find(messages, r'duav-controller|Failed|timed out|Watchdog'))}"
        )
    if not problems and not _find(messages + ev.messages(ev.steps.get("starts-on-can0", step)), STARTED):
        problems.append("no 'Started duav yaw controller' (READY=1) in the journal")
    return not problems, "; ".join(problems) or f"READY: {_state(after)}"


def _judge_restart(ev: Evidence, step: dict, expected: list[tuple[str, str]]) -> tuple[bool, str]:
    before, gone, after = (step["snapshots"].get(k) for k in ("before", "gone", "after"))
    messages = ev.messages(step)
    if not before or not guest.running(before) or before.get("MainPID") in (None, "", "0"):
        return False, f"not running before the signal: {_state(before)}; journal: {ev.said(step)}"
    if not gone or gone.get("outcome") != "done":
        return False, (f"MainPID {before.get('MainPID')} was never replaced: {_state(gone)}; journal: {ev.said(step)}")
    problems = [
        f"no {what} in the journal"
        for what, pattern in expected
        if not _find(messages, pattern.format(pid=before.get("MainPID")))
    ]
    if after is None or not _is_tracking(after, ev.rate_hz):
        problems.append(f"not tracking again after the restart: {_state(after)}")
    elif int(after.get("NRestarts", -1)) != int(before.get("NRestarts", 0)) + 1:
        problems.append(f"NRestarts {before.get('NRestarts')} -> {after.get('NRestarts')}, not one restart")
    detail = (
        f"MainPID {before.get('MainPID')} -> {after.get('MainPID') if after else '?'}, NRestarts "
        f"{before.get('NRestarts')} -> {after.get('NRestarts') if after else '?'}, tracking again"
    )
    return not problems, "; ".join(problems) or detail


def judge_watchdog(ev: Evidence, step: dict) -> tuple[bool, str]:
    return _judge_restart(
        ev,
        step,
        [
            ("watchdog timeout", r"Watchdog timeout"),
            ("SIGABRT to the hung process", r"Killing process {pid} .*with signal SIGABRT"),
            ("Python's 'Fatal Python error: Aborted'", r"Fatal Python error: Aborted"),
            ("traceback of the controller's loop", r'File "/opt/duav/lib/python3[.\d]*/site-packages/firmware_py/'),
            ("exit on signal 6/ABRT", r"Main process exited, code=(dumped|killed), status=6/ABRT"),
        ],
    )


def judge_kill(ev: Evidence, step: dict) -> tuple[bool, str]:
    return _judge_restart(ev, step, [("exit on signal 9/KILL", r"Main process exited, code=killed, status=9/KILL")])


def judge_stop(ev: Evidence, step: dict) -> tuple[bool, str]:
    before, after = step["snapshots"].get("before"), step["snapshots"].get("after")
    stop = _command(step, "stop")
    t0, t1 = ev.window(step)
    frames = [f for f in ev.frames if t0 <= f.t < t1]
    rudders = [f for f in frames if f.frame_id == 0x101]
    problems = []
    if not before or not guest.running(before):
        problems.append(f"not running before the stop: {_state(before)}")
    if stop["rc"] != 0 or not after or (after.get("ActiveState"), after.get("Result")) != ("inactive", "success"):
        problems.append(f"systemctl stop exit {stop['rc']}: {_state(after)}")
    if not _find(ev.messages(step), r"final frames: neutral RUDDER_CMD and CTRL_STATUS sent"):
        problems.append("no 'final frames: neutral RUDDER_CMD and CTRL_STATUS sent' in the journal")
    if not rudders:
        problems.append("no RUDDER_CMD on can0 during the stop")
    elif not rudders[-1].neutral:
        problems.append(f"the last RUDDER_CMD on can0 (t={rudders[-1].t:.3f}) is not neutral")
    elif not any(f.frame_id == 0x300 and f.t >= rudders[-1].t for f in frames):
        problems.append("no CTRL_STATUS on can0 after the neutral RUDDER_CMD")
    tracked = [f for f in ev.frames if f.frame_id == 0x101 and f.t < t0]
    if not problems and (not tracked or all(f.neutral for f in tracked[-50:])):
        problems.append("the rudders were neutral before the stop too: the capture shows no tracking")
    return not problems, "; ".join(problems) or (
        f"Result=success; on can0 the last RUDDER_CMD neutral, then CTRL_STATUS ({len(rudders)} RUDDER_CMD "
        "in the stop's window)"
    )


def judge_broken_config(ev: Evidence, step: dict) -> tuple[bool, str]:
    after = step["snapshots"].get("after")
    messages = ev.messages(step)
    exits = _find(messages, r"Main process exited, code=exited, status=2/")
    errors = [m for m in messages if BROKEN_CONFIG_ERROR in m]
    problems = []
    if not after or after.get("ActiveState") != "failed":
        problems.append(f"not failed: {_state(after)}")
    if len(exits) != START_LIMIT_BURST:
        problems.append(f"{len(exits)} starts ended with exit status 2, not {START_LIMIT_BURST}")
    if not errors:
        problems.append(f"the config's error line {BROKEN_CONFIG_ERROR!r} is not in the journal: {ev.said(step)}")
    if not _find(messages, r"Start request repeated too quickly"):
        problems.append("no 'Start request repeated too quickly' (the start limit) in the journal")
    return not problems, "; ".join(problems) or (
        f"{len(exits)} starts, each exit 2 with {BROKEN_CONFIG_ERROR!r} ({len(errors)}x), then {_state(after)}"
    )


JUDGES = {
    "install": judge_install,
    "enable": judge_enable,
    "starts-on-can0": judge_starts_on_can0,
    "ready": judge_ready,
    "watchdog": judge_watchdog,
    "kill": judge_kill,
    "stop": judge_stop,
    "broken-config": judge_broken_config,
}


def judge(ev: Evidence, why_missing: str = "the guest did not get there") -> list[Verdict]:
    verdicts = []
    for name in STEPS:
        step = ev.steps.get(name)
        if step is None:
            verdicts.append(Verdict(name, False, f"no evidence ({why_missing})"))
            continue
        ok, detail = JUDGES[name](ev, step)
        verdicts.append(Verdict(name, ok, f"{detail} [{step.get('t1', step['t0']) - step['t0']:.0f} s]"))
    return verdicts


# --------------------------------------------------------------------------- the phase


def guest_order(requested: str) -> list[str]:
    """The guests to try: ``auto`` is User-mode Linux where it can be had (apt installs it), qemu where it does not
    boot; ``uml`` or ``qemu`` that one alone."""
    if requested != "auto":
        return [requested]
    return list(GUESTS)


def run_phase(
    unit: Path,
    timeout_s: float,
    out: Path,
    keep: bool = False,
    python: str = SYSTEM_PYTHON,
    requested: str = "auto",
) -> tuple[list[Verdict], dict]:
    """Prepare, boot, judge; the verdicts and the figures (prepare_s, boot_s, vm_s, and ``guest``: the kind that
    ran the steps). Under ``auto`` a UML guest that cannot be had or never reaches the test falls back to qemu."""
    figures: dict = {}
    SCRATCH_ROOT.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix="run-", dir=SCRATCH_ROOT))
    try:
        scratch.chmod(0o755)
        t0 = time.monotonic()
        order = guest_order(requested)
        prepare(scratch, unit, python, order[0])
        figures["prepare_s"] = time.monotonic() - t0
        results = scratch / "results"
        for n, kind in enumerate(order):
            last = n == len(order) - 1
            if n:
                shutil.rmtree(results, ignore_errors=True)
                stage_files(scratch, unit, kind)
            try:
                argv = guest_argv(kind, scratch)
            except RunnerError as exc:
                if last:
                    raise
                say(f"no {kind} guest ({exc}): the {order[n + 1]} guest instead")
                continue
            result = boot(argv, scratch, timeout_s, kind)
            if result.boot_s is None and not last:
                say(f"the {kind} guest never reached the test (rc {result.rc}): the {order[n + 1]} guest instead")
                shutil.copyfile(scratch / "console.log", scratch / f"console-{kind}.log")
                continue
            break
        figures["guest"] = kind
        figures["vm_s"] = result.total_s
        if result.boot_s is not None:
            figures["boot_s"] = result.boot_s
        if out.exists():
            shutil.rmtree(out)
        out.mkdir(parents=True)
        consoles = sorted(scratch.glob("console*.log"))
        for f in [*consoles, *(results.iterdir() if results.is_dir() else [])]:
            if f.is_file():
                shutil.copyfile(f, out / f.name)
        why = (
            "the guest never started the test (see console.log)"
            if result.boot_s is None
            else "the guest stopped before this step (see console.log)"
            if (results / "done").exists() is False
            else "the guest did not get there"
        )
        verdicts = judge(Evidence(out, rate_hz=GUEST_RATE_HZ[kind]), why)
    finally:
        if keep:
            say(f"kept {scratch}")
        else:
            shutil.rmtree(scratch, ignore_errors=True)
            with contextlib.suppress(OSError):  # unless another run is using it
                SCRATCH_ROOT.rmdir()
    return verdicts, figures


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python3 -m testbed.systemd_runner",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--unit", type=Path, default=UNIT_FILE, help=f"the unit under test (default: {UNIT_FILE})")
    parser.add_argument(
        "--guest",
        choices=("auto", *GUESTS),
        default="auto",
        help="the guest whose PID 1 is systemd: uml (User-mode Linux, native speed, the shipped unit with no "
        f"allowance, {GUEST_RATE_HZ['uml']} Hz), qemu (virtme-ng under TCG, the emulator drop-in, "
        f"{GUEST_RATE_HZ['qemu']} Hz), auto: uml, qemu where it does not boot (default)",
    )
    parser.add_argument("--timeout", type=float, default=2400.0, help="limit of the guest's run [s] (default 2400)")
    parser.add_argument("--out", type=Path, default=OUT, help=f"where the evidence goes (default {OUT})")
    parser.add_argument("--keep", action="store_true", help="keep the phase's directory (debugging)")
    parser.add_argument(
        "--venv-python",
        default=SYSTEM_PYTHON,
        metavar="PYTHON",
        help=f"make the venv from PYTHON instead of {SYSTEM_PYTHON} (one under a home directory shows "
        "the 203/EXEC pitfall: install and ready fail)",
    )
    args = parser.parse_args(argv)
    t0 = time.monotonic()
    if not args.unit.is_file():
        say(f"error: {args.unit}: no such unit file")
        return RUNNER_FAILURE
    try:
        verdicts, figures = run_phase(
            args.unit.resolve(), args.timeout, args.out.resolve(), args.keep, args.venv_python, args.guest
        )
    except RunnerError as exc:
        say(f"error: {exc}")
        return RUNNER_FAILURE
    for v in verdicts:
        print(f"[systemd] {v.line()}", flush=True)
    passed = sum(v.ok for v in verdicts)
    boot_s = figures.get("boot_s")
    print(
        f"[systemd] unit {args.unit}; guest {figures.get('guest', '-')} at "
        f"{GUEST_RATE_HZ.get(figures.get('guest', ''), '-')} Hz; prepare {figures.get('prepare_s', 0):.0f} s, "
        f"boot to the test {'-' if boot_s is None else f'{boot_s:.0f}'} s, guest total "
        f"{figures.get('vm_s', 0):.0f} s; evidence in {args.out}"
    )
    print(f"{passed} passed, {len(verdicts) - passed} failed in {time.monotonic() - t0:.1f}s", flush=True)
    return 0 if passed == len(verdicts) else 1


if __name__ == "__main__":
    sys.exit(main())
