"""Where a flight's path error (docs/metrics.md) comes from: the drone against the common
ideal path over time, for one lockstep flight of each planner.

Run: python bench/planner_path_error.py SCENARIO SEED [--every S] [--window T0-T1] [--smooth]
     [NAME=VALUE ...]
e.g. python bench/planner_path_error.py turn-away 2001 --every 0.5

Per planner: one line every S seconds (default 0.5) of the APPROACH grid — time, flight state,
the drone's and the ideal path's position, their distance, the drone's bearing from the
user's facing (cos) and its horizontal distance from the chest — and then the share of the
squared error per second of the flight, so the phase that makes the error shows, and its
integral over the APPROACH time (the RMS is that over the planner's own APPROACH time). NAME=VALUE
overrides a constant of `falconryd.planner.smooth`. Tuning seeds only (not 1000–1049).
Lockstep, simulated time.
"""

from __future__ import annotations

import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from falconryd.flightlog import metrics as fm
from falconryd.flightlog.reader import load_log
from falconryd.planner import smooth
from falconryd.planner.domains import facing_cos
from falconryd.sim.compare import is_evaluation_seed
from falconryd.sim.lockstep import run_scenario


def profile(
    scenario: str, seed: int, planner: str, every: float, window: tuple[float, float]
) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "f.mcap"
        r = run_scenario(scenario, seed=seed, planner=planner, log_path=path, log_detail="battery")
        log = load_log(path)
        cfg, _ = fm.config_of(log)
        cfg = fm.with_user(log, cfg)
        v = fm._View(log, cfg, fm.APPROACH_STATES, fm.STAY_STATES, fm.LANDED_STATES,
                     fm.GROUND_STATES)  # fmt: skip
        ideal = fm._ideal_path(v)
    assert ideal is not None
    g = v.grid
    m = v.approach_mask(g) & np.all(np.isfinite(ideal), axis=1) & np.all(np.isfinite(v.gp), axis=1)
    e = np.linalg.norm(v.gp - ideal, axis=1)
    chest, facing = v.at(v.chest, g), v.facing_at(g)
    print(f"# {scenario} {seed} {planner}: path error {r.metrics.get('path_error_m')}, "
          f"time to land {r.metrics.get('time_to_land_s')}")  # fmt: skip
    last = -math.inf
    for i in np.flatnonzero(m):
        if g[i] - last < every - 1e-9 or not window[0] <= g[i] <= window[1]:
            continue
        last = g[i]
        f = None if facing is None else facing[i]
        row = {
            "t": round(float(g[i]), 2), "state": v.g_state[i],
            "drone": np.round(v.gp[i], 2).tolist(), "ideal": np.round(ideal[i], 2).tolist(),
            "chest": np.round(chest[i][:2], 2).tolist(),
            "err": round(float(e[i]), 3), "cos": round(facing_cos(v.gp[i], chest[i], f), 2),
            "r": round(float(np.hypot(*(v.gp[i] - chest[i])[:2])), 2),
        }  # fmt: skip
        print(json.dumps(row))
    total = float(np.sum(e[m] ** 2))
    dt = float(g[1] - g[0]) if len(g) > 1 else 0.0
    print(f"# approach {m.sum() * dt:.1f} s, integral of the squared error {total * dt:.2f} m²·s")
    secs = np.floor(g[m]).astype(int)
    share = {int(s): round(float(np.sum(e[m][secs == s] ** 2)) / total, 3) for s in np.unique(secs)}
    print("# share of the squared error per second:", json.dumps(share))


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print(__doc__)
        return 2
    scenario, seed = argv[0], int(argv[1])
    if is_evaluation_seed(seed):
        raise SystemExit(f"seed {seed} is an evaluation seed: profile on others")
    every = 0.5
    rest = argv[2:]
    window = (-math.inf, math.inf)
    if "--window" in rest:
        k = rest.index("--window")
        lo, _, hi = rest[k + 1].partition("-")
        window = (float(lo), float(hi))
        rest = rest[:k] + rest[k + 2 :]
    if "--every" in rest:
        k = rest.index("--every")
        every = float(rest[k + 1])
        rest = rest[:k] + rest[k + 2 :]
    planners = ["smooth", "paper"]
    if "--smooth" in rest:
        planners, rest = ["smooth"], [a for a in rest if a != "--smooth"]
    for item in rest:
        name, _, value = item.partition("=")
        setattr(smooth, name, float(value))
    for pl in planners:
        profile(scenario, seed, pl, every, window)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
