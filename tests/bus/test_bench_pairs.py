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
