"""``python3 -m testbed wheelhouse --arch arm64|x86_64 DIR``: every wheel the controller needs, for a board with
neither a compiler nor a network (``pip install --no-index --find-links DIR duav``).

What goes in DIR: the duav wheel (built here, pure Python) and one wheel of each package of the controller's
run-time closure (``[project] dependencies`` of pyproject.toml and what they require, markers evaluated for Linux
on that architecture), at the version ``constraints.txt`` pins. A wheel the registry has is downloaded
(``pip download --only-binary=:all: --platform manylinux..._<arch> --python-version 3.11``); a package with a
rule in ``BUILD_RULES`` whose pin has no wheel for the architecture is built from its sdist: for arm64 inside an
emulated Debian 12 arm64 root (``debootstrap --foreign`` + qemu-user-static through binfmt_misc), kept outside the
repository under ``--cache`` and reused. A wheel already in DIR is reused. Each run verifies ``ARM64_WHEELS``
(``testbed/arm64-wheels.txt``, the checked-in table the fast test ``tests/unit/test_wheelhouse.py`` reads)
against the registry, and ``--write-table`` rewrites that table from what it found.

``--verify`` then proves the wheelhouse: in a fresh copy of a Debian 12 root with python3 and python3-venv and no
compiler (arm64: under qemu-user; x86_64: a fresh venv from this machine's python3), ``python3 -m venv
/opt/duav``, ``pip install --no-index --find-links DIR duav``, ``duav controller --check-install`` and
``duav controller --interface virtual --duration 2``.

Runs as root (debootstrap, chroot, mount) from the project's venv (it reads the installed packages' metadata).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.metadata as md
import os
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name, parse_wheel_filename

ROOT = Path(__file__).resolve().parent.parent
CONSTRAINTS = ROOT / "constraints.txt"
PYPROJECT = ROOT / "pyproject.toml"
TABLE = Path(__file__).resolve().parent / "arm64-wheels.txt"
SUITE = "bookworm"  # Debian 12: Raspberry Pi OS 64-bit's base, Python 3.11
MIRROR = "http://deb.debian.org/debian"
PYTHON_VERSION = "3.11"  # Debian 12's python3
GLIBC_MINOR = 36  # Debian 12's glibc 2.36: the newest manylinux_2_x a board can install
#: the Debian architecture and the wheel platform suffix of each ``--arch``
ARCHES = {"arm64": ("arm64", "aarch64"), "x86_64": ("amd64", "x86_64")}
#: what the emulated build root has beyond minbase: Python's headers, a C compiler and the libc headers (CMake and
#: the other build requirements come from the registry into pip's isolated build environment)
BUILD_ROOT_PACKAGES = ("python3", "python3-venv", "python3-dev", "gcc", "libc6-dev", "ca-certificates")
#: what the target root has: what a user installs on a fresh board, and no compiler
TARGET_ROOT_PACKAGES = ("python3", "python3-venv", "ca-certificates")


@dataclass(frozen=True)
class BuildRule:
    """A run-time dependency whose pinned version the registry has no arm64 wheel of: built from its sdist in the
    emulated build root. ``needed_by``: where the controller uses it (why it cannot move to an extra)."""

    needed_by: str
    builds_with: str


BUILD_RULES: dict[str, BuildRule] = {
    "autosar-e2e": BuildRule(
        needed_by="firmware_py/wire/codec.py: the AUTOSAR E2E profile 2 (CRC and counter) of every frame",
        builds_with="C extension, scikit-build-core + CMake from the registry, gcc, libc6-dev, python3-dev",
    ),
    "hdrhistogram": BuildRule(
        needed_by="firmware_py/node.py: the fixed-rate task's lateness and tick-time histograms (--json, stats)",
        builds_with="C extension pyhdrh, setuptools + pbr from the registry, gcc, libc6-dev, python3-dev",
    ),
}


def say(text: str) -> None:
    print(f"[wheelhouse] {text}", file=sys.stderr, flush=True)


# --- the functional core: the run-time closure and its arm64 routes (no network, no subprocess) -------------------


def read_pins(text: str) -> dict[str, str]:
    """``constraints.txt``'s ``name==version`` lines as ``{canonical name: version}``."""
    pins = {}
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if "==" in line:
            name, version = line.split("==", 1)
            pins[canonicalize_name(name)] = version.strip()
    return pins


