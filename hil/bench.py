"""``duav bench``: what one controller tick costs beside the bare cost of its own I/O, and a real-time run.

Both are measured in the same process and the same loop, interleaved, on python-can's virtual bus, with a scripted
plant that sends ``YAW_SETPOINT`` and ``YAW_FEEDBACK`` before each tick (the controller tracks):

* tick: ``ControllerNode.drain`` (receive and E2E-decode both frames into the core) + ``ControllerNode.step`` (state
  machine, law, limits, encode and send ``RUDDER_CMD``, ``CTRL_STATUS`` every 20 ticks), as the task runs them;
* baseline: the same I/O with the bare libraries: receive both frames, decode each with cantools and check its
  E2E Profile 2 CRC with autosar-e2e; encode one ``RUDDER_CMD`` with cantools, protect it, send it. Nothing else.

Both in thread CPU time (``time.thread_time``), the first 1000 ticks dropped as warm-up. The ratio is that of the
two medians; ``ratio_blocks`` gives its spread (the ratio of medians in each block of 1000 ticks), ``baseline_us``
the baseline's own percentiles (p10, p50, p90, p99), so the ratio can be checked. ``parts_us`` times the
tick's parts one by one in the same loop (``time.perf_counter``: they are a few microseconds each): decode (both
frames), law, limits, encode, send. ``realtime`` runs the task on its own deadlines (``run_timer``, autostart, no
plant: FAILSAFE neutral frames, the summary's lateness histogram) for the given seconds. ``sysid`` compares the tick
with a system-identification excitation running (a chirp) against the same tick without one, two controllers
alternating in one loop on the same frames; ``laws`` the tick of ``tde-preview`` against ``tde-ismc-smooth``'s
the same way, the controller generating reference (c).

``crossover`` (``duav bench --crossover``) times the simulator's closed loop on floats (one vehicle per loop) and on
arrays (the batch) for batches of B references, each draw its own true plant as in ``duav robustness``: where the
arrays start to win is where ``hil.sim.FLOAT_BATCH_MAX`` belongs.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

import can
import numpy as np
from e2e.p02 import e2e_p02_check, e2e_p02_protect

from firmware_py import config
from firmware_py.control.limits import limit_rudder
from firmware_py.node import ControllerNode, Summary
from firmware_py.wire import dbc
from firmware_py.wire.codec import Encoder
from firmware_py.wire.messages import (
    CtrlCmd,
    FeedbackStatus,
    Law,
    ModeReq,
    Reference,
    RudderCmd,
    YawFeedback,
    YawSetpoint,
)

WARM_UP = 1000
BASELINE = (
    "receive YAW_SETPOINT and YAW_FEEDBACK, cantools-decode both and check their P02 CRC with autosar-e2e; "
    "cantools-encode, protect and send one RUDDER_CMD"
)
VALID = FeedbackStatus.YAW_VALID | FeedbackStatus.YAW_RATE_VALID


BLOCK = 1000  # ticks per block of the ratio's spread


def _p(values: list[float]) -> dict[str, float]:
    a = np.asarray(values)
    return {f"p{q}": float(np.percentile(a, q)) for q in (50, 99, 10, 90)}


def _block_ratios(tick_us: list[float], base_us: list[float]) -> dict[str, float]:
    """The ratio of medians in each block of ``BLOCK`` ticks: how much it moves within the run (min, median, max)."""
    t, b = np.asarray(tick_us), np.asarray(base_us)
    ratios = [np.median(t[k : k + BLOCK]) / np.median(b[k : k + BLOCK]) for k in range(0, len(t) - BLOCK + 1, BLOCK)]
    return {
        "min": float(np.min(ratios)),
        "p50": float(np.median(ratios)),
        "max": float(np.max(ratios)),
        "blocks": len(ratios),
    }


class _Baseline:
    """The bare-library I/O of one tick on its own virtual channel."""

    def __init__(self, channel: str) -> None:
        self.rx = can.Bus(interface="virtual", channel=channel)
        self.tx = can.Bus(interface="virtual", channel=channel)
        self.feedback, self.setpoint = dbc.message("YAW_FEEDBACK"), dbc.message("YAW_SETPOINT")
        self.rudder = dbc.message("RUDDER_CMD")
        self.ids = {m.frame_id: (m, dbc.e2e_data_ids(m.name)) for m in (self.feedback, self.setpoint)}
        self.rudder_ids = dbc.e2e_data_ids("RUDDER_CMD")
        self.counter = 0

    def tick(self) -> None:
        while (frame := self.rx.recv(timeout=0.0)) is not None:
            message, ids = self.ids[frame.arbitration_id]
            data = bytes(frame.data)
            e2e_p02_check(data, ids, length=8)
            message.decode(data, decode_choices=False)
        self.counter = (self.counter + 1) % 16
        data = bytearray(
            self.rudder.encode(
                {
                    "RUDDER_CMD_CRC": 0,
                    "RUDDER_CMD_COUNTER": self.counter,
                    "RUDDER_1": 1.0,
                    "RUDDER_2": 1.0,
                    "RUDDER_3": 1.0,
                    "RUDDER_4": 1.0,
                }
            )
        )
        e2e_p02_protect(data, self.rudder_ids, length=8, increment_counter=False)
        self.rx.send(can.Message(arbitration_id=self.rudder.frame_id, data=data, is_extended_id=False))

    def close(self) -> None:
        self.rx.shutdown()
        self.tx.shutdown()


def tick_cost(
    ticks: int = 20000,
    settings: config.ControllerSettings | None = None,
    progress: Callable[[float], None] | None = None,
) -> dict[str, object]:
    """The tick against the bare baseline, interleaved, and the parts of the tick."""
    settings = settings or config.build(rudder_limit_deg=40.95, rudder_rate_limit_deg_s=1e4)
    node = ControllerNode(can.Bus(interface="virtual", channel="bench-tick"), settings)
    plant = can.Bus(interface="virtual", channel="bench-tick")
    base = _Baseline("bench-base")
    enc, base_enc = Encoder(), Encoder()
    plant.send(enc.encode_can(CtrlCmd(ModeReq.TRACK, Law[node.core.law_id.name], Reference.SETPOINT)))
    tick_us, base_us = [], []
    parts: dict[str, list[float]] = {k: [] for k in ("decode", "law", "limits", "encode", "send")}
    part_enc, part_dec = Encoder(), node.endpoint.decoder.__class__()
    sink = can.Bus(interface="virtual", channel="bench-parts")
    t = time.monotonic()
    every = max(1, ticks // 20)
    for k in range(ticks):
        yaw = 10.0 * np.sin(k * 1e-3)
        for bus, e in ((plant, enc), (base.tx, base_enc)):
            bus.send(e.encode_can(YawSetpoint(round(yaw, 3), 0.0, 0.0)))
            bus.send(e.encode_can(YawFeedback(round(0.9 * yaw, 4), 0.0, VALID)))
        t += settings.period_s
        c0 = time.thread_time()
        node.drain(t)
        node.step(t)
        c1 = time.thread_time()
        base.tick()
        c2 = time.thread_time()
        tick_us.append((c1 - c0) * 1e6)
        base_us.append((c2 - c1) * 1e6)
        while plant.recv(timeout=0.0) is not None:  # the controller's frames
            pass
        # the parts, one at a time, on the same inputs
        sp = part_enc.encode_can(YawSetpoint(round(yaw, 3), 0.0, 0.0))
        fb = part_enc.encode_can(YawFeedback(round(0.9 * yaw, 4), 0.0, VALID))
        p0 = time.perf_counter()
        part_dec.decode_can(sp)
        part_dec.decode_can(fb)
        p1 = time.perf_counter()
        raw = node.core.law.step(0.9 * yaw, 0.0, yaw, 0.0, 0.0, 1.0, False)
        p2 = time.perf_counter()
        sent, _ = limit_rudder(raw, 1.0, node.core.limits, settings.period_s)
        p3 = time.perf_counter()
        frame = part_enc.encode_can(RudderCmd((sent, sent, sent, sent)))
        p4 = time.perf_counter()
        sink.send(frame)
        p5 = time.perf_counter()
        for name, dt in zip(parts, (p1 - p0, p2 - p1, p3 - p2, p4 - p3, p5 - p4), strict=True):
            parts[name].append(dt * 1e6)
        if progress is not None and k % every == 0:
            progress(k / ticks)
    if progress is not None:
        progress(1.0)
    state = node.core.state.name
    for b in (plant, sink, node.endpoint.bus):
        b.shutdown()
    base.close()
    tick, baseline = _p(tick_us[WARM_UP:]), _p(base_us[WARM_UP:])
    return {
        "ticks": ticks,
        "state": state,
        "tick_us": tick,
        "baseline_us": baseline,
        "ratio": tick["p50"] / baseline["p50"],
        "ratio_blocks": _block_ratios(tick_us[WARM_UP:], base_us[WARM_UP:]),
        "baseline": BASELINE,
        "parts_us": {k: float(np.median(v[WARM_UP:])) for k, v in parts.items()},
    }


def _alternating(
    extras: tuple[dict[str, object], dict[str, object]],
    reference: Reference,
    ticks: int,
    name: str,
    progress: Callable[[float], None] | None,
) -> tuple[list[list[float]], list[ControllerNode], list[int]]:
    """Two controllers in one loop, fed the same frames, their ticks alternating in order, in thread CPU time: the
    cost of each tick, the nodes, and how many ticks each ran an excitation."""
    base = {"rudder_limit_deg": 40.95, "rudder_rate_limit_deg_s": 1e4}
    nodes = [
        ControllerNode(can.Bus(interface="virtual", channel=f"bench-{name}-{i}"), config.build(**base, **extra))
        for i, extra in enumerate(extras)
    ]
    plants = [can.Bus(interface="virtual", channel=f"bench-{name}-{i}") for i in range(2)]
    encoders = [Encoder(), Encoder()]
    for bus, e, node in zip(plants, encoders, nodes, strict=True):
        bus.send(e.encode_can(CtrlCmd(ModeReq.TRACK, Law[node.core.law_id.name], reference)))
    cost_us: list[list[float]] = [[], []]
    active = [0, 0]
    t = time.monotonic()
    every = max(1, ticks // 20)
    for k in range(ticks):
        yaw = 10.0 * np.sin(k * 1e-3)  # a sine of 1 rad/s, its rate and acceleration as the flight computer sends
        for bus, e in zip(plants, encoders, strict=True):
            bus.send(e.encode_can(YawSetpoint(round(yaw, 3), round(10.0 * np.cos(k * 1e-3), 3), round(-yaw, 3))))
            bus.send(e.encode_can(YawFeedback(round(0.9 * yaw, 4), 0.0, VALID)))
        t += nodes[0].settings.period_s
        for i in (0, 1) if k % 2 == 0 else (1, 0):
            c0 = time.thread_time()
            nodes[i].drain(t)
            nodes[i].step(t)
            cost_us[i].append((time.thread_time() - c0) * 1e6)
            active[i] += nodes[i].core.sysid is not None
        for bus in plants:
            while bus.recv(timeout=0.0) is not None:
                pass
        if progress is not None and k % every == 0:
            progress(k / ticks)
    if progress is not None:
        progress(1.0)
    for b in (*plants, *(n.endpoint.bus for n in nodes)):
        b.shutdown()
    return cost_us, nodes, active


def sysid_cost(
    ticks: int = 20000, signal: str = "chirp", progress: Callable[[float], None] | None = None
) -> dict[str, object]:
    """The tick with a system-identification excitation running against the same tick without one."""
    exc = {"sysid_signal": signal, "sysid_start_s": 0.0, "sysid_duration_s": 409.5}  # runs for all the ticks
    cost_us, nodes, active = _alternating(({}, exc), Reference.SETPOINT, ticks, "sysid", progress)
    without, with_ = _p(cost_us[0][WARM_UP:]), _p(cost_us[1][WARM_UP:])
    return {
        "signal": signal,
        "ticks": ticks,
        "states": [n.core.state.name for n in nodes],
        "ticks_with_excitation": active[1],
        "tick_us": without,
        "tick_sysid_us": with_,
        "ratio": with_["p50"] / without["p50"],
    }


def law_cost(
    ticks: int = 20000,
    laws: tuple[str, str] = ("tde-ismc-smooth", "tde-preview"),
    progress: Callable[[float], None] | None = None,
    reference: Reference = Reference.C,
) -> dict[str, object]:
    """Two laws' ticks against each other, the controller generating reference (c) (CTRL_CMD REFERENCE C: the
    preview law follows its plan, made before the first tick, ``plan_references``), or with ``Reference.SETPOINT``
    on the streamed sine setpoints (tde-preview then runs the smooth law and the sine tracking both): p50 and p99 of
    each, their ratios."""
    cost_us, nodes, _ = _alternating(
        tuple({"law": law, "plan_references": "c"} for law in laws),  # type: ignore
        reference,
        ticks,
        f"laws-{reference.name}",
        progress,
    )
    a, b = _p(cost_us[0][WARM_UP:]), _p(cost_us[1][WARM_UP:])
    return {
        "laws": list(laws),
        "reference": reference.name,
        "ticks": ticks,
        "states": [n.core.state.name for n in nodes],
        "tick_us": {laws[0]: a, laws[1]: b},
        "ratio_p50": b["p50"] / a["p50"],
        "ratio_p99": b["p99"] / a["p99"],
    }


SWITCHES = (Reference.A, Reference.D, Reference.B)  # from (c), planned at start-up


def switch_stall(
    switches: tuple[Reference, ...] = SWITCHES,
    latency_s: float = 1.0,
    hold_s: float = 0.2,
    progress: Callable[[float], None] | None = None,
) -> dict[str, object]:
    """tde-preview TRACKING a generated (c) (planned before READY=1), then a CTRL_CMD switching the generated
    reference to each of ``switches`` in turn, each plan made by the planner service (a worker process) off the
    task: the task's ticks on 1 ms deadlines (``time.sleep`` to each), wall time of ``drain`` + ``step``
    (``time.perf_counter``, what a deadline sees, preemption included) from the first switch until ``hold_s`` after
    the last plan is taken up. Per switch: the ticks until the plan was taken up, and the longest tick meanwhile;
    ``qp_s``: what each plan takes to make here, timed afterwards in this process (what the tick stalled for while
    the QP ran inside ``on_frame``); ``without_switch``: the same loop tracking (c) with no switch, as long as three
    latencies, just before (what the machine's load alone does to the longest tick)."""
    from firmware_py.control.laws import make_plans, reference_plans
    from firmware_py.control.references import get_reference

    settings = config.build(
        law="tde-preview",
        plan_references="c",
        plan_latency_s=latency_s,
        rudder_limit_deg=40.95,
        rudder_rate_limit_deg_s=1e4,
    )
    node = ControllerNode(can.Bus(interface="virtual", channel="bench-switch"), settings)
    plant = can.Bus(interface="virtual", channel="bench-switch")
    enc = Encoder()
    period = settings.period_s
    law = node.core.law
    next_s = time.perf_counter()
    t = 0.0

    def tick() -> float:
        nonlocal next_s, t
        next_s += period
        wait = next_s - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        plant.send(enc.encode_can(YawFeedback(0.0, 0.0, VALID)))
        t += period
        c0 = time.perf_counter()
        node.drain(t)
        node.step(t)
        took = time.perf_counter() - c0
        while plant.recv(timeout=0.0) is not None:
            pass
        return took * 1e6

    plant.send(enc.encode_can(CtrlCmd(ModeReq.TRACK, Law.TDE_PREVIEW, Reference.C)))
    for _ in range(200):  # tracking (c) on its plan
        tick()
    quiet_us = [tick() for _ in range(round(3 * (latency_s + hold_s) / period))]  # no switch: the machine's own
    rows, all_us = [], []
    for i, reference in enumerate(switches):
        plant.send(enc.encode_can(CtrlCmd(ModeReq.TRACK, Law.TDE_PREVIEW, reference)))
        spec = get_reference(reference.name.lower())
        ticks_us = [tick()]
        while law.plans is None or law.spec != spec:  # type: ignore[union-attr]
            ticks_us.append(tick())
            if len(ticks_us) > 600_000:
                raise RuntimeError(f"the plan of reference {spec.name} was not taken up within 600 s")
        taken = len(ticks_us)
        ticks_us += [tick() for _ in range(round(hold_s / period))]
        all_us += ticks_us
        rows.append(
            {
                "reference": spec.name,
                "ticks_to_plan": taken,
                "longest_tick_us": max(ticks_us),
                "state": node.core.state.name,
            }
        )
        if progress is not None:
            progress((i + 1) / len(switches))
    node.shutdown()
    plant.shutdown()
    qp_s = {}
    for reference in switches:  # the same plans again, inline, for comparison
        reference_plans.cache_clear()
        request = settings.make_law("tde-preview").plan_request(get_reference(reference.name.lower()))
        c0 = time.perf_counter()
        make_plans(request)  # type: ignore[arg-type]
        qp_s[reference.name.lower()] = time.perf_counter() - c0
    a = np.asarray(all_us)
    return {
        "switches": rows,
        "latency_s": latency_s,
        "ticks": len(all_us),
        "longest_tick_us": float(a.max()),
        "tick_us": {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99))},
        "qp_s": qp_s,
        "without_switch": {
            "ticks": len(quiet_us),
            "longest_tick_us": float(np.max(quiet_us)),
            "p50": float(np.percentile(quiet_us, 50)),
            "p99": float(np.percentile(quiet_us, 99)),
        },
    }


