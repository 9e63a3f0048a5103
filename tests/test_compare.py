"""`falconryd compare`: aggregation and the goals table on known values; one real flight."""

from __future__ import annotations

from falconryd.sim.compare import fly, goals, summarise, table


def row(sc: str, planner: str, seed: int, **metrics) -> dict:
    return {
        "scenario": sc, "seed": seed, "planner": planner, "metrics": metrics,
        "passed": True, "success": metrics.get("landing_success", True),
        "violations": len(metrics.get("violations", [])), "final_state": "landed_on_palm",
    }  # fmt: skip


def test_summary_means_maxima_and_success_rate() -> None:
    rows = [
        row("a", "paper", 0, lag_s=1.0, ripple_mps=0.04, landing_error_m=0.01),
        row("a", "paper", 1, lag_s=0.8, ripple_mps=0.02, landing_error_m=0.03),
        row("a", "smooth", 0, lag_s=0.0, ripple_mps=0.002, landing_error_m=0.02),
        row("a", "smooth", 1, lag_s=0.1, ripple_mps=0.002, landing_error_m=0.01,
            landing_success=False, violations=[{"kind": "speed"}]),
    ]  # fmt: skip
    s = summarise(rows)["a"]
    assert abs(s["paper"]["lag_s"] - 0.9) < 1e-12
    assert s["paper"]["landing_error_m"] == 0.03  # worst seed
    assert s["smooth"]["success_rate"] == 0.5 and s["smooth"]["violations"] == 1
    text = goals({"a": s})
    assert "| lag | ≤ 0.2 s | 0.050 s | yes |" in text
    assert "| speed ripple / paper's | ≤ 10 % | 7 % | yes |" in text
    assert "| landing success | 100 % | 50 % | **no** |" in text
    assert "| violations | 0 | 1 | **no** |" in text
    assert "### a (2 seeds)" in table({"a": s})


def test_one_real_flight_row() -> None:
    r = fly(("palm-landing", 3, "smooth", "crazyradio"))
    assert r["success"] and r["violations"] == 0
    assert r["metrics"]["lag_s"] < 0.2
    assert "ripple_10hz_mps" in r["metrics"]