def read_table(text: str) -> dict[str, str]:
    """``arm64-wheels.txt``: the pins known to have a wheel for Linux arm64 and CPython 3.11."""
    return read_pins(text)


def project_dependencies(pyproject_text: str) -> list[str]:
    """``[project] dependencies`` of pyproject.toml: the controller's run-time requirements (no extra)."""
    return list(tomllib.loads(pyproject_text)["project"]["dependencies"])


def linux_environment(machine: str) -> dict[str, str]:
    """The marker environment of the board: Linux, CPython 3.11, ``machine`` (``aarch64``, ``x86_64``)."""
    env = dict(default_environment())
    env.update(
        sys_platform="linux",
        platform_system="Linux",
        os_name="posix",
        platform_machine=machine,
        implementation_name="cpython",
        platform_python_implementation="CPython",
        python_version=PYTHON_VERSION,
        python_full_version=f"{PYTHON_VERSION}.2",
    )
    return env


def installed_requires(name: str) -> list[str] | None:
    """The ``Requires-Dist`` of an installed distribution, None where it is not installed."""
    try:
        return md.distribution(name).requires or []
    except md.PackageNotFoundError:
        return None


def installed_version(name: str) -> str | None:
    try:
        return md.version(name)
    except md.PackageNotFoundError:
        return None


@dataclass(frozen=True)
class Closure:
    """The controller's run-time packages ``{canonical name: version}`` and what could not be resolved."""

    versions: dict[str, str]
    problems: list[str]


def runtime_closure(
    roots: list[str],
    pins: dict[str, str],
    requires: Callable[[str], list[str] | None],
    fallback_version: Callable[[str], str | None],
    machine: str = "aarch64",
) -> Closure:
    """Every package ``roots`` need on Linux ``machine``, each at its pin (``fallback_version`` where
    constraints.txt has none: the lock leaves out setuptools, which hdrhistogram requires at run time, so the
    table of arm64 wheels pins it for the wheelhouse).
    ``requires(name)``: the package's requirements (installed metadata), None where unknown."""
    env = linux_environment(machine)
    versions: dict[str, str] = {}
    problems: list[str] = []
    todo = [(Requirement(r), "pyproject.toml") for r in roots]
    while todo:
        req, by = todo.pop()
        if req.marker is not None and not req.marker.evaluate({**env, "extra": ""}):
            continue
        name = canonicalize_name(req.name)
        if name in versions:
            continue
        version = pins.get(name) or fallback_version(name)
        if version is None:
            problems.append(f"{name} (required by {by}): pinned neither in constraints.txt nor in {TABLE.name}")
            continue
        if not req.specifier.contains(version, prereleases=True):
            problems.append(f"{name}=={version} does not satisfy {req} (required by {by})")
        versions[name] = version
        deps = requires(name)
        if deps is None:
            problems.append(
                f"{name} (required by {by}): not installed, its requirements are unknown "
                "(pip install -c constraints.txt -e . first)"
            )
            continue
        todo += [(Requirement(d), name) for d in deps]
    return Closure(dict(sorted(versions.items())), problems)


def route_problems(versions: dict[str, str], table: dict[str, str], rules: dict[str, BuildRule]) -> list[str]:
    """The run-time packages with no arm64 route: neither their pinned version in the table of known wheels nor a
    build rule. Empty when the board install can work."""
    problems = []
    for name, version in versions.items():
        if name in rules or table.get(name) == version:
            continue
        known = f" (the table has {table[name]})" if name in table else ""
        problems.append(
            f"{name}=={version}: no arm64 wheel known{known} and no build rule; run python3 -m "
            "testbed wheelhouse --arch arm64 DIR --write-table to check the registry, or add a "
            "BuildRule to testbed/wheelhouse.py (or keep it out of the controller's dependencies)"
        )
    return problems


