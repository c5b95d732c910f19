"""Recordings for the duav identify tests: a simulated closed-loop excitation run, and its frames as a log."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import can
import numpy as np

from firmware_py.control.excitation import Excitation
from firmware_py.control.references import get_reference
from firmware_py.wire.codec import Encoder
from firmware_py.wire.messages import (
    CtrlFault,
    CtrlState,
    CtrlStatus,
    FeedbackStatus,
    Law,
    Message,
    PlantFault,
    PlantStatus,
    RudderCmd,
    YawFeedback,
)
from hil.faults import Faults
from hil.plant import plant_params
from hil.sim import Trajectories, closed_loop, sim_settings

VALID = FeedbackStatus.YAW_VALID | FeedbackStatus.YAW_RATE_VALID
CHIRP = Excitation("chirp", 5.0, 0.05, 5.0, 20.0)


def excitation_run(
    rate_hz: float = 200.0,
    *,
    k_scale: float = 1.0,
    q_scale: float = 1.0,
    p_scale: float = 1.0,
    lag_s: float = 1.0,
    delay: int = 1,
    seed: int = 3,
    excitation: Excitation | None = CHIRP,
    start_s: float = 1.0,
    duration_s: float = 22.0,
) -> tuple[Trajectories, float]:
    """tde-ismc-smooth (configured for the nominal plant) tracking (c) on a true plant, the excitation added from
    ``start_s``, with the wire's quantisation (a lockstep run's bus); returns the trajectories and dt."""
    dt = 1.0 / rate_hz
    params = plant_params("realistic", lag_time_constant_s=lag_s, transport_delay_samples=delay, seed=seed)
    n = round(duration_s / dt)
    exc = None if excitation is None else excitation.value(np.arange(n) * dt - start_s)
    traj = closed_loop(
        "tde-ismc-smooth",
        [get_reference("c")],
        params,
        replace(sim_settings(params), rate_hz=rate_hz),
        n_steps=n,
        dt_s=dt,
        wire=True,
        excitation_deg=exc,
        faults=Faults(k_scale=k_scale, q_scale=q_scale, p_scale=p_scale),
    )
    return traj, dt


def frames_of(
    traj: Trajectories,
    dt: float,
    *,
    sysid_from_s: float | None = 1.0,
    sysid_until_s: float = 21.0,
    statuses: bool = True,
    commands: bool = True,
    lockstep: bool = True,
    preroll: int = 0,
    t0: float = 1000.0,
    wall_dt: float = 0.00013,
) -> list[can.Message]:
    """The frames a lockstep run of ``traj`` puts on the bus, in order, with wall-clock timestamps ``wall_dt`` apart
    (lockstep: not the simulated time): per sample k, PLANT_STATUS every 20 ms (lockstep), YAW_FEEDBACK k, then the
    RUDDER_CMD answering it and CTRL_STATUS every 20 ms (SYSID_ACTIVE from ``sysid_from_s`` to ``sysid_until_s``).
    ``preroll`` idle feedback frames come first (the vehicle frozen, before any PLANT_STATUS)."""
    enc = Encoder()
    out: list[can.Message] = []
    clock = [t0]

    def put(msg: Message) -> None:
        frame = enc.encode_can(msg)
        frame.timestamp = clock[0]
        clock[0] += wall_dt
        out.append(frame)

    for _ in range(preroll):
        put(YawFeedback(0.0, 0.0, VALID))
        if commands:
            put(RudderCmd((0.0,) * 4))
    every = max(1, round(0.02 / dt))
    n = len(traj.t_s)
    for k in range(n):
        t = k * dt
        if lockstep and k % every == 0:
            put(PlantStatus(round(t, 3), PlantFault(0), True, k % 65536))
        put(YawFeedback(float(traj.yaw_meas_deg[k, 0]), float(traj.yaw_rate_meas_deg_s[k, 0]), VALID))
        if commands:
            u = float(traj.rudder_deg[k, 0])
            put(RudderCmd((u, u, u, u)))
        if statuses and k % every == 0:
            active = sysid_from_s is not None and sysid_from_s <= t < sysid_until_s
            put(CtrlStatus(CtrlState.TRACKING, CtrlFault(0), Law.TDE_ISMC_SMOOTH, active, 0, 0, 0, 0.0))
    return out


def write_candump(frames: list[can.Message], path: Path) -> Path:
    """``frames`` as a candump ``-L`` log (python-can's writer), channel vcan0."""
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = can.CanutilsLogWriter(str(path))
    for f in frames:
        f.channel = "vcan0"
        writer.on_message_received(f)
    writer.stop()
    return path
