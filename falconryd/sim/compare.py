"""`falconryd compare`: the paper's planner and the smooth planner, same worlds, same seeds.

Every (scenario, seed) pair is flown twice in lockstep — once per planner —
with the same randomised user, start position and noise, and the metrics
are summarised side by side. `--write docs/results.md` refreshes the
results page from the same numbers.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from falconryd.progress import flight_progress

PLANNERS = ("paper", "smooth")
SUMMARY_KEYS = (
    ("lag_s", "lag [s]", "mean"),
    ("rmse_m", "RMSE to reference [m]", "mean"),
    ("rmse_ideal_m", "RMSE to ideal path [m]", "mean"),
    ("ripple_mps", "speed ripple [m/s]", "mean"),
    ("ripple_10hz_mps", "ripple at the 10 Hz update rate [m/s]", "mean"),
    ("stay_overshoot_m", "STAY overshoot [m]", "max"),
    ("landing_error_m", "landing error [m]", "max"),
    ("time_to_land_s", "time to land [s]", "mean"),
    ("min_chest_distance_m", "min chest distance [m]", "min"),
    ("peak_speed_mps", "peak speed [m/s]", "max"),
    ("rms_jerk_mps3", "RMS jerk near chest [m/s³]", "mean"),
)


def fly(job: tuple[str, int, str, str]) -> dict[str, Any]:
    """One lockstep flight → its metrics and pass/fail (runs in a worker process)."""
    from falconryd.sim.lockstep import run_scenario

    scenario, seed, planner, backend = job
    with tempfile.TemporaryDirectory(prefix="falconryd-cmp-") as tmp:
        r = run_scenario(
            scenario, seed=seed, planner=planner, backend=backend,  # type: ignore[arg-type]
            log_path=Path(tmp) / "f.mcap",
        )  # fmt: skip
    m = dict(r.metrics)
    # The part of the ripple at the goal-update rate (8–12 Hz): what the paper's Fig. 10 shows.
    ripple, share = m.get("ripple_mps"), m.get("ripple_band_share")
    if isinstance(ripple, (int, float)) and isinstance(share, (int, float)):
        m["ripple_10hz_mps"] = ripple * math.sqrt(max(share, 0.0))
    return {
        "scenario": scenario,
        "seed": seed,
        "planner": planner,
        "metrics": m,
        "passed": r.passed,
        "success": bool(m.get("landing_success")),
        "violations": len(m.get("violations") or []),
        "final_state": r.final_state,
    }


def _agg(values: list[float], how: str) -> float | None:
    vals = [v for v in values if isinstance(v, (int, float)) and math.isfinite(v)]
    if not vals:
        return None
    if how == "max":
        return max(vals)
    if how == "min":
        return min(vals)
    return statistics.fmean(vals)


def summarise(rows: list[dict[str, Any]]) -> dict[str, dict[str, dict[str, Any]]]:
    """scenario → planner → {metric: aggregate, success_rate, violations, n}."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for sc in dict.fromkeys(r["scenario"] for r in rows):
        out[sc] = {}
        for pl in PLANNERS:
            sel = [r for r in rows if r["scenario"] == sc and r["planner"] == pl]
            if not sel:
                continue
            s: dict[str, Any] = {"n": len(sel)}
            for key, _label, how in SUMMARY_KEYS:
                s[key] = _agg([r["metrics"].get(key) for r in sel], how)
            s["success_rate"] = sum(r["success"] for r in sel) / len(sel)
            s["violations"] = sum(r["violations"] for r in sel)
            out[sc][pl] = s
    return out


def _fmt(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.3f}"
    return str(v)


def table(summary: dict[str, dict[str, dict[str, Any]]]) -> str:
    """Markdown table: one block per scenario, paper and smooth side by side."""
    lines = []
    for sc, per in summary.items():
        n = max((p["n"] for p in per.values()), default=0)
        lines += [f"### {sc} ({n} seeds)", "", "| metric | paper | smooth |", "|---|---|---|"]
        for key, label, how in SUMMARY_KEYS:
            agg = "" if how == "mean" else f" ({how})"
            lines.append(
                f"| {label}{agg} | {_fmt(per.get('paper', {}).get(key))} "
                f"| {_fmt(per.get('smooth', {}).get(key))} |"
            )
        for key, label in (("success_rate", "landing success"), ("violations", "violations")):
            lines.append(
                f"| {label} | {_fmt(per.get('paper', {}).get(key))} "
                f"| {_fmt(per.get('smooth', {}).get(key))} |"
            )
        lines.append("")
    return "\n".join(lines)


def _ratio(a: Any, b: Any) -> float | None:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and b > 0:
        return a / b
    return None


