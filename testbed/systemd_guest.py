"""The guest half of the systemd CI phase (``testbed.systemd_runner``): the steps, as a user would take them.

Run inside a virtme-ng guest whose PID 1 is this machine's own systemd, by the test's unit (written by the phase's
generator), as root, with Debian's ``/usr/bin/python3`` and the standard library alone: ``python3 systemd_guest.py
SHARE``. ``SHARE`` is the phase's directory on the host, shared read-write over 9p; it holds what the host
prepared (the venv ``opt-duav`` made at ``/opt/duav`` from the system Python with the wheel installed, the deploy
files under test, the test's own files, a copy of the checkout for the plant node) and receives the evidence.

This module acts and waits; it judges nothing. Each step records what systemd says (``systemctl show``), what the
commands printed, and its start and end time (the guest's ``CLOCK_REALTIME``, the clock of the journal and of
``candump -L``); at the end the unit's journal (JSON) and the capture of can0 join them. The host judges
(``systemd_runner.judge``). A wait ends early on a state that cannot become the awaited one (``failed``), so a
broken unit costs no full timeout; a step whose precondition is missing still runs, and the host's judgement says
which step failed and why.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

UNIT = "duav-controller.service"
#: what ``systemctl show`` is asked for at every snapshot
PROPERTIES = (
    "ActiveState",
    "SubState",
    "MainPID",
    "NRestarts",
    "Result",
    "StatusText",
    "ExecMainCode",
    "ExecMainStatus",
    "UnitFileState",
)
#: progress lines on the console carry this prefix; the host forwards them live
PREFIX = "[duav-ci]"
#: the guest's own scratch space (a tmpfs), for what is written often (the capture) before it is copied to the share
WORK = Path("/run/duav-ci-work")
POLL_S = 2.0
#: generous deadlines under TCG: a start of the controller costs 15-30 s of imports there, the plant's more
START_S = 120.0
READY_S = 420.0
NOTICE_S = 60.0
BROKEN_S = 900.0
#: the unit's StartLimitBurst=
START_LIMIT_BURST = 5


def say(text: str) -> None:
    print(f"{PREFIX} {text}", flush=True)


def run(argv: list[str], timeout: float = 600.0, **kwargs: object) -> dict:
    """Run ``argv``; its record (argv, rc, output). Never raises: a command that cannot run has rc -1."""
    t0 = time.monotonic()
    try:
        proc = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, check=False, **kwargs)
        rc, out = proc.returncode, (proc.stdout + proc.stderr).strip()
    except (OSError, subprocess.TimeoutExpired) as exc:
        rc, out = -1, f"{type(exc).__name__}: {exc}"
    return {"argv": argv, "rc": rc, "out": out, "s": round(time.monotonic() - t0, 1)}


def show() -> dict[str, str]:
    """``systemctl show -p ...`` of the unit, as a dict."""
    out = run(["systemctl", "show", "-p", ",".join(PROPERTIES), UNIT])["out"]
    props = dict(line.split("=", 1) for line in out.splitlines() if "=" in line)
    props["t"] = f"{time.time():.6f}"
    return props


def running(props: dict[str, str]) -> bool:
    return props.get("ActiveState") == "active" and props.get("SubState") == "running"


def tracking(props: dict[str, str]) -> bool:
    return running(props) and props.get("StatusText", "").startswith("TRACKING")


def wait_for(
    done: Callable[[dict[str, str]], bool],
    timeout_s: float,
    hopeless: Callable[[dict[str, str]], bool] = lambda p: p.get("ActiveState") == "failed",
) -> dict[str, str]:
    """Poll ``systemctl show`` until ``done`` holds, ``hopeless`` holds, or ``timeout_s`` passes; the last snapshot
    (with ``waited_s`` and ``outcome``: done, hopeless or timeout)."""
    t0 = time.monotonic()
    while True:
        props = show()
        outcome = "done" if done(props) else "hopeless" if hopeless(props) else None
        if outcome is None and time.monotonic() - t0 > timeout_s:
            outcome = "timeout"
        if outcome is not None:
            props.update(waited_s=f"{time.monotonic() - t0:.1f}", outcome=outcome)
            return props
        time.sleep(POLL_S)


class Steps:
    """The evidence, written to ``results/steps.json`` after every step (a guest that dies leaves what it had)."""

    def __init__(self, results: Path) -> None:
        self.path = results / "steps.json"
        self.steps: list[dict] = []

    def begin(self, name: str) -> dict:
        step = {"name": name, "t0": time.time(), "commands": [], "snapshots": {}}
        self.steps.append(step)
        say(f"step {name}")
        return step

    def end(self, step: dict) -> None:
        step["t1"] = time.time()
        self.path.write_text(json.dumps(self.steps, indent=1))

    @staticmethod
    def cmd(step: dict, argv: list[str], **kwargs: object) -> dict:
        record = run(argv, **kwargs)
        step["commands"].append(record)
        return record


def install_file(step: dict, src: Path, dest: str, mode: str = "0644") -> None:
    """``install -D -m MODE SRC DEST``, as the README does it."""
    Steps.cmd(step, ["install", "-D", "-m", mode, str(src), dest])


def prepare_filesystem(venv_mount: list[str]) -> dict:
    """Make the README's paths writable in the guest, without touching the host: /etc and /var/lib (where systemd
    makes the unit's ``StateDirectory=``) become overlays (their changes in a tmpfs), /opt a tmpfs holding the venv
    the host made at /opt/duav, mounted read-only by ``venv_mount`` (qemu: its own 9p export, cached in the guest's
    memory; UML: the host's copy through hostfs), never copied (its 4400 files would take minutes under TCG)."""
    WORK.mkdir(parents=True, exist_ok=True)
    machine_id = Path("/etc/machine-id").read_text()  # the running system's (systemd may have mounted it)
    overlays = []
    for where, name in (("/etc", "etc"), ("/var/lib", "var-lib")):
        for sub in (f"{name}-upper", f"{name}-work"):
            (WORK / sub).mkdir(exist_ok=True)
        options = f"lowerdir={where},upperdir={WORK / f'{name}-upper'},workdir={WORK / f'{name}-work'}"
        overlays.append(["mount", "-t", "overlay", "overlay", "-o", options, where])
    commands = [
        *overlays,
        ["mount", "-t", "tmpfs", "-o", "mode=0755", "tmpfs", "/opt"],
        ["mkdir", "/opt/duav"],
        venv_mount,
    ]
    records = [run(argv) for argv in commands]
    for record in records:
        if record["rc"] != 0:
            raise RuntimeError(f"{' '.join(record['argv'])} failed: {record['out']}")
    # what the overlay hides of the mounts on /etc: the running machine id, and virtme-ng's empty fstab
    Path("/etc/machine-id").write_text(machine_id)
    Path("/etc/fstab").write_text("")
    return {"name": "filesystem", "commands": records}


def main(argv: list[str]) -> int:
    share = Path(argv[1])
    results = share / "results"
    results.mkdir(exist_ok=True)
    spec = json.loads((share / "spec.json").read_text())
    say(f"guest up, uptime {Path('/proc/uptime').read_text().split()[0]} s")
    (results / "guest-up").write_text(Path("/proc/uptime").read_text())
    steps = Steps(results)
    children: list[subprocess.Popen] = []
    try:
        (results / "filesystem.json").write_text(json.dumps(prepare_filesystem(spec["venv_mount"])))
        run_steps(share, spec, steps, children)
    finally:
        for proc in reversed(children):  # the plant, then candump: SIGTERM lets candump flush its capture
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()
        for name in ("candump.log", "plant.log"):
            if (WORK / name).exists():
                shutil.copyfile(WORK / name, results / name)
        with (results / "journal-unit.json").open("w") as out:
            subprocess.run(["journalctl", "-b", "-o", "json", "--no-pager", "-u", UNIT], stdout=out, check=False)
        with (results / "journal.txt").open("w") as out:
            subprocess.run(["journalctl", "-b", "--no-pager", "-o", "short-monotonic"], stdout=out, check=False)
        (results / "systemd-analyze.txt").write_text(run(["systemd-analyze", "time"])["out"] + "\n")
        (results / "done").write_text(f"{time.time():.6f}\n")
        say("done")
    return 0


def run_steps(share: Path, spec: dict, steps: Steps, children: list[subprocess.Popen]) -> None:
    files = share / "files"

    # -- the README's install: the venv exists (made by the host at /opt/duav from the system Python), the
    # configuration goes to /etc/duav, and the user checks both before enabling anything
    step = steps.begin("install")
    step["python"] = os.path.realpath("/opt/duav/bin/python3")
    install_file(step, files / "controller.toml", "/etc/duav/controller.toml")
    Steps.cmd(
        step,
        ["/opt/duav/bin/duav", "controller", "--check-install", "--check-config", "/etc/duav/controller.toml"],
        timeout=300,
    )
    steps.end(step)

    # -- the unit, the test's drop-in, enabled while can0 does not exist yet (and systemd-networkd, not started)
    step = steps.begin("enable")
    install_file(step, files / UNIT, f"/etc/systemd/system/{UNIT}")
    if (files / "emulator.conf").exists():  # the qemu guest's allowances; the UML guest runs the unit as shipped
        install_file(step, files / "emulator.conf", f"/etc/systemd/system/{UNIT}.d/50-emulator.conf")
    Steps.cmd(step, ["systemctl", "enable", UNIT, "systemd-networkd.service"])  # one reload: slow under TCG
    Steps.cmd(step, ["systemctl", "is-enabled", UNIT])
    Steps.cmd(step, ["systemd-analyze", "security", "--no-pager", UNIT])
    step["can0_before"] = Path("/sys/class/net/can0").exists()
    step["snapshots"]["after"] = show()
    steps.end(step)

    # -- can0 appears (networkd creates it from the test's .netdev): nobody starts the unit, it starts itself
    step = steps.begin("starts-on-can0")
    candump = subprocess.Popen(
        ["candump", "-L", "any"], stdout=(WORK / "candump.log").open("w"), stderr=subprocess.STDOUT
    )
    children.append(candump)
    install_file(step, files / "80-can0.network", "/etc/systemd/network/80-can0.network")
    install_file(step, files / "70-can0-test.netdev", "/etc/systemd/network/70-can0-test.netdev")
    Steps.cmd(step, ["systemctl", "restart", "systemd-networkd"], timeout=300)
    deadline = time.monotonic() + START_S
    while not Path("/sys/class/net/can0").exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    Steps.cmd(step, ["ip", "-details", "link", "show", "can0"])
    plant = subprocess.Popen(
        spec["plant"],
        cwd=share / "src",
        stdout=(WORK / "plant.log").open("w"),
        stderr=subprocess.STDOUT,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    children.append(plant)
    step["snapshots"]["after"] = wait_for(lambda p: p.get("ActiveState") != "inactive", START_S)
    steps.end(step)

    # -- READY=1, and the controller tracks what the plant's flight computer asks for
    step = steps.begin("ready")
    step["snapshots"]["after"] = wait_for(tracking, READY_S)
    steps.end(step)

    # -- a hung loop: SIGSTOP; the watchdog must kill it (SIGABRT) and systemd restart it
    for name, sig in (("watchdog", "STOP"), ("kill", "KILL")):
        step = steps.begin(name)
        before = step["snapshots"]["before"] = show()
        pid = before.get("MainPID", "0")
        if pid not in ("", "0"):
            step["t_signal"] = time.time()
            Steps.cmd(step, ["kill", f"-{sig}", pid])
            step["snapshots"]["gone"] = wait_for(lambda p, pid=pid: p.get("MainPID") != pid, NOTICE_S)
            if step["snapshots"]["gone"]["outcome"] == "done":
                step["snapshots"]["after"] = wait_for(tracking, READY_S)
        steps.end(step)

    # -- systemctl stop: STOPPING=1, the neutral RUDDER_CMD, the final CTRL_STATUS, exit 0
    step = steps.begin("stop")
    step["snapshots"]["before"] = show()
    Steps.cmd(step, ["systemctl", "stop", UNIT], timeout=300)
    step["snapshots"]["after"] = show()
    time.sleep(2.0)  # the capture sees the last frames
    steps.end(step)

    # -- a controller that cannot start: five starts, then failed
    step = steps.begin("broken-config")
    plant.send_signal(signal.SIGTERM)  # not needed any more: its CPU goes to the five starts
    try:
        step["plant_exit"] = plant.wait(timeout=60)
    except subprocess.TimeoutExpired:
        plant.kill()
        step["plant_exit"] = "killed"
    install_file(step, files / "broken.toml", "/etc/duav/controller.toml")
    Steps.cmd(step, ["systemctl", "reset-failed", UNIT])
    Steps.cmd(step, ["systemctl", "start", "--no-block", UNIT])
    # more restarts than the start limit's burst allows means the limit will never stop it
    step["snapshots"]["after"] = wait_for(
        lambda p: p.get("ActiveState") == "failed",
        BROKEN_S,
        hopeless=lambda p: int(p.get("NRestarts") or 0) > START_LIMIT_BURST,
    )
    steps.end(step)


if __name__ == "__main__":
    sys.exit(main(sys.argv))
