"""`falconryd compare`: the paper's planner and the smooth planner, same worlds, same seeds.

Every (scenario, seed) pair is flown twice in lockstep — once per planner —
with the same randomised user, start position and noise, and the metrics
are summarised side by side, the planner-neutral metrics first, then every
goal of issue 11 as met or missed. Reported figures use the evaluation seeds
1000–1049 (the default); tuning uses any other seeds, and every table says
which seeds it used. `--write docs/results.md` refreshes the results page
from the same numbers.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import TYPE_CHECKING, Any

from falconryd.errors import FalconrydError
from falconryd.progress import flight_progress
from falconryd.sim.verdict import BEHIND_GRACE_S

if TYPE_CHECKING:
    from falconryd.sim.lockstep import LockstepResult

PLANNERS = ("paper", "smooth")
# Results are reported on these seeds; tuning uses any others (issue 11: disjoint sets).
EVAL_FIRST_SEED, EVAL_SEEDS = 1000, 50
SCENARIOS = ("palm-landing", "stay-approach", "moving-user", "from-behind", "turn-away")
# Planner-neutral first (what the person experiences, measured the same way for both
# planners, docs/metrics.md), then each planner's error and lag to its own command.
SUMMARY_KEYS = (
    ("path_error_m", "path error to the ideal path [m]", "mean"),
    ("stop_distance_m", "stop distance after a bend [m]", "max"),
    ("closing_speed_max_mps", "closing speed inside r_v [m/s]", "max"),
    ("chest_margin_m", "chest margin over the keep-out [m]", "min"),
    ("interventions", "safety interventions", "sum"),
    ("time_to_land_s", "time to land [s]", "mean"),
    ("speed_law_rel_err", "speed law (eq. 5) relative error", "mean"),
    ("rms_jerk_mps3", "RMS jerk near the chest [m/s³]", "mean"),
    ("landing_error_m", "landing error at rest [m]", "max"),
    ("behind_s", "closing in from behind [s]", "max"),
    ("rmse_m", "error to its own command [m]", "mean"),
    ("lag_s", "lag to its own command [s]", "mean"),
    ("ripple_mps", "speed ripple [m/s]", "mean"),
    ("ripple_10hz_mps", "ripple at the 10 Hz update rate [m/s]", "mean"),
    ("stay_overshoot_m", "STAY overshoot past its own rest point [m]", "max"),
    ("peak_speed_mps", "peak speed [m/s]", "max"),
)
NEUTRAL_ROWS = 10  # the first this many SUMMARY_KEYS are planner-neutral


def eval_seeds(n: int = EVAL_SEEDS, first: int = EVAL_FIRST_SEED) -> list[int]:
    """`n` consecutive seeds from `first` (default: the evaluation seeds 1000–1049)."""
    return list(range(first, first + n))


def is_evaluation_seed(seed: int) -> bool:
    """One of the seeds the results report (1000–1049): never tune or profile on it."""
    return EVAL_FIRST_SEED <= seed < EVAL_FIRST_SEED + EVAL_SEEDS


def seeds_label(seeds: list[int]) -> str:
    """'1000–1049 (evaluation seeds)' or '0–9 (tuning seeds: not for reporting)'."""
    if not seeds:
        return "none"
    lo, hi = min(seeds), max(seeds)
    span = f"{lo}–{hi}" if hi > lo else str(lo)
    ev = set(eval_seeds())
    if set(seeds) <= ev:
        kind = "evaluation seeds"
    elif set(seeds) & ev:
        kind = "MIXED evaluation and tuning seeds"
    else:
        kind = "tuning seeds: not for reporting"
    return f"{span} ({kind})"


def fly(job: tuple[str, int, str, str]) -> dict[str, Any]:
    """One lockstep flight → its metrics and pass/fail (runs in a worker process)."""
    from falconryd.sim.lockstep import run_scenario

    scenario, seed, planner, backend = job
    with tempfile.TemporaryDirectory(prefix="falconryd-cmp-") as tmp:
        r = run_scenario(
            scenario, seed=seed, planner=planner, backend=backend,  # type: ignore[arg-type]
            log_path=Path(tmp) / "f.mcap", log_detail="battery",  # what the metrics read
        )  # fmt: skip
    return flight_row(r)


def flight_row(r: LockstepResult) -> dict[str, Any]:
    """A finished lockstep flight → the row `fly` gives (also `falconryd battery`'s source)."""
    m = dict(r.metrics)
    # The part of the ripple at the goal-update rate (8–12 Hz): what the paper's Fig. 10 shows.
    ripple, share = m.get("ripple_mps"), m.get("ripple_band_share")
    if isinstance(ripple, (int, float)) and isinstance(share, (int, float)):
        m["ripple_10hz_mps"] = ripple * math.sqrt(max(share, 0.0))
    # Time spent closing in on the user from behind (the world's truth, every scenario).
    m["behind_s"] = round(r.observed.behind_s, 3)
    return {
        "scenario": r.scenario,
        "seed": r.seed,
        "planner": r.planner,
        "metrics": m,
        "passed": r.passed,
        "failed_checks": sorted(k for k, ok in r.checks.items() if not ok),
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
    if how == "sum":
        return sum(vals)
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
            s["passed_rate"] = sum(bool(r.get("passed")) for r in sel) / len(sel)
            s["seeds"] = sorted(r["seed"] for r in sel)
            out[sc][pl] = s
    return out


def _fmt(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.3f}"
    return str(v)


def table(summary: dict[str, dict[str, dict[str, Any]]]) -> str:
    """Markdown table: one block per scenario, paper and smooth side by side, the
    planner-neutral metrics first."""
    lines = []
    for sc, per in summary.items():
        seeds = sorted({x for p in per.values() for x in p.get("seeds", [])})
        lines += [f"### {sc} (seeds {seeds_label(seeds)})", "",
                  "| metric | paper | smooth |", "|---|---|---|"]  # fmt: skip
        for i, (key, label, how) in enumerate(SUMMARY_KEYS):
            if i == NEUTRAL_ROWS:
                lines.append("| *each planner against its own command (not comparable)* | | |")
            agg = "" if how == "mean" else f" ({how})"
            lines.append(
                f"| {label}{agg} | {_fmt(per.get('paper', {}).get(key))} "
                f"| {_fmt(per.get('smooth', {}).get(key))} |"
            )
        for key, label in (
            ("success_rate", "landings ≤ 3 cm (share)"),
            ("violations", "violations"),
            ("passed_rate", "every expectation held (share)"),
        ):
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


def _num(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def paired_worse(rows: list[dict[str, Any]], key: str) -> tuple[int, int]:
    """(flights where the smooth planner scores above the paper's on `key`, flights paired):
    the same scenario and seed, both defined."""
    by = {(r["scenario"], r["seed"], r["planner"]): r["metrics"].get(key) for r in rows}
    worse = paired = 0
    for (sc, seed, pl), v in by.items():
        if pl != "smooth":
            continue
        w = by.get((sc, seed, "paper"))
        if _num(v) and _num(w):
            paired += 1
            worse += v > w
    return worse, paired


Goal = tuple[str, str, Any, bool | None]  # (goal, target, measured text, met)


def goal_rows(
    summary: dict[str, dict[str, dict[str, Any]]], rows: list[dict[str, Any]]
) -> list[Goal]:
    """Issue 11's goals for the smooth planner, each against its worst scenario or seed."""
    per = {sc: v for sc, v in summary.items() if "smooth" in v}
    smooth = [r for r in rows if r["planner"] == "smooth"]

    def worst(key: str, how: str) -> Any:
        vals = [v["smooth"].get(key) for v in per.values()]
        vals = [x for x in vals if _num(x)]
        if not vals:
            return None
        return max(vals) if how == "max" else min(vals)

    def worst_ratio(key: str) -> tuple[float | None, str]:
        best: tuple[float | None, str] = (None, "")
        for sc, v in per.items():
            q = _ratio(v["smooth"].get(key), v.get("paper", {}).get(key))
            if q is not None and (best[0] is None or q > best[0]):
                best = (q, sc)
        return best

    def judged(value: Any, ok: Any, fmt: str) -> tuple[str, bool | None]:
        if value is None:
            return "—", None
        return fmt.format(value), bool(ok(value))

    out: list[Goal] = []
    iv = worst("interventions", "max")
    n_iv = sum(1 for r in smooth if (r["metrics"].get("interventions") or 0) > 0)
    shown, met = judged(iv, lambda x: x == 0, "{:.0f}")
    out.append(
        (
            "interventions, every fault-free flight",
            "0",
            f"{shown} (worst scenario's total; {n_iv}/{len(smooth)} flights)",
            met,
        )
    )
    worse, paired = paired_worse(rows, "stop_distance_m")
    out.append(
        (
            "stop distance ≤ the paper's, every seed",
            "0 seeds worse",
            f"{worse} of {paired} seeds worse" if paired else "—",
            (worse == 0) if paired else None,
        )
    )
    shown, met = judged(worst("stop_distance_m", "max"), lambda x: x <= 0.20, "{:.3f} m")
    out.append(("stop distance (worst seed)", "≤ 0.20 m", shown, met))
    q, sc = worst_ratio("path_error_m")
    shown, met = judged(q, lambda x: x <= 0.8, "{:.2f}")
    out.append(
        (
            "path error / paper's (worst scenario)",
            "≤ 0.80",
            f"{shown} ({sc})" if q is not None else shown,
            met,
        )
    )
    q, sc = worst_ratio("time_to_land_s")
    shown, met = judged(q, lambda x: x <= 0.5, "{:.2f}")
    out.append(
        (
            "time to land / paper's (worst scenario)",
            "≤ 0.50",
            f"{shown} ({sc})" if q is not None else shown,
            met,
        )
    )
    shown, met = judged(worst("chest_margin_m", "min"), lambda x: x >= 0.05, "{:.3f} m")
    out.append(("chest margin (worst seed)", "≥ 0.05 m", shown, met))
    shown, met = judged(worst("speed_law_rel_err", "max"), lambda x: x <= 0.10, "{:.2f}")
    out.append(("domain 2 follows eq. 5 (worst scenario)", "≤ 0.10", shown, met))
    shown, met = judged(worst("behind_s", "max"), lambda x: x <= BEHIND_GRACE_S, "{:.2f} s")
    out.append(
        ("never closes in from behind (worst seed)", f"≤ {BEHIND_GRACE_S} s re-plan", shown, met)
    )
    shown, met = judged(worst("success_rate", "min"), lambda x: x >= 1.0, "{:.0%}")
    out.append(("landings ≤ 3 cm (worst scenario)", "100 %", shown, met))
    shown, met = judged(worst("landing_error_m", "max"), lambda x: x <= 0.03, "{:.3f} m")
    out.append(("landing error at rest (worst seed)", "≤ 0.03 m", shown, met))
    failed = sorted({c for r in smooth for c in r.get("failed_checks", [])})
    n_failed = sum(1 for r in smooth if not r.get("passed", True))
    out.append(("every scenario expectation held", "all flights",
                f"{len(smooth) - n_failed}/{len(smooth)}" + (f" (failed: {', '.join(failed)})"
                                                            if failed else ""),
                n_failed == 0 if smooth else None))  # fmt: skip
    return out


def goals(summary: dict[str, dict[str, dict[str, Any]]], rows: list[dict[str, Any]]) -> str:
    """Issue 11's goals as a markdown table: each met or missed, none left out."""
    g = goal_rows(summary, rows)
    if not g:
        return ""
    seeds = sorted({r["seed"] for r in rows})
    out = [f"## Goals (issue 11), smooth planner — seeds {seeds_label(seeds)}", "",
           "| goal | target | measured | met |", "|---|---|---|---|"]  # fmt: skip
    for name, target, shown, met in g:
        mark = "—" if met is None else ("yes" if met else "**no**")
        out.append(f"| {name} | {target} | {shown} | {mark} |")
    return "\n".join(out) + "\n"


def run_compare(
    scenarios: list[str],
    seeds: list[int],
    backend: str = "crazyradio",
    workers: int | None = None,
    planners: tuple[str, ...] = PLANNERS,
    progress: bool = False,
) -> list[dict[str, Any]]:
    """Every (scenario, seed, planner) flight, in parallel worker processes, in job order.

    `progress`: a bar on stderr with the flight count and the ETA.
    """
    jobs = [(sc, seed, pl, backend) for sc in scenarios for seed in seeds for pl in planners]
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

Generated by `{command}` on {date}
({wall:.0f} s on this machine), seeds {seeds}. Every flight is a lockstep run of the real
core (NatNet codec, tracker, gesture, state machine, planner, safety monitor, CRTP codec)
against the simulated Flapper; both planners fly the same worlds: the same randomised
user (height, arm length 0.55–0.75 m — the planner's r_p is the user's arm —, facing,
gesture timing), start position and mocap noise for each seed. No parameter was tuned on
these seeds (tuning used seeds 0–99). Metric definitions: `docs/metrics.md`.
Aggregates are means over the seeds unless marked.

The first block of each table is planner-neutral: measured from the true state of the
simulated world, the same way for both planners (distance to the common ideal path, how
far the drone keeps coming after the user bends the arm, closing speed, margin to the
keep-out sphere, safety-monitor interventions, landing at rest). The second block is
each planner against *its own command* — the paper's held goal, which sits k'·d ahead
of the drone by design, or the smooth planner's internal reference — and does not
compare the planners. Why the smooth planner departs from eq. 5 inside r_v, and what
is behind each goal it misses: `docs/interaction.md` (§3, "Against the goals").

Speed ripple, as `docs/metrics.md` defines it (RMS of the speed about its 0.5 s moving average),
also counts the simulator's turbulence (calibrated to the real hover's 1–5 cm) and the
smooth reference's own speed changes: the reference alone, with no drone, already scores
0.004–0.006 m/s, so ≤ 10 % of the paper's (≈ 0.003 m/s) is out of reach by definition.
The row "ripple at the 10 Hz update rate" (ripple × √(8–12 Hz share)) isolates the
paper's Fig. 10 effect, the oscillation at the goal-update rate.

"""


README_START = "<!-- results: generated by falconryd compare (do not edit by hand) -->"
README_END = "<!-- /results -->"


def readme_block(summary: dict[str, dict[str, dict[str, Any]]], rows: list[dict[str, Any]],
                 command: str) -> str:  # fmt: skip
    """The README's results: the same goals table as docs/results.md, between markers."""
    return (
        f"{README_START}\n{goals(summary, rows)}\n"
        f"`docs/results.md` has every metric per scenario (`{command}`).\n{README_END}"
    )


def readme_markers(path: Path) -> tuple[str, int, int]:
    """(text, start, end) of the README's marked results block; FalconrydError if absent."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise FalconrydError(f"{path}: cannot read the README ({exc.strerror})") from None
    a, b = text.find(README_START), text.find(README_END)
    if a < 0 or b < a:
        raise FalconrydError(f"{path}: no {README_START!r} … {README_END!r} block to replace")
    return text, a, b


def update_readme(path: Path, block: str) -> None:
    """Replace the marked results block of the README."""
    text, a, b = readme_markers(path)
    path.write_text(text[:a] + block + text[b + len(README_END) :])


KEEP_START, KEEP_END = "<!-- kept: ", "<!-- /kept -->"


def kept_sections(path: Path) -> str:
    """The blocks of an existing results page that `--write` keeps (the battery and speed
    figures, written by hand from their benches), each between `<!-- kept: NAME -->` and
    `<!-- /kept -->`; '' when there are none."""
    try:
        text = path.read_text()
    except OSError:
        return ""
    out, at = [], 0
    while (a := text.find(KEEP_START, at)) >= 0 and (b := text.find(KEEP_END, a)) >= 0:
        out.append(text[a : b + len(KEEP_END)])
        at = b + len(KEEP_END)
    return "".join(f"\n{block}\n" for block in out)


def run_compare_cli(args: argparse.Namespace) -> int:
    scenarios = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    seeds = eval_seeds(args.seeds, args.first_seed)
    if args.readme and not args.write:
        raise FalconrydError("compare: --readme goes with --write (the results page)")
    if args.readme:
        readme_markers(Path(args.readme))  # before hours of flights, not after
    t0 = time.monotonic()
    if not args.json:
        n = len(scenarios) * len(seeds) * len(PLANNERS)
        print(f"flying {n} lockstep flights, seeds {seeds_label(seeds)} ...", file=sys.stderr,
              flush=True)  # fmt: skip
    rows = run_compare(scenarios, seeds, args.backend, progress=True)
    wall = time.monotonic() - t0
    summary = summarise(rows)
    if args.json:
        g = [{"goal": n, "target": t, "measured": m, "met": ok} for n, t, m, ok in
             goal_rows(summary, rows)]  # fmt: skip
        print(json.dumps({"seeds": seeds, "goals": g, "summary": summary, "runs": rows},
                         default=str))  # fmt: skip
    else:
        print(goals(summary, rows))
        print(table(summary))
    if args.write:
        cmd = f"falconryd compare --seeds {args.seeds}"
        if args.first_seed != EVAL_FIRST_SEED:
            cmd += f" --first-seed {args.first_seed}"
        if args.scenarios != ",".join(SCENARIOS):
            cmd += f" --scenarios {args.scenarios}"
        if args.readme:
            cmd += f" --readme {args.readme}"
        head = RESULTS_HEAD.format(
            command=f"{cmd} --write {args.write}", date=time.strftime("%Y-%m-%d"), wall=wall,
            seeds=seeds_label(seeds),
        )  # fmt: skip
        page = head + goals(summary, rows) + "\n" + table(summary)
        Path(args.write).write_text(page + kept_sections(Path(args.write)))
        if args.readme:
            update_readme(Path(args.readme), readme_block(summary, rows, cmd))
    return 0
