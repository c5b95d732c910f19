"""A fork server: pay the interpreter's import cost once, then start Python processes by ``fork``.

Why: the vcan tests run inside a qemu TCG guest where every new Python process spends 8-30 s importing
numpy, scipy, cantools and python-can before it does anything, and a vcan session starts ~25 of them.
A fork server imports those modules ONCE; every ``python -m MOD ...`` / ``python -c CODE ...`` is then a
``fork()`` of that warm interpreter: a real, separate OS process (its own pid, its own descriptors, its
own CAN socket once it opens one), started in a fraction of a second instead of tens of seconds.

Pieces (standard library only):

* ``python -m testbed.forkserver serve --socket PATH [--preload m1,m2] [--project-packages p1,p2]``: the
  server.  It binds the UNIX socket first (clients may connect at once; they queue in the backlog),
  imports the preload (default ``DEFAULT_PRELOAD`` plus every module of ``PROJECT_PACKAGES`` found on
  disk, at any depth, never a ``__main__``; failures are logged and skipped), freezes the heap for the
  garbage collector, then serves requests in a single-threaded ``poll`` loop, so ``fork`` is safe.
* ``popen()`` / ``run()``: drop-in ``subprocess.Popen`` / ``subprocess.run``.  They fork through a server
  only when ``$DUAV_FORKSERVER`` names one and argv is ``[sys.executable, "-m", MOD, ...]`` or
  ``[sys.executable, "-c", CODE, ...]``; anything else (``candump``, another interpreter, interpreter
  options, no or an unreachable server, a refusal) runs through plain ``subprocess`` with the same
  arguments, so callers behave the same with or without a server.  ``spawn()`` always uses a given
  server.  ``$DUAV_FORKSERVER`` may also be a route table (``parse_routes``), e.g. the controller to a
  server preloading the firmware alone (``FIRMWARE_PRELOAD``), so that its process holds no harness.
* ``start_server()`` / ``serving()`` / ``ServerHandle``: a server for a test session (``stop()`` after).
* ``python -m testbed.forkserver ping|bench``: readiness and a cold-vs-fork timing.

Protocol (one UNIX stream connection per process; frames are a 4-byte big-endian length + JSON):

1. client -> server: ``{"op": "spawn", "argv", "env", "stdio", "pgid", "ignored", "mask", "umask",
   "affinity", "new_session"}``; SCM_RIGHTS carries the cwd as an ``O_DIRECTORY`` fd, then the child's
   stdin/stdout/stderr (those ``stdio`` marks present).  Or ``{"op": "ping"}`` -> ``{"pong": {...}}``
   (answered once the preload is done).
2. server -> client, at once: ``{"pid": N}`` with a pidfd of the child (SCM_RIGHTS); or ``{"refused":
   reason}`` (the client then starts the process cold); or ``{"error", "errno"}`` (fork failed: OSError).
3. server -> client when the child ends: ``{"returncode": rc, "status": raw}``, then the server closes.
   A requester that disconnects first is forgotten (the child keeps running; its status is dropped).

The child closes every server descriptor (it holds fds 0-2 only, as after ``Popen(close_fds=True)``),
takes the requester's stdio, cwd, environment, umask, CPU affinity, signal dispositions (as exec leaves
them, then as the interpreter sets them: SIGPIPE/SIGXFSZ ignored, SIGINT -> KeyboardInterrupt) and
signal mask, joins the requester's process group (or ``setsid`` for ``start_new_session``), rebuilds
``sys.std*`` as the interpreter does, ``sys.argv``/``orig_argv``/``path[0]`` and a fresh ``__main__``,
forgets preloaded modules that a cold start in its cwd would find elsewhere, reseeds numpy's global
RandomState, then runs the request exactly as ``python`` does (``runpy._run_module_as_main``, the function
``python -m`` itself calls, or ``exec`` of the ``-c`` code) and exits with the interpreter's status:
SystemExit codes (None, int, str/other printed), 1 + traceback for an uncaught exception, death by SIGINT
after an uncaught KeyboardInterrupt, 120 when flushing stdout fails - after joining non-daemon threads,
running atexit handlers and finalizing what only ``__main__`` held (an unclosed file is flushed).  Signals
are blocked across the fork, so one sent before the child is set up acts with the right disposition.

Limits (what a fork cannot re-do, so it is shared with the server): the preloaded modules themselves (code
changed on disk after the server started is not seen; start the server per session); the str hash seed;
resource limits, nice value, uid/gid; the process tree (the child's parent is the server, not the
requester; ``os.getppid()`` differs); the server's start-up environment: a request whose environment
differs in a variable read at start-up (every ``PYTHON*`` but ``PYTHONBREAKPOINT``, plus ``STARTUP_ENV``) or
that names another interpreter is refused and started cold.  ``popen`` takes the Popen arguments the
project uses (stdin, stdout, stderr, cwd, env, text, encoding, errors, start_new_session); for others
call ``subprocess`` directly.  On SIGTERM the server stops listening, keeps reporting to waiting
requesters for ``--drain-timeout`` s, then exits; it never signals children, which keep running
(re-parented), as orphans of a cold parent would; their requesters then get ForkServerError from wait().
"""

from __future__ import annotations

import argparse
import array
import atexit
import builtins
import contextlib
import gc
import importlib
import importlib.machinery
import importlib.util
import io
import json
import locale
import os
import pkgutil
import runpy
import select
import shutil
import signal
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
import traceback
import types
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, NoReturn

#: Environment variable naming the server's socket (or a route table, see ``route``); empty/"0"/"off": none.
ENV_VAR = "DUAV_FORKSERVER"
#: Seconds a client waits for the server to answer a request (the server may still be preloading).
TIMEOUT_ENV = "DUAV_FORKSERVER_TIMEOUT"
DEFAULT_TIMEOUT_S = 900.0
#: Third-party modules preloaded by default (what the nodes, the tests and ``duav hil`` import).
DEFAULT_PRELOAD = ("numpy", "scipy.linalg", "can", "can.interfaces.socketcan", "cantools", "e2e")
#: Project packages (and top-level modules) whose modules, found on disk at any depth, are preloaded too.
PROJECT_PACKAGES = ("duav", "firmware_py", "hil")
#: A preload for a server of the controller alone: what ``python -m firmware_py`` imports, no harness, no scipy.
FIRMWARE_PRELOAD = ("numpy", "can", "can.interfaces.socketcan", "cantools", "e2e")
FIRMWARE_PACKAGES = ("firmware_py",)
#: Variables (besides every PYTHON*) read once at start-up by the interpreter or a preloaded library: a
#: request whose value differs from the server's cannot be served by a fork and starts cold instead.
STARTUP_ENV = (
    "LANG",
    "LC_ALL",
    "LC_CTYPE",
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "MPLBACKEND",
    "MPLCONFIGDIR",
    "DUAV_DBC",
)  # firmware_py.contract reads it once, at import
#: PYTHON* variables the interpreter reads at run time (so they may differ between server and request).
RUNTIME_PYTHON_ENV = frozenset({"PYTHONBREAKPOINT"})
PROTOCOL_VERSION = 1

_MAX_FRAME = 64 * 1024 * 1024
_MAX_FDS = 8
_LISTEN_BACKLOG = 128
_REQUEST_READ_TIMEOUT_S = 30.0
_REPLY_SEND_TIMEOUT_S = 5.0
_LOOP_TICK_S = 1.0
_UNIX_PATH_MAX = 107
_CATCHABLE = tuple(sorted(int(s) for s in signal.valid_signals() if s not in (signal.SIGKILL, signal.SIGSTOP)))
_THIS_FILE = (lambda: None).__code__.co_filename


class ForkServerError(subprocess.SubprocessError):
    """The fork server failed, refused a ``spawn()``, or went away before reporting an exit status."""


class _Fallback(Exception):
    """Internal: this request cannot go through the server; start it with plain ``subprocess``."""

    def __init__(self, reason: str, *, warn: bool) -> None:
        super().__init__(reason)
        self.warn = warn


# --------------------------------------------------------------------------- wire format


