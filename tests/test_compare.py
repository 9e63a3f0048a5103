"""`falconryd compare`: aggregation and the goals table on known values; one real flight."""

from __future__ import annotations

import subprocess
import sys

from falconryd.sim.compare import (
    eval_seeds,
    fly,
    goal_rows,
    goals,
    paired_worse,
    seeds_label,
    summarise,
    table,
)


def row(sc: str, planner: str, seed: int, passed: bool = True, **metrics) -> dict:
    return {
        "scenario": sc, "seed": seed, "planner": planner, "metrics": metrics,
        "passed": passed, "failed_checks": [] if passed else ["landing_error"],
        "success": metrics.get("landing_success", True),
        "violations": len(metrics.get("violations", [])), "final_state": "landed_on_palm",
    }  # fmt: skip


def rows() -> list[dict]:
    return [
        row("a", "paper", 0, lag_s=1.0, path_error_m=0.40, stop_distance_m=0.30,
            time_to_land_s=16.0, landing_error_m=0.01, interventions=0),
        row("a", "paper", 1, lag_s=0.8, path_error_m=0.30, stop_distance_m=0.10,
            time_to_land_s=14.0, landing_error_m=0.03, interventions=0),
        row("a", "smooth", 0, lag_s=0.0, path_error_m=0.20, stop_distance_m=0.12,
            time_to_land_s=7.0, landing_error_m=0.02, interventions=3, chest_margin_m=0.2),
        row("a", "smooth", 1, False, lag_s=0.1, path_error_m=0.30, stop_distance_m=0.15,
            time_to_land_s=9.0, landing_error_m=0.04, interventions=0, chest_margin_m=0.04,
            landing_success=False, violations=[{"kind": "speed"}]),
    ]  # fmt: skip


def test_summary_means_maxima_sums_and_success_rate() -> None:
    s = summarise(rows())["a"]
    assert abs(s["paper"]["lag_s"] - 0.9) < 1e-12
    assert s["paper"]["landing_error_m"] == 0.03  # worst seed
    assert s["smooth"]["interventions"] == 3  # the scenario's total
    assert s["smooth"]["success_rate"] == 0.5 and s["smooth"]["violations"] == 1
    assert s["smooth"]["passed_rate"] == 0.5 and s["smooth"]["seeds"] == [0, 1]


def test_every_goal_is_met_or_missed_on_known_values() -> None:
    r = rows()
    summary = summarise(r)
    assert paired_worse(r, "stop_distance_m") == (1, 2)  # seed 1: 0.15 > 0.10
    g = {name: (shown, met) for name, _t, shown, met in goal_rows(summary, r)}
    iv = g["interventions, every fault-free flight"]
    assert iv == ("3 (worst scenario's total; 1/2 flights)", False)
    assert g["stop distance ≤ the paper's, every seed"] == ("1 of 2 seeds worse", False)
    assert g["stop distance (worst seed)"] == ("0.150 m", True)
    assert g["path error / paper's (worst scenario)"] == ("0.71 (a)", True)  # 0.25 / 0.35
    assert g["time to land / paper's (worst scenario)"] == ("0.53 (a)", False)  # 8 / 15
    assert g["chest margin (worst seed)"] == ("0.040 m", False)
    assert g["landings ≤ 3 cm (worst scenario)"] == ("50%", False)
    assert g["landing error at rest (worst seed)"] == ("0.040 m", False)
    assert g["every scenario expectation held"] == ("1/2 (failed: landing_error)", False)
    assert g["domain 2 follows eq. 5 (worst scenario)"] == ("—", None)  # not measured: no verdict
    text = goals(summary, r)
    assert "seeds 0–1 (tuning seeds: not for reporting)" in text
    assert "| chest margin (worst seed) | ≥ 0.05 m | 0.040 m | **no** |" in text
    assert "| stop distance (worst seed) | ≤ 0.20 m | 0.150 m | yes |" in text
    t = table(summary)
    assert t.index("path error to the ideal path") < t.index("error to its own command")
    assert "### a (seeds 0–1 (tuning seeds: not for reporting))" in t


def test_evaluation_seeds_are_1000_to_1049_and_labelled() -> None:
    assert eval_seeds() == list(range(1000, 1050))
    assert seeds_label(eval_seeds()) == "1000–1049 (evaluation seeds)"
    assert seeds_label(list(range(990, 1010))).endswith("(MIXED evaluation and tuning seeds)")


def test_one_real_flight_row() -> None:
    r = fly(("palm-landing", 3, "smooth", "crazyradio"))
    assert r["success"] and r["violations"] == 0 and r["passed"]
    m = r["metrics"]
    assert m["lag_s"] < 0.2
    assert "ripple_10hz_mps" in m and m["behind_s"] == 0.0
    assert m["landing_error_m"] <= 0.03 and m["chest_margin_m"] > 0


def test_bad_seed_arguments_get_one_line_not_a_traceback() -> None:
    for args in (["--seeds", "0"], ["--first-seed", "-1"], ["--seeds", "many"]):
        p = subprocess.run(
            [sys.executable, "-m", "falconryd", "compare", *args],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert p.returncode == 2 and "Traceback" not in p.stderr
        assert "falconryd compare: error: argument" in p.stderr.splitlines()[-1]
