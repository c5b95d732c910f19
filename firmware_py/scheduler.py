"""Fixed-rate deadlines on a monotonic clock (no drift), with injectable clock and sleep for tests.

Tick n is due at ``t0 + n * period``. The scheduler sleeps until ``spin_s`` before the deadline, then
busy-waits. A tick that starts more than one period late is an overrun: the missed ticks are counted and
skipped (the next deadline is the next one in the future), never run in a burst to catch up.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass


@dataclass
class Deadline:
    index: int  # tick number n
    due_s: float  # t0 + n * period
    start_s: float  # when the tick actually started
    missed: int  # ticks skipped before this one (overrun)

    @property
    def lateness_s(self) -> float:
        return self.start_s - self.due_s


class DeadlineScheduler:
    def __init__(
        self,
        period_s: float,
        *,
        spin_s: float = 200e-6,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        start_s: float | None = None,
    ) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0 s, got {period_s}")
        self.period_s = period_s
        self.spin_s = spin_s
        self.clock = clock
        self.sleep = sleep
        self.t0 = clock() if start_s is None else start_s
        self.index = 0
        self.overruns = 0

    def due(self, index: int) -> float:
        return self.t0 + index * self.period_s

    def wait_next(self) -> Deadline:
        """Block until the next deadline; return it with its lateness and the ticks skipped before it."""
        due = self.due(self.index)
        now = self.clock()
        remaining = due - now - self.spin_s
        if remaining > 0:
            self.sleep(remaining)
        while (now := self.clock()) < due:
            pass
        missed = 0
        late = now - due
        if late > self.period_s:
            missed = math.floor(late / self.period_s)
            self.index += missed
            self.overruns += missed
            due = self.due(self.index)
        deadline = Deadline(self.index, due, now, missed)
        self.index += 1
        return deadline