def current_closure(machine: str = "aarch64") -> Closure:
    """The closure of this checkout: pyproject.toml, constraints.txt (the table's version where it has no pin),
    and the installed packages' metadata."""
    table = read_table(TABLE.read_text())
    return runtime_closure(
        project_dependencies(PYPROJECT.read_text()),
        read_pins(CONSTRAINTS.read_text()),
        installed_requires,
        table.get,
        machine,
    )


def platform_tags(machine: str) -> list[str]:
    """The ``--platform`` tags Debian 12 on ``machine`` installs: manylinux up to glibc 2.36, and linux_<machine>
    (what a build in the emulated root is tagged)."""
    return (
        [f"manylinux2014_{machine}"]
        + [f"manylinux_2_{m}_{machine}" for m in range(17, GLIBC_MINOR + 1)]
        + [f"linux_{machine}"]
    )


def wheel_fits(filename: str, machine: str) -> bool:
    """Whether a wheel installs on CPython 3.11 on Linux ``machine``."""
    py = "cp" + PYTHON_VERSION.replace(".", "")
    try:
        _, _, _, tags = parse_wheel_filename(filename)
    except ValueError:
        return False
    for tag in tags:
        platform_ok = tag.platform == "any" or tag.platform.endswith(f"_{machine}")
        python_ok = tag.interpreter in ("py3", "py" + py[2:], py) and tag.abi in ("none", py, "abi3")
        abi3_ok = tag.abi == "abi3" and tag.interpreter.startswith("cp3") and int(tag.interpreter[3:]) <= 11
        if platform_ok and (python_ok or abi3_ok):
            return True
    return False


def wheel_in(directory: Path, name: str, version: str, machine: str) -> Path | None:
    """A wheel of ``name==version`` for ``machine`` already in ``directory``."""
    for path in sorted(directory.glob("*.whl")):
        try:
            wname, wversion, _, _ = parse_wheel_filename(path.name)
        except ValueError:
            continue
        if wname == name and str(wversion) == version and wheel_fits(path.name, machine):
            return path
    return None


def size_text(n_bytes: int) -> str:
    return f"{n_bytes / 1e6:.1f} MB"


# --- the imperative shell: roots, chroot, pip --------------------------------------------------------------------


def run(argv: list[str], **kw) -> subprocess.CompletedProcess:
    return subprocess.run(argv, check=True, **kw)


def ensure_binfmt() -> None:
    """qemu-aarch64 registered with binfmt_misc (fix-binary), so that arm64 programs run in a chroot."""
    fs = Path("/proc/sys/fs/binfmt_misc")
    if not (fs / "status").exists():
        say("mount -t binfmt_misc binfmt_misc /proc/sys/fs/binfmt_misc")
        run(["mount", "-t", "binfmt_misc", "binfmt_misc", str(fs)])
    if not (fs / "qemu-aarch64").exists():
        say("update-binfmts --enable qemu-aarch64")
        run(["update-binfmts", "--enable", "qemu-aarch64"])
    if not (fs / "qemu-aarch64").exists():
        raise SystemExit(
            "qemu-aarch64 is not registered with binfmt_misc: apt-get install qemu-user-static binfmt-support"
        )