def _encode(obj: Mapping[str, Any]) -> bytes:
    """One frame: 4-byte big-endian length + compact JSON (ASCII: lone surrogates of odd bytes survive)."""
    payload = json.dumps(obj, separators=(",", ":")).encode("ascii")
    return struct.pack("!I", len(payload)) + payload


def _send(sock: socket.socket, obj: Mapping[str, Any], fds: Sequence[int] = ()) -> None:
    """Send one frame, with ``fds`` as SCM_RIGHTS on its first bytes (the rest follows with sendall)."""
    data = _encode(obj)
    if fds:
        sent = sock.sendmsg([data], [(socket.SOL_SOCKET, socket.SCM_RIGHTS, array.array("i", fds))])
        data = data[sent:]
    if data:
        sock.sendall(data)


def _close_fds(fds: Sequence[int]) -> None:
    """Close raw descriptors, ignoring ones already closed."""
    for fd in fds:
        with contextlib.suppress(OSError):
            os.close(fd)


class _Channel:
    """Frames from a UNIX stream socket; descriptors that arrive on the way are collected in ``fds``.

    Byte-stream framing with a buffer (rather than one ``recvmsg`` per frame) keeps this correct however
    the kernel splits or merges the writes.
    """

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.buf = bytearray()
        self.fds: list[int] = []
        self.eof = False

    def _fill(self) -> None:
        data, anc, flags, _ = self.sock.recvmsg(65536, socket.CMSG_SPACE(_MAX_FDS * 4), socket.MSG_CMSG_CLOEXEC)
        for level, kind, payload in anc:
            if level == socket.SOL_SOCKET and kind == socket.SCM_RIGHTS:
                fds = array.array("i")
                fds.frombytes(payload[: len(payload) - len(payload) % fds.itemsize])
                self.fds.extend(fds)
        if flags & socket.MSG_CTRUNC:
            raise ForkServerError("file descriptors lost in transit (MSG_CTRUNC)")
        if data:
            self.buf += data
        else:
            self.eof = True

    def _frame(self) -> dict[str, Any] | None:
        if len(self.buf) < 4:
            return None
        (size,) = struct.unpack_from("!I", self.buf)
        if size > _MAX_FRAME:
            raise ForkServerError(f"frame of {size} bytes exceeds the limit")
        if len(self.buf) < 4 + size:
            return None
        payload = bytes(self.buf[4 : 4 + size])
        del self.buf[: 4 + size]
        msg = json.loads(payload)
        if not isinstance(msg, dict):
            raise ForkServerError("malformed frame")
        return msg

    def read(self, deadline: float | None = None) -> dict[str, Any] | None:
        """Next frame, or None at end of stream; TimeoutError once ``deadline`` (monotonic) passes."""
        while (msg := self._frame()) is None:
            if self.eof:
                return None
            if deadline is not None:
                left = max(0.0, deadline - time.monotonic())
                poller = select.poll()
                poller.register(self.sock.fileno(), select.POLLIN)
                if not poller.poll(left * 1000):
                    raise TimeoutError
            self._fill()
        return msg

    def take_fds(self) -> list[int]:
        fds, self.fds = self.fds, []
        return fds


# --------------------------------------------------------------------------- routing (client side)


def parse_routes(value: str) -> tuple[str | None, list[tuple[list[str], str]]]:
    """``$DUAV_FORKSERVER`` -> (default socket, [(argv prefix after the interpreter, socket), ...]).

    The value is one socket path, or ``;``-separated entries ``PREFIX=PATH`` and at most one bare
    ``PATH`` (the default), e.g. ``-m firmware_py=/run/fw.sock;-m duav controller=/run/fw.sock;/run/all.sock``:
    the controller goes to a server that preloads the firmware alone, everything else to the default.
    """
    default, routes = None, []
    for entry in (e.strip() for e in value.split(";")):
        if not entry:
            continue
        prefix, sep, path = entry.rpartition("=")
        if sep and prefix.strip():
            routes.append((prefix.split(), path.strip()))
        else:
            default = entry
    return default, sorted(routes, key=lambda r: -len(r[0]))


def route_value(
    default: str | os.PathLike[str] | ServerHandle | None = None,
    routes: Mapping[str, str | os.PathLike[str] | ServerHandle] | None = None,
) -> str:
    """The ``$DUAV_FORKSERVER`` value for a default server and ``{"-m firmware_py": server, ...}`` routes."""

    def path(x: str | os.PathLike[str] | ServerHandle) -> str:
        return str(x.socket_path) if isinstance(x, ServerHandle) else os.fspath(x)

    entries = [f"{prefix}={path(target)}" for prefix, target in (routes or {}).items()]
    return ";".join([*entries, path(default)] if default is not None else entries)


def server_socket() -> str | None:
    """The default socket named by ``$DUAV_FORKSERVER`` in this process, or None (unset, empty, "0", "off")."""
    value = os.environ.get(ENV_VAR, "").strip()
    return None if value.lower() in ("", "0", "off", "no", "false") else parse_routes(value)[0]


def _python_argv(argv: Any) -> list[str] | None:
    """``argv`` as a str list if it is ``[sys.executable, "-m"|"-c", X, ...]``, else None (not forkable)."""
    if isinstance(argv, (str, bytes)) or not isinstance(argv, Sequence) or len(argv) < 3:
        return None
    if not all(isinstance(a, (str, os.PathLike)) for a in argv):
        return None
    args = [os.fspath(a) for a in argv]
    if not all(isinstance(a, str) for a in args):
        return None
    if args[0] != sys.executable or args[1] not in ("-m", "-c"):
        return None
    return args


def route(argv: Any) -> str | None:
    """The socket ``popen``/``run`` would use for ``argv``, or None when they use plain subprocess.

    Longest matching route prefix first (``-m firmware_py`` matches ``[exe, "-m", "firmware_py", ...]``),
    else the default socket.
    """
    value = os.environ.get(ENV_VAR, "").strip()
    args = _python_argv(argv)
    if args is None or value.lower() in ("", "0", "off", "no", "false"):
        return None
    default, routes = parse_routes(value)
    tail = args[1:]
    return next((path for prefix, path in routes if tail[: len(prefix)] == prefix), default)


_warned: set[str] = set()


def _warn_once(reason: str) -> None:
    """One line on stderr per distinct reason and process: the server was expected but not usable."""
    if reason not in _warned:
        _warned.add(reason)
        print(f"testbed.forkserver: {reason}; starting Python processes cold (plain subprocess)", file=sys.stderr)


# --------------------------------------------------------------------------- the proxy (client side)


def _fd_open(fd: int) -> bool:
    try:
        os.fstat(fd)
    except OSError:
        return False
    return True


def _current_umask() -> int | None:
    """This process's umask from /proc (reading it with os.umask would race with other threads)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    return None


def _text_encoding() -> str:
    """The encoding subprocess.Popen uses for text=True without encoding= (utf-8 in UTF-8 mode)."""
    return "utf-8" if sys.flags.utf8_mode else locale.getencoding()


@dataclass
class _Stdio:
    """The child's three descriptors (None: closed in the child) and the ends kept here for PIPE."""

    child: list[int | None] = field(default_factory=lambda: [None, None, None])
    parent: list[int | None] = field(default_factory=lambda: [None, None, None])
    to_close: list[int] = field(default_factory=list)  # ours to close once the server has its copies

    def close_all(self) -> None:
        _close_fds([fd for fd in self.parent if fd is not None] + self.to_close)


def _resolve_stdio(specs: Sequence[Any]) -> _Stdio:
    """Popen's stdin/stdout/stderr rules: None inherits, PIPE, DEVNULL, STDOUT (stderr), an fd, a file."""
    out = _Stdio()
    devnull: int | None = None
    try:
        for n, spec in enumerate(specs):
            if spec is None:
                out.child[n] = n if _fd_open(n) else None
            elif spec == subprocess.PIPE:
                r, w = os.pipe()
                out.child[n], out.parent[n] = (r, w) if n == 0 else (w, r)
                out.to_close.append(out.child[n])  # type: ignore[arg-type]
            elif spec == subprocess.DEVNULL:
                if devnull is None:
                    devnull = os.open(os.devnull, os.O_RDWR | os.O_CLOEXEC)
                    out.to_close.append(devnull)
                out.child[n] = devnull
            elif spec == subprocess.STDOUT:
                if n != 2:
                    raise ValueError("STDOUT is only valid for stderr")
                out.child[n] = out.child[1]
            elif isinstance(spec, int):
                if spec < 0:
                    raise ValueError(f"invalid file descriptor {spec}")
                out.child[n] = spec
            else:
                out.child[n] = spec.fileno()
    except BaseException:
        out.close_all()
        raise
    return out


