"""``duav bench``: the controller tick beside the bare cost of its I/O, its parts, and a real-time run."""

from __future__ import annotations

import argparse
import sys

from firmware_py.argtypes import number

HELP = "benchmark: the controller tick against the bare cost of its own I/O, and a real-time run"


def add_subparser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "bench",
        help=HELP,
        description="Measure, in one process and one loop, the controller tick (receive and decode YAW_SETPOINT "
        "and YAW_FEEDBACK, run the state machine, law and limits, encode and send RUDDER_CMD) and a bare baseline "
        "of the same I/O (python-can, cantools, autosar-e2e only), interleaved, in thread CPU time; the parts of "
        "the tick; the tick with a system-identification excitation running against the same tick without one; the "
        "longest tick across three switches of the generated reference while tde-preview is TRACKING (its plans made "
        "off the task); then the task on its own deadlines for --realtime-s seconds. A benchmark, not a test: the "
        "figures depend on the machine and its load.",
    )
    p.add_argument(
        "--ticks",
        type=number(2000, 10_000_000, integer=True),
        default=20000,
        metavar="N",
        help="ticks of the cost measurement, the first 1000 dropped as warm-up (default: 20000)",
    )
    p.add_argument(
        "--realtime-s",
        type=number(0, 86400, unit="s"),
        default=30.0,
        metavar="S",
        help="seconds of the real-time run, 0 for none (default: 30)",
    )
    p.add_argument(
        "--rate-hz",
        type=number(1, 10000, unit="Hz"),
        default=1000.0,
        metavar="HZ",
        help="rate of the real-time run (default: 1000)",
    )
    p.add_argument(
        "--config",
        metavar="FILE.toml",
        help="controller configuration for the real-time run (real-time "
        "keys: sched_fifo_priority, cpu_affinity, mlockall)",
    )
    p.add_argument(
        "--crossover",
        action="store_true",
        help="instead: time the simulator's closed loop on floats (one vehicle per loop) against arrays "
        "(the batch) for batches of 1 to 64 references, each law and plant (where the arrays win)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_do_bench)


def _do_crossover(as_json: bool) -> int:
    import json

    from hil import bench
    from hil.progress import Progress

    rows = bench.crossover(
        progress=Progress(sys.stderr if not as_json or sys.stderr.isatty() else None, "crossover", 1).part(
            0, "floats against arrays"
        )
    )
    if as_json:
        print(json.dumps({"crossover": rows}))
        return 0
    sizes = sorted({r["batch"] for r in rows})  # type: ignore[type-var]
    print("simulator closed loop, arrays / floats per step of a batch of B (above 1: floats win), wall clock:")
    print(f"{'plant':9s} {'law':16s} " + " ".join(f"B={b:<4d}" for b in sizes))
    for plant, law in dict.fromkeys((r["plant"], r["law"]) for r in rows):
        cells = {r["batch"]: r["arrays_over_floats"] for r in rows if (r["plant"], r["law"]) == (plant, law)}
        print(f"{plant!s:9s} {law!s:16s} " + " ".join(f"{cells[b]:6.2f}" for b in sizes))  # type: ignore[index]
    return 0


def _do_bench(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    if args.crossover:
        return _do_crossover(args.json)

    from firmware_py import config
    from hil import bench
    from hil.bench import BLOCK
    from hil.progress import Progress

    settings = config.build(Path(args.config) if args.config else None)
    from firmware_py import realtime

    try:
        for done in realtime.apply(settings):  # the whole benchmark runs as the controller would
            print(f"bench: real time: {done}", file=sys.stderr)
    except realtime.RealtimeError as exc:
        print(f"duav bench: error: {exc}", file=sys.stderr)
        return 1
    bar = Progress(sys.stderr if not args.json or sys.stderr.isatty() else None, "bench", 1)
    if args.realtime_s:
        print(f"bench: then {args.realtime_s:g} s of real time at {args.rate_hz:g} Hz", file=sys.stderr)
    result = bench.run(args.ticks, args.realtime_s, args.rate_hz, progress=bar.part(0, "tick cost"), settings=settings)
    if args.json:
        print(json.dumps(result))
        return 0
    t, b, parts = result["tick_us"], result["baseline_us"], result["parts_us"]
    r = result["ratio_blocks"]
    print(f"{result['ticks']} ticks on the virtual bus (state {result['state']}), thread CPU time, interleaved:")
    for name, x in (("tick", t), ("baseline", b)):
        print(
            f"  {name:8s}  p50 {x['p50']:7.1f} us  (p10 {x['p10']:.1f}, p90 {x['p90']:.1f}, "  # type: ignore[index]
            f"p99 {x['p99']:.1f} us)"
        )  # type: ignore[index]
    print(f"  baseline: {result['baseline']} (bare python-can, cantools, autosar-e2e)")
    print(
        f"  ratio of medians {result['ratio']:.2f} (per block of {BLOCK} ticks: min {r['min']:.2f}, "  # type: ignore
        f"median {r['p50']:.2f}, max {r['max']:.2f})"
    )  # type: ignore[index]
    print("  parts p50: " + ", ".join(f"{k} {v:.1f} us" for k, v in parts.items()))  # type: ignore[union-attr]
    sy = result["sysid"]
    print(
        f"  with a {sy['signal']} excitation running ({sy['ticks_with_excitation']} ticks; two controllers "  # type: ignore[index]
        f"alternating): p50 {sy['tick_sysid_us']['p50']:.1f} us against {sy['tick_us']['p50']:.1f} us "  # type: ignore[index]
        f"without, ratio {sy['ratio']:.3f}"
    )  # type: ignore[index]
    lw = result["laws"]
    (la, ta), (lb, tb) = lw["tick_us"].items()  # type: ignore[attr-defined]
    print(
        f"laws (reference c generated by the controller, two controllers alternating): {lb} p50 {tb['p50']:.1f} "
        f"p99 {tb['p99']:.1f} us against {la} p50 {ta['p50']:.1f} p99 {ta['p99']:.1f} us, ratio p50 "
        f"{lw['ratio_p50']:.3f} p99 {lw['ratio_p99']:.3f}"
    )  # type: ignore[index]
    ls = result["laws_setpoint"]
    (la, ta), (lb, tb) = ls["tick_us"].items()  # type: ignore[attr-defined]
    print(
        f"laws (streamed sine setpoints, two controllers alternating): {lb} p50 {tb['p50']:.1f} p99 {tb['p99']:.1f} "
        f"us against {la} p50 {ta['p50']:.1f} p99 {ta['p99']:.1f} us, ratio p50 {ls['ratio_p50']:.3f} p99 "
        f"{ls['ratio_p99']:.3f}"
    )  # type: ignore[index]
    sw = result["switch"]
    print(
        f"switches of the generated reference while TRACKING (tde-preview, from c; plans by the worker process, "
        f"taken up {sw['latency_s']:g} s after the request), ticks on 1 ms deadlines, wall time: longest tick "  # type: ignore[index]
        f"{sw['longest_tick_us'] / 1000:.2f} ms over {sw['ticks']} ticks (p50 {sw['tick_us']['p50']:.0f} us, "  # type: ignore[index]
        f"p99 {sw['tick_us']['p99']:.0f} us)"
    )  # type: ignore[index]
    ws = sw["without_switch"]  # type: ignore[index]
    print(
        f"  the same loop just before, no switch: longest tick {ws['longest_tick_us'] / 1000:.2f} ms over "
        f"{ws['ticks']} ticks (p50 {ws['p50']:.0f} us, p99 {ws['p99']:.0f} us): the machine's own"
    )
    for row in sw["switches"]:  # type: ignore[index]
        print(
            f"  to {row['reference']}: plan taken up after {row['ticks_to_plan']} ticks, longest tick "
            f"{row['longest_tick_us'] / 1000:.2f} ms (the QP alone, inline: {sw['qp_s'][row['reference']]:.3f} s)"
        )  # type: ignore[index]
    pf = result["profile"]
    td, tc = pf["tick_us"]["dbc"], pf["tick_us"]["dronecan"]  # type: ignore[index]
    print(
        f"wire profile (two controllers alternating; DroneCAN: ArrayCommand every tick, ahrs.Solution feedback): "
        f"dronecan p50 {tc['p50']:.1f} p99 {tc['p99']:.1f} us against dbc p50 {td['p50']:.1f} p99 {td['p99']:.1f} "
        f"us, ratio p50 {pf['ratio_p50']:.3f} p99 {pf['ratio_p99']:.3f}"
    )  # type: ignore[index]
    rt = result["realtime"]
    if rt:
        lat = rt["lateness_us"]  # type: ignore[index]
        share = 100 * rt["overruns"] / max(1, rt["ticks"])  # type: ignore[index,operator]
        print(
            f"real time: {rt['seconds']:g} s at {rt['rate_hz']:g} Hz, {rt['ticks']} ticks, "  # type: ignore[index]
            f"{rt['overruns']} overruns ({share:.3f} %), lateness p50 {lat['p50']:.0f} us "  # type: ignore[index]
            f"p99 {lat['p99']:.0f} us max {lat['max']:.0f} us"
        )
    return 0