def ensure_root(root: Path, packages: tuple[str, ...], debian_arch: str) -> float:
    """A Debian 12 root at ``root`` with ``packages`` (debootstrap --foreign, then its second stage emulated),
    made once and reused; returns the seconds it took (0 when reused)."""
    marker = root / ".duav-root"
    if marker.exists():
        say(f"reusing the {debian_arch} root {root}")
        return 0.0
    if shutil.which("debootstrap") is None:
        raise SystemExit("debootstrap not found: apt-get install debootstrap qemu-user-static binfmt-support")
    if root.exists():
        say(f"{root} is incomplete (no {marker.name}): removing it")
        shutil.rmtree(root)
    root.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    say(f"debootstrap {SUITE} {debian_arch} into {root} with {','.join(packages)} (minutes under emulation)")
    run(
        [
            "debootstrap",
            f"--arch={debian_arch}",
            "--foreign",
            "--variant=minbase",
            f"--include={','.join(packages)}",
            SUITE,
            str(root),
            MIRROR,
        ]
    )
    run(["chroot", str(root), "/debootstrap/debootstrap", "--second-stage"])
    marker.write_text(f"{SUITE} {debian_arch}: {' '.join(packages)}\n")
    took = time.monotonic() - t0
    say(f"root {root} made in {took:.0f} s")
    return took


@contextlib.contextmanager
def mounted(root: Path) -> Iterator[None]:
    """/proc, /dev and the host's resolv.conf inside ``root`` for as long as commands run in it."""
    mounts = []
    try:
        for src, dst, how in (("proc", "proc", ["-t", "proc"]), ("/dev", "dev", ["--bind"])):
            target = root / dst
            target.mkdir(exist_ok=True)
            run(["mount", *how, src, str(target)])
            mounts.append(target)
        with contextlib.suppress(OSError):
            shutil.copyfile("/etc/resolv.conf", root / "etc" / "resolv.conf")
        yield
    finally:
        for target in reversed(mounts):
            subprocess.run(["umount", "-l", str(target)], check=False)


#: the host's proxy settings, passed into a root's pip unchanged
PASSED_ENV = (
    "HTTP_PROXY",
    "HTTPS_PROXY",
    "NO_PROXY",
    "http_proxy",
    "https_proxy",
    "no_proxy",
    "PIP_INDEX_URL",
    "PIP_DEFAULT_TIMEOUT",
)
ROOT_CA = "/etc/ssl/duav-host-ca.crt"


def host_ca_bundle() -> Path | None:
    """The CA bundle this machine's pip trusts where it is told one (``PIP_CERT``, ``REQUESTS_CA_BUNDLE``,
    ``SSL_CERT_FILE``): behind a TLS-inspecting proxy a Debian root's own ca-certificates do not reach the registry."""
    for var in ("PIP_CERT", "REQUESTS_CA_BUNDLE", "SSL_CERT_FILE"):
        if (value := os.environ.get(var)) and Path(value).is_file():
            return Path(value)
    return None


def chroot(root: Path, script: str, **kw) -> subprocess.CompletedProcess:
    """``sh -ec script`` inside ``root``, with the host's proxy settings and CA bundle for pip."""
    env = {
        "PATH": "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
        "HOME": "/root",
        "LANG": "C.UTF-8",
        **{k: os.environ[k] for k in PASSED_ENV if k in os.environ},
    }
    if (bundle := host_ca_bundle()) is not None:
        shutil.copyfile(bundle, root / ROOT_CA.lstrip("/"))
        env["PIP_CERT"] = ROOT_CA
    return subprocess.run(["chroot", str(root), "/bin/sh", "-ec", script], env=env, **kw)


def pip_download(name: str, version: str, machine: str, dest: Path) -> bool:
    """One wheel of ``name==version`` for CPython 3.11 on Linux ``machine`` from the registry, into ``dest``."""
    argv = [
        sys.executable,
        "-m",
        "pip",
        "download",
        "-q",
        "--disable-pip-version-check",
        "--no-deps",
        "--only-binary=:all:",
        "--python-version",
        PYTHON_VERSION,
        "--implementation",
        "cp",
        *[a for tag in platform_tags(machine) for a in ("--platform", tag)],
        "-d",
        str(dest),
        f"{name}=={version}",
    ]
    return subprocess.run(argv, capture_output=True, text=True, env=pip_env()).returncode == 0