class ForkedProcess:
    """A process started by the fork server, with the ``subprocess.Popen`` interface callers use.

    ``pid``, ``args``, ``returncode`` (negative signal number on death by a signal), ``stdin``/``stdout``/
    ``stderr`` (file objects for PIPE), ``poll``, ``wait``, ``communicate``, ``send_signal``,
    ``terminate``, ``kill`` and context-manager use behave as Popen's.  The process is not our child (the
    server forked and reaps it), so its status comes over the server connection, and signals go through
    a pidfd the server sent: no pid-reuse race even after the server reaped it.
    """

    def __init__(
        self,
        args: list[str],
        socket_path: str,
        *,
        stdin: Any,
        stdout: Any,
        stderr: Any,
        cwd: Any,
        env: Mapping[str, str] | None,
        text: bool,
        encoding: str | None,
        errors: str | None,
        start_new_session: bool,
    ) -> None:
        self.args = args
        self.pid: int = -1
        self.returncode: int | None = None
        self.stdin: IO[Any] | None = None
        self.stdout: IO[Any] | None = None
        self.stderr: IO[Any] | None = None
        self.text_mode = bool(text or encoding or errors)
        self.encoding = encoding if encoding or not self.text_mode else _text_encoding()
        self.errors = errors
        self._lock = threading.Lock()
        self._pidfd: int | None = None
        self._communication_started = False
        self._input: bytes | None = None
        self._input_offset = 0
        self._chunks: dict[str, list[bytes]] = {}
        self._sock, self._chan = self._start(socket_path, stdin, stdout, stderr, cwd, env, start_new_session)

    # -- start

    def _start(
        self,
        path: str,
        stdin: Any,
        stdout: Any,
        stderr: Any,
        cwd: Any,
        env: Mapping[str, str] | None,
        new_session: bool,
    ) -> tuple[socket.socket, _Channel]:
        """Send the request and take the pid; raises _Fallback (nothing started) or an OSError like Popen."""
        stdio = _resolve_stdio((stdin, stdout, stderr))
        sock: socket.socket | None = None
        try:
            cwd_fd = os.open(os.fspath(cwd) if cwd is not None else ".", os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
            stdio.to_close.append(cwd_fd)
            environ = dict(os.environ) if env is None else {os.fsdecode(k): os.fsdecode(v) for k, v in env.items()}
            request = {
                "op": "spawn",
                "v": PROTOCOL_VERSION,
                "argv": self.args,
                "env": environ,
                "stdio": [fd is not None for fd in stdio.child],
                "new_session": bool(new_session),
                "pgid": os.getpgrp(),
                "umask": _current_umask(),
                "affinity": sorted(os.sched_getaffinity(0)),
                "ignored": [
                    s
                    for s in _CATCHABLE
                    if s not in (signal.SIGPIPE, signal.SIGXFSZ) and signal.getsignal(s) == signal.SIG_IGN
                ],
                "mask": sorted(int(s) for s in signal.pthread_sigmask(signal.SIG_BLOCK, [])),
            }
            fds = [cwd_fd, *(fd for fd in stdio.child if fd is not None)]
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                sock.connect(path)
                _send(sock, request, fds)
            except OSError as exc:
                raise _Fallback(f"fork server {path} unreachable ({exc.strerror or exc})", warn=True) from None
            chan = _Channel(sock)
            deadline = time.monotonic() + float(os.environ.get(TIMEOUT_ENV, DEFAULT_TIMEOUT_S))
            try:
                reply = chan.read(deadline)
            except TimeoutError:
                raise ForkServerError(f"fork server {path} did not answer within the {TIMEOUT_ENV} timeout") from None
            except OSError as exc:
                raise _Fallback(f"fork server {path} dropped the request ({exc})", warn=True) from None
            got = chan.take_fds()
            if reply is None:
                _close_fds(got)
                raise _Fallback(f"fork server {path} closed the connection before answering", warn=True)
            if "refused" in reply:
                _close_fds(got)
                raise _Fallback(str(reply["refused"]), warn=False)
            if "error" in reply:
                _close_fds(got)
                raise OSError(int(reply.get("errno") or 0), f"fork server: {reply['error']}")
            self.pid = int(reply["pid"])
            self._pidfd = got.pop(0) if got else None
            _close_fds(got)
        except BaseException:
            if sock is not None:
                sock.close()
            stdio.close_all()
            raise
        _close_fds(stdio.to_close)
        self._open_pipes(stdio.parent)
        return sock, chan

    def _open_pipes(self, ends: list[int | None]) -> None:
        """File objects for the PIPE ends, exactly as subprocess.Popen makes them (bufsize -1)."""
        r_in, r_out, r_err = ends
        if r_in is not None:
            self.stdin = open(r_in, "wb", -1)  # noqa: SIM115 - owned by the proxy, like Popen
            if self.text_mode:
                self.stdin = io.TextIOWrapper(
                    self.stdin, write_through=True, line_buffering=False, encoding=self.encoding, errors=self.errors
                )
        for name, fd in (("stdout", r_out), ("stderr", r_err)):
            if fd is not None:
                stream: IO[Any] = open(fd, "rb", -1)  # noqa: SIM115 - owned by the proxy
                if self.text_mode:
                    stream = io.TextIOWrapper(stream, encoding=self.encoding, errors=self.errors)  # type: ignore[arg-type]
                setattr(self, name, stream)

    # -- status

    def _set_returncode(self, rc: int) -> None:
        self.returncode = rc
        if self._pidfd is not None:
            _close_fds([self._pidfd])
            self._pidfd = None
        self._sock.close()

    def _pidfd_ended(self, timeout: float | None) -> bool:
        """True once the process has terminated (pidfd readable) within ``timeout`` s (None: block)."""
        if self._pidfd is None:
            return True
        poller = select.poll()
        poller.register(self._pidfd, select.POLLIN)
        return bool(poller.poll(None if timeout is None else max(0.0, timeout) * 1000))

    def _read_status(self, deadline: float | None, timeout: float | None) -> None:
        """Read server frames until the exit status arrives (caller holds ``_lock``)."""
        while self.returncode is None:
            try:
                msg = self._chan.read(deadline)
            except TimeoutError:
                raise subprocess.TimeoutExpired(self.args, timeout) from None
            if msg is None:  # the server went away: wait for the end, then say the status is lost
                if not self._pidfd_ended(None if deadline is None else deadline - time.monotonic()):
                    raise subprocess.TimeoutExpired(self.args, timeout)
                raise ForkServerError(f"pid {self.pid} ended but its exit status was lost: the fork server went away")
            if "returncode" in msg:
                self._set_returncode(int(msg["returncode"]))

    def wait(self, timeout: float | None = None) -> int:
        """Wait for the process to end; returns ``returncode``; raises TimeoutExpired like Popen."""
        if self.returncode is not None:
            return self.returncode
        deadline = None if timeout is None else time.monotonic() + timeout
        if not self._lock.acquire(timeout=-1 if timeout is None else max(0.0, timeout)):
            raise subprocess.TimeoutExpired(self.args, timeout)
        try:
            self._read_status(deadline, timeout)
        finally:
            self._lock.release()
        assert self.returncode is not None
        return self.returncode

    def poll(self) -> int | None:
        """``returncode`` if the process has ended, else None; never blocks (not even on another waiter)."""
        if self.returncode is None and self._lock.acquire(blocking=False):
            try:
                self._read_status(time.monotonic(), 0)
            except subprocess.TimeoutExpired:
                pass
            finally:
                self._lock.release()
        return self.returncode

    # -- signals

    def send_signal(self, sig: int) -> None:
        """Deliver ``sig`` to the process itself (pidfd, else os.kill); nothing once it is known to be dead."""
        with contextlib.suppress(ForkServerError):
            self.poll()
        if self.returncode is not None:
            return
        with contextlib.suppress(ProcessLookupError):
            if self._pidfd is not None:
                signal.pidfd_send_signal(self._pidfd, sig)
            else:
                os.kill(self.pid, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)

    # -- communicate (Popen's POSIX algorithm: one selector over the pipes, partial output kept on timeout)

    def communicate(self, input: Any = None, timeout: float | None = None) -> tuple[Any, Any]:
        """Send ``input``, read stdout/stderr to EOF, wait; TimeoutExpired keeps the partial output."""
        if self._communication_started and input:
            raise ValueError("Cannot send input after starting communication")
        deadline = None if timeout is None else time.monotonic() + timeout
        if not self._communication_started:
            self._communication_started = True
            self._chunks = {name: [] for name in ("stdout", "stderr") if getattr(self, name) is not None}
            if self.stdin is not None:
                with contextlib.suppress(BrokenPipeError):
                    self.stdin.flush()
                data = input.encode(self.stdin.encoding, self.stdin.errors) if self.text_mode and input else input
                self._input = bytes(data or b"")
                if not self._input:
                    with contextlib.suppress(BrokenPipeError):
                        self.stdin.close()
        streams: dict[int, tuple[str, IO[Any]]] = {}
        poller = select.poll()
        for name in ("stdin", "stdout", "stderr"):
            stream = getattr(self, name)
            if stream is not None and not stream.closed:
                streams[stream.fileno()] = (name, stream)
                poller.register(stream.fileno(), select.POLLOUT if name == "stdin" else select.POLLIN)
        while streams:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                raise subprocess.TimeoutExpired(
                    self.args, timeout, output=self._joined("stdout"), stderr=self._joined("stderr")
                )
            for fd, _ in poller.poll(None if left is None else left * 1000):
                name, stream = streams[fd]
                if name == "stdin":
                    assert self._input is not None
                    chunk = self._input[self._input_offset : self._input_offset + select.PIPE_BUF]
                    try:
                        self._input_offset += os.write(fd, chunk)
                        done = self._input_offset >= len(self._input)
                    except BrokenPipeError:
                        done = True
                    if not done:
                        continue
                else:
                    data = os.read(fd, 32768)
                    if data:
                        self._chunks[name].append(data)
                        continue
                poller.unregister(fd)
                del streams[fd]
                with contextlib.suppress(BrokenPipeError):
                    stream.close()
        self.wait(None if deadline is None else max(0.0, deadline - time.monotonic()))
        return self._result("stdout"), self._result("stderr")

    def _joined(self, name: str) -> bytes | None:
        return b"".join(self._chunks[name]) if name in self._chunks else None

    def _result(self, name: str) -> Any:
        data = self._joined(name)
        if data is None or not self.text_mode:
            return data
        stream = getattr(self, name)
        text = data.decode(stream.encoding, stream.errors)
        return text.replace("\r\n", "\n").replace("\r", "\n")

    # -- lifetime

    def __enter__(self) -> ForkedProcess:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        for s in (self.stdout, self.stderr):
            if s is not None:
                s.close()
        try:
            if self.stdin is not None:
                self.stdin.close()
        finally:
            if exc_type is not KeyboardInterrupt:
                self.wait()

    def __del__(self) -> None:
        if getattr(self, "_pidfd", None) is not None:
            _close_fds([self._pidfd])  # type: ignore[list-item]
            self._pidfd = None

    def __repr__(self) -> str:
        return f"<ForkedProcess: pid {self.pid} returncode: {self.returncode} args: {self.args!r}>"


#: What ``popen`` returns: a ForkedProcess through the server, else a plain Popen.
Process = ForkedProcess | subprocess.Popen  # type: ignore[type-arg]


def spawn(
    argv: Sequence[str],
    *,
    socket_path: str | os.PathLike[str],
    stdin: Any = None,
    stdout: Any = None,
    stderr: Any = None,
    cwd: Any = None,
    env: Mapping[str, str] | None = None,
    text: bool = False,
    encoding: str | None = None,
    errors: str | None = None,
    start_new_session: bool = False,
) -> ForkedProcess:
    """Start ``argv`` through the server at ``socket_path`` - always (ForkServerError if it cannot)."""
    args = _python_argv(argv)
    if args is None:
        raise ValueError(f"not [sys.executable, '-m'|'-c', X, ...]: {argv!r}")
    try:
        return ForkedProcess(
            args,
            os.fspath(socket_path),
            stdin=stdin,
            stdout=stdout,
            stderr=stderr,
            cwd=cwd,
            env=env,
            text=text,
            encoding=encoding,
            errors=errors,
            start_new_session=start_new_session,
        )
    except _Fallback as why:
        raise ForkServerError(str(why)) from None


def popen(
    argv: Sequence[str],
    *,
    stdin: Any = None,
    stdout: Any = None,
    stderr: Any = None,
    cwd: Any = None,
    env: Mapping[str, str] | None = None,
    text: bool = False,
    encoding: str | None = None,
    errors: str | None = None,
    start_new_session: bool = False,
) -> Process:
    """``subprocess.Popen(argv, ...)``, through the fork server when ``route(argv)`` says so.

    Falls back to plain Popen (same arguments) whenever the server cannot serve the request: none
    configured, unreachable, or a refusal (different start-up environment or interpreter).
    """
    kwargs: dict[str, Any] = {
        "stdin": stdin,
        "stdout": stdout,
        "stderr": stderr,
        "cwd": cwd,
        "env": env,
        "text": text,
        "encoding": encoding,
        "errors": errors,
        "start_new_session": start_new_session,
    }
    path = route(argv)
    args = _python_argv(argv)
    if path is not None and args is not None:
        try:
            return ForkedProcess(args, path, **kwargs)
        except _Fallback as why:
            if why.warn:
                _warn_once(str(why))
    return subprocess.Popen(argv, **kwargs)


def run(
    argv: Sequence[str],
    *,
    capture_output: bool = False,
    text: bool = False,
    timeout: float | None = None,
    check: bool = False,
    input: Any = None,
    stdin: Any = None,
    stdout: Any = None,
    stderr: Any = None,
    cwd: Any = None,
    env: Mapping[str, str] | None = None,
    encoding: str | None = None,
    errors: str | None = None,
    start_new_session: bool = False,
) -> subprocess.CompletedProcess[Any]:
    """``subprocess.run`` on top of ``popen``: same arguments, same exceptions, same CompletedProcess."""
    if input is not None:
        if stdin is not None:
            raise ValueError("stdin and input arguments may not both be used.")
        stdin = subprocess.PIPE
    if capture_output:
        if stdout is not None or stderr is not None:
            raise ValueError("stdout and stderr arguments may not be used with capture_output.")
        stdout = stderr = subprocess.PIPE
    with popen(
        argv,
        stdin=stdin,
        stdout=stdout,
        stderr=stderr,
        cwd=cwd,
        env=env,
        text=text,
        encoding=encoding,
        errors=errors,
        start_new_session=start_new_session,
    ) as process:
        try:
            out, err = process.communicate(input, timeout=timeout)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
            raise
        except BaseException:
            process.kill()
            raise
        retcode = process.poll()
        assert retcode is not None
        if check and retcode:
            raise subprocess.CalledProcessError(retcode, process.args, output=out, stderr=err)
    return subprocess.CompletedProcess(process.args, retcode, out, err)


# --------------------------------------------------------------------------- the child (runs after fork)


def _reset_signals(ignored: set[int]) -> None:
    """Dispositions a fresh ``python`` started by the requester would have (signals are still blocked).

    exec keeps SIG_IGN and resets handlers to SIG_DFL; then the interpreter ignores SIGPIPE and SIGXFSZ
    and installs its KeyboardInterrupt handler for SIGINT unless SIGINT is ignored.
    """
    for sig in _CATCHABLE:
        with contextlib.suppress(OSError, ValueError):
            signal.signal(sig, signal.SIG_IGN if sig in ignored else signal.SIG_DFL)
    signal.signal(signal.SIGPIPE, signal.SIG_IGN)
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    if signal.SIGINT not in ignored:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def _make_stdio(fd: int, write: bool, name: str, encoding: str, errors: str, unbuffered: bool) -> IO[str] | None:
    """One of sys.stdin/stdout/stderr as the interpreter builds it (Python/pylifecycle.c create_stdio)."""
    if not _fd_open(fd):
        return None
    buffering = 0 if unbuffered and write else -1  # stdin stays buffered: TextIOWrapper needs read1()
    buf: Any = open(fd, "wb" if write else "rb", buffering, closefd=False)  # noqa: SIM115 - sys.std*
    raw = buf if buffering == 0 else buf.raw
    raw.name = name
    line_buffering = not unbuffered and (raw.isatty() or fd == 2)  # stderr: line-buffered since 3.9
    stream = io.TextIOWrapper(buf, encoding, errors, "\n", line_buffering, unbuffered)
    stream.mode = "w" if write else "r"  # type: ignore[misc]
    return stream


def _spec_location(spec: Any) -> tuple[str, ...] | None:
    """Where a spec's code lives: package directories, a file, or "built-in"/"frozen"; None if unknown."""
    if spec is None:
        return None
    if spec.submodule_search_locations:
        return tuple(sorted(os.path.realpath(p) for p in spec.submodule_search_locations))
    if spec.origin is None:
        return None
    return (os.path.realpath(spec.origin),) if spec.has_location else (spec.origin,)


def _cold_spec(name: str) -> Any:
    """The spec a cold interpreter with this sys.path would find for top-level ``name`` (sys.modules ignored)."""
    for finder in sys.meta_path:
        find = getattr(finder, "find_spec", None)
        if find is None:
            continue
        try:
            spec = find(name, None)
        except Exception:
            continue
        if spec is not None:
            return spec
    return None


def _purge_shadowed(server_dir: str, child_dir: str) -> None:
    """Forget preloaded modules that a cold start in ``child_dir`` would import from somewhere else.

    Only sys.path[0] differs between the server and the child (the rest is pinned by the start-up
    environment check), so the candidates are the top-level modules the server found in its own
    sys.path[0] and the names present in the child's; each is looked up again through sys.meta_path,
    and dropped from sys.modules (with its submodules) when the answer differs, so it imports afresh.
    """
    server_dir, child_dir = os.path.realpath(server_dir), os.path.realpath(child_dir)
    if server_dir == child_dir:
        return
    try:
        entries = {e.split(".", 1)[0] for e in os.listdir(child_dir)}
    except OSError:
        entries = set()
    purge = set()
    for name, module in list(sys.modules.items()):
        if "." in name or module is None or name == "__main__":
            continue
        here = _spec_location(getattr(module, "__spec__", None))
        from_server_dir = here is not None and any(os.path.dirname(p) == server_dir for p in here)
        if (from_server_dir or name in entries) and _spec_location(_cold_spec(name)) != here:
            purge.add(name)
    for name in list(sys.modules):
        if name.split(".", 1)[0] in purge:
            del sys.modules[name]


def _fresh_main() -> types.ModuleType:
    """A new ``__main__`` with exactly the globals a fresh interpreter gives it."""
    main = types.ModuleType("__main__")
    main.__dict__.update(
        {"__loader__": importlib.machinery.BuiltinImporter, "__annotations__": {}, "__builtins__": builtins}
    )
    sys.modules["__main__"] = main
    return main


def _forget_target(module: str) -> None:
    """Drop a preloaded copy of the ``-m`` target so it runs (and later imports) as on a cold start."""
    for name in (module, f"{module}.__main__"):
        mod = sys.modules.get(name)
        if mod is not None and not hasattr(mod, "__path__"):
            del sys.modules[name]


def _system_exit_status(exc: SystemExit) -> int:
    """Exit status of an uncaught SystemExit, printing a non-integer code like the interpreter does."""
    code = exc.code
    if code is None:
        return 0
    if isinstance(code, int):
        return 255 if not -(2**63) <= code < 2**63 else code & 0xFF
    if sys.stderr is not None:
        with contextlib.suppress(Exception):
            sys.stderr.write(f"{code}\n")
    return 1


def _print_uncaught(exc: BaseException) -> None:
    """Print an uncaught exception through sys.excepthook, without this module's frames."""
    tb = exc.__traceback__
    while tb is not None and tb.tb_frame.f_code.co_filename == _THIS_FILE:
        tb = tb.tb_next
    exc.__traceback__ = tb
    try:
        sys.excepthook(type(exc), exc, tb)
    except BaseException:  # the interpreter prints the hook's failure, then the original
        traceback.print_exc()
        traceback.print_exception(type(exc), exc, tb)


def _finalize(status: int) -> int:
    """The interpreter's shutdown, in its order: join threads, atexit, drop __main__, flush stdio.

    ``__main__`` leaves sys.modules and the collector finalizes what only it held, as the interpreter's
    shutdown collection does: ``__del__`` methods run (PEP 442) while their globals are still intact,
    and an unclosed buffered file is flushed.
    """
    shutdown = getattr(threading, "_shutdown", None)
    if shutdown is not None:
        try:
            shutdown()
        except BaseException:
            print("Exception ignored on threading shutdown:", file=sys.stderr)
            traceback.print_exc()
    atexit._run_exitfuncs()
    with contextlib.suppress(BaseException):
        sys.modules.pop("__main__", None)
        gc.collect()
    for stream in (sys.stdout, sys.stderr):
        if stream is None or getattr(stream, "closed", False):
            continue
        try:
            stream.flush()
        except Exception as exc:
            status = 120
            with contextlib.suppress(Exception):
                sys.__stderr__.write(f"Exception ignored in: {stream!r}\n")  # type: ignore[union-attr]
                sys.__stderr__.write("".join(traceback.format_exception_only(type(exc), exc)))  # type: ignore[union-attr]
                sys.__stderr__.flush()  # type: ignore[union-attr]
    return status


def _run_as_main(kind: str, target: str, args: list[str], mask: list[int]) -> int:
    """Run ``python -m target args`` / ``python -c target args`` in this process; its exit status."""
    interrupted = False
    try:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)  # signals sent since the fork are delivered here
        if kind == "-c":
            sys.argv = ["-c", *args]
            exec(compile(target, "<string>", "exec", dont_inherit=True), _fresh_main().__dict__)
        else:
            _fresh_main()
            sys.argv = ["-m", *args]
            _forget_target(target)
            runpy._run_module_as_main(target, alter_argv=True)  # type: ignore[attr-defined]
        status = 0
    except SystemExit as exc:
        status = _system_exit_status(exc)
    except BaseException as exc:
        interrupted = isinstance(exc, KeyboardInterrupt)
        _print_uncaught(exc)
        status = 1
    status = _finalize(status)
    if interrupted:  # since 3.8 an uncaught KeyboardInterrupt ends the interpreter by SIGINT
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGINT)
        status = 128 + signal.SIGINT
    return status


