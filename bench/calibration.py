"""Simulator calibration figures and cost: python3 bench/calibration.py [--plot docs/img/x.png].

Prints (a) the paper-planner replay's RMSE and lag over seeds and the STAY overshoot,
(b) the takeoff error against the recorded flights and the hover std, and the cost of
one Flapper step and of one simulated second of the World.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

import numpy as np

from falconryd.sim.calibration import (
    CLEAN_TAKEOFF,
    SIMILAR_TAKEOFFS,
    hover_positions,
    lag_s,
    paper_replay,
    recorded_hover,
    rmse_to_goal,
    takeoff_profile,
)
from falconryd.sim.flapper import Flapper
from falconryd.sim.scenarios import load_scenario
from falconryd.sim.world import World

# The recorded takeoffs are the test suite's slices (tests/data/flapper-flights/PROVENANCE.md).
os.environ.setdefault("FALCONRYD_DATA", str(Path(__file__).resolve().parents[1] / "tests" / "data"))


def step_cost_us(n: int = 50_000) -> float:
    f = Flapper(seed=1)
    f.arm(True)
    f.hl_takeoff(1.0, 2.0)
    f.step_to(3.0)
    t0 = time.perf_counter()
    f.step_to(3.0 + n * f.params.dt_s)
    return (time.perf_counter() - t0) / n * 1e6


def world_speed(seconds: float = 30.0) -> float:
    w = World(load_scenario("palm-landing"), seed=1)
    t, t0 = 0.0, time.perf_counter()
    while t < seconds:
        t = round(t + 1 / 120, 9)
        w.step_to(t)
        for s in w.mocap_samples(t):
            if s.body_id == 1:
                w.flapper.external_pose(s.position, s.quaternion)
        if abs(t - 1.0) < 1e-6:
            w.flapper.arm(True)
            w.flapper.hl_takeoff(1.0, 3.0)
    return seconds / (time.perf_counter() - t0)


def hover_std(seed: int = 2) -> tuple[np.ndarray, float, float]:
    h, real = hover_positions(seed), recorded_hover()
    return h.std(0), math.sqrt(float(h.var(0).sum())), math.sqrt(float(real.var(0).sum()))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--plot", help="write the calibration figure here")
    ap.add_argument("--seeds", type=int, default=8)
    args = ap.parse_args()
    runs = [paper_replay(s) for s in range(args.seeds)]
    rm = [rmse_to_goal(r) for r in runs]
    lg = [lag_s(r) for r in runs]
    print(f"(a) RMSE to held goal: mean {np.mean(rm):.3f} m, range {min(rm):.3f}–{max(rm):.3f}")
    print(f"(a) lag: mean {np.mean(lg):.2f} s, range {min(lg):.2f}–{max(lg):.2f}")
    st = paper_replay(0, stay_at=11.0, stay_for=6.0, t_end=17.0)
    i = int(np.argmax(st["t"] >= 11.0))
    vh = st["v"][i] / np.linalg.norm(st["v"][i])
    proj = (st["p"][i:] - st["p"][i]) @ vh
    print(
        f"(a) STAY at 11 s, speed {np.linalg.norm(st['v'][i][:2]):.2f} m/s: "
        f"past the frozen goal by {proj.max() * 100:.1f} cm, {proj[-1] * 100:.1f} cm after 6 s"
    )
    for name in (CLEAN_TAKEOFF, *SIMILAR_TAKEOFFS):
        rt, rz, sz = takeoff_profile(name)
        e = sz - rz
        print(
            f"(b) takeoff vs {name}: RMSE {math.sqrt(float((e * e).mean())) * 100:.1f} cm, "
            f"max {np.abs(e).max() * 100:.1f} cm at {rt[np.argmax(np.abs(e))]:.2f} s, "
            f"peak {sz.max():.3f} vs {rz.max():.3f} m"
        )
    ax_std, s3, r3 = hover_std()
    print(
        f"(b) hover std per axis {np.round(ax_std * 100, 2)} cm, 3-D {s3 * 100:.2f} cm "
        f"(recorded {r3 * 100:.2f} cm)"
    )
    print(
        f"cost: Flapper step {step_cost_us():.1f} µs (500 Hz); World {world_speed():.0f}× real "
        "time with 120 Hz mocap and pose forwarding"
    )
    if args.plot:
        plot(args.plot, runs[0], st)


def plot(path: str, run: dict, stay: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 3, figsize=(15, 4.2))
    ax = axs[0]
    for k, name in enumerate((CLEAN_TAKEOFF, *SIMILAR_TAKEOFFS)):
        rt, rz, sz = takeoff_profile(name)
        ax.plot(
            rt,
            rz,
            color="0.6" if k else "k",
            lw=1 if k else 1.8,
            label="recorded" if k < 2 else None,
        )
        if k == 0:
            ax.plot(rt, sz, color="tab:red", lw=1.8, label="simulated")
    ax.set(
        xlabel="time since takeoff command (s)",
        ylabel="z (m)",
        title="High-level takeoff to 1.0 m in 3 s",
    )
    ax.legend()
    ax = axs[1]
    m = run["approach"]
    t = run["t"][m] - run["t"][m][0]
    ax.step(t, run["goal"][m, 0], where="post", color="tab:blue", lw=1, label="goal x (held 0.1 s)")
    ax.plot(t, run["p"][m, 0], color="tab:red", label="drone x")
    ax.set(
        xlabel="time since approach start (s)",
        ylabel="x (m)",
        title=f"Paper planner replay: RMSE {rmse_to_goal(run):.3f} m, lag {lag_s(run):.2f} s",
    )
    ax.legend()
    ax = axs[2]
    ax.plot(t, np.linalg.norm(run["v"][m][:, :2], axis=1), color="tab:purple")
    ax.set(
        xlabel="time since approach start (s)",
        ylabel="XY speed (m/s)",
        title="Speed: ripple at the 10 Hz goal update",
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