def build_in_root(root: Path, name: str, version: str, dest: Path) -> Path:
    """``pip wheel --no-deps name==version`` from the registry's sdist inside the emulated build root, always through
    an isolated PEP 517 build (hdrhistogram's sdist has no pyproject.toml: the legacy ``setup.py bdist_wheel`` path
    fails in a bare venv, ``invalid command 'bdist_wheel'``, measured)."""
    out = root / "tmp" / "duav-wheels"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    script = (
        "test -x /opt/build/bin/pip || python3 -m venv /opt/build\n"
        "/opt/build/bin/pip wheel --disable-pip-version-check --no-cache-dir --no-deps --use-pep517 "
        f"--no-binary {name} -w /tmp/duav-wheels '{name}=={version}'"
    )
    say(f"building {name}=={version} from its sdist in {root} (emulated: minutes; pip's output follows)")
    with mounted(root):
        result = chroot(root, script, stdout=sys.stderr)  # pip's progress is the run's progress
    if result.returncode != 0:
        raise SystemExit(f"building {name}=={version} in {root} failed (exit {result.returncode}, pip's output above)")
    built = sorted(out.glob("*.whl"))
    if len(built) != 1:
        raise SystemExit(f"building {name}=={version} gave {[p.name for p in built]}, not one wheel")
    target = dest / built[0].name
    shutil.move(built[0], target)
    return target


def build_on_host(name: str, version: str, dest: Path) -> Path:
    """``pip wheel`` here (x86_64: this machine is the architecture)."""
    with tempfile.TemporaryDirectory() as tmp:
        run(
            [
                sys.executable,
                "-m",
                "pip",
                "wheel",
                "-q",
                "--disable-pip-version-check",
                "--no-deps",
                "--no-binary",
                name,
                "-w",
                tmp,
                f"{name}=={version}",
            ],
            env=pip_env(),
        )
        (built,) = Path(tmp).glob("*.whl")
        target = dest / built.name
        shutil.move(built, target)
    return target


def build_duav(dest: Path) -> Path:
    """The duav wheel of this checkout (pure Python: one for every architecture), replacing an older one."""
    for old in dest.glob("duav-*.whl"):
        old.unlink()
    with tempfile.TemporaryDirectory() as tmp:
        run(
            [
                sys.executable,
                "-m",
                "pip",
                "wheel",
                "-q",
                "--disable-pip-version-check",
                "--no-deps",
                "-w",
                tmp,
                str(ROOT),
            ],
            env=pip_env(),
        )
        (built,) = Path(tmp).glob("duav-*.whl")
        target = dest / built.name
        shutil.move(built, target)
    return target


def check_complete(dest: Path, machine: str) -> None:
    """The wheelhouse resolves duav offline: pip's resolver, ``--no-index --find-links DIR``, for the board."""
    with tempfile.TemporaryDirectory() as tmp:
        argv = [
            sys.executable,
            "-m",
            "pip",
            "download",
            "-q",
            "--disable-pip-version-check",
            "--no-index",
            "--find-links",
            str(dest),
            "--only-binary=:all:",
            "--python-version",
            PYTHON_VERSION,
            "--implementation",
            "cp",
            *[a for t in platform_tags(machine) for a in ("--platform", t)],
            "-d",
            tmp,
            "duav",
        ]
        result = subprocess.run(argv, capture_output=True, text=True, env=pip_env())
    if result.returncode != 0:
        raise SystemExit(f"the wheelhouse does not resolve duav offline:\n{result.stdout}{result.stderr}")
    say(f"complete: pip resolves duav from {dest} alone (--no-index) for CPython {PYTHON_VERSION} on {machine}")


def write_table(found: dict[str, str]) -> None:
    header = [
        "# The controller's run-time pins known to have a wheel for Linux arm64 (aarch64), CPython 3.11.",
        "# Read by tests/unit/test_wheelhouse.py (offline); verified against the registry and rewritten by",
        "#   python3 -m testbed wheelhouse --arch arm64 DIR --write-table",
        "# A run-time dependency neither listed here at its pin nor under BUILD_RULES (testbed/wheelhouse.py)",
        "# fails that test. A package constraints.txt does not pin (setuptools: the lock leaves it out) is",
        "# pinned here.",
    ]
    TABLE.write_text("\n".join([*header, *(f"{n}=={v}" for n, v in sorted(found.items()))]) + "\n")
    say(f"wrote {TABLE.relative_to(ROOT)} ({len(found)} pins)")