def _child_main(server: _Server, conn: socket.socket, req: dict[str, Any], fds: list[int]) -> NoReturn:
    """Body of a forked child: become the requested process, run it, ``os._exit`` - never return."""
    status = 255
    try:
        signal.set_wakeup_fd(-1)
        server.close_in_child(conn)
        ignored = set(req.get("ignored", []))
        _reset_signals(ignored)
        if req.get("new_session"):
            os.setsid()
        elif os.getpgrp() != req.get("pgid", os.getpgrp()):
            with contextlib.suppress(OSError):  # EPERM: requester in another session; stay in the server's
                os.setpgid(0, req["pgid"])
        cwd_fd, stdio_fds = fds[0], fds[1:]
        it = iter(stdio_fds)
        for n, present in enumerate(req["stdio"]):
            if present:
                os.dup2(next(it), n)
            else:
                with contextlib.suppress(OSError):
                    os.close(n)
        os.fchdir(cwd_fd)
        _close_fds(fds)
        if req.get("umask") is not None:
            os.umask(req["umask"])
        if req.get("affinity") and set(req["affinity"]) != os.sched_getaffinity(0):
            with contextlib.suppress(OSError):
                os.sched_setaffinity(0, req["affinity"])
        os.environ.clear()
        os.environ.update(req["env"])
        time.tzset()
        unbuffered = bool(os.environ.get("PYTHONUNBUFFERED"))
        names = ("<stdin>", "<stdout>", "<stderr>")
        streams = [
            _make_stdio(n, n > 0, names[n], enc, err, unbuffered) for n, (enc, err) in enumerate(server.stdio_params)
        ]
        sys.stdin, sys.stdout, sys.stderr = streams
        sys.__stdin__, sys.__stdout__, sys.__stderr__ = streams  # type: ignore[misc]
        argv = req["argv"]
        kind, target, args = argv[1], argv[2], argv[3:]
        sys.orig_argv = list(argv)
        if server.path0 is not None:
            sys.path[0] = os.getcwd() if kind == "-m" else ""
            _purge_shadowed(server.path0, os.getcwd())
        for name in server.unrequested:  # a firmware-only server's children must not show the harness package
            sys.modules.pop(name, None)
        if "tempfile" in sys.modules:
            sys.modules["tempfile"].tempdir = None  # computed from this environment's TMPDIR on first use
        if "numpy.random" in sys.modules:  # the global RandomState is seeded once per process from entropy
            with contextlib.suppress(Exception):
                sys.modules["numpy.random"].seed()
        status = _run_as_main(kind, target, args, req.get("mask", []))
    except BaseException:
        with contextlib.suppress(BaseException):
            traceback.print_exc()
            sys.stderr.flush()
    finally:
        os._exit(status)


