"""The README's two commands, runnable on a fresh clone (standard library only until installed).

``python3 -m testbed demo``  installs the project, then runs the HIL demo: ``duav hil``, the paper's
                                   TDE-ISMC beside tde-ismc-smooth on the realistic plant, on vcan0 where the
                                   kernel has vcan, else on the embedded virtual bus (lockstep).
``python3 -m testbed test``  installs the project with its test extras, runs every host test, then the
                                   systemd phase (``testbed.systemd_runner``: the deploy under this
                                   machine's systemd as PID 1 in a virtme-ng VM, one test per step), then
                                   every ``vcan`` test on a real vcan0 (natively, or inside one guest
                                   kernel boot: User-mode Linux, installing user-mode-linux and can-utils,
                                   or where it does not boot a virtme-ng VM under qemu TCG),
                                   and ends with one line ``N passed, N failed, N skipped``.
``python3 -m testbed docs``  installs the project with its docs extra and builds the documentation site
                                   (``sphinx-build -W --keep-going``: a warning fails it), printing where
                                   the HTML is; the test command builds it too, beside ruff's lint and format
                                   checks.
``python3 -m testbed lock``  regenerates ``constraints.txt`` from the newest releases (see below).
``python3 -m testbed wheelhouse --arch arm64|x86_64 DIR``  every wheel the controller needs for an offline board
                                   without a compiler (``testbed.wheelhouse``; run it from the project's venv).

Reproducible installs: both commands install the library versions the suite was last green with, pinned in
``constraints.txt`` (``pip install -c constraints.txt``); ``--latest`` installs the newest releases instead, so that
an upstream break is found on purpose. ``lock`` installs the project with every extra into a fresh venv from the
newest releases and writes what it got (``pip freeze``) as the new ``constraints.txt``: run it, then ``test``, and
commit the file once the suite is green with it.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
VCAN_TESTS = ["tests/vcan"]
# pytest plugins the vcan tests never use; in the TCG guest each one costs seconds of imports (hypothesis's, and
# pytest-benchmark's where it is installed)
GUEST_PLUGINS_OFF = ["-p", "no:hypothesispytest", "-p", "no:benchmark"]
# pytest's closing line, with (-v) or without (-q) its ===== frame: "241 passed, 11 deselected in 22.05s"
CLOSING_LINE = re.compile(r"^(=+ )?(\d+ \w+|no tests ran)(, \d+ \w+)*( in [\d.]+s.*)$")


def say(text: str) -> None:
    print(f"[bootstrap] {text}", file=sys.stderr, flush=True)


CONSTRAINTS = ROOT / "constraints.txt"
#: every extra of pyproject.toml: what the lock must cover (the demo and the test command install subsets of it)
ALL_EXTRAS = "hil,test,vm,docs"
DOCS = ROOT / "docs"
DOCS_HTML = ROOT / "out" / "docs" / "html"


def pip_install(extras: str, latest: bool = False) -> None:
    """``pip install -e .[extras]`` with the pinned versions of ``constraints.txt``, or the newest (``latest``)."""
    pins = ["--upgrade", "--upgrade-strategy", "eager"] if latest else ["-c", str(CONSTRAINTS)]
    say(f"pip install -e .[{extras}] " + ("(newest releases)" if latest else f"(pinned by {CONSTRAINTS.name})"))
    cmd = [sys.executable, "-m", "pip", "install", "--disable-pip-version-check", "-q", *pins, "-e", f".[{extras}]"]
    subprocess.run(cmd, cwd=ROOT, check=True)


def lock_text(freeze: str, python: str) -> str:
    """``constraints.txt`` from a ``pip freeze`` of a fresh venv: a header saying where it came from, then the pins
    (the project itself left out: it is what is being installed)."""
    pins = sorted(
        (line for line in freeze.splitlines() if "==" in line and not line.lower().startswith(("duav==", "-e "))),
        key=str.lower,
    )
    header = [
        "# The library versions the test suite was last green with; `python3 -m testbed demo|test` install",
        "# exactly these (`--latest`: the newest releases instead).",
        "# Regenerate: python3 -m testbed lock   (then python3 -m testbed test, and commit this file)",
        f"# Locked with {python}.",
    ]
    return "\n".join([*header, *pins]) + "\n"


def lock(args: argparse.Namespace) -> int:
    """Install ``.[ALL_EXTRAS]`` from the newest releases into a fresh venv and write its freeze as the lock."""
    with tempfile.TemporaryDirectory(prefix="duav-lock-") as tmp:
        venv = Path(tmp) / "venv"
        say(f"a fresh venv in {venv}, then pip install .[{ALL_EXTRAS}] (newest releases)")
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
        pip = [str(venv / "bin" / "python"), "-m", "pip", "--disable-pip-version-check"]
        subprocess.run([*pip, "install", "-q", f".[{ALL_EXTRAS}]"], cwd=ROOT, check=True)
        freeze = subprocess.run(
            [*pip, "freeze", "--all", "--exclude", "pip", "--exclude", "setuptools"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        python = subprocess.run(
            [str(venv / "bin" / "python"), "-V"], capture_output=True, text=True, check=True
        ).stdout.strip()
    CONSTRAINTS.write_text(lock_text(freeze, python))
    say(
        f"wrote {CONSTRAINTS} ({sum(1 for line in CONSTRAINTS.read_text().splitlines() if '==' in line)} pins); "
        "now run python3 -m testbed test and commit it once green"
    )
    return 0


#: a terminal's colour codes: pytest colours its lines where stdout is a terminal (the UML guest's console is one)
ANSI_ESCAPE = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def tally(line: str) -> dict[str, int] | None:
    """The counts of pytest's closing line (``{"passed": 241, "failed": 1}``), coloured or not, or None for any
    other line."""
    line = ANSI_ESCAPE.sub("", line)
    if not CLOSING_LINE.match(line.strip()):
        return None
    return {k: int(n) for n, k in re.findall(r"(\d+) (passed|failed|errors?|skipped|xfailed|xpassed)", line)}


#: the vcan runner's line saying where vcan0 came from: a guest (its kind, boot time and real-time rate) or native
GUEST_BOOTED = re.compile(r"\[vcan_runner\] (\w+) guest booted in ([\d.]+) s, real time at ([\d.]+) Hz")
NATIVE_VCAN = re.compile(r"\[vcan_runner\] vcan0 is native, real time at ([\d.]+) Hz")
#: the systemd runner's line saying which guest ran the steps, at which rate
SYSTEMD_GUEST = re.compile(r"\[systemd\] unit .*; guest (\w+) at ([\d.]+) Hz")


def systemd_guest_seen(line: str, seen: dict) -> None:
    """``seen`` gets the systemd phase's guest (``systemd_guest``: uml or qemu) and rate (``systemd_hz``)."""
    if found := SYSTEMD_GUEST.search(line):
        seen["systemd_guest"], seen["systemd_hz"] = found.group(1), float(found.group(2))