def wheelhouse(args: argparse.Namespace) -> int:
    debian_arch, machine = ARCHES[args.arch]
    dest = Path(args.dir).resolve()
    dest.mkdir(parents=True, exist_ok=True)
    cache = Path(args.cache).expanduser().resolve()
    build_root = Path(args.root).resolve() if args.root else cache / f"{args.arch}-build"
    closure = current_closure(machine)
    if closure.problems:
        raise SystemExit("the run-time closure does not resolve:\n  " + "\n  ".join(closure.problems))
    installed_off = {n: v for n, v in closure.versions.items() if installed_version(n) not in (None, v)}
    if installed_off:
        say(
            f"note: this venv has other versions installed than the pins of {sorted(installed_off)}; "
            "their requirements are read from what is installed"
        )
    say(
        f"the controller's run-time closure on {machine}: {len(closure.versions)} packages, "
        + ", ".join(f"{n}=={v}" for n, v in closure.versions.items())
    )
    t_all = time.monotonic()
    t0 = time.monotonic()
    duav = build_duav(dest)
    say(f"built   {duav.name} ({size_text(duav.stat().st_size)}) in {time.monotonic() - t0:.1f} s")
    table = read_table(TABLE.read_text()) if TABLE.exists() else {}
    has_wheel: dict[str, str] = {}
    table_wrong: list[str] = []
    for name, version in closure.versions.items():
        if (have := wheel_in(dest, name, version, machine)) is not None:
            say(f"reused  {have.name}")
            if name not in BUILD_RULES or not have.name.endswith(f"linux_{machine}.whl"):
                has_wheel[name] = version
            continue
        t0 = time.monotonic()
        if pip_download(name, version, machine, dest):
            got = wheel_in(dest, name, version, machine)
            assert got is not None, f"pip downloaded {name}=={version} but no fitting wheel is in {dest}"
            say(f"fetched {got.name} ({size_text(got.stat().st_size)}) in {time.monotonic() - t0:.1f} s")
            has_wheel[name] = version
            if name in BUILD_RULES and machine == "aarch64":
                say(f"note: the registry now has a {machine} wheel of {name}=={version}: its build rule can go")
            continue
        if name in table and table[name] == version and machine == "aarch64":
            table_wrong.append(f"{name}=={version}")
        if name not in BUILD_RULES:
            raise SystemExit(
                f"{name}=={version}: the registry has no wheel for CPython {PYTHON_VERSION} on "
                f"{machine}, and testbed/wheelhouse.py has no BuildRule for it"
            )
        if machine == "aarch64":
            ensure_binfmt()
            ensure_root(build_root, BUILD_ROOT_PACKAGES, debian_arch)
            t0 = time.monotonic()  # the build alone (the root's making is reported by ensure_root)
            built = build_in_root(build_root, name, version, dest)
        elif os.uname().machine == machine:
            built = build_on_host(name, version, dest)
        else:
            raise SystemExit(f"{name}=={version} must be built for {machine}: not from a {os.uname().machine} host")
        say(
            f"built   {built.name} ({size_text(built.stat().st_size)}) in {time.monotonic() - t0:.1f} s "
            f"({'emulated arm64 root' if machine == 'aarch64' else 'this machine'})"
        )
    check_complete(dest, machine)
    total = sum(p.stat().st_size for p in dest.glob("*.whl"))
    say(f"{dest}: {len(list(dest.glob('*.whl')))} wheels, {size_text(total)}, in {time.monotonic() - t_all:.0f} s")
    if machine == "aarch64":
        stale = sorted(f"{n}=={v}" for n, v in has_wheel.items() if table.get(n) != v)
        if table_wrong:
            say(f"the table {TABLE.name} lists {table_wrong} as having arm64 wheels: the registry has none")
        if stale:
            say(f"the table {TABLE.name} lacks {stale}, verified against the registry now")
        if args.write_table:
            write_table(has_wheel)
        elif stale or table_wrong:
            say("rerun with --write-table to record what the registry has")
    if args.verify:
        return verify(args, dest, cache)
    return 0


