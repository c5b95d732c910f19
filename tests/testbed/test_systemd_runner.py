"""Host tests of the systemd CI phase (``testbed.systemd_runner``; no VM boot): what the guest is given, and the
judgement of its evidence.

The judgement is tested on the evidence of a real run (``tests/data/systemd/``: the steps, the unit's journal and
the controller's frames of one ``python3 -m testbed.systemd_runner`` under the shipped unit, trimmed), which passes
every step, and on copies of it changed the way a broken unit changes it: each must fail, naming its step, while
the other steps still pass.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from firmware_py import config
from testbed import systemd_guest as guest
from testbed import systemd_runner as sr
from testbed import vcan_runner

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "tests" / "data" / "systemd"


# --------------------------------------------------------------------------- what the guest gets


def test_the_test_config_is_the_shipped_one_with_two_keys_uncommented(tmp_path: Path) -> None:
    text = sr.guest_config((ROOT / "deploy" / "controller.toml").read_text())
    path = tmp_path / "controller.toml"
    path.write_text(text)
    assert config.load_toml(path) == {"rate_hz": 50.0, "feedback_timeout_ms": 100.0}
    assert config.build(path) == config.build(None, rate_hz=50.0, feedback_timeout_ms=100.0)
    with pytest.raises(sr.RunnerError, match="rate_hz"):
        sr.guest_config(text)  # nothing left to uncomment


def test_the_broken_config_fails_with_the_line_the_journal_must_show(tmp_path: Path) -> None:
    path = tmp_path / "controller.toml"
    path.write_text(sr.BROKEN_CONFIG)
    out = subprocess.run(
        [sys.executable, "-m", "duav", "controller", "--check-config", str(path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2 and out.stderr.strip() == sr.BROKEN_CONFIG_ERROR


def test_the_emulator_dropin_only_relaxes_start_up(tmp_path: Path) -> None:
    """The allowances are the start timeout and the start-limit window; the watchdog, the restart policy, the
    sandbox and the burst of five stay the unit's own."""
    keys = [line.split("=")[0] for line in sr.EMULATOR_DROPIN.splitlines() if "=" in line and line[0] != "#"]
    assert keys == ["TimeoutStartSec", "StartLimitIntervalSec"]


def test_the_unit_under_test_is_staged_unchanged(tmp_path: Path) -> None:
    unit = tmp_path / "broken.service"
    unit.write_text((ROOT / "deploy" / guest.UNIT).read_text().replace("WatchdogSec=1s\n", ""))
    sr.stage_files(tmp_path / "scratch", unit)
    files = tmp_path / "scratch" / "files"
    assert (files / guest.UNIT).read_bytes() == unit.read_bytes()
    assert (files / "80-can0.network").read_bytes() == (ROOT / "deploy" / "80-can0.network").read_bytes()
    assert (tmp_path / "scratch" / "guest.py").read_bytes() == Path(guest.__file__).read_bytes()
    spec = json.loads((tmp_path / "scratch" / "spec.json").read_text())
    assert spec["plant"][:5] == [sys.executable, "-m", "duav", "plant", "--interface"]
    assert (tmp_path / "scratch" / "generator" / sr.GENERATOR).stat().st_mode & 0o111