def run_pytest(argv: list[str], seen: dict | None = None) -> tuple[int, dict[str, int]]:
    """Run a pytest command, stream its output, and count its closing line; ``seen`` gets where vcan0 came from
    (``guest``: native, uml or qemu), the guest's boot time (``vm_boot_s``) and the real-time rate (``realtime_hz``)."""
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert proc.stdout is not None
    counts: dict[str, int] = {}
    for line in proc.stdout:
        sys.stdout.write(line)
        sys.stdout.flush()
        if (found := tally(line)) is not None:
            counts = found
        if seen is not None and (boot := GUEST_BOOTED.search(line)):
            seen["guest"], seen["vm_boot_s"], seen["realtime_hz"] = (
                boot.group(1),
                float(boot.group(2)),
                float(boot.group(3)),
            )
        elif seen is not None and (native := NATIVE_VCAN.search(line)):
            seen["guest"], seen["realtime_hz"] = "native", float(native.group(1))
        elif seen is not None:
            systemd_guest_seen(line, seen)
    return proc.wait(), counts


class Beside:
    """A command run beside the next ones, its output held back and shown whole when it is collected (so that it
    does not interleave with theirs); ``collect`` returns its exit status, its tally and how long it ran."""

    def __init__(self, argv: list[str]) -> None:
        self.log = tempfile.TemporaryFile()  # noqa: SIM115 (open until collect() shows and closes it)
        self.t0 = time.monotonic()
        self.proc = subprocess.Popen(argv, cwd=ROOT, stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True)
        self.elapsed_s = 0.0
        self.waiter = threading.Thread(target=self._wait, daemon=True)
        self.waiter.start()

    def _wait(self) -> None:
        self.proc.wait()
        self.elapsed_s = time.monotonic() - self.t0

    def collect(self, seen: dict | None = None) -> tuple[int, dict[str, int], float]:
        self.waiter.join()
        self.log.seek(0)
        counts: dict[str, int] = {}
        for raw in self.log:
            line = raw.decode("utf-8", "replace")
            sys.stdout.write(line)
            if (found := tally(line)) is not None:
                counts = found
            if seen is not None:
                systemd_guest_seen(line, seen)
        sys.stdout.flush()
        self.log.close()
        return self.proc.returncode, counts, self.elapsed_s

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGINT)  # the runner kills its VM and removes its directory
            self.proc.wait()


