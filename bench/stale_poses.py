"""Stale and bunched mocap poses in lockstep: what the drone truly does (issue 10, items 1, 2).

Flies `palm-landing` on both backends with an extra mocap fault from take-off on —
`mocap_latency` (extra_s, jitter 20 % of it) or `mocap_bunched` (frames held and released
together every period_s, a starved receiver) — and measures from the world's truth, at
every event of the run: the peak true speed, the peak height, how far outside the fence,
the closest the drone came to the chest, and which of the monitor's faults fired.

    nice -n 19 python bench/stale_poses.py --seeds 0-3                # the fault from 1 s on
    nice -n 19 python bench/stale_poses.py --seeds 0-4 --fault-t 10   # from mid-approach on
    nice -n 19 python bench/stale_poses.py --seeds 0-19 --cases lat250,bunch200 --backends mavlink

From `--fault-t 0` the latency is the link's from its first frame on: the daemon cannot
tell it from the link's own (NatNet shares no clock with it), so nothing is compensated.

Lockstep: simulated time, deterministic for a seed; the CPU it takes is all it costs
(≈ 3 s a flight on this 2-core machine under load). Run it before and after a change
(`git stash`, or two worktrees) to get the before → after table.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from collections import Counter
from typing import Any

import numpy as np

from falconryd.config import Config
from falconryd.sim.lockstep import Lockstep
from falconryd.sim.scenarios import build_scenario, load_scenario

# The filter's own clamps (every flight has some): not failsafe faults.
FILTER_KINDS = {"speed", "accel", "fence", "keep_out", "fallback", "conflict"}
CASES: dict[str, list[dict[str, Any]]] = {
    "clean": [],
    **{
        f"lat{ms}": [{"kind": "mocap_latency", "extra_s": ms / 1000, "jitter_s": ms / 5000}]
        for ms in (50, 100, 150, 250)
    },
    **{f"bunch{ms}": [{"kind": "mocap_bunched", "period_s": ms / 1000}] for ms in (100, 200)},
}


def fly(case: str, backend: str, seed: int, fault_t: float = 1.0) -> dict[str, Any]:
    """One flight of `case`, its fault from `fault_t` on; the truth's figures and the faults
    that fired."""
    base = load_scenario("palm-landing")
    raw = {**base.raw, "faults": [{**f, "t": fault_t} for f in CASES[case]]}
    sc = build_scenario(raw, f"palm-landing+{case}", None)
    cfg = Config()
    ls = Lockstep(sc, seed=seed, backend=backend, log_detail="memory", cfg=cfg)  # type: ignore[arg-type]
    fmin = np.array(cfg.safety.fence.min_m, dtype=float)
    fmax = np.array(cfg.safety.fence.max_m, dtype=float)
    w = ls.world
    v_peak = z_peak = out_peak = 0.0
    chest_min = math.inf
    ls.begin()
    while ls.step():
        f = w.flapper
        if f.pz < 0.05:
            continue  # on the floor: nothing to judge
        p = np.array(f.position, dtype=float)
        v_peak = max(v_peak, float(np.linalg.norm(f.velocity)))
        z_peak = max(z_peak, f.pz)
        out_peak = max(out_peak, float(np.max(np.maximum(fmin - p, p - fmax).clip(min=0.0))))
        chest_min = min(chest_min, float(np.linalg.norm(p - np.array(w.human.chest_position))))
    r = ls.finish()
    faults = Counter(
        e["intervention"]
        for e in r.events
        if e.get("kind") == "safety" and e["intervention"] not in FILTER_KINDS
    )
    return {
        "case": case, "backend": backend, "seed": seed, "v_peak": v_peak, "z_peak": z_peak,
        "fence_out": out_peak, "chest_min": chest_min,
        "violations": len(r.metrics.get("violations") or ()),
        "final": r.final_state, "passed": r.passed, "faults": dict(faults),
    }  # fmt: skip


def seeds_arg(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-3", help="e.g. 0-19 or 0,3,5")
    ap.add_argument("--cases", default=",".join(CASES), help=f"of {', '.join(CASES)}")
    ap.add_argument("--backends", default="crazyradio,mavlink")
    ap.add_argument("--fault-t", type=float, default=1.0,
                    help="when the fault begins (s; the operator starts at 2 s). From 0 the "
                         "latency is the link's from the first frame on: the daemon cannot "
                         "tell it from the link's own")  # fmt: skip
    a = ap.parse_args()
    logging.disable(logging.WARNING)  # the flights' own journal lines
    cfg = Config()
    v_cap = cfg.safety.v_max_mps
    print(f"v_max {v_cap} m/s, fence top {cfg.safety.fence.max_m[2]} m, keep-out "
          f"{cfg.safety.keep_out_radius_m} m")  # fmt: skip
    print(f"{'backend':10} {'case':9} {'seed':>4} {'v_peak':>6} {'z_peak':>6} {'fence+':>6} "
          f"{'chest':>5} {'viol':>4} {'final':16} pass faults")  # fmt: skip
    summary: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for backend in a.backends.split(","):
        for case in a.cases.split(","):
            if case not in CASES:
                raise SystemExit(f"unknown case {case!r}: one of {', '.join(CASES)}")
            for seed in seeds_arg(a.seeds):
                t0 = time.process_time()
                row = fly(case, backend, seed, a.fault_t)
                summary.setdefault((backend, case), []).append(row)
                faults = " ".join(f"{k}×{n}" for k, n in sorted(row["faults"].items()))
                print(f"{backend:10} {case:9} {seed:4d} {row['v_peak']:6.2f} {row['z_peak']:6.2f} "
                      f"{row['fence_out']:6.2f} {row['chest_min']:5.2f} {row['violations']!s:>4} "
                      f"{row['final']:16} {'yes' if row['passed'] else 'NO ':3}  {faults}"
                      f"  ({time.process_time() - t0:.1f} s cpu)", flush=True)  # fmt: skip
    print("\nsummary (worst over seeds; over-cap: flights with true speed > v_max + 0.3 m/s)")
    print(f"{'backend':10} {'case':9} {'n':>3} {'v_peak':>6} {'z_peak':>6} {'fence+':>6} "
          f"{'chest':>5} {'over-cap':>8} {'passed':>6}")  # fmt: skip
    for (backend, case), rows in summary.items():
        over = sum(r["v_peak"] > v_cap + 0.3 for r in rows)
        print(f"{backend:10} {case:9} {len(rows):3d} {max(r['v_peak'] for r in rows):6.2f} "
              f"{max(r['z_peak'] for r in rows):6.2f} {max(r['fence_out'] for r in rows):6.2f} "
              f"{min(r['chest_min'] for r in rows):5.2f} {over:8d} "
              f"{sum(r['passed'] for r in rows):3d}/{len(rows)}")  # fmt: skip


if __name__ == "__main__":
    main()
