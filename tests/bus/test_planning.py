"""tde-preview's plans are made off the control task (issue 26): no QP runs on the task's thread, a plan is taken up at
its due tick (lockstep: exactly; real time: the first tick after it is ready), and the default planner is a worker
process."""

from __future__ import annotations

import concurrent.futures
import os
import threading
import time

import can
import numpy as np
import pytest

from firmware_py import config
from firmware_py.control import plan
from firmware_py.control.laws import TdePreview, make_plans, reference_plans
from firmware_py.control.references import get_reference
from firmware_py.node import ControllerNode
from firmware_py.planning import PlanService
from firmware_py.wire.codec import Encoder
from firmware_py.wire.messages import CtrlCmd, FeedbackStatus, Law, ModeReq, Reference, YawFeedback

VALID = FeedbackStatus.YAW_VALID | FeedbackStatus.YAW_RATE_VALID


@pytest.fixture
def qp_threads(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """The thread of every QP (``Planner.orbit`` and ``Planner.entry``) made in this process from now on."""
    seen: list[int] = []
    for name in ("orbit", "entry"):
        original = getattr(plan.Planner, name)

        def recorded(self, *args, _original=original, **kwargs):  # type: ignore[no-untyped-def]
            seen.append(threading.get_ident())
            return _original(self, *args, **kwargs)

        monkeypatch.setattr(plan.Planner, name, recorded)
    reference_plans.cache_clear()  # made anew here, not taken from another test's cache
    yield seen
    reference_plans.cache_clear()


class Flight:
    """A controller node on a virtual bus, driven tick by tick from this thread (the task's thread), fed feedback."""

    def __init__(self, channel: str, planner: PlanService | None = None, **overrides: object) -> None:
        self.settings = config.build(law="tde-preview", **overrides)  # type: ignore[arg-type]
        self.node = ControllerNode(can.Bus(interface="virtual", channel=channel), self.settings, planner=planner)
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.enc = Encoder()
        self.t = 0.0
        self.ticks = 0

    def cmd(self, reference: Reference) -> None:
        self.bus.send(self.enc.encode_can(CtrlCmd(ModeReq.TRACK, Law.TDE_PREVIEW, reference)))

    def tick(self, pace_s: float = 0.0) -> None:
        self.bus.send(self.enc.encode_can(YawFeedback(0.0, 0.0, VALID)))
        self.t += self.settings.period_s
        self.node.drain(self.t)
        self.node.step(self.t)
        self.ticks += 1
        while self.bus.recv(timeout=0.0) is not None:
            pass
        if pace_s:
            time.sleep(pace_s)

    @property
    def reference_sample(self) -> int:
        return round((self.t - self.node.core.tracking_since_s) / self.settings.period_s)

    def close(self) -> None:
        self.node.shutdown()
        self.bus.shutdown()


def test_no_plan_is_made_on_the_task_thread_when_the_reference_changes_while_tracking(qp_threads: list[int]) -> None:
    """Three switches of the generated reference while TRACKING (c -> a -> d -> b, none planned at start-up): every
    QP runs on the planner's worker thread, none on the task's; each plan is taken up at its due tick or later, and
    until then the law tracks with the smooth loops."""
    task = threading.get_ident()
    planner = PlanService(executor=lambda: concurrent.futures.ThreadPoolExecutor(1))  # in-process: QPs recorded
    f = Flight("plan-threads", planner, plan_latency_s=0.05)
    law = f.node.core.law
    assert isinstance(law, TdePreview)
    f.cmd(Reference.C)
    taken = []
    for reference in (Reference.C, Reference.A, Reference.D, Reference.B):
        if reference is not Reference.C:
            f.cmd(reference)
        f.tick()
        requested_at = f.reference_sample
        assert law.plans is None and f.node.core.state.name == "TRACKING"  # the smooth loops meanwhile
        for _ in range(20000):
            if law.plans is not None:
                break
            f.tick(pace_s=2e-4)
        assert law.plans is not None and law.spec == get_reference(reference.name.lower())
        taken.append(law.plan.start - requested_at)
    f.close()
    assert len(qp_threads) == 8 and task not in qp_threads  # an orbit and an entry per reference, all off the task
    assert min(taken) >= 49  # never before the latency (50 ms: the request's tick counts as 0 or 1)


def test_in_lockstep_a_plan_is_taken_up_exactly_at_its_due_tick(qp_threads: list[int]) -> None:
    """Feedback timing (simulated time, the plant waits for the answer): the shell waits for the plan at its due tick,
    so it is taken up there however slow the planner; the QPs still run on the worker."""
    task = threading.get_ident()
    slow = threading.Event()

    def slow_plan(request):  # type: ignore[no-untyped-def]
        slow.wait(0.3)  # slower than the 5 ms latency
        return make_plans(request)

    planner = PlanService(slow_plan, executor=lambda: concurrent.futures.ThreadPoolExecutor(1))
    f = Flight("plan-lockstep", planner, plan_latency_s=0.005, timing="feedback")
    f.cmd(Reference.D)
    f.tick()
    requested_at = f.reference_sample
    for _ in range(10):
        f.tick()
    law = f.node.core.law
    assert law.plans is not None and law.plan.start == requested_at + 5
    f.close()
    assert qp_threads and task not in qp_threads


def test_a_configured_reference_is_planned_before_the_first_tick(qp_threads: list[int]) -> None:
    """plan_references: made when the node is built (before its first tick, so before READY=1): a CTRL_CMD selecting
    it follows the plan from the entry at once, and nothing is asked of the planner."""
    f = Flight("plan-configured", plan_references="c")
    assert len(qp_threads) == 2  # before any tick
    f.cmd(Reference.C)
    f.tick()
    law = f.node.core.law
    assert law.plans is not None and law.plan.start == 0 and f.node.planner.in_flight == 0
    f.close()


def _plans_and_pid(request):  # type: ignore[no-untyped-def]
    return os.getpid(), make_plans(request)


def test_the_default_planner_is_a_worker_process() -> None:
    request = config.build(law="tde-preview").make_law("tde-preview").plan_request(get_reference("c"))
    service = PlanService(_plans_and_pid)
    service.submit(request)
    assert service.wait(request, timeout_s=300)
    [(done, (pid, (orbit, entry)))] = service.poll()
    service.close()
    assert done == request and pid != os.getpid()
    want_orbit, want_entry = make_plans(request)
    np.testing.assert_allclose(orbit.command, want_orbit.command, atol=1e-9)
    np.testing.assert_allclose(entry.entry_command, want_entry.entry_command, atol=1e-9)


def test_a_failed_plan_leaves_the_smooth_loops_and_is_not_waited_for_again() -> None:
    def failing(request):  # type: ignore[no-untyped-def]
        raise RuntimeError("no solution")

    planner = PlanService(failing, executor=lambda: concurrent.futures.ThreadPoolExecutor(1))
    f = Flight("plan-failed", planner, plan_latency_s=0.002, timing="feedback")
    f.cmd(Reference.A)
    for _ in range(20):
        f.tick()
    assert f.node.core.law.plans is None and f.node.core.state.name == "TRACKING"
    assert f.node._plan_failed  # waited once at the due tick, then never again
    f.close()
