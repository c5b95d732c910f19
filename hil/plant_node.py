"""``duav plant``: the plant core (``hil.plant_core``) on a python-can bus (the HIL's imperative shell).

Time:
- real time: the node's own deadlines at ``rate_hz``; per tick it takes the newest valid RUDDER_CMD, sends the
  frames of sample k, then advances the vehicle one sample (samples the node was too late for are simulated
  all the same: the vehicle does not wait).
- lockstep (PX4-style, the plant is the time master): arm first (idle feedback, the vehicle frozen, until
  CTRL_STATUS says ARMED), then CTRL_CMD TRACK; per step k send the frames of k, wait for the RUDDER_CMD
  answering the feedback (controller in ``--timing feedback``), then advance exactly one sample.
A stop signal ends the run after the current sample; CTRL_CMD DISARM is sent and the bus closed either way.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import can

from firmware_py.endpoint import BusEndpoint, install_stop_handlers
from firmware_py.scheduler import DeadlineScheduler
from firmware_py.wire.messages import ModeReq
from hil.plant_core import PlantCore, PlantSummary

if TYPE_CHECKING:
    from firmware_py.wire.profile import DroneCanLink

log = logging.getLogger("duav.plant")
ARM_CTRL_CMD_EVERY = 100  # pre-roll: repeat CTRL_CMD ARM every this many idle feedback frames


class PlantNode:
    """Wires a bus endpoint and a ``PlantCore``; ``clock``/``sleep`` are injectable for tests."""

    def __init__(
        self,
        bus: can.BusABC,
        core: PlantCore,
        *,
        answer_timeout_s: float = 2.0,
        arm_timeout_s: float = 60.0,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        link: DroneCanLink | None = None,
    ) -> None:
        self.endpoint = BusEndpoint(bus, log, link=link)  # link: the DroneCAN profile's AHRS and servos
        self.bus = bus
        self.core = core
        self.answer_timeout_s = answer_timeout_s
        self.arm_timeout_s = arm_timeout_s
        self.clock, self.sleep = clock, sleep
        self.stopping = False

    @property
    def summary(self) -> PlantSummary:
        return self.core.summary

    # -- frames -----------------------------------------------------------------------------------------------
    def take(self, frame: can.Message, sim_s: float) -> bool:
        """Decode one received frame into the core; True if it was a valid RUDDER_CMD."""
        previous = self.core.controller_state
        result = self.endpoint.decode(frame)
        if result is None:  # a DroneCAN transfer under way, or a frame the plant does not consume
            return False
        answered = self.core.on_frame(result, sim_s)
        if self.core.controller_state != previous:
            log.info("controller state %s", self.core.controller_state.name)  # type: ignore[union-attr]
        return answered

    def drain(self, sim_s: float) -> None:
        self.endpoint.drain(lambda frame: self.take(frame, sim_s))

    def wait_answer(self, sim_s: float) -> bool:
        end = self.clock() + self.answer_timeout_s
        while (left := end - self.clock()) > 0 and not self.stopping:
            frame = self.endpoint.recv(left)
            if frame is not None and self.take(frame, sim_s):
                return True
        self.core.summary.answers_missed += 1
        return False

    def send(self, *messages: object) -> None:
        self.endpoint.send(messages, timeout_s=0.1)  # type: ignore[arg-type]

    # -- runs -------------------------------------------------------------------------------------------------
    def arm(self) -> None:
        """Lockstep pre-roll: idle feedback with the vehicle frozen until the controller reports ARMED."""
        core = self.core
        self.send(core.ctrl_cmd(ModeReq.ARM))
        end = self.clock() + self.arm_timeout_s
        n = 0
        while not core.armed():
            if self.clock() > end or self.stopping:
                raise TimeoutError(f"controller did not report ARMED within {self.arm_timeout_s:g} s")
            if n % ARM_CTRL_CMD_EVERY == 0:
                self.send(core.ctrl_cmd(ModeReq.ARM))
            fb = core.feedback(0.0)
            if fb is not None:
                self.drain(-math.inf)
                self.send(fb)
                self.wait_answer(-math.inf)
            n += 1
        core.last_command_s = -math.inf

    def sample(self, k: int, *, wait_answer: bool) -> None:
        """Sample k: drain, its frames (in lockstep: wait for the feedback's answer), advance."""
        core = self.core
        t = k * core.dt_s
        if k % max(1, core.n_steps // 10) == 0:  # progress of a long run
            log.info("step %d of %d (%.0f %%), simulated time %.2f s", k, core.n_steps, 100 * k / core.n_steps, t)
        self.drain(t)  # in lockstep, stale frames (neutral commands queued while this node started) are no answers
        frames, fb = core.sample(k)
        self.send(*frames)
        if fb is not None:
            self.send(fb)
            if self.endpoint.link is not None:  # the DroneCAN servos' actuator.Status, at their own rate
                self.endpoint.send_frames(self.endpoint.link.servo_statuses(), timeout_s=0.1)
            if wait_answer:
                self.wait_answer(t)
        core.advance(k)

    def run_lockstep(self) -> None:
        self.arm()
        self.send(self.core.ctrl_cmd(ModeReq.TRACK))
        for k in range(self.core.n_steps):
            if self.stopping:
                break
            self.sample(k, wait_answer=True)

    def run_realtime(self) -> None:
        sched = DeadlineScheduler(self.core.dt_s, clock=self.clock, sleep=self.sleep)
        k = 0
        while k < self.core.n_steps and not self.stopping:
            d = sched.wait_next()
            for _ in range(d.missed):  # the vehicle does not wait: elapsed samples are simulated
                self.core.advance(k)
                k += 1
            self.sample(k, wait_answer=False)
            k += 1

    def run(self) -> PlantSummary:
        core = self.core
        log.info(
            "plant on %s: reference %s, %s, %.0f Hz, %d steps, faults %s",
            self.bus.channel_info,
            core.spec.name,
            "lockstep" if core.lockstep else "real time",
            1 / core.dt_s,
            core.n_steps,
            ", ".join(core.faults.flags_given) or "none",
        )
        try:
            (self.run_lockstep if core.lockstep else self.run_realtime)()
        finally:
            self.send(core.ctrl_cmd(ModeReq.DISARM))
            self.endpoint.close()
            log.info("plant summary: %s", core.summary)
        return core.summary

    def install_signal_handlers(self) -> None:
        def stop(sig: object) -> None:
            self.stopping = True

        install_stop_handlers(stop)
