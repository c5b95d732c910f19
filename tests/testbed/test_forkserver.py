"""The fork server (``testbed.forkserver``) on the host: forked processes must be indistinguishable from cold ones.

Most checks are differential: the same argv is started cold (``subprocess.run``) and through the server,
and return code, stdout and stderr must be identical - that is the guarantee the vcan tests rely on when
they swap ``subprocess`` for ``forkserver``.  The rest covers what a diff cannot: signals, timeouts,
nesting, routing, a requester that dies, the server's own shutdown, and the speed-up (printed, not
asserted: machines are noisy).
"""

from __future__ import annotations

import os
import pty
import signal
import socket
import statistics
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from testbed import forkserver
from testbed.forkserver import ENV_VAR, ForkedProcess, ForkServerError, ServerHandle

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable
PIPE = subprocess.PIPE
CLI = ["-m", "duav"] if (ROOT / "duav.py").exists() else ["-m", "firmware_py.cli"]  # the layout before duav.py
HARNESS_PROBE = "import sys; print(sorted(m for m in sys.modules if m.split('.')[0] in ('hil', 'scipy', 'matplotlib')))"


@pytest.fixture(scope="module")
def server() -> Iterator[ServerHandle]:
    """One server with the default preload (numpy, scipy, can, cantools, e2e, project modules)."""
    with forkserver.start_server(cwd=ROOT) as handle:
        yield handle


@pytest.fixture
def routed(server: ServerHandle, monkeypatch: pytest.MonkeyPatch) -> ServerHandle:
    """The server, with $DUAV_FORKSERVER set so that ``popen``/``run`` (and children) route to it."""
    monkeypatch.setenv(ENV_VAR, str(server.socket_path))
    return server


def light_server(tmp_path: Path, **kwargs: Any) -> ServerHandle:
    """A server that preloads nothing (starts in ~0.1 s), for tests that stop or reconfigure it."""
    return forkserver.start_server(tmp_path / "light.sock", preload=(), project_packages=(), cwd=ROOT, **kwargs)


def cold(tail: list[str], *, input: bytes | None = None, **kwargs: Any) -> subprocess.CompletedProcess[bytes]:
    stdin = subprocess.DEVNULL if input is None else None
    return subprocess.run([PY, *tail], input=input, stdin=stdin, capture_output=True, timeout=60, **kwargs)


def forked(
    handle: ServerHandle, tail: list[str], *, input: bytes | None = None, **kwargs: Any
) -> subprocess.CompletedProcess[bytes]:
    """Like ``cold`` but always through ``handle`` (``spawn`` raises rather than fall back)."""
    stdin = subprocess.DEVNULL if input is None else PIPE
    with forkserver.spawn(
        [PY, *tail], socket_path=handle.socket_path, stdin=stdin, stdout=PIPE, stderr=PIPE, **kwargs
    ) as proc:
        out, err = proc.communicate(input, timeout=60)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def ready_child(handle: ServerHandle, body: str, **kwargs: Any) -> ForkedProcess:
    """A forked child that prints "ready" once its set-up (``body``'s first part) is done, then sleeps."""
    code = f"{body}\nprint('ready', flush=True)\nimport time\ntime.sleep(60)"
    proc = forkserver.spawn(
        [PY, "-c", code], socket_path=handle.socket_path, stdout=PIPE, stderr=PIPE, text=True, **kwargs
    )
    assert proc.stdout is not None and proc.stdout.readline() == "ready\n"
    return proc


# --------------------------------------------------------------------------- differential: forked == cold