def profile_cost(ticks: int = 20000, progress: Callable[[float], None] | None = None) -> dict[str, object]:
    """The tick on the DroneCAN profile (ArrayCommand every tick, ahrs.Solution feedback: 5 frames in, 3 out)
    against the tick on the DBC profile, two controllers alternating in one loop, each fed the same yaw on its own
    wire (the AHRS frames made by the plant's own DroneCAN link): p50 and p99 of each, their ratios."""
    from firmware_py.wire.profile import PLANT, link_for

    base = {"rudder_limit_deg": 40.95, "rudder_rate_limit_deg_s": 1e4}
    dronecan = {"actuators": "dronecan", "attitude": "dronecan", "actuator_rate_hz": 1000.0}
    settings = [config.build(**base), config.build(**base, **dronecan)]
    nodes = [
        ControllerNode(can.Bus(interface="virtual", channel=f"bench-profile-{i}"), s) for i, s in enumerate(settings)
    ]
    plants = [can.Bus(interface="virtual", channel=f"bench-profile-{i}") for i in range(2)]
    encoders = [Encoder(), Encoder()]
    ahrs = link_for(PLANT, settings[1])
    for bus, e in zip(plants, encoders, strict=True):
        bus.send(e.encode_can(CtrlCmd(ModeReq.TRACK, Law.TDE_ISMC_SMOOTH, Reference.SETPOINT)))
    cost_us: list[list[float]] = [[], []]
    t = time.monotonic()
    every = max(1, ticks // 20)
    for k in range(ticks):
        yaw = 10.0 * np.sin(k * 1e-3)
        fb = YawFeedback(round(0.9 * yaw, 4), 0.0, VALID)
        for bus, e in zip(plants, encoders, strict=True):
            bus.send(e.encode_can(YawSetpoint(round(yaw, 3), 0.0, 0.0)))
        plants[0].send(encoders[0].encode_can(fb))
        for can_id, data in ahrs.frames(fb) or ():
            plants[1].send(can.Message(arbitration_id=can_id, data=data, is_extended_id=True))
        t += nodes[0].settings.period_s
        for i in (0, 1) if k % 2 == 0 else (1, 0):
            c0 = time.thread_time()
            nodes[i].drain(t)
            nodes[i].step(t)
            cost_us[i].append((time.thread_time() - c0) * 1e6)
        for bus in plants:
            while bus.recv(timeout=0.0) is not None:
                pass
        if progress is not None and k % every == 0:
            progress(k / ticks)
    if progress is not None:
        progress(1.0)
    for b in (*plants, *(n.endpoint.bus for n in nodes)):
        b.shutdown()
    a, b = _p(cost_us[0][WARM_UP:]), _p(cost_us[1][WARM_UP:])
    return {
        "ticks": ticks,
        "states": [n.core.state.name for n in nodes],
        "tick_us": {"dbc": a, "dronecan": b},
        "ratio_p50": b["p50"] / a["p50"],
        "ratio_p99": b["p99"] / a["p99"],
        "array_commands_sent": nodes[1].endpoint.link.commands_sent,  # type: ignore[union-attr]
        "solutions_accepted": nodes[1].endpoint.link.attitude.transfers,
    }  # type: ignore[union-attr]


def realtime(seconds: float, settings: config.ControllerSettings | None = None) -> dict[str, object]:
    """The task on its own deadlines for ``seconds``: ticks, overruns, lateness (the node's own summary)."""
    settings = settings or config.build()
    node = ControllerNode(can.Bus(interface="virtual", channel="bench-rt"), settings, autostart=True)
    summary: Summary = node.run("timer", seconds)
    lat = Summary.percentiles(summary.lateness_us)
    return {
        "seconds": seconds,
        "rate_hz": settings.rate_hz,
        "ticks": summary.ticks,
        "overruns": summary.overruns,
        "lateness_us": {"p50": lat["p50"], "p99": lat["p99"], "max": lat["max"]},
    }


def run(
    ticks: int,
    realtime_s: float,
    rate_hz: float = 1000.0,
    progress: Callable[[float], None] | None = None,
    settings: config.ControllerSettings | None = None,
) -> dict[str, object]:
    """The whole benchmark: ``duav bench --json`` prints this object."""
    settings = settings or config.build()
    out = tick_cost(ticks, progress=progress)
    out["sysid"] = sysid_cost(ticks)
    out["laws"] = law_cost(ticks)
    out["laws_setpoint"] = law_cost(ticks, reference=Reference.SETPOINT)
    out["switch"] = switch_stall()
    out["profile"] = profile_cost(ticks)
    out["realtime"] = realtime(realtime_s, replace(settings, rate_hz=rate_hz)) if realtime_s > 0 else None
    return out


CROSSOVER_SIZES = (1, 4, 8, 12, 16, 20, 24, 32, 64)


def crossover(
    sizes: tuple[int, ...] = CROSSOVER_SIZES,
    laws: tuple[str, ...] | None = None,
    plants: tuple[str, ...] = ("paper", "realistic"),
    n_steps: int = 2000,
    repeats: int = 3,
    progress: Callable[[float], None] | None = None,
) -> list[dict[str, object]]:
    """Per plant, law and batch size B: the seconds per step of the batch on floats and on arrays (the best of
    ``repeats``, wall clock), and their ratio arrays / floats (above 1: floats win)."""
    from firmware_py.control.references import REFERENCES
    from firmware_py.wire.messages import LAW_NAMES
    from hil.faults import Faults
    from hil.plant import plant_params
    from hil.robustness import draw_scales
    from hil.sim import closed_loop, sim_settings

    rows: list[dict[str, object]] = []
    cases = [(p, law, b) for p in plants for law in (laws or LAW_NAMES) for b in sizes]
    for floats in (True, False):  # warm-up: the discretisation's import, the first calls
        closed_loop(
            cases[0][1],
            [REFERENCES["a"]],
            plant_params("paper"),
            sim_settings(plant_params("paper")),
            n_steps=10,
            floats=floats,
        )
    for i, (plant, law, b) in enumerate(cases):
        params = plant_params(plant)
        settings = sim_settings(params)
        specs = [list(REFERENCES.values())[k % len(REFERENCES)] for k in range(b)]
        scales = draw_scales(b, 0, 0.5)
        faults = Faults(k_scale=scales[:, 0], q_scale=scales[:, 1], p_scale=scales[:, 2])
        best = {}
        for floats in (True, False):
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                closed_loop(law, specs, params, settings, n_steps=n_steps, faults=faults, floats=floats)
                times.append(time.perf_counter() - t0)
            best[floats] = min(times) / n_steps
        rows.append(
            {
                "plant": plant,
                "law": law,
                "batch": b,
                "floats_us_per_step": best[True] * 1e6,
                "arrays_us_per_step": best[False] * 1e6,
                "arrays_over_floats": best[False] / best[True],
            }
        )
        if progress is not None:
            progress((i + 1) / len(cases))
    return rows