@pytest.mark.parametrize("kind", sr.GUESTS)
def test_the_generator_writes_units_systemd_accepts(tmp_path: Path, kind: str) -> None:
    """Run the generator as systemd would (normal, early, late directories) and verify what it wrote."""
    if shutil.which("systemd-analyze") is None:
        pytest.fail("systemd-analyze is missing (Debian package systemd)", pytrace=False)
    gen = tmp_path / "gen"
    scratch = Path("/root/.cache/duav-systemd/run-x")
    gen.write_text(sr.generator_script(scratch, kind))
    dirs = [tmp_path / d for d in ("normal", "early", "late")]
    for d in dirs:
        d.mkdir()
    subprocess.run(["sh", str(gen), *map(str, dirs)], check=True, timeout=60)
    early = dirs[1]
    assert (early / "default.target").readlink() == Path(sr.TEST_TARGET)
    mounts = {p.name for p in early.glob("*.mount")}
    names = subprocess.run(
        ["systemd-escape", "--path", "--suffix=mount", "/tmp", "/var/tmp", sr.GUEST_SHARE],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    assert mounts == set(names) == {p.name for p in (early / "local-fs.target.requires").iterdir()}
    service = (early / sr.TEST_UNIT).read_text()
    assert f"ExecStart={sr.SYSTEM_PYTHON} -u {sr.GUEST_SHARE}/guest.py {sr.GUEST_SHARE}" in service
    assert "SuccessAction=poweroff-force" in service and "FailureAction=poweroff-force" in service
    share = (early / names[2]).read_text()
    if kind == "qemu":
        assert f"What={sr.SHARE_TAG}" in share and "Type=9p" in share
    else:  # the host's directory itself, read-write, through hostfs (the guest's root is read-only)
        assert "What=none" in share and "Type=hostfs" in share and f"Options={scratch}\n" in share
    units = [str(early / n) for n in (*names, sr.TEST_UNIT, sr.TEST_TARGET)]
    verify = subprocess.run(
        ["systemd-analyze", "verify", "--man=no", "--recursive-errors=no", *units],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=early,
    )
    assert (verify.returncode, (verify.stdout + verify.stderr).strip()) == (0, "")
    assert not [p for d in (dirs[0], dirs[2]) for p in d.iterdir()]


def test_the_vm_shares_the_phase_directory_and_passes_the_generator_path(tmp_path: Path) -> None:
    argv = sr.vng_argv(Path("/x/vng"), Path("/boot/vmlinuz-6.1"), tmp_path)
    assert "--systemd" in argv and "--disable-kvm" in argv and "--force-9p" in argv
    # the phase's generator alone: the host's (SysV scripts, getty, fstab ...) cost minutes of a TCG boot
    assert argv[argv.index("--append") + 1] == f"SYSTEMD_GENERATOR_PATH={tmp_path}/generator"
    (qemu,) = [a for a in argv if a.startswith("--qemu-opts=")]
    shares = qemu.removeprefix("--qemu-opts=").split(" ")
    assert shares == [
        "-virtfs",
        f"local,path={tmp_path},mount_tag={sr.SHARE_TAG},security_model=none,multidevs=remap",
        "-virtfs",
        f"local,path={tmp_path}/opt-duav,mount_tag={sr.VENV_TAG},security_model=none,readonly=on,multidevs=remap",
    ]
    for bad in ("a b", "a,b", "a:b"):
        with pytest.raises(sr.RunnerError, match="blanks, commas or colons"):
            sr.vng_argv(Path("/x/vng"), Path("/k"), tmp_path / bad)


def test_the_uml_guest_boots_the_hosts_root_read_only_with_systemd_as_pid1(tmp_path: Path) -> None:
    tools = vcan_runner.UmlTooling(Path("/usr/bin/linux.uml"), ())
    argv = sr.build_uml_argv(tools, tmp_path / "init.sh", tmp_path, read_only=True, umid="duav-systemd")
    assert argv[0] == "/usr/bin/linux.uml"
    assert {"rootfstype=hostfs", "rootflags=/", "ro"} <= set(argv) and "rw" not in argv
    assert f"init={tmp_path}/init.sh" in argv and f"uml_dir={tmp_path}" in argv
    modules = [Path(f"/m/kernel/{m}") for m in (*sr.UML_MODULES, sr.UML_OVERLAY_MODULE)]
    script = sr.uml_init_script(tmp_path, modules).splitlines()
    loads = [line.split()[1] for line in script if line.startswith("insmod ")]
    assert loads == [str(m) for m in modules]  # in order: vcan needs can-dev's symbols
    # systemd ignores the kernel command line here (it takes the guest for a container): the environment it is
    assert script[-1] == f"exec env SYSTEMD_GENERATOR_PATH={tmp_path}/generator {sr.SYSTEMD}"


@pytest.mark.parametrize("kind", sr.GUESTS)
def test_each_guest_gets_its_rate_and_only_qemu_the_emulator_dropin(tmp_path: Path, kind: str) -> None:
    """The UML guest runs the shipped unit with nothing relaxed, at the rate it sustains; qemu TCG needs the
    start-up allowances and half the rate."""
    scratch = tmp_path / "scratch"
    sr.stage_files(scratch, ROOT / "deploy" / guest.UNIT, kind)
    files = scratch / "files"
    assert (files / "emulator.conf").exists() == (kind == "qemu")
    rate = sr.GUEST_RATE_HZ[kind]
    assert config.load_toml(files / "controller.toml") == {
        "rate_hz": float(rate),
        "feedback_timeout_ms": 5000 / rate,
    }
    spec = json.loads((scratch / "spec.json").read_text())
    assert spec["guest"] == kind and spec["rate_hz"] == rate
    assert spec["plant"][spec["plant"].index("--rate-hz") + 1] == str(rate)
    mount = spec["venv_mount"]
    assert mount[:3] == ["mount", "-t", "hostfs" if kind == "uml" else "9p"] and mount[-1] == "/opt/duav"
    assert "ro" in mount[4].split(",")
    sr.stage_files(scratch, ROOT / "deploy" / guest.UNIT, "uml")  # restaged for the other guest: no stale drop-in
    assert not (files / "emulator.conf").exists()


def test_auto_tries_uml_first_then_qemu() -> None:
    assert sr.guest_order("auto") == ["uml", "qemu"]
    assert sr.guest_order("qemu") == ["qemu"] and sr.guest_order("uml") == ["uml"]


def test_the_scratch_directory_is_not_under_tmp() -> None:
    """The guest's /tmp is a tmpfs over the host's: a generator or share path under /tmp would vanish in it."""
    assert not sr.SCRATCH_ROOT.is_relative_to("/tmp") and not sr.SCRATCH_ROOT.is_relative_to("/var/tmp")


def test_read_journal_takes_byte_array_messages(tmp_path: Path) -> None:
    path = tmp_path / "j.json"
    path.write_text(
        json.dumps({"__REALTIME_TIMESTAMP": "1500000", "MESSAGE": list(b"caf\xc3\xa9 \xff")})
        + "\n"
        + "not json\n"
        + json.dumps({"__REALTIME_TIMESTAMP": "2500000", "SYSLOG_IDENTIFIER": "duav", "MESSAGE": "plain"})
        + "\n"
    )
    assert sr.read_journal(path) == [(1.5, "", "café \ufffd"), (2.5, "duav", "plain")]


# --------------------------------------------------------------------------- judging the evidence


def trim_evidence(results: Path, dest: Path) -> None:
    """The fixture from a run's ``out/systemd``: the steps, the unit's journal (time and message only), and the
    controller's frames around the stop. Refresh: ``python3 -c "from pathlib import Path; from
    tests.testbed.test_systemd_runner import trim_evidence, DATA; trim_evidence(Path('out/systemd'), DATA)"``."""
    dest.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(results / "steps.json", dest / "steps.json")
    entries = [json.loads(line) for line in (results / "journal-unit.json").read_text().splitlines()]
    (dest / "journal-unit.json").write_text(
        "".join(
            json.dumps({k: e[k] for k in ("__REALTIME_TIMESTAMP", "SYSLOG_IDENTIFIER", "MESSAGE") if k in e}) + "\n"
            for e in entries
        )
    )
    stop = next(s for s in json.loads((results / "steps.json").read_text()) if s["name"] == "stop")
    keep = []
    for line in (results / "candump.log").read_text().splitlines():
        t, _, frame = line.split()
        if frame[:4] in ("101#", "300#") and stop["t0"] - 5 <= float(t.strip("()")) <= stop["t1"] + 5:
            keep.append(line)
    (dest / "candump.log").write_text("\n".join(keep) + "\n")


@pytest.fixture(scope="module")
def frames() -> list[sr.Frame]:
    """The recorded capture decoded once by the checkout's ``duav decode`` (as the phase does)."""
    return sr.decode_capture(DATA / "candump.log")


def evidence(tmp_path: Path, frames: list[sr.Frame], change=None) -> sr.Evidence:
    """The recorded evidence, optionally changed: ``change(steps, journal)`` edits the step list and the journal
    entries (dicts) in place."""
    steps = json.loads((DATA / "steps.json").read_text())
    journal = [json.loads(line) for line in (DATA / "journal-unit.json").read_text().splitlines()]
    if change is not None:
        change(steps, journal)
    (tmp_path / "steps.json").write_text(json.dumps(steps))
    (tmp_path / "journal-unit.json").write_text("".join(json.dumps(e) + "\n" for e in journal))
    return sr.Evidence(tmp_path, frames=frames)


def step(steps: list[dict], name: str) -> dict:
    return next(s for s in steps if s["name"] == name)


def only_failure(verdicts: list[sr.Verdict]) -> sr.Verdict:
    failed = [v for v in verdicts if not v.ok]
    assert len(failed) == 1, [v.line() for v in verdicts]
    return failed[0]


def drop_messages(journal: list[dict], pattern: str) -> None:
    journal[:] = [e for e in journal if not re.search(pattern, str(e.get("MESSAGE")))]


def test_the_recorded_run_passes_every_step(tmp_path: Path, frames: list[sr.Frame]) -> None:
    verdicts = sr.judge(evidence(tmp_path, frames))
    assert [v.step for v in verdicts] == list(sr.STEPS)
    assert all(v.ok for v in verdicts), [v.line() for v in verdicts if not v.ok]
    assert "TRACKING, law tde-ismc-smooth, 50 Hz" in verdicts[3].detail


def test_a_run_at_another_rate_than_the_guests_fails_install_and_ready(tmp_path: Path, frames: list[sr.Frame]) -> None:
    """The recorded run is the qemu guest's (50 Hz): judged as the UML guest's (100 Hz) its config and its status
    are wrong, and the steps that judge the status say so."""
    ev = evidence(tmp_path, frames)
    ev.rate_hz = sr.GUEST_RATE_HZ["uml"]
    failed = {v.step: v.detail for v in sr.judge(ev) if not v.ok}
    assert set(failed) == {"install", "ready", "watchdog", "kill"}, failed
    assert "rate_hz = 100" in failed["install"] and "not READY and TRACKING" in failed["ready"]


def test_the_capture_decodes_to_tracking_then_one_neutral_frame_and_a_status(frames: list[sr.Frame]) -> None:
    rudders = [f for f in frames if f.frame_id == 0x101]
    assert rudders and rudders[-1].neutral and not all(f.neutral for f in rudders[:-1])
    assert frames[-1].frame_id == 0x300 and frames[-1].t >= rudders[-1].t


def test_a_watchdog_that_never_fires_fails_the_watchdog_step(tmp_path: Path, frames: list[sr.Frame]) -> None:
    """What WatchdogSec= removed does: the stopped process keeps its MainPID, nothing in the journal."""

    def change(steps: list[dict], journal: list[dict]) -> None:
        wd = step(steps, "watchdog")
        wd["snapshots"]["gone"] = {**wd["snapshots"]["before"], "outcome": "timeout", "waited_s": "60.0"}
        del wd["snapshots"]["after"]
        t0, t1 = wd["t0"] * 1e6, step(steps, "kill")["t0"] * 1e6
        journal[:] = [e for e in journal if not t0 <= int(e["__REALTIME_TIMESTAMP"]) < t1]

    failure = only_failure(sr.judge(evidence(tmp_path, frames, change)))
    assert failure.step == "watchdog" and "was never replaced" in failure.line()
    assert failure.line().startswith("FAILED watchdog: MainPID ")


@pytest.mark.parametrize(
    ("pattern", "missing"),
    [
        (r"Fatal Python error", "Python's 'Fatal Python error: Aborted'"),
        (r'File "/opt/duav', "traceback of the controller's loop"),
        (r"SIGABRT", "SIGABRT to the hung process"),
    ],
)
def test_the_watchdog_step_needs_the_abort_and_its_traceback(
    tmp_path: Path, frames: list[sr.Frame], pattern: str, missing: str
) -> None:
    failure = only_failure(sr.judge(evidence(tmp_path, frames, lambda s, j: drop_messages(j, pattern))))
    assert failure.step == "watchdog" and f"no {missing}" in failure.detail


def test_a_unit_that_cannot_open_the_bus_fails_ready(tmp_path: Path, frames: list[sr.Frame]) -> None:
    def change(steps: list[dict], journal: list[dict]) -> None:
        step(steps, "ready")["snapshots"]["after"].update(
            ActiveState="failed", SubState="failed", MainPID="0", Result="exit-code", outcome="hopeless"
        )

    failure = only_failure(sr.judge(evidence(tmp_path, frames, change)))
    assert failure.step == "ready" and "ActiveState=failed" in failure.detail


def test_a_restart_before_ready_fails_ready(tmp_path: Path, frames: list[sr.Frame]) -> None:
    failure = only_failure(
        sr.judge(evidence(tmp_path, frames, lambda s, j: step(s, "ready")["snapshots"]["after"].update(NRestarts="1")))
    )
    assert failure.step == "ready" and "restarted on its way to READY" in failure.detail


def test_failsafe_is_not_tracking(tmp_path: Path, frames: list[sr.Frame]) -> None:
    failure = only_failure(
        sr.judge(
            evidence(
                tmp_path,
                frames,
                lambda s, j: step(s, "kill")["snapshots"]["after"].update(
                    StatusText="FAILSAFE (FEEDBACK_TIMEOUT), law tde-ismc-smooth, 50 Hz", outcome="timeout"
                ),
            )
        )
    )
    assert failure.step == "kill" and "not tracking again" in failure.detail


def test_a_unit_started_by_hand_or_before_can0_fails(tmp_path: Path, frames: list[sr.Frame]) -> None:
    def by_hand(steps: list[dict], journal: list[dict]) -> None:
        step(steps, "starts-on-can0")["commands"].append(
            {"argv": ["systemctl", "start", guest.UNIT], "rc": 0, "out": ""}
        )

    assert only_failure(sr.judge(evidence(tmp_path, frames, by_hand))).step == "starts-on-can0"
    early = only_failure(
        sr.judge(
            evidence(
                tmp_path, frames, lambda s, j: step(s, "enable")["snapshots"]["after"].update(ActiveState="activating")
            )
        )
    )
    assert early.step == "enable" and "must be inactive" in early.detail


def test_stop_needs_the_neutral_frame_last_and_a_status_after_it(tmp_path: Path, frames: list[sr.Frame]) -> None:
    last = max(i for i, f in enumerate(frames) if f.frame_id == 0x101)
    moved = [*frames[:last], sr.Frame(frames[last].t, 0x101, False), *frames[last + 1 :]]
    failure = only_failure(sr.judge(evidence(tmp_path, moved)))
    assert failure.step == "stop" and "is not neutral" in failure.detail
    no_status = [f for f in frames if not (f.frame_id == 0x300 and f.t >= frames[last].t)]
    failure = only_failure(sr.judge(evidence(tmp_path, no_status)))
    assert failure.step == "stop" and "no CTRL_STATUS on can0 after the neutral RUDDER_CMD" in failure.detail
    timeout = only_failure(
        sr.judge(
            evidence(tmp_path, frames, lambda s, j: step(s, "stop")["snapshots"]["after"].update(Result="timeout"))
        )
    )
    assert timeout.step == "stop" and "Result=timeout" in timeout.detail


def test_broken_config_needs_five_starts_the_error_line_and_failed(tmp_path: Path, frames: list[sr.Frame]) -> None:
    def four_starts(steps: list[dict], journal: list[dict]) -> None:
        exits = [i for i, e in enumerate(journal) if "code=exited, status=2/" in str(e.get("MESSAGE"))]
        del journal[exits[-1]]

    failure = only_failure(sr.judge(evidence(tmp_path, frames, four_starts)))
    assert failure.step == "broken-config" and "4 starts ended with exit status 2, not 5" in failure.detail
    failure = only_failure(sr.judge(evidence(tmp_path, frames, lambda s, j: drop_messages(j, "allowed range is"))))
    assert failure.step == "broken-config" and "error line" in failure.detail


def test_an_interpreter_under_a_home_directory_fails_install(tmp_path: Path, frames: list[sr.Frame]) -> None:
    failure = only_failure(
        sr.judge(
            evidence(
                tmp_path,
                frames,
                lambda s, j: step(s, "install").update(python="/root/.pyenv/versions/3.11.7/bin/python3.11"),
            )
        )
    )
    assert failure.step == "install" and "not the system Python" in failure.detail


def test_steps_the_guest_never_reached_fail_by_name(tmp_path: Path, frames: list[sr.Frame]) -> None:
    def died(steps: list[dict], journal: list[dict]) -> None:
        del steps[5:]

    verdicts = sr.judge(evidence(tmp_path, frames, died), "the guest stopped before this step")
    assert [v.step for v in verdicts if not v.ok] == ["kill", "stop", "broken-config"]
    assert verdicts[-1].line() == "FAILED broken-config: no evidence (the guest stopped before this step)"


def test_five_starts_is_the_shipped_start_limit() -> None:
    unit = (ROOT / "deploy" / guest.UNIT).read_text()
    assert re.findall(r"^StartLimitBurst=(\d+)$", unit, re.MULTILINE) == [str(sr.START_LIMIT_BURST)]