PROBE_MODULE = """\
import sys
print(sys.argv, __name__, __file__.rsplit("/", 1)[-1], __package__, repr(sys.path[0]), sorted(globals()))
def boom():
    raise RuntimeError("from a module")
boom()
"""
STDIO_PROBE = """\
import sys
for s in (sys.stdin, sys.stdout, sys.stderr):
    raw = getattr(s.buffer, "raw", s.buffer)
    print(s.name, s.mode, s.encoding, s.errors, s.line_buffering, s.write_through, type(s.buffer).__name__, raw.name,
          raw.closefd)
print(sys.stdin is sys.__stdin__, sys.stdout is sys.__stdout__, sys.stderr is sys.__stderr__)
"""
SIGNAL_PROBE = """\
import signal
names = ["SIGINT", "SIGTERM", "SIGHUP", "SIGCHLD", "SIGPIPE", "SIGXFSZ", "SIGUSR1", "SIGALRM", "SIGQUIT", "SIGRTMIN"]
print({n: str(signal.getsignal(getattr(signal, n))) for n in names})
print(sorted(signal.pthread_sigmask(signal.SIG_BLOCK, [])))
"""
DEL_AT_EXIT = """\
import logging
class Noisy:
    def __del__(self):
        logging.getLogger("probe").warning("finalized at exit, globals intact")
cycle = Noisy()
cycle.me = cycle
plain = Noisy()
"""
LATE_THREAD = """\
import threading, time
def late():
    time.sleep(0.2)
    print("late thread done")
threading.Thread(target=late).start()
print("main done")
"""


def _write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def _probe_module(d: Path) -> None:
    _write(d / "probe_mod.py", PROBE_MODULE)


def _probe_package(d: Path) -> None:
    _write(d / "probe_pkg" / "__init__.py", "")
    main = "import sys\nprint(__name__, __spec__.name, sys.argv[0].rsplit('/', 2)[-2:])\n"
    _write(d / "probe_pkg" / "__main__.py", main)


def _probe_ki(d: Path) -> None:
    _write(d / "probe_ki.py", "def f():\n    raise KeyboardInterrupt\nf()\n")


def _shadow_e2e(d: Path) -> None:
    _write(d / "e2e.py", "SHADOW = True\n")