# --------------------------------------------------------------------------- the server


def _log(msg: str) -> None:
    """One line on the server's stderr (never through ``logging``: children must inherit no handlers)."""
    with contextlib.suppress(Exception):
        print(f"[forkserver {os.getpid()}] {msg}", file=sys.stderr, flush=True)


def _env_value(env: Mapping[str, str], key: str) -> str | None:
    """A variable as the interpreter and libc see it: empty means unset."""
    return env.get(key) or None


def _startup_keys(env: Mapping[str, str]) -> set[str]:
    return {k for k in env if k.startswith("PYTHON") and k not in RUNTIME_PYTHON_ENV} | set(STARTUP_ENV)


def project_modules(packages: Sequence[str]) -> list[str]:
    """Each of ``packages`` and, for packages, every module and subpackage below it found on disk.

    Nothing is imported here; ``__main__`` modules are left out (importing one would run it).
    """
    names: list[str] = []

    def walk(prefix: str, paths: Sequence[str]) -> None:
        for info in sorted(pkgutil.iter_modules(paths), key=lambda m: m.name):
            if info.name == "__main__":
                continue
            names.append(f"{prefix}.{info.name}")
            if info.ispkg:
                walk(f"{prefix}.{info.name}", [os.path.join(info.module_finder.path, info.name)])  # type: ignore[union-attr]

    for pkg in packages:
        try:
            spec = importlib.util.find_spec(pkg)
        except (ImportError, ValueError):
            spec = None
        if spec is None:
            continue
        names.append(pkg)
        if spec.submodule_search_locations:
            walk(pkg, list(spec.submodule_search_locations))
    return names


