"""Real-time hygiene of the control task on a companion computer: scheduler, CPUs, locked memory, the collector.

Each of the ``[realtime]`` keys asks for something the kernel may refuse; a refusal stops the controller with one
line saying what was refused and what grants it (``RealtimeError``), never a silent downgrade:

* ``sched_fifo_priority``: ``sched_setscheduler(SCHED_FIFO)``; needs root, ``CAP_SYS_NICE``, or ``LimitRTPRIO=`` in
  the systemd unit. A PREEMPT_RT kernel is what makes the worst case hard; on a stock kernel SCHED_FIFO shortens
  the wait for the CPU but does not bound it.
* ``cpu_affinity``: ``sched_setaffinity``, e.g. to a core isolated with ``isolcpus=``.
* ``mlockall``: ``mlockall(MCL_CURRENT | MCL_FUTURE)`` through libc: no page fault in the loop; needs root,
  ``CAP_IPC_LOCK`` or ``LimitMEMLOCK=``.

The garbage collector (``quiet_collector``) is not a key: the task always freezes what start-up allocated and keeps
the automatic collector out of the control loop (the hot path makes no reference cycles, so reference counting
frees everything; a collection of the youngest generation runs at most once a second in the slack after a tick).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import gc
import os
from collections.abc import Iterator
from contextlib import contextmanager

from firmware_py.config import ControllerSettings

MCL_CURRENT, MCL_FUTURE = 1, 2  # <sys/mman.h> on Linux


class RealtimeError(RuntimeError):
    """A real-time setting the kernel refused; the message names the key, what was refused and what grants it."""


def apply(settings: ControllerSettings) -> list[str]:
    """Apply the ``[realtime]`` settings to this process; returns what was done (for the log)."""
    done = []
    if settings.cpu_affinity:
        try:
            os.sched_setaffinity(0, settings.cpu_affinity)
        except OSError as exc:
            raise RealtimeError(
                f"[realtime] cpu_affinity = {list(settings.cpu_affinity)}: refused ({exc.strerror}); "
                f"this machine has CPUs {sorted(os.sched_getaffinity(0))}"
            ) from None
        done.append(f"CPU affinity {sorted(os.sched_getaffinity(0))}")
    if settings.sched_fifo_priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(settings.sched_fifo_priority))
        except OSError as exc:
            raise RealtimeError(
                f"[realtime] sched_fifo_priority = {settings.sched_fifo_priority}: SCHED_FIFO refused "
                f"({exc.strerror}); it needs root, CAP_SYS_NICE, or LimitRTPRIO= at least this high "
                "in the systemd unit"
            ) from None
        done.append(f"SCHED_FIFO priority {settings.sched_fifo_priority}")
    if settings.mlockall:
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            code = ctypes.get_errno()
            raise RealtimeError(
                f"[realtime] mlockall = true: refused ({os.strerror(code)}); it needs root, "
                "CAP_IPC_LOCK, or LimitMEMLOCK=infinity in the systemd unit"
                + (" (or more RAM)" if code == errno.ENOMEM else "")
            ) from None
        done.append("memory locked (mlockall)")
    return done


@contextmanager
def quiet_collector() -> Iterator[None]:
    """Inside: start-up's objects frozen out of every collection, and no automatic collection."""
    was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()