# (id, argv after the interpreter, expected return code or None, set-up in the cwd, run in the tmp cwd?, input)
CASES: list[tuple[str, list[str], int | None, Callable[[Path], None] | None, bool, bytes | None]] = [
    ("pass", ["-c", "pass"], 0, None, False, None),
    ("exit-3", ["-c", "raise SystemExit(3)"], 3, None, False, None),
    ("exit-msg", ["-c", "raise SystemExit('bad thing happened')"], 1, None, False, None),
    ("exit-none", ["-c", "import sys; sys.exit(None)"], 0, None, False, None),
    ("exit-minus-1", ["-c", "import sys; sys.exit(-1)"], 255, None, False, None),
    ("exit-256", ["-c", "import sys; sys.exit(256)"], 0, None, False, None),
    ("exit-tuple", ["-c", "raise SystemExit(1, 2)"], 1, None, False, None),
    ("os-exit", ["-c", "import os; os._exit(7)"], 7, None, False, None),
    ("traceback", ["-c", "def f():\n    raise ValueError('boom')\nf()"], 1, None, False, None),
    ("chained", ["-c", "try:\n    1/0\nexcept Exception as e:\n    raise KeyError('k') from e"], 1, None, False, None),
    ("syntax-error", ["-c", "x = ("], 1, None, False, None),
    ("import-error", ["-c", "import no_such_module_abc"], 1, None, False, None),
    ("keyboard-interrupt", ["-c", "raise KeyboardInterrupt"], -signal.SIGINT, None, False, None),
    ("keyboard-interrupt-m", ["-m", "probe_ki"], -signal.SIGINT, _probe_ki, True, None),
    ("del-at-exit", ["-c", DEL_AT_EXIT], 0, None, False, None),
    (
        "excepthook",
        ["-c", "import sys\nsys.excepthook = lambda t, v, tb: print('hook', t.__name__)\nraise OSError"],
        1,
        None,
        False,
        None,
    ),
    (
        "argv",
        ["-c", "import sys; print(sys.argv, sys.orig_argv[1:], repr(sys.path[0]))", "a", "b c", "-m", "--x"],
        0,
        None,
        False,
        None,
    ),
    (
        "main-globals",
        ["-c", "print(sorted(globals()), __name__, __spec__, __loader__, __package__, __doc__)"],
        0,
        None,
        False,
        None,
    ),
    ("stdio", ["-c", STDIO_PROBE], 0, None, False, None),
    ("signals", ["-c", SIGNAL_PROBE], 0, None, False, None),
    ("process-group", ["-c", "import os; print(os.getpgrp(), os.getsid(0))"], 0, None, False, None),
    (
        "unflushed",
        ["-c", "import sys; sys.stdout.write('no newline'); sys.stderr.write('err no newline')"],
        0,
        None,
        False,
        None,
    ),
    ("late-thread", ["-c", LATE_THREAD], 0, None, False, None),
    ("atexit", ["-c", "import atexit; atexit.register(print, 'bye'); print('hi')"], 0, None, False, None),
    ("warning", ["-c", "import warnings; warnings.warn('careful')"], 0, None, False, None),
    ("stdin", ["-c", "import sys; print(sys.stdin.read().upper())"], 0, None, False, b"hello\nworld\n"),
    ("cwd", ["-c", "import os; print(os.getcwd())"], 0, None, True, None),
    ("module", ["-m", "probe_mod", "x", "--y"], 1, _probe_module, True, None),
    ("package", ["-m", "probe_pkg", "arg"], 0, _probe_package, True, None),
    ("module-missing", ["-m", "no_such_module_xyz"], 1, None, False, None),
    (
        "shadowed-preload",
        ["-c", "import e2e; print(e2e.__file__, getattr(e2e, 'SHADOW', False))"],
        0,
        _shadow_e2e,
        True,
        None,
    ),
    (
        "project-elsewhere",
        ["-c", "import firmware_py.config as c, hil; print(c.__file__, hil.__file__)"],
        0,
        None,
        True,
        None,
    ),
    ("cli-help", [*CLI, "controller", "--help"], 0, None, False, None),
    (
        "numpy-blas",
        [
            "-c",
            "import numpy as np; a = np.random.default_rng(0).random((300, 300)); "
            "print(round(float(np.linalg.solve(a, a.sum(1)).sum()), 6))",
        ],
        0,
        None,
        False,
        None,
    ),
]


@pytest.mark.parametrize(
    ("tail", "expected", "setup", "in_tmp", "stdin"), [c[1:] for c in CASES], ids=[c[0] for c in CASES]
)
def test_forked_equals_cold(
    server: ServerHandle,
    tmp_path: Path,
    tail: list[str],
    expected: int | None,
    setup: Callable[[Path], None] | None,
    in_tmp: bool,
    stdin: bytes | None,
) -> None:
    """Return code, stdout and stderr of a fork are byte-for-byte those of a cold interpreter."""
    cwd = tmp_path if in_tmp else ROOT
    if setup is not None:
        setup(cwd)
    want = cold(tail, input=stdin, cwd=cwd)
    got = forked(server, tail, input=stdin, cwd=cwd)
    assert (got.returncode, got.stdout.decode(), got.stderr.decode()) == (
        want.returncode,
        want.stdout.decode(),
        want.stderr.decode(),
    )
    if expected is not None:
        assert got.returncode == expected, got.stderr.decode()[-2000:]


def test_exit_codes_and_messages(server: ServerHandle) -> None:
    """The brief's four: 0, 3, SystemExit('msg') -> 1 with the message, uncaught -> 1 with a traceback."""
    assert forked(server, ["-c", "pass"]).returncode == 0
    assert forked(server, ["-c", "raise SystemExit(3)"]).returncode == 3
    msg = forked(server, ["-c", "raise SystemExit('msg')"])
    assert (msg.returncode, msg.stderr) == (1, b"msg\n")
    exc = forked(server, ["-c", "raise ValueError('boom')"])
    assert exc.returncode == 1
    assert exc.stderr.decode().splitlines() == [
        "Traceback (most recent call last):",
        '  File "<string>", line 1, in <module>',
        "ValueError: boom",
    ]