def docs_argv(source: Path = DOCS, html: Path = DOCS_HTML) -> list[str]:
    """``sphinx-build -W --keep-going`` of ``source`` into ``html``, the environment fresh (``-E``: every figure the
    build step runs comes from this checkout's code); a warning is an error."""
    doctrees = html.parent / f"{html.name}.doctrees"
    # -j auto: the pages read in parallel, so the commands they run share the CPUs
    return [
        sys.executable,
        "-m",
        "sphinx",
        "-W",
        "--keep-going",
        "-E",
        "-q",
        "-j",
        "auto",
        "-b",
        "html",
        "-d",
        str(doctrees),
        str(source),
        str(html),
    ]


def build_docs(source: Path = DOCS, html: Path = DOCS_HTML) -> int:
    """Build the site (``docs_argv``); its exit code."""
    return subprocess.run(docs_argv(source, html), cwd=ROOT).returncode


def docs(args: argparse.Namespace) -> int:
    pip_install("docs", args.latest)
    say(f"sphinx-build -W --keep-going {DOCS.relative_to(ROOT)} {DOCS_HTML.relative_to(ROOT)}")
    t0 = time.monotonic()
    code = build_docs()
    if code == 0:
        say(f"built in {time.monotonic() - t0:.0f} s: open {DOCS_HTML / 'index.html'}")
    else:
        say(f"the documentation build failed (exit {code}): every warning above is an error")
    return code


#: the checks that are no pytest run, each counted as one test: ruff's lint, ruff's format check, the docs build
def checks() -> dict[str, int]:
    """ruff's lint and format checks, their exit codes."""
    ruff = [sys.executable, "-m", "ruff"]
    return {
        "ruff check": subprocess.run([*ruff, "check", "."], cwd=ROOT).returncode,
        "ruff format --check": subprocess.run([*ruff, "format", "--check", "--quiet", "."], cwd=ROOT).returncode,
    }


def host_workers() -> list[str]:
    """pytest-xdist's workers for the host tests, one per CPU (measured on 2 cores: 159 s against 230 s in one
    process); a machine with one CPU runs them in this process."""
    cpus = os.cpu_count() or 1
    # loadgroup: a module marked xdist_group (an expensive module-scoped fixture) stays on one worker
    return ["-n", str(cpus), "--dist", "loadgroup"] if cpus > 1 else []


