"""Tune the smooth planner on TUNING seeds only (never 1000–1049, the evaluation seeds).

Run: python bench/smooth_tuning.py SCENARIO[,SCENARIO] SEEDS [NAME=VALUE ...]
e.g. python bench/smooth_tuning.py stay-approach 5,14 BRAKE_ACCEL_MPS2=1.5
     python bench/smooth_tuning.py moving-user 0-4 planner.kp_hold=5 --paper

NAME=VALUE overrides a constant of `falconryd.planner.smooth` (upper-case names) or a
config setting (dotted names); `--paper` flies the paper planner too. One line per
flight: the planner-neutral metrics, the interventions by kind, the failed checks.
Lockstep, simulated time; each flight takes ~5 s of CPU.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from falconryd.config import Config, replace
from falconryd.planner import smooth
from falconryd.sim.compare import is_evaluation_seed
from falconryd.sim.lockstep import run_scenario

SHOW = (
    "path_error_m", "stop_distance_m", "closing_speed_max_mps", "chest_margin_m",
    "interventions", "interventions_by_kind", "time_to_land_s", "speed_law_rel_err",
    "rms_jerk_mps3", "landing_error_m", "stay_overshoot_m",
)  # fmt: skip


def seeds_of(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    bad = [s for s in out if is_evaluation_seed(s)]
    if bad:
        raise SystemExit(f"seeds {bad} are evaluation seeds: tune on others")
    return out


def main(argv: list[str]) -> int:
    planners = ["smooth"] + (["paper"] if "--paper" in argv else [])
    args = [a for a in argv if a != "--paper"]
    scenarios, seeds = args[0].split(","), seeds_of(args[1])
    cfg_changes = {}
    for item in args[2:]:
        name, _, value = item.partition("=")
        if name.isupper():
            setattr(smooth, name, float(value))
        else:
            cfg_changes[name] = float(value)
    cfg = replace(Config(), **cfg_changes)
    for sc in scenarios:
        for seed in seeds:
            for pl in planners:
                with tempfile.TemporaryDirectory() as tmp:
                    r = run_scenario(sc, seed=seed, planner=pl, cfg=cfg,
                                     log_path=Path(tmp) / "f.mcap")  # fmt: skip
                m = {k: r.metrics.get(k) for k in SHOW}
                m["behind_s"] = round(r.observed.behind_s, 2)
                failed = sorted(k for k, ok in r.checks.items() if not ok)
                print(sc, seed, pl, "FAILED " + ",".join(failed) if failed else "ok",
                      json.dumps(m), flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
