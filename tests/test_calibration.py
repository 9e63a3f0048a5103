"""Calibration of the simulated Flapper against the paper and the real flights (issue 5 §1).

(a) The paper's planner replayed on the sim in the paper's scenario (user standing,
    arm stretched, drone ~2.5 m away) gives what the paper measured on hardware:
    RMSE to the held goal 0.17 ± 0.05 m, lag 1.0 ± 0.3 s, an overshoot after a STAY.
(b) The high-level takeoff to 1.0 m in 3 s follows the recorded z(t) within a few
    cm, and the hover position std is 1–5 cm with mocap noise on.

The replay is an equivalent of `planner/paper.py` reduced to what matters here
(paper eq. 6 and §V-B2): every Δt = 0.1 s the goal is the measured drone position
plus k'·(target − drone), k' = 0.2 (0.5 within 0.3 m of the target), sent as a
position setpoint and held; the target is 0.15 m above the palm (the authors then
land with the high-level commander); yaw toward the chest. Firmware gains as
the authors set them (posCtlPid.xKp = yKp = 1.0, xKd = yKd = 0.1). Metric
definitions: DESIGN §8.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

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


@pytest.fixture(scope="module")
def replays() -> list[dict[str, np.ndarray]]:
    return [paper_replay(seed) for seed in range(4)]


def test_a_paper_planner_rmse_and_lag(replays) -> None:
    rmses = [rmse_to_goal(r) for r in replays]
    lags = [lag_s(r) for r in replays]
    # The paper: RMSE 0.1695 m, lag ≈ 1.0 s (ten times Δt).
    assert all(0.12 <= x <= 0.22 for x in rmses), rmses
    assert abs(float(np.mean(lags)) - 1.0) <= 0.3, lags
    assert all(0.6 <= x <= 1.6 for x in lags), lags
    # The drone really got there (the authors' land-from-here condition was met).
    assert all(r["approach"][-1] for r in replays)


def test_a_goal_steps_make_speed_ripple_at_the_update_rate(replays) -> None:
    """The 10 Hz goal steps show as a peak in the speed spectrum (paper §V-A2 'oscillated')."""
    r = replays[0]
    speed = np.linalg.norm(r["v"][r["approach"]][:800, :2], axis=1)
    x = speed - speed.mean()
    spec = np.abs(np.fft.rfft(x * np.hanning(len(x)))) ** 2
    freqs = np.fft.rfftfreq(len(x), 0.01)

    def density(lo: float, hi: float) -> float:
        return float(spec[(freqs >= lo) & (freqs < hi)].mean())

    peak = density(9.5, 10.5)
    assert peak > 4 * density(6.5, 9.0)
    assert peak > 4 * density(11.0, 14.0)


def test_a_overshoot_after_stay() -> None:
    t_s = 11.0
    r = paper_replay(0, stay_at=t_s, stay_for=6.0, t_end=17.0)
    i = int(np.argmax(r["t"] >= t_s))
    v = r["v"][i]
    assert np.linalg.norm(v[:2]) > 0.15  # it was moving when the user bent the arm
    vh = v / np.linalg.norm(v)
    m = (r["t"] >= t_s) & (r["t"] < t_s + 6.0)
    proj = (r["p"][m] - r["p"][i]) @ vh
    # The goal froze at p(t_s); the drone goes past it (inertia, position-only loop) ...
    assert 0.01 < proj.max() < 0.15
    # ... and swings back toward it.
    assert proj[-1] < proj.max() - 0.003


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


def test_b_takeoff_follows_the_recorded_flight(shared_data) -> None:
    rt, rz, sz = takeoff_profile(CLEAN_TAKEOFF)
    e = sz - rz
    assert math.sqrt(float((e * e).mean())) < 0.04
    assert float(np.abs(e).max()) < 0.10
    late = rt > 2.8  # arrival and the small overshoot above 1.0 m
    assert float(np.abs(e[late]).max()) < 0.03
    assert abs(sz.max() - rz.max()) < 0.03
    for name in SIMILAR_TAKEOFFS:
        _rt, rz2, sz2 = takeoff_profile(name)
        assert math.sqrt(float(((sz2 - rz2) ** 2).mean())) < 0.05, name


def test_b_hover_std_with_mocap_noise(shared_data) -> None:
    w = World(load_scenario("palm-landing"), seed=2)
    f = w.flapper
    for name, value in AUTHORS_GAINS.items():
        f.set_param(name, value)
    t, hover = 0.0, []
    while t < 18.0:
        t = round(t + 0.01, 9)
        w.step_to(t)
        for s in w.mocap_samples(t):
            if s.body_id == 1:
                f.external_pose(s.position, s.quaternion)
        if abs(t - 1.0) < 1e-9:
            f.arm(True)
            f.hl_takeoff(1.0, 3.0)
        if t > 8.0:
            hover.append(f.position)
    h = np.array(hover)
    std3 = math.sqrt(float(h.var(0).sum()))
    assert 0.01 <= std3 <= 0.05
    assert np.all(h.std(0) < 0.05)
    # The recorded clean hover for comparison (README: std ≈ 1 cm per axis).
    tr = load_flight(CLEAN_TAKEOFF).tracks["flapper"]
    real = tr.position[(tr.t > 80.0) & (tr.t < 88.0)]
    real3 = math.sqrt(float(real.var(0).sum()))
    assert 0.5 * real3 < std3 < 2.5 * real3