def test(args: argparse.Namespace) -> int:
    phases: dict[str, float] = {}
    t0 = time.monotonic()
    pip_install("test,vm,docs", args.latest)
    phases["install_s"] = time.monotonic() - t0
    totals: dict[str, int] = {}
    systemd_argv = [sys.executable, "-m", "testbed.systemd_runner", "--timeout", str(args.systemd_timeout)]
    # the systemd phase's one-CPU guest (UML; a TCG VM where UML does not boot) runs real time at 100 Hz (50 Hz under
    # TCG): after the host tests by default, because beside them on 2 cores the TCG guest's plant node never got to
    # send within the ready step's 420 s; --systemd-beside runs it beside them on a machine with CPUs to spare.
    # Never beside the vcan tests, whose real-time runs need the guest's CPU.
    # The site's build (its pages run the project's commands for their figures: minutes of one CPU) goes beside the
    # systemd phase, niced, whose one-CPU guest mostly waits for systemd; with --systemd-beside, before the host tests.
    beside = Beside(systemd_argv) if args.systemd_beside else None
    if beside is not None:
        say("the systemd phase runs beside the checks and the host tests (its output follows them)")
        phases["systemd_beside"] = 1.0
    t0 = time.monotonic()
    try:
        check_codes = checks()
        phases["checks_s"] = time.monotonic() - t0
        if beside is not None:
            t0 = time.monotonic()
            check_codes["docs"] = build_docs()
            phases["docs_s"] = time.monotonic() - t0
    except KeyboardInterrupt:
        if beside is not None:
            beside.kill()
        raise
    t0 = time.monotonic()
    try:
        host_code, host = run_pytest(
            [
                sys.executable,
                "-m",
                "pytest",
                "-m",
                "not vcan",
                "-q",
                "-p",
                "no:cacheprovider",
                "--durations",
                "10",  # the slowest ten, for whoever looks for the phase's waste
                *host_workers(),
            ]
        )
    except KeyboardInterrupt:
        if beside is not None:
            beside.kill()
        raise
    phases["host_tests_s"] = time.monotonic() - t0
    for k, v in host.items():
        totals[k] = totals.get(k, 0) + v
    if beside is not None:
        systemd_code, systemd, phases["systemd_s"] = beside.collect(phases)
    else:
        # niced: the guest's controller must start within the unit's own TimeoutStartSec=30s (measured: beside a
        # build at the same priority on a loaded host, three restarts in a row timed out)
        site = Beside(["nice", "-n", "10", *docs_argv()])
        phases["docs_beside"] = 1.0
        t0 = time.monotonic()
        try:
            systemd_code, systemd = run_pytest(systemd_argv, phases)
        except KeyboardInterrupt:
            site.kill()
            raise
        phases["systemd_s"] = time.monotonic() - t0
        check_codes["docs"], _, phases["docs_s"] = site.collect()
    for name, code in check_codes.items():
        say(f"{name}: {'ok' if code == 0 else f'FAILED (exit {code})'}")
    totals["passed"] = totals.get("passed", 0) + sum(code == 0 for code in check_codes.values())
    totals["failed"] = totals.get("failed", 0) + sum(code != 0 for code in check_codes.values())
    for k, v in systemd.items():
        totals[k] = totals.get(k, 0) + v
    runner = [sys.executable, "-m", "testbed.vcan_runner", "--timeout", str(args.vcan_timeout), "--"]
    t0 = time.monotonic()
    vcan_code, vcan = run_pytest(
        [
            *runner,
            sys.executable,
            "-m",
            "pytest",
            "-m",
            "vcan",
            "-q",
            "-s",
            "-p",
            "no:cacheprovider",
            *GUEST_PLUGINS_OFF,
            "--durations",
            "5",
            *VCAN_TESTS,
        ],
        phases,
    )
    phases["vcan_phase_s"] = time.monotonic() - t0
    for k, v in vcan.items():
        totals[k] = totals.get(k, 0) + v
    failed = totals.get("failed", 0) + totals.get("error", 0) + totals.get("errors", 0)
    for phase, counts, code in (("systemd", systemd, systemd_code), ("vcan", vcan, vcan_code)):
        if not counts:
            say(f"the {phase} phase did not report (runner exit {code})")
            failed += 1
    print(f"checks: {check_codes}; host tests: {host}; systemd steps: {systemd}; vcan tests: {vcan}")
    print(phase_line(phases))
    print(f"{totals.get('passed', 0)} passed, {failed} failed, {totals.get('skipped', 0)} skipped")
    return (
        0
        if host_code == 0 and systemd_code == 0 and vcan_code == 0 and failed == 0 and not any(check_codes.values())
        else 1
    )


def phase_line(phases: dict) -> str:
    """``phases: install 12 s, host tests 80 s, systemd 110 s (uml, 100 Hz), uml guest boot 2 s, vcan tests 150 s
    at 100 Hz real time`` (systemd: the whole systemd phase, its guest included, and that guest's kind and rate; the
    guest boot is the vcan phase's, part of it when a guest runs it; natively there is none)."""
    boot = phases.get("vm_boot_s")
    vcan = phases.get("vcan_phase_s", 0.0) - (boot or 0.0)
    parts = [f"install {phases.get('install_s', 0):.0f} s"]
    if "checks_s" in phases:
        parts.append(f"ruff {phases['checks_s']:.0f} s")
    if "docs_s" in phases and not phases.get("docs_beside"):
        parts.append(f"docs {phases['docs_s']:.0f} s")
    parts.append(f"host tests {phases.get('host_tests_s', 0):.0f} s")
    if "systemd_s" in phases:
        where = [f"{phases['systemd_guest']}, {phases['systemd_hz']:g} Hz"] if "systemd_guest" in phases else []
        if phases.get("systemd_beside"):
            where.append("beside the checks and the host tests")
        parts.append(f"systemd {phases['systemd_s']:.0f} s" + (f" ({'; '.join(where)})" if where else ""))
    if "docs_s" in phases and phases.get("docs_beside"):
        parts.append(f"docs {phases['docs_s']:.0f} s (beside the systemd phase)")
    guest = phases.get("guest", "?")
    parts += [f"{guest} guest boot {boot:.0f} s"] if boot is not None else [f"guest boot - (vcan0 {guest})"]
    rate = phases.get("realtime_hz")
    parts.append(f"vcan tests {vcan:.0f} s" + (f" at {rate:g} Hz real time" if rate is not None else ""))
    return "phases: " + ", ".join(parts)