#: what --verify runs on the fresh board (or fresh venv): the install and the controller's two checks
BOARD_STEPS = [
    ("venv", "python3 -m venv /opt/duav"),
    ("install", "/opt/duav/bin/pip install -q --disable-pip-version-check --no-index --find-links {dir} duav"),
    ("check-install", "/opt/duav/bin/duav controller --check-install"),
    ("controller 2 s", "/opt/duav/bin/duav controller --interface virtual --duration 2"),
]


def verify(args: argparse.Namespace, dest: Path, cache: Path) -> int:
    debian_arch, machine = ARCHES[args.arch]
    if machine == "aarch64":
        ensure_binfmt()
        pristine = cache / f"{args.arch}-target"
        ensure_root(pristine, TARGET_ROOT_PACKAGES, debian_arch)
        board = Path(tempfile.mkdtemp(prefix="duav-board-", dir=cache))
        t0 = time.monotonic()
        run(["cp", "-a", f"{pristine}/.", str(board)])
        say(f"a fresh copy of the target root in {board} ({time.monotonic() - t0:.1f} s)")
        shutil.copytree(dest, board / "wheelhouse")
        try:
            with mounted(board):
                compilers = chroot(board, "command -v gcc cc c99 || true", capture_output=True, text=True).stdout
                if compilers.strip():
                    raise SystemExit(f"the target root has a compiler ({compilers.split()}): not a fair test")
                say("the target root has no compiler (command -v gcc cc finds nothing)")
                arch = chroot(board, "uname -m; python3 -V", capture_output=True, text=True).stdout.split()
                say(f"board: {' '.join(arch)} (under qemu-user)")
                for label, step in BOARD_STEPS:
                    code = timed_step(label, lambda s=step: chroot(board, s.format(dir="/wheelhouse")).returncode)
                    if code != 0:
                        return code
        finally:
            if not args.keep_board:
                shutil.rmtree(board, ignore_errors=True)
        return 0
    python3 = shutil.which("python3", path="/usr/bin:/bin") or "python3"
    with tempfile.TemporaryDirectory(prefix="duav-board-") as tmp:
        venv = Path(tmp) / "duav"
        for label, step in BOARD_STEPS:
            line = step.replace("/opt/duav", str(venv)).replace("python3 ", f"{python3} ", 1).format(dir=dest)
            code = timed_step(
                label, lambda s=line: subprocess.run(["/bin/sh", "-ec", s], cwd=tmp, env=_clean_env()).returncode
            )
            if code != 0:
                return code
    return 0


def pip_env() -> dict[str, str]:
    """This environment for pip, without this machine's pip configuration (files and ``PIP_*`` but the CA bundle,
    proxy and index): a local ``find-links`` or ``constraint`` must neither stand in for the registry nor slip
    wheels into a ``--no-index`` install that should see the wheelhouse alone."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PIP_") or k in PASSED_ENV or k == "PIP_CERT"}
    env["PIP_CONFIG_FILE"] = os.devnull
    return env


def _clean_env() -> dict[str, str]:
    """``pip_env`` without the project's venv (the fresh venv must not see it)."""
    env = {k: v for k, v in pip_env().items() if k not in ("VIRTUAL_ENV", "PYTHONPATH")}
    venv_bin = str(Path(sys.executable).parent)
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep) if p != venv_bin)
    return env


def timed_step(label: str, step: Callable[[], int]) -> int:
    t0 = time.monotonic()
    code = step()
    say(f"board: {label}: {'ok' if code == 0 else f'FAILED (exit {code})'} in {time.monotonic() - t0:.1f} s")
    return code
