"""Calibration runs of the simulated Flapper against the paper and the real flights.

`paper_replay` is an equivalent of `planner/paper.py` reduced to what matters for
calibration (paper eq. 6 and §V-B2): every Δt = 0.1 s the goal is the measured drone
position plus k'·(target − drone), k' = 0.2 (0.5 within 0.3 m of the target), sent as
a position setpoint and held; the target is 0.15 m above the palm (the authors then
land with the high-level commander); yaw toward the chest; the firmware gains the
authors set (posCtlPid.xKp = yKp = 1.0, xKd = yKd = 0.1). `rmse_to_goal` and `lag_s`
follow docs/metrics.md. `takeoff_profile` flies the recorded takeoff command of a real
flight. Used by tests/test_calibration.py and bench/calibration.py.
"""

from __future__ import annotations

import math

import numpy as np

from falconryd.geometry import quat_yaw, yaw_towards
from falconryd.sim.flapper import Flapper
from falconryd.sim.recorded import load_flight
from falconryd.sim.scenarios import load_scenario
from falconryd.sim.world import World

AUTHORS_GAINS = {
    "posCtlPid.xKp": 1.0,
    "posCtlPid.yKp": 1.0,
    "posCtlPid.xKd": 0.1,
    "posCtlPid.yKd": 0.1,
}
CLEAN_TAKEOFF = "2025-02-28-13-49-18"  # README: clean takeoff–hover–land at ~1.0 m
SIMILAR_TAKEOFFS = (
    "2025-02-27-16-07-24",
    "2025-02-27-16-08-54",
    "2025-02-28-14-02-07-check-yaw-stability",
)


def paper_replay(
    seed: int,
    stay_at: float | None = None,
    stay_for: float = 3.0,
    t_start: float = 9.0,
    t_end: float = 40.0,
) -> dict[str, np.ndarray]:
    """Fly the palm-landing scenario with the paper's stepped goal; log at 100 Hz."""
    w = World(load_scenario("palm-landing"), seed=seed, randomize=False)
    f = w.flapper
    for name, value in AUTHORS_GAINS.items():
        f.set_param(name, value)
    dt, k, k_near, near = 0.1, 0.2, 0.5, 0.3
    t, goal, yaw, mode = 0.0, None, 0.0, None
    meas = f.position
    rows = []
    k_tick = 0
    while t < t_end:
        t = round(t + 0.01, 9)
        w.step_to(t)
        s = {x.body_id: x for x in w.mocap_samples(t)}
        if 1 in s:
            f.external_pose(s[1].position, s[1].quaternion)
            meas = s[1].position
        if abs(t - 2.0) < 1e-9:
            f.arm(True)
            f.hl_takeoff(1.0, 3.0)
        if t >= t_start - 1e-9 and round((t - t_start) / dt, 6) >= k_tick:
            k_tick += 1
            target = s[2].position + np.array([0.0, 0.0, 0.15])
            if stay_at is not None and stay_at <= t < stay_at + stay_for:
                if mode != "stay":
                    goal = meas.copy()  # STAY: hold where the drone is (paper §V-C)
                mode = "stay"
            else:
                mode = "approach"
                rel = target - meas
                if math.hypot(rel[0], rel[1]) < 0.05:
                    break  # the authors' code lands from here
                goal = meas + (k_near if np.linalg.norm(rel) < near else k) * rel
            yaw = math.degrees(yaw_towards(meas, s[3].position))
        if goal is not None:
            f.setpoint_position(float(goal[0]), float(goal[1]), float(goal[2]), yaw)
            rows.append((t, *f.position, *goal, mode == "approach", *f.velocity))
    a = np.array(rows, dtype=float)
    return {"t": a[:, 0], "p": a[:, 1:4], "goal": a[:, 4:7], "approach": a[:, 7] > 0.5,
            "v": a[:, 8:11]}  # fmt: skip


def rmse_to_goal(r: dict[str, np.ndarray]) -> float:
    m = r["approach"]
    e = r["p"][m] - r["goal"][m]
    return math.sqrt(float((e * e).sum(1).mean()))


def lag_s(r: dict[str, np.ndarray]) -> float:
    """τ* = argmin over τ ∈ [0, 2] s of mean ‖p(t) − p_ref(t − τ)‖², 10 ms steps."""
    m = r["approach"]
    t, p, g = r["t"][m], r["p"][m], r["goal"][m]
    best, best_c = 0.0, math.inf
    for tau in np.arange(0.0, 2.0 + 1e-9, 0.01):
        ok = t - tau >= t[0]
        # The goal is held between updates: sample it with "previous" interpolation.
        idx = np.searchsorted(t, t[ok] - tau, side="right") - 1
        c = float(((p[ok] - g[idx]) ** 2).sum(1).mean())
        if c < best_c:
            best, best_c = float(tau), c
    return best


def takeoff_profile(name: str, seed: int = 0, horizon: float = 4.0):
    """(t, recorded z, simulated z) from the takeoff command of a recorded flight."""
    fl = load_flight(name)
    tc = fl.event_time("command", "takeoff")
    assert tc is not None
    tr = fl.tracks["flapper"]
    p0 = tr.position_at(tc)
    yaw = quat_yaw(tr.quaternion[int(np.searchsorted(tr.t, tc))])
    f = Flapper(seed=seed, position=p0, yaw=yaw)
    floor = float(p0[2])  # the markers sit above the floor
    f.set_support(lambda x, y: floor)
    for name_, value in AUTHORS_GAINS.items():
        f.set_param(name_, value)
    rng = np.random.default_rng(seed)
    f.arm(True)
    assert f.hl_takeoff(1.0, 3.0)
    ts, zs = [0.0], [f.pz]
    t = 0.0
    while t < horizon:
        t = round(t + 0.01, 9)
        f.step_to(t)
        f.external_pose(f.position + rng.normal(0.0, 0.0005, 3), f.quaternion)
        ts.append(t)
        zs.append(f.pz)
    m = (tr.t >= tc) & (tr.t <= tc + horizon)
    rt = tr.t[m] - tc
    return rt, tr.position[m, 2], np.interp(rt, ts, zs)


def hover_positions(seed: int = 2, until_s: float = 18.0, after_s: float = 8.0) -> np.ndarray:
    """True drone positions in a high-level hover at 1.0 m (authors' gains, mocap noise on).

    Takeoff at 1 s over 3 s, mocap fed back at 100 Hz; the samples after `after_s`.
    """
    w = World(load_scenario("palm-landing"), seed=seed)
    f = w.flapper
    for name, value in AUTHORS_GAINS.items():
        f.set_param(name, value)
    t, hover = 0.0, []
    while t < until_s:
        t = round(t + 0.01, 9)
        w.step_to(t)
        for s in w.mocap_samples(t):
            if s.body_id == 1:
                f.external_pose(s.position, s.quaternion)
        if abs(t - 1.0) < 1e-9:
            f.arm(True)
            f.hl_takeoff(1.0, 3.0)
        if t > after_s:
            hover.append(f.position)
    return np.array(hover)


def recorded_hover(name: str = CLEAN_TAKEOFF, t0: float = 80.0, t1: float = 88.0) -> np.ndarray:
    """The recorded flight's drone positions during its hover window."""
    tr = load_flight(name).tracks["flapper"]
    return tr.position[(tr.t > t0) & (tr.t < t1)]