def demo(args: argparse.Namespace) -> int:
    pip_install("test", args.latest)
    sys.path.insert(0, str(ROOT))
    from testbed.vcan_runner import ensure_vcan_native

    out = ROOT / "out" / "demo"
    native = ensure_vcan_native()
    interface = "socketcan" if native else "virtual"
    say(f"HIL demo on {'vcan0 (SocketCAN)' if native else 'the embedded virtual bus (no vcan in this kernel)'}")
    cmd = [
        sys.executable,
        "-m",
        "duav",
        "hil",
        "--interface",
        interface,
        "--reference",
        args.reference,
        "--plant",
        "realistic",
        "--law",
        "tde-ismc,tde-ismc-smooth",
        "--log",
        str(out / "run.log"),
        "--plot",
        str(out),
    ]
    if not native:
        cmd.append("--lockstep")  # one process holds both nodes: lockstep keeps the timing honest
    say(" ".join(cmd[2:]))
    code = subprocess.run(cmd, cwd=ROOT).returncode
    say(
        f"recordings and plots in {out} (hil_rudders.png: the paper law's rudders beside the smooth law's); "
        f"decode one with: duav decode {out / 'run-tde-ismc.log'} | head"
    )
    return code


def wheelhouse(args: argparse.Namespace) -> int:
    from testbed.wheelhouse import wheelhouse as build  # needs `packaging`: imported only when asked for

    return build(args)


def add_wheelhouse_parser(sub: argparse._SubParsersAction) -> None:
    w = sub.add_parser(
        "wheelhouse",
        help="every wheel the controller needs, for an offline board without a compiler "
        "(arm64: what the registry lacks is built in an emulated Debian 12 root)",
        description="Every wheel the controller needs at run time, pinned by constraints.txt, for "
        "`pip install --no-index --find-links DIR duav` on a board with neither a compiler nor a "
        "network. Downloads what the registry has, builds what it lacks (arm64: inside an emulated "
        "Debian 12 arm64 root, debootstrap + qemu-user-static, kept in --cache), reuses what is "
        "in DIR. Run it as root from the project's venv. See docs/install-arm64.md.",
    )
    w.add_argument("--arch", required=True, choices=("arm64", "x86_64"), help="the board's architecture")
    w.add_argument("dir", metavar="DIR", help="the wheelhouse directory (made if missing; wheels in it are reused)")
    w.add_argument(
        "--cache", default="~/.cache/duav", help="where the Debian roots are kept between runs (default: ~/.cache/duav)"
    )
    w.add_argument("--root", help="the arm64 build root (default: CACHE/arm64-build)")
    w.add_argument(
        "--verify",
        action="store_true",
        help="then install from DIR with --no-index on a fresh board "
        "(arm64: a fresh copy of a Debian 12 root without a compiler, under qemu-user; x86_64: a fresh "
        "venv from /usr/bin/python3) and run duav controller --check-install and a 2 s virtual-bus run",
    )
    w.add_argument("--keep-board", action="store_true", help="with --verify: keep the board's copy (under CACHE)")
    w.add_argument(
        "--write-table",
        action="store_true",
        help="rewrite testbed/arm64-wheels.txt with the run-time pins the registry has arm64 wheels of",
    )
    w.set_defaults(func=wheelhouse)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python3 -m testbed", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("test", help="install and run every test (host, then vcan natively or in a VM)")
    t.add_argument("--vcan-timeout", type=float, default=2400, help="limit of the vcan run incl. VM boot [s]")
    t.add_argument("--systemd-timeout", type=float, default=2400, help="limit of the systemd phase's VM [s]")
    t.add_argument(
        "--systemd-beside",
        action="store_true",
        help="run the systemd phase beside the checks and the host tests instead of after them (more CPUs than 2)",
    )
    t.set_defaults(func=test)
    d = sub.add_parser("demo", help="install and run the HIL demo")
    d.add_argument("--reference", default="c", choices=("a", "b", "c", "d"), help="reference (default: c)")
    d.set_defaults(func=demo)
    dc = sub.add_parser("docs", help="install the docs extra and build the documentation site (warnings are errors)")
    dc.set_defaults(func=docs)
    for p in (t, d, dc):
        p.add_argument(
            "--latest",
            action="store_true",
            help="install the newest releases instead of the versions "
            f"pinned in {CONSTRAINTS.name} (to find an upstream break on purpose)",
        )
    lk = sub.add_parser("lock", help=f"regenerate {CONSTRAINTS.name} from the newest releases (a fresh venv)")
    lk.set_defaults(func=lock)
    add_wheelhouse_parser(sub)
    args = parser.parse_args(argv)
    return args.func(args)