class _Server:
    """The single-threaded server: a listening socket, a wakeup pipe for signals, one connection per child."""

    def __init__(self, path: str, drain_timeout_s: float, parent_pid: int | None) -> None:
        self.path = path
        self.drain_timeout_s = drain_timeout_s
        self.parent_pid = parent_pid
        self.listener: socket.socket | None = None
        self.inode: tuple[int, int] | None = None
        self.children: dict[int, socket.socket | None] = {}  # pid -> requester connection (None: gone)
        self.stop_requests = 0
        self.wake_r, self.wake_w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
        self.path0: str | None = sys.path[0] if sys.path and not sys.flags.safe_path else None
        self.stdio_params = [
            (getattr(s, "encoding", None) or _text_encoding(), getattr(s, "errors", None) or d)
            for s, d in ((sys.stdin, "strict"), (sys.stdout, "strict"), (sys.stderr, "backslashreplace"))
        ]
        self.startup_env = {k: _env_value(os.environ, k) for k in _startup_keys(os.environ)}
        self.info: dict[str, Any] = {"pid": os.getpid(), "executable": sys.executable, "version": sys.version}
        self.unrequested: list[str] = []  # modules only the server's own start-up imported: hidden from children

    # -- set-up

    def bind(self) -> None:
        """Listen on ``path`` (replacing a stale socket, refusing a live one), owner-only."""
        if len(os.fsencode(self.path)) > _UNIX_PATH_MAX:
            raise ForkServerError(f"socket path longer than {_UNIX_PATH_MAX} bytes: {self.path}")
        if os.path.exists(self.path):
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as probe:
                try:
                    probe.connect(self.path)
                except OSError:
                    os.unlink(self.path)
                else:
                    raise ForkServerError(f"another fork server is listening on {self.path}")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.bind(self.path)
        os.chmod(self.path, 0o600)
        sock.listen(_LISTEN_BACKLOG)
        sock.setblocking(False)
        st = os.stat(self.path)
        self.listener, self.inode = sock, (st.st_dev, st.st_ino)
        _log(f"listening on {self.path}")

    def preload(self, modules: Sequence[str]) -> None:
        """Import ``modules`` (failures logged, not fatal), then freeze the heap for copy-on-write."""
        t0 = time.monotonic()
        loaded, failed = [], {}
        for name in modules:
            try:
                importlib.import_module(name)
            except BaseException as exc:  # a module may even call sys.exit on import
                failed[name] = f"{type(exc).__name__}: {exc}"
                _log(f"preload: cannot import {name}: {failed[name]}")
            else:
                loaded.append(name)
        own = (__spec__.parent or "").split(".")[0] if __spec__ is not None else ""
        if own and not any(n.split(".")[0] == own for n in loaded):  # e.g. "hil", imported only to run us
            self.unrequested = [n for n in sys.modules if n.split(".")[0] == own]
        gc.collect()
        gc.freeze()
        seconds = time.monotonic() - t0
        self.info.update(preloaded=loaded, failed=failed, preload_s=round(seconds, 3), modules=len(sys.modules))
        if threading.active_count() > 1:
            _log(f"warning: preloading started {threading.active_count() - 1} Python thread(s); fork is unsafe")
        _log(
            f"preloaded {len(loaded)} modules ({len(sys.modules)} in sys.modules) in {seconds:.2f} s; "
            f"{len(failed)} failed; ready"
        )

    def install_signals(self) -> None:
        signal.set_wakeup_fd(self.wake_w, warn_on_full_buffer=False)
        signal.signal(signal.SIGCHLD, lambda *_: None)  # a handler (not SIG_IGN) so children stay reapable

        def stop(signum: int, _frame: object) -> None:
            self.stop_requests += 1

        for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
            signal.signal(sig, stop)

    # -- loop

    def _live_requesters(self) -> int:
        return sum(conn is not None for conn in self.children.values())

    def serve(self) -> int:
        """Accept and fork until stopped; on stop, drain children whose requesters still wait."""
        deadline = None
        while True:
            if self.parent_pid is not None and os.getppid() != self.parent_pid and not self.stop_requests:
                _log("parent process gone; stopping")
                self.stop_requests = 1
            if self.stop_requests and self.listener is not None:
                self._close_listener()
                deadline = time.monotonic() + self.drain_timeout_s
            if self.stop_requests and (
                self.stop_requests > 1 or not self._live_requesters() or time.monotonic() >= (deadline or 0)
            ):
                break
            poller = select.poll()
            poller.register(self.wake_r, select.POLLIN)
            if self.listener is not None:
                poller.register(self.listener.fileno(), select.POLLIN)
            waiting = {conn.fileno(): pid for pid, conn in self.children.items() if conn is not None}
            for fd in waiting:
                poller.register(fd, select.POLLIN)
            tick = _LOOP_TICK_S if deadline is None else min(_LOOP_TICK_S, max(0.0, deadline - time.monotonic()))
            for fd, _ in poller.poll(tick * 1000):
                if fd == self.wake_r:
                    with contextlib.suppress(BlockingIOError):
                        while os.read(self.wake_r, 4096):
                            pass
                elif self.listener is not None and fd == self.listener.fileno():
                    self._accept_all()
                elif fd in waiting:
                    self._requester_event(waiting[fd])
            self._reap()
        return self._shutdown()

    def _close_listener(self) -> None:
        assert self.listener is not None
        self.listener.close()
        self.listener = None
        with contextlib.suppress(OSError):
            st = os.stat(self.path)
            if (st.st_dev, st.st_ino) == self.inode:
                os.unlink(self.path)
        _log(
            f"stopping: no longer listening; {len(self.children)} child(ren) running, "
            f"{self._live_requesters()} requester(s) waiting"
        )

    def _shutdown(self) -> int:
        self._reap()
        for conn in self.children.values():
            if conn is not None:
                conn.close()
        if self.children:
            _log(f"exiting; children left running (re-parented, never signalled): {sorted(self.children)}")
        else:
            _log("exiting; no children running")
        return 0

    def _requester_event(self, pid: int) -> None:
        """A waiting requester's connection is readable: EOF means it went away (its child keeps running)."""
        conn = self.children.get(pid)
        if conn is None:
            return
        try:
            data = conn.recv(4096)
        except OSError:
            data = b""
        if not data:
            conn.close()
            self.children[pid] = None
            _log(f"requester of pid {pid} disconnected; the child keeps running, its status will be dropped")

    def _reap(self) -> None:
        while True:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            rc = os.waitstatus_to_exitcode(status)
            conn = self.children.pop(pid, None)
            if conn is not None:
                with contextlib.suppress(OSError):
                    _send(conn, {"returncode": rc, "status": status})
                conn.close()

    def _accept_all(self) -> None:
        assert self.listener is not None
        while True:
            try:
                conn, _ = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                _log(f"accept failed: {exc}")
                return
            keep = False
            try:
                conn.settimeout(_REQUEST_READ_TIMEOUT_S)
                keep = self._handle(conn)
            except Exception as exc:
                _log(f"request failed: {type(exc).__name__}: {exc}")
            finally:
                if not keep:
                    conn.close()

    def _handle(self, conn: socket.socket) -> bool:
        """Serve one connection; True if it stays open (it now waits for a child's exit status)."""
        uid = struct.unpack("3i", conn.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, 12))[1]
        if uid != os.getuid():
            _log(f"refusing a connection from uid {uid}")
            return False
        chan = _Channel(conn)
        fds: list[int] = []
        try:
            req = chan.read()
            fds = chan.take_fds()
            if req is None:
                return False
            if req.get("op") == "ping":
                _send(conn, {"pong": {**self.info, "children": len(self.children)}})
                return False
            if req.get("op") != "spawn":
                _send(conn, {"error": f"unknown request {req.get('op')!r}"})
                return False
            why = self._refusal(req, fds)
            if why is not None:
                _send(conn, {"refused": why})
                return False
            return self._fork(conn, req, fds)
        finally:
            _close_fds(fds + chan.take_fds())  # the child has its copies (or there is no child)

    def _refusal(self, req: dict[str, Any], fds: list[int]) -> str | None:
        """Why a fork of this server would not be what a cold start of the request gives, or None."""
        argv, env = req.get("argv"), req.get("env")
        if req.get("v") != PROTOCOL_VERSION:
            return f"protocol version {req.get('v')} (server speaks {PROTOCOL_VERSION})"
        if not isinstance(argv, list) or len(argv) < 3 or argv[1] not in ("-m", "-c") or not isinstance(env, dict):
            return "malformed request"
        if os.path.realpath(argv[0]) != os.path.realpath(sys.executable):
            return f"{argv[0]} is not the server's interpreter {sys.executable}"
        stdio = req.get("stdio")
        if not isinstance(stdio, list) or len(stdio) != 3 or len(fds) != 1 + sum(map(bool, stdio)):
            return "descriptor count does not match the request"
        for key in sorted(_startup_keys(env) | set(self.startup_env)):
            if _env_value(env, key) != self.startup_env.get(key):
                return f"{key} differs from the fork server's (read at interpreter start-up)"
        return None

    def _fork(self, conn: socket.socket, req: dict[str, Any], fds: list[int]) -> bool:
        """Fork the child (signals blocked across the fork), then report its pid with a pidfd."""
        if threading.active_count() > 1:
            _log("warning: forking with other Python threads alive")
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()  # type: ignore[union-attr]
        old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, _CATCHABLE)
        try:
            pid = os.fork()
        except OSError as exc:
            signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)
            _send(conn, {"error": f"fork failed: {exc.strerror}", "errno": exc.errno})
            return False
        if pid == 0:
            try:
                _child_main(self, conn, req, fds)
            finally:
                os._exit(255)
        signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)
        pidfd: int | None = None
        with contextlib.suppress(OSError, AttributeError):
            pidfd = os.pidfd_open(pid)
        try:
            conn.settimeout(_REPLY_SEND_TIMEOUT_S)
            _send(conn, {"pid": pid}, [pidfd] if pidfd is not None else [])
        except OSError:
            self.children[pid] = None
            return False
        finally:
            if pidfd is not None:
                os.close(pidfd)
        self.children[pid] = conn
        return True

    def close_in_child(self, conn: socket.socket) -> None:
        """In a fresh child: close every descriptor the server owns, so the child holds only its own."""
        for c in (self.listener, conn, *self.children.values()):
            if c is not None:
                c.close()
        _close_fds([self.wake_r, self.wake_w])