def test_unclosed_file_is_flushed_at_exit(server: ServerHandle, tmp_path: Path) -> None:
    """Objects only __main__ holds are finalized at exit (a buffered file reaches the disk), as cold."""
    code = "f = open('out.txt', 'w'); f.write('data ' * 1000)"
    (tmp_path / "cold").mkdir()
    (tmp_path / "fork").mkdir()
    assert cold(["-c", code], cwd=tmp_path / "cold").returncode == 0
    assert forked(server, ["-c", code], cwd=tmp_path / "fork").returncode == 0
    assert (tmp_path / "fork" / "out.txt").read_text() == (tmp_path / "cold" / "out.txt").read_text() != ""


def test_env_and_umask_come_from_the_request(server: ServerHandle, tmp_path: Path) -> None:
    """Environment (env=) and umask are the requester's, not the server's."""
    code = "import os; m = os.umask(0); print(oct(m), os.environ.get('DUAV_PROBE'), os.environ.get('HOME'))"
    env = {**os.environ, "DUAV_PROBE": "42"}
    old = os.umask(0o027)
    try:
        want, got = cold(["-c", code], env=env), forked(server, ["-c", code], env=env)
    finally:
        os.umask(old)
    assert got.stdout == want.stdout
    assert got.stdout.split()[:2] == [b"0o27", b"42"]


