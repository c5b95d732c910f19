"""The planner service: tde-preview's motion plans made off the control task (the imperative shell's worker).

The controller core only *requests* plans (``ControllerCore.plan_requests``: ``PlanRequest``, pure data) and
*receives* them as input events (``ControllerCore.on_plan``). This service carries a request from the task to an
executor and the finished plans back, so that the task does nothing longer than putting a request on a queue and
polling one for results:

- the task thread calls ``submit`` (a queue put) and ``poll`` (non-blocking gets);
- a helper thread takes the requests, hands each to the executor and waits for it (blocked: it holds no GIL
  while it waits);
- the executor runs ``make_plans`` (the QPs, 0.1-1 s each). By default it is one worker *process*: DAQP's solve
  and numpy's loops hold the GIL, so a worker thread would stall the task for as long as a QP (CPython hands the
  GIL back only every ``sys.getswitchinterval()``, 5 ms, and not inside a C call). The process is started at the
  first request, from the helper thread, whose priority it inherits: nice 19, so that it takes only the CPU time
  the task leaves (a spawned process imports the main module, numpy and DAQP: seconds of CPU), with one BLAS
  thread.

``wait`` blocks until a given request is done: the lockstep shell (feedback timing) calls it at the tick the plan
is due, so that a run on simulated time takes it up at that same tick whatever the machine's speed (the plant, the
time master, waits for the answer).
"""

from __future__ import annotations

import concurrent.futures
import logging
import multiprocessing
import os
import queue
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from firmware_py.control.laws import PlanRequest

log = logging.getLogger("duav.controller")
Plans = object  # (orbit, entry from rest): what ``make_plans`` returns
_STOP = object()
WORKER_NICE = 19  # the worker yields the CPU to the task (a companion board has few cores)


def _lower_this_thread() -> None:
    """The calling thread at nice ``WORKER_NICE`` (Linux: nice is per thread, and a process started from a thread
    inherits that thread's), so that the worker process is niced from its first instruction, its imports included."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), WORKER_NICE)
    except (OSError, AttributeError):  # not Linux, or not allowed: the worker still runs, at the task's priority
        log.warning("cannot lower the planner's priority; its worker competes with the task for the CPU")


def _worker_start() -> None:
    """In the worker, before numpy is imported (this module imports none): one BLAS thread (OpenBLAS would start
    one per core, each competing with the control task)."""
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[name] = "1"


def worker_process() -> concurrent.futures.Executor:
    """One worker process (spawned, not forked: the task's process has threads and open buses), started niced."""
    return concurrent.futures.ProcessPoolExecutor(
        max_workers=1, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_start
    )


class PlanService:
    """Makes ``PlanRequest``s into plans with ``plan`` on ``executor()`` (default: a worker process), off the caller's
    thread. Thread-safe queues only: ``submit`` and ``poll`` never block."""

    def __init__(
        self,
        plan: Callable[[PlanRequest], Plans] | None = None,
        executor: Callable[[], concurrent.futures.Executor] = worker_process,
    ) -> None:
        if plan is None:
            from firmware_py.control.laws import make_plans as plan  # here: the worker imports this module bare
        self.plan, self._make_executor = plan, executor
        self._executor: concurrent.futures.Executor | None = None
        self._requests: queue.SimpleQueue[object] = queue.SimpleQueue()
        self._done: queue.SimpleQueue[tuple[PlanRequest, Plans | None]] = queue.SimpleQueue()
        self._finished: dict[PlanRequest, Plans | None] = {}  # taken from ``_done`` by ``wait``, not yet polled
        self.in_flight = 0  # submitted, not yet polled
        self._thread = threading.Thread(target=self._serve, name="duav-planner", daemon=True)
        self._thread.start()

    def submit(self, request: PlanRequest) -> None:
        """Make ``request`` (returns at once)."""
        self.in_flight += 1
        self._requests.put(request)

    def poll(self) -> list[tuple[PlanRequest, Plans | None]]:
        """The requests finished since the last poll, with their plans (None: planning failed, logged)."""
        out = list(self._finished.items())
        self._finished.clear()
        while True:
            try:
                out.append(self._done.get_nowait())
            except queue.Empty:
                break
        self.in_flight -= len(out)
        return out

    def wait(self, request: PlanRequest, timeout_s: float | None = None) -> bool:
        """Block until ``request`` is finished (then ``poll`` returns it); False if ``timeout_s`` passed first."""
        while request not in self._finished:
            try:
                done, plans = self._done.get(timeout=timeout_s)
            except queue.Empty:
                return False
            self._finished[done] = plans
        return True

    def _serve(self) -> None:
        _lower_this_thread()  # before the executor starts its worker, which inherits the priority
        while (request := self._requests.get()) is not _STOP:
            try:
                if self._executor is None:
                    self._executor = self._make_executor()
                plans: Plans | None = self._executor.submit(self.plan, request).result()
                log.info("plan of reference %s ready", request.spec.name)
            except Exception as exc:  # a failed plan: the law keeps the smooth loops; say why
                log.error("plan of reference %s failed: %s: %s", request.spec.name, type(exc).__name__, exc)
                plans = None
            self._done.put((request, plans))

    def close(self) -> None:
        """Stop the helper thread and the executor (a plan being made is abandoned)."""
        self._requests.put(_STOP)
        self._thread.join(timeout=5.0)
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