def _ensure_std_fds() -> None:
    """Open /dev/null on closed fds 0-2, so received descriptors never land on 0-2 before the dup2."""
    for fd in range(3):
        if not _fd_open(fd):
            os.open(os.devnull, os.O_RDWR)


def serve(
    socket_path: str, preload: Sequence[str], *, drain_timeout_s: float = 5.0, parent_pid: int | None = None
) -> int:
    """Run a server in this process until SIGTERM/SIGINT/SIGHUP (or its parent's death); exit code."""
    _ensure_std_fds()
    server = _Server(os.path.abspath(socket_path), drain_timeout_s, parent_pid)
    server.install_signals()
    server.bind()
    try:
        server.preload(preload)
        return server.serve()
    finally:
        if server.listener is not None:
            server._close_listener()


# --------------------------------------------------------------------------- session helpers


def ping(socket_path: str | os.PathLike[str], timeout: float = 10.0) -> dict[str, Any]:
    """The server's info (pid, preloaded modules, preload time...); answered only once it is ready."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(timeout)
        sock.connect(os.fspath(socket_path))
        _send(sock, {"op": "ping", "v": PROTOCOL_VERSION})
        chan = _Channel(sock)
        try:
            reply = chan.read(time.monotonic() + timeout)
        except TimeoutError:
            raise ForkServerError(f"fork server {os.fspath(socket_path)} not ready within {timeout:g} s") from None
        if reply is None or "pong" not in reply:
            raise ForkServerError(f"unexpected answer to ping: {reply!r}")
        return reply["pong"]


@dataclass
class ServerHandle:
    """A running ``serve`` subprocess started by ``start_server``."""

    process: subprocess.Popen  # type: ignore[type-arg]
    socket_path: Path
    log_path: Path
    info: dict[str, Any] | None = None
    _own_dir: Path | None = None

    @property
    def pid(self) -> int:
        return self.process.pid

    @property
    def env(self) -> dict[str, str]:
        """The variable that routes ``popen``/``run`` (and every child's) requests to this server."""
        return {ENV_VAR: str(self.socket_path)}

    def ping(self, timeout: float = 10.0) -> dict[str, Any]:
        """The server's info once it has preloaded (blocks until then, at most ``timeout`` s)."""
        self.info = ping(self.socket_path, timeout)
        return self.info

    def wait_listening(self, timeout: float = 600.0) -> None:
        """Block until the socket accepts connections (it is bound before the preload starts)."""
        deadline = time.monotonic() + timeout
        while True:
            if self.process.poll() is not None:
                tail = self.log_path.read_text(errors="replace")[-2000:]
                raise ForkServerError(f"fork server exited with {self.process.returncode} during start-up:\n{tail}")
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as probe:
                try:
                    probe.connect(str(self.socket_path))
                    return
                except OSError:
                    pass
            if time.monotonic() > deadline:
                raise ForkServerError(f"fork server socket {self.socket_path} not up within {timeout:g} s")
            time.sleep(0.01)

    def stop(self, timeout: float = 30.0) -> int | None:
        """SIGTERM the server (it drains, then exits; children are left running); SIGKILL after ``timeout``."""
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        if self._own_dir is not None:
            shutil.rmtree(self._own_dir, ignore_errors=True)
        return self.process.returncode

    def __enter__(self) -> ServerHandle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def start_server(
    socket_path: str | os.PathLike[str] | None = None,
    *,
    preload: Sequence[str] | None = None,
    project_packages: Sequence[str] | None = None,
    wait_listening: bool = True,
    wait_ready: bool = True,
    timeout: float = 600.0,
    log_path: str | os.PathLike[str] | None = None,
    cwd: str | os.PathLike[str] | None = None,
    env: Mapping[str, str] | None = None,
    drain_timeout_s: float = 5.0,
) -> ServerHandle:
    """Start ``python -m testbed.forkserver serve`` and return once its socket accepts connections.

    ``preload``/``project_packages`` default to DEFAULT_PRELOAD / PROJECT_PACKAGES (whose modules on
    disk are all preloaded).  With ``wait_ready`` it also waits
    until preloading is done (a ping answers); without, requests made meanwhile simply queue, so the
    preload overlaps with whatever the session does next.  The server exits with its parent (checked
    once a second) and logs to ``log_path`` (default: next to the socket).  Environment and cwd are the
    caller's unless given: children served by a fork share the server's start-up environment.
    ``wait_listening=False`` returns at once (call ``handle.wait_listening()`` later), so that several
    servers start side by side; until a socket exists, requests start cold.
    """
    own_dir = None
    if socket_path is None:
        own_dir = Path(tempfile.mkdtemp(prefix="duav-fs-"))
        socket_path = own_dir / "sock"
    path = Path(socket_path).absolute()
    if len(os.fsencode(str(path))) > _UNIX_PATH_MAX:
        raise ValueError(f"socket path longer than {_UNIX_PATH_MAX} bytes (AF_UNIX limit): {path}")
    log = Path(log_path) if log_path is not None else path.with_name(path.name + ".log")
    argv = [
        sys.executable,
        "-m",
        "testbed.forkserver",
        "serve",
        "--socket",
        str(path),
        "--exit-with-parent",
        "--drain-timeout",
        str(drain_timeout_s),
    ]
    if preload is not None:
        argv += ["--preload", ",".join(preload)]
    if project_packages is not None:
        argv += ["--project-packages", ",".join(project_packages)]
    server_env = {k: v for k, v in (os.environ if env is None else env).items() if k != ENV_VAR}
    with log.open("ab") as log_fh:
        proc = subprocess.Popen(
            argv, stdin=subprocess.DEVNULL, stdout=log_fh, stderr=subprocess.STDOUT, cwd=cwd, env=server_env
        )
    handle = ServerHandle(proc, path, log, _own_dir=own_dir)
    if not wait_listening:
        return handle
    deadline = time.monotonic() + timeout
    try:
        handle.wait_listening(timeout)
        if wait_ready:
            handle.ping(max(1.0, deadline - time.monotonic()))
    except BaseException:
        handle.stop(timeout=5.0)
        raise
    return handle


@contextlib.contextmanager
def serving(socket_path: str | os.PathLike[str] | None = None, **kwargs: Any) -> Iterator[ServerHandle]:
    """Start a server, route this process's (and its children's) Python starts to it, stop it after."""
    handle = start_server(socket_path, **kwargs)
    old = os.environ.get(ENV_VAR)
    os.environ[ENV_VAR] = str(handle.socket_path)
    try:
        yield handle
    finally:
        if old is None:
            os.environ.pop(ENV_VAR, None)
        else:
            os.environ[ENV_VAR] = old
        handle.stop()


# --------------------------------------------------------------------------- bench + CLI


def _bench_cases() -> list[tuple[str, ...]]:
    """``python -c pass``, the heavy imports, and the CLI's ``controller --help`` (old or new layout)."""
    try:
        old_cli = importlib.util.find_spec("firmware_py.cli") is not None
    except ImportError:
        old_cli = False
    cli = ("-m", "firmware_py.cli") if old_cli else ("-m", "duav")
    return [("-c", "pass"), ("-c", "import numpy, scipy.linalg, cantools, can"), (*cli, "controller", "--help")]


def _timed(start: Any, argv: list[str]) -> float:
    t0 = time.perf_counter()
    res = start(argv)
    dt = time.perf_counter() - t0
    if res.returncode != 0:
        raise ForkServerError(f"{argv[1:]} exited with {res.returncode}: {res.stderr[-500:]!r}")
    return dt


def bench(cases: Sequence[Sequence[str]], repeat: int, socket_path: str | None) -> list[dict[str, Any]]:
    """Wall time of each case started cold and through the server (``repeat`` runs each), printed."""
    handle = None
    t0 = time.perf_counter()
    if socket_path is None:
        handle = start_server()
        socket_path = str(handle.socket_path)
    ready_s = time.perf_counter() - t0
    info = ping(socket_path, timeout=600)
    print(
        f"server ready in {ready_s:.2f} s (preload {info.get('preload_s')} s, {info.get('modules')} modules)",
        flush=True,
    )
    rows = []
    try:
        for case in cases:
            argv = [sys.executable, *case]
            cold = [_timed(lambda a: subprocess.run(a, capture_output=True, text=True), argv) for _ in range(repeat)]
            warm = [_timed(lambda a: _run_spawned(a, socket_path), argv) for _ in range(repeat)]
            row = {
                "case": " ".join(case),
                "cold_s": cold,
                "fork_s": warm,
                "speedup": statistics.median(cold) / statistics.median(warm),
            }
            rows.append(row)
            print(
                f"{row['case'][:60]:60s} cold median {statistics.median(cold):8.3f} s (min {min(cold):.3f})   "
                f"fork median {statistics.median(warm):8.3f} s (min {min(warm):.3f})   x{row['speedup']:.0f}",
                flush=True,
            )
    finally:
        if handle is not None:
            handle.stop()
    return rows


def _run_spawned(argv: list[str], socket_path: str) -> subprocess.CompletedProcess[str]:
    with spawn(argv, socket_path=socket_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) as p:
        out, err = p.communicate()
    return subprocess.CompletedProcess(argv, p.returncode, out, err)


def _split(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: ``serve``, ``ping``, ``bench``."""
    parser = argparse.ArgumentParser(prog="python -m testbed.forkserver", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("serve", help="run a fork server on a UNIX socket")
    p.add_argument("--socket", required=True, help="socket path (<= 107 bytes; put it in a private directory)")
    p.add_argument(
        "--preload",
        type=_split,
        default=list(DEFAULT_PRELOAD),
        help=f"comma-separated modules to import once (default: {','.join(DEFAULT_PRELOAD)})",
    )
    p.add_argument(
        "--project-packages",
        type=_split,
        default=list(PROJECT_PACKAGES),
        help=f"packages whose modules on disk are preloaded too (default: {','.join(PROJECT_PACKAGES)}; '' for none)",
    )
    p.add_argument(
        "--drain-timeout",
        type=float,
        default=5.0,
        metavar="S",
        help="on SIGTERM, keep reporting exit statuses to waiting requesters this long (default 5)",
    )
    p.add_argument("--exit-with-parent", action="store_true", help="stop when the parent process dies")
    p = sub.add_parser("ping", help="print a server's info as JSON once it is ready")
    p.add_argument("--socket", required=True)
    p.add_argument("--timeout", type=float, default=600.0)
    p = sub.add_parser("bench", help="time Python starts cold vs through a server")
    p.add_argument("--socket", help="an existing server (default: start one)")
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("argv", nargs=argparse.REMAINDER, help="-- ARGS... after the interpreter (default: 3 cases)")
    args = parser.parse_args(argv)
    if args.cmd == "serve":
        modules = [*args.preload, *project_modules(args.project_packages)]
        return serve(
            args.socket,
            modules,
            drain_timeout_s=args.drain_timeout,
            parent_pid=os.getppid() if args.exit_with_parent else None,
        )
    if args.cmd == "ping":
        print(json.dumps(ping(args.socket, args.timeout), indent=2))
        return 0
    cases = [args.argv[1:] if args.argv[:1] == ["--"] else args.argv] if args.argv else _bench_cases()
    print(json.dumps(bench(cases, args.repeat, args.socket)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