def test_stdio_on_a_tty_when_buffered(tmp_path: Path) -> None:
    """Without PYTHONUNBUFFERED, a tty stdout is line-buffered in the child, exactly as cold."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    code = (
        "import sys; print(sys.stdout.isatty(), sys.stdout.line_buffering, sys.stdout.write_through, "
        "sys.stderr.line_buffering, type(sys.stdout.buffer).__name__, file=sys.stderr)"
    )
    master, slave = pty.openpty()
    try:
        with light_server(tmp_path, env=env) as handle:
            want = subprocess.run([PY, "-c", code], stdout=slave, stderr=PIPE, env=env, timeout=60)
            with forkserver.spawn(
                [PY, "-c", code], socket_path=handle.socket_path, stdout=slave, stderr=PIPE, env=env
            ) as proc:
                _, err = proc.communicate(timeout=60)
    finally:
        os.close(master)
        os.close(slave)
    assert (proc.returncode, err) == (want.returncode, want.stderr)
    assert err.split() == [b"True", b"True", b"False", b"True", b"BufferedWriter"]


# --------------------------------------------------------------------------- Popen interface


def test_stdout_to_a_file_and_stderr_to_stdout(server: ServerHandle, tmp_path: Path) -> None:
    out = tmp_path / "out.txt"
    with out.open("w") as fh:
        proc = forkserver.spawn(
            [PY, "-c", "import sys; print('to out'); print('to err', file=sys.stderr)"],
            socket_path=server.socket_path,
            stdout=fh,
            stderr=subprocess.STDOUT,
        )
        assert proc.wait(timeout=30) == 0
    assert sorted(out.read_text().splitlines()) == ["to err", "to out"]


def test_pipes_text_and_communicate(server: ServerHandle) -> None:
    """PIPE on all three, text=True, communicate with more input than a pipe holds: the same as Popen."""
    code = "import sys; data = sys.stdin.read(); print(data[::-1]); print(len(data), file=sys.stderr); sys.exit(5)"
    data = "abc\r\n" * 10000
    results = []
    for start in (subprocess.Popen, lambda argv, **kw: forkserver.spawn(argv, socket_path=server.socket_path, **kw)):
        proc = start([PY, "-c", code], stdin=PIPE, stdout=PIPE, stderr=PIPE, text=True)
        out, err = proc.communicate(data, timeout=30)
        assert proc.stdout is not None and proc.stdout.closed
        results.append((type(proc).__name__, proc.returncode, out, err))
    (_, *want), (kind, *got) = results
    assert kind == "ForkedProcess"
    assert got == want, "differs from subprocess.Popen"
    assert got[0] == 5 and got[2] == "50000\n" and got[1].startswith("\n\ncba")  # CRLF translated on output


def test_wait_timeout_then_kill(server: ServerHandle) -> None:
    proc = forkserver.spawn([PY, "-c", "import time; time.sleep(60)"], socket_path=server.socket_path)
    with pytest.raises(subprocess.TimeoutExpired):
        proc.wait(timeout=0.2)
    assert proc.poll() is None
    waiter = threading.Thread(target=proc.wait)
    waiter.start()
    time.sleep(0.05)
    t0 = time.monotonic()
    assert proc.poll() is None and time.monotonic() - t0 < 0.5  # another thread waiting does not block poll()
    proc.kill()
    waiter.join(timeout=10)
    assert proc.wait(timeout=10) == -signal.SIGKILL
    assert proc.poll() == -signal.SIGKILL


def test_communicate_timeout_keeps_partial_output(server: ServerHandle) -> None:
    code = "import sys, time; print('first', flush=True); time.sleep(60)"
    proc = forkserver.spawn([PY, "-c", code], socket_path=server.socket_path, stdout=PIPE)
    with pytest.raises(subprocess.TimeoutExpired) as info:
        proc.communicate(timeout=0.5)
    assert info.value.output == b"first\n"
    proc.kill()
    out, _ = proc.communicate(timeout=10)
    assert out == b"first\n" and proc.returncode == -signal.SIGKILL


def test_run_mirrors_subprocess_run(routed: ServerHandle) -> None:
    res = forkserver.run(
        [PY, "-c", "import sys; print(sys.stdin.read() * 2, end='')"],
        input="ab",
        text=True,
        capture_output=True,
        timeout=30,
    )
    assert (res.returncode, res.stdout, res.stderr) == (0, "abab", "")
    with pytest.raises(subprocess.CalledProcessError) as failed:
        forkserver.run([PY, "-c", "raise SystemExit(4)"], check=True)
    assert failed.value.returncode == 4
    with pytest.raises(subprocess.TimeoutExpired):
        forkserver.run([PY, "-c", "import time; time.sleep(60)"], timeout=0.3)


# --------------------------------------------------------------------------- signals


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL, signal.SIGINT, signal.SIGHUP], ids=lambda s: s.name)
def test_signal_kills_with_default_disposition(server: ServerHandle, sig: signal.Signals) -> None:
    """A signal to the proxy reaches the child itself; returncode is -signal as with Popen.

    The child has the requester's dispositions, as a cold start would: a shell running a job in the background
    leaves SIGINT ignored, and then neither a cold nor a forked child dies of it."""
    if signal.getsignal(sig) == signal.SIG_IGN:
        cold = subprocess.Popen(
            [PY, "-c", "print('ready', flush=True)\nimport time\ntime.sleep(60)"], stdout=PIPE, text=True
        )
        assert cold.stdout is not None and cold.stdout.readline() == "ready\n"
        forked = ready_child(server, "pass")
        for proc in (cold, forked):
            proc.send_signal(sig)
        with pytest.raises(subprocess.TimeoutExpired):
            cold.wait(timeout=1)
        with pytest.raises(subprocess.TimeoutExpired):
            forked.wait(timeout=1)  # ignored, as cold
        for proc in (cold, forked):
            proc.kill()
            proc.wait(timeout=10)
        return
    proc = ready_child(server, "pass")
    proc.send_signal(sig)
    assert proc.wait(timeout=10) == -sig
    if sig == signal.SIGINT:  # the KeyboardInterrupt traceback, then death by SIGINT (as cold since 3.8)
        assert proc.stderr is not None and proc.stderr.read().rstrip().endswith("KeyboardInterrupt")


def test_signal_right_after_spawn_is_not_lost(server: ServerHandle) -> None:
    """Signals sent before the child finished its set-up stay pending, then act with the default disposition."""
    for _ in range(5):
        proc = forkserver.spawn([PY, "-c", "import time; time.sleep(60)"], socket_path=server.socket_path)
        proc.terminate()
        assert proc.wait(timeout=10) == -signal.SIGTERM


def test_own_sigterm_handler_exits_zero(server: ServerHandle) -> None:
    proc = ready_child(server, "import signal, sys\nsignal.signal(signal.SIGTERM, lambda *_: sys.exit(0))")
    proc.terminate()
    assert proc.wait(timeout=10) == 0


# --------------------------------------------------------------------------- processes, nesting, routing


def _fd_targets(pid: int | str) -> dict[int, str]:
    out = {}
    for name in os.listdir(f"/proc/{pid}/fd"):
        try:
            out[int(name)] = os.readlink(f"/proc/{pid}/fd/{name}")
        except FileNotFoundError:  # the listing's own directory fd
            continue
    return out


def test_child_is_a_separate_process_with_its_own_descriptors(server: ServerHandle) -> None:
    """Own pid; nothing of the server's (listener, connections) inherited; a socket it opens is its own."""
    body = textwrap.dedent("""\
        import os, socket
        fds = sorted(int(n) for n in os.listdir('/proc/self/fd') if os.path.exists(f'/proc/self/fd/{n}'))
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(('127.0.0.1', 0))
        print(os.getpid(), os.getppid(), fds, os.readlink(f'/proc/self/fd/{s.fileno()}'), sep='|')""")
    proc = forkserver.spawn(
        [PY, "-c", body + "\nimport sys; sys.stdin.read()"],
        socket_path=server.socket_path,
        stdin=PIPE,
        stdout=PIPE,
        text=True,
    )
    assert proc.stdout is not None and proc.stdin is not None
    pid, ppid, fds, sock = proc.stdout.readline().strip().split("|")
    assert int(pid) == proc.pid and proc.pid not in (os.getpid(), server.pid)
    assert int(ppid) == server.pid  # the server forked it: a real OS process of its own
    assert fds == "[0, 1, 2]"  # exactly what Popen(close_fds=True) leaves: no server descriptor leaked
    assert sock.startswith("socket:[") and sock in _fd_targets(proc.pid).values()
    assert sock not in _fd_targets(server.pid).values() and sock not in _fd_targets("self").values()
    proc.stdin.close()
    assert proc.wait(timeout=10) == 0