def goals(summary: dict[str, dict[str, dict[str, Any]]]) -> str:
    """Issue 7 §5's goals for the smooth planner, each against its worst scenario."""
    per = [v for v in summary.values() if "smooth" in v]
    if not per:
        return ""

    def worst(key: str, how: str = "max") -> Any:
        vals = [v["smooth"].get(key) for v in per]
        vals = [x for x in vals if isinstance(x, (int, float))]
        if not vals:
            return None
        return max(vals) if how == "max" else min(vals)

    def worst_ratio(key: str) -> Any:
        vals = [_ratio(v["smooth"].get(key), v.get("paper", {}).get(key)) for v in per]
        vals = [x for x in vals if x is not None]
        return max(vals) if vals else None

    rows = [
        ("lag", "≤ 0.2 s", worst("lag_s"), lambda x: x <= 0.2, "s"),
        ("RMSE to reference", "≤ 0.05 m", worst("rmse_m"), lambda x: x <= 0.05, "m"),
        ("speed ripple / paper's", "≤ 10 %", worst_ratio("ripple_mps"), lambda x: x <= 0.10, "%"),
        ("10 Hz ripple / paper's", "(≤ 10 %)", worst_ratio("ripple_10hz_mps"),
         lambda x: x <= 0.10, "%"),
        ("STAY overshoot (worst seed)", "≤ 0.02 m", worst("stay_overshoot_m"),
         lambda x: x <= 0.02, "m"),
        ("landing error (worst seed)", "≤ 0.03 m", worst("landing_error_m"),
         lambda x: x <= 0.03, "m"),
        ("landing success", "100 %", worst("success_rate", "min"), lambda x: x >= 1.0, "%"),
        ("violations", "0", worst("violations"), lambda x: x == 0, ""),
    ]  # fmt: skip
    out = ["## Goals (issue 7 §5), smooth planner, worst scenario", "",
           "| goal | target | measured | met |", "|---|---|---|---|"]  # fmt: skip
    for name, target, value, ok, unit in rows:
        if value is None:
            shown, met = "—", "—"
        else:
            if unit == "%":
                shown = f"{100 * value:.0f} %"
            elif unit:
                shown = f"{value:.3f} {unit}"
            else:
                shown = str(value)
            met = "yes" if ok(value) else "**no**"
        out.append(f"| {name} | {target} | {shown} | {met} |")
    return "\n".join(out) + "\n"


def run_compare(
    scenarios: list[str],
    seeds: int,
    backend: str = "crazyradio",
    workers: int | None = None,
    planners: tuple[str, ...] = PLANNERS,
    progress: bool = False,
) -> list[dict[str, Any]]:
    """Every (scenario, seed, planner) flight, in parallel worker processes, in job order.

    `progress`: a bar on stderr with the flight count and the ETA.
    """
    jobs = [(sc, seed, pl, backend) for sc in scenarios for seed in range(seeds) for pl in planners]
    workers = workers or max(1, min(len(jobs), os.cpu_count() or 1))
    with flight_progress(len(jobs), "lockstep flights", enabled=progress) as advance:
        if workers == 1:
            rows = []
            for j in jobs:
                rows.append(fly(j))
                advance()
            return rows
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futures = {pool.submit(fly, j): i for i, j in enumerate(jobs)}
            done: dict[int, dict[str, Any]] = {}
            for fut in as_completed(futures):
                done[futures[fut]] = fut.result()
                advance()
        return [done[i] for i in range(len(jobs))]


RESULTS_HEAD = """# Results: the paper's planner against the smooth planner

Generated by `falconryd compare --seeds {seeds} --write docs/results.md` on {date}
({wall:.0f} s on this machine). Every flight is a lockstep run of the real core (NatNet
codec, tracker, gesture, state machine, planner, safety monitor, CRTP codec) against the
simulated Flapper; both planners fly the same worlds: the same randomised user (height,
arm length 0.55–0.75 m, facing), start position and mocap noise for each seed. Metric
definitions: `docs/metrics.md`. Aggregates are means over the seeds unless marked.

Speed ripple, as `docs/metrics.md` defines it (RMS of the speed about its 0.5 s moving average),
also counts the simulator's turbulence (calibrated to the real hover's 1–5 cm) and the
smooth reference's own speed changes: the reference alone, with no drone, already scores
0.004–0.006 m/s, so ≤ 10 % of the paper's (≈ 0.003 m/s) is out of reach by definition.
The row "ripple at the 10 Hz update rate" (ripple × √(8–12 Hz share)) isolates the
paper's Fig. 10 effect, the oscillation at the goal-update rate.

"""


def run_compare_cli(args: argparse.Namespace) -> int:
    scenarios = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    t0 = time.monotonic()
    rows = run_compare(scenarios, args.seeds, args.backend, progress=True)
    wall = time.monotonic() - t0
    summary = summarise(rows)
    if args.json:
        print(json.dumps({"summary": summary, "runs": rows}, default=str))
    else:
        print(goals(summary))
        print(table(summary))
    if args.write:
        head = RESULTS_HEAD.format(seeds=args.seeds, date=time.strftime("%Y-%m-%d"), wall=wall)
        Path(args.write).write_text(head + goals(summary) + "\n" + table(summary))
    return 0
