"""duav bench's paired measurements run what they say (the figures themselves are benchmarks, never asserted)."""

from __future__ import annotations

from hil import bench


def test_the_law_comparison_runs_both_laws_tracking_a_generated_reference() -> None:
    r = bench.law_cost(1500)
    assert r["laws"] == ["tde-ismc-smooth", "tde-preview"] and r["states"] == ["TRACKING", "TRACKING"]
    for law in r["laws"]:
        assert set(r["tick_us"][law]) >= {"p50", "p99"}  # type: ignore[index]
    assert r["ratio_p99"] == r["tick_us"]["tde-preview"]["p99"] / r["tick_us"]["tde-ismc-smooth"]["p99"]  # type: ignore


def test_the_excitation_comparison_runs_one_excitation_for_every_tick() -> None:
    r = bench.sysid_cost(1500)
    assert r["states"] == ["TRACKING", "TRACKING"] and r["ticks_with_excitation"] >= 1490


def test_the_law_comparison_on_streamed_setpoints_runs_both_laws_tracking() -> None:
    from firmware_py.wire.messages import Reference

    r = bench.law_cost(1500, reference=Reference.SETPOINT)
    assert r["reference"] == "SETPOINT" and r["states"] == ["TRACKING", "TRACKING"]


def test_the_switch_benchmark_switches_three_times_while_tracking_and_takes_each_plan_up() -> None:
    """Three switches of the generated reference (from c), each plan made by the worker process and taken up no
    earlier than its latency (the longest tick is a figure, not asserted)."""
    r = bench.switch_stall(latency_s=0.05, hold_s=0.01)
    assert [row["reference"] for row in r["switches"]] == ["a", "d", "b"]  # type: ignore[index]
    for row in r["switches"]:  # type: ignore[union-attr]
        assert row["state"] == "TRACKING" and row["ticks_to_plan"] >= 50
    assert r["longest_tick_us"] == max(row["longest_tick_us"] for row in r["switches"])  # type: ignore[union-attr]
    assert set(r["qp_s"]) == {"a", "d", "b"} and r["without_switch"]["ticks"] > 0  # type: ignore[index,arg-type]