def test_numpy_random_state_differs_between_children(server: ServerHandle) -> None:
    """The legacy global RandomState is reseeded per child, as every cold process seeds its own."""
    draws = {forked(server, ["-c", "import numpy; print(numpy.random.random())"]).stdout for _ in range(3)}
    assert len(draws) == 3


def test_nesting_grandchild_goes_through_the_server(routed: ServerHandle) -> None:
    """A forked child's own forkserver.popen reaches the same server (env var inherited): the nodes of duav hil."""
    code = textwrap.dedent("""\
        import os, sys
        from testbed import forkserver
        p = forkserver.popen([sys.executable, '-c', 'import os; print(os.getppid())'], stdout=-1)  # PIPE
        out, _ = p.communicate(timeout=30)
        print(type(p).__name__, out.decode().strip(), p.returncode)""")
    res = forkserver.run([PY, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["ForkedProcess", str(routed.pid), "0"]


def test_routing_rule(
    routed: ServerHandle, monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Only [sys.executable, -m|-c, ...] with $DUAV_FORKSERVER set goes to the server; the rest is plain Popen."""

    def kind(argv: list[str], **kwargs: Any) -> tuple[type, int]:
        with forkserver.popen(argv, stdout=subprocess.DEVNULL, **kwargs) as proc:
            return type(proc), proc.wait(timeout=30)

    assert kind([PY, "-c", "pass"]) == (ForkedProcess, 0)
    assert kind([PY, "-m", "json.tool", "--help"]) == (ForkedProcess, 0)
    assert kind(["/bin/sh", "-c", "exit 4"]) == (subprocess.Popen, 4)
    assert kind(["true"]) == (subprocess.Popen, 0)
    assert kind([PY, "-u", "-c", "pass"]) == (subprocess.Popen, 0)  # interpreter options: not ours to emulate
    other = tmp_path / "python-link"  # the same binary under another name: another interpreter as far as we know
    other.symlink_to(PY)
    assert kind([str(other), "-c", "pass"]) == (subprocess.Popen, 0)
    # a start-up variable that differs: the server refuses, the client silently starts cold
    assert kind(
        [PY, "-c", "import sys; assert sys.flags.hash_randomization == 0"], env={**os.environ, "PYTHONHASHSEED": "0"}
    ) == (subprocess.Popen, 0)
    monkeypatch.delenv(ENV_VAR)
    assert kind([PY, "-c", "pass"]) == (subprocess.Popen, 0)
    monkeypatch.setenv(ENV_VAR, str(tmp_path / "no-such.sock"))  # configured but gone: cold, with one warning
    capsys.readouterr()
    assert kind([PY, "-c", "pass"]) == (subprocess.Popen, 0)
    assert kind([PY, "-c", "pass"]) == (subprocess.Popen, 0)
    assert capsys.readouterr().err.count("starting Python processes cold") == 1


def test_route_table() -> None:
    """``PREFIX=PATH`` entries pick a server by the argv after the interpreter; the bare PATH is the default."""
    value = "-m firmware_py=/run/fw.sock; -m duav controller=/run/fw.sock;/run/all.sock"
    assert forkserver.parse_routes(value) == (
        "/run/all.sock",
        [(["-m", "duav", "controller"], "/run/fw.sock"), (["-m", "firmware_py"], "/run/fw.sock")],
    )
    env = {ENV_VAR: value}
    with pytest.MonkeyPatch.context() as mp:
        for k, v in env.items():
            mp.setenv(k, v)
        assert forkserver.route([PY, "-m", "firmware_py", "--rate-hz", "50"]) == "/run/fw.sock"
        assert forkserver.route([PY, "-m", "duav", "controller", "--help"]) == "/run/fw.sock"
        assert forkserver.route([PY, "-m", "duav", "plant"]) == "/run/all.sock"
        assert forkserver.route([PY, "-m", "firmware_py.wire"]) == "/run/all.sock"  # whole tokens only
        assert forkserver.route([PY, "-c", "pass"]) == "/run/all.sock"
        assert forkserver.route(["candump", "vcan0"]) is None
        mp.setenv(ENV_VAR, "-m firmware_py=/run/fw.sock")  # no default: only the controller is forked
        assert forkserver.route([PY, "-c", "pass"]) is None
    assert forkserver.route_value("/b", {"-m firmware_py": "/a"}) == "-m firmware_py=/a;/b"


def test_a_server_that_preloads_no_harness_shows_none(tmp_path: Path) -> None:
    """The server's own ``hil`` package is hidden from children of a server that does not preload it."""
    with light_server(tmp_path) as handle:
        got, want = forked(handle, ["-c", HARNESS_PROBE]), cold(["-c", HARNESS_PROBE])
    assert got.stdout == want.stdout == b"[]\n"


def test_firmware_server_keeps_the_controller_alone(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Routed to a firmware-only server, the controller process has no harness and no scipy (the import contract)."""
    with (
        forkserver.start_server(
            tmp_path / "fw.sock",
            preload=forkserver.FIRMWARE_PRELOAD,
            project_packages=forkserver.FIRMWARE_PACKAGES,
            cwd=ROOT,
        ) as fw,
        light_server(tmp_path) as default,
    ):
        monkeypatch.setenv(ENV_VAR, forkserver.route_value(default, {"-c": fw}))
        code = f"import firmware_py.node; {HARNESS_PROBE}; print(len(sys.modules))"
        res = forkserver.run([PY, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
        probe = forkserver.run([PY, "-c", "import os; print(os.getppid())"], capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    assert res.stdout.splitlines()[0] == "[]"
    assert probe.stdout.strip() == str(fw.pid)  # it really was the firmware server that forked it


def test_requester_dying_leaves_child_running_and_server_serving(routed: ServerHandle, tmp_path: Path) -> None:
    """SIGKILL the requester: its child finishes its work (like an orphan), the server keeps serving."""
    marker = tmp_path / "done"
    code = textwrap.dedent("""\
        import os, signal, sys
        from testbed import forkserver
        work = 'import pathlib, sys, time; time.sleep(0.5); pathlib.Path(sys.argv[1]).write_text("ok")'
        p = forkserver.popen([sys.executable, '-c', work, sys.argv[1]])
        print(p.pid, flush=True)
        os.kill(os.getpid(), signal.SIGKILL)""")
    requester = forkserver.popen([PY, "-c", code, str(marker)], stdout=PIPE, text=True, cwd=ROOT)
    assert isinstance(requester, ForkedProcess) and requester.stdout is not None
    orphan = int(requester.stdout.readline())
    assert requester.wait(timeout=10) == -signal.SIGKILL
    os.kill(orphan, 0)  # still running after its requester died
    deadline = time.monotonic() + 10
    while not marker.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert marker.read_text() == "ok"
    assert forked(routed, ["-c", "print('still serving')"]).stdout == b"still serving\n"


def test_stop_drains_waiting_requesters(tmp_path: Path) -> None:
    """SIGTERM: the server stops listening, still reports a child that ends within the drain time, exits 0."""
    handle = light_server(tmp_path, drain_timeout_s=10.0)
    proc = forkserver.spawn([PY, "-c", "import time; time.sleep(0.3)"], socket_path=handle.socket_path)
    assert handle.stop(timeout=20) == 0
    assert proc.wait(timeout=10) == 0
    assert not handle.socket_path.exists()


def test_stop_leaves_running_children_alone(tmp_path: Path) -> None:
    """After the drain time the server exits without signalling children; their status is then lost."""
    handle = light_server(tmp_path, drain_timeout_s=0.3)
    proc = forkserver.spawn([PY, "-c", "import time; time.sleep(60)"], socket_path=handle.socket_path)
    t0 = time.monotonic()
    assert handle.stop(timeout=20) == 0
    assert time.monotonic() - t0 < 10
    os.kill(proc.pid, 0)  # still alive
    assert proc.poll() is None
    proc.kill()  # the pidfd still reaches it
    with pytest.raises(ForkServerError, match="exit status was lost"):
        proc.wait(timeout=10)
    with socket.socket(socket.AF_UNIX) as probe, pytest.raises(OSError):
        probe.connect(str(handle.socket_path))


# --------------------------------------------------------------------------- speed (printed, not asserted)


def _median_start(start: Callable[[], object], n: int) -> float:
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        start()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def test_startup_through_the_server_is_faster(server: ServerHandle, capsys: pytest.CaptureFixture[str]) -> None:
    """Print cold vs forked start-up; a fork should win by a wide margin, but timings are not asserted."""
    lines = []
    for tail, n in (
        (["-c", "pass"], 5),
        (["-c", "import numpy, scipy.linalg, cantools, can"], 2),
        ([*CLI, "controller", "--help"], 2),
    ):
        t_cold = _median_start(lambda tail=tail: cold(tail, cwd=ROOT), n)
        t_fork = _median_start(lambda tail=tail: forked(server, tail, cwd=ROOT), n)
        lines.append(
            f"{' '.join(tail)[:48]:48s} cold {1000 * t_cold:7.1f} ms   fork {1000 * t_fork:6.1f} ms   "
            f"x{t_cold / t_fork:.0f}"
        )
    with capsys.disabled():
        print("\nstart-up (median): preload took", server.info and server.info.get("preload_s"), "s")
        print("\n".join(lines))
