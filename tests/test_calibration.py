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
definitions: `docs/metrics.md`.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from _data import flight_csv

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

pytestmark = pytest.mark.battery  # long: -m 'not battery' for a quick run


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


def test_b_takeoff_follows_the_recorded_flight() -> None:
    rt, rz, sz = takeoff_profile(flight_csv(CLEAN_TAKEOFF))
    e = sz - rz
    assert math.sqrt(float((e * e).mean())) < 0.04
    assert float(np.abs(e).max()) < 0.10
    late = rt > 2.8  # arrival and the small overshoot above 1.0 m
    assert float(np.abs(e[late]).max()) < 0.03
    assert abs(sz.max() - rz.max()) < 0.03
    for name in SIMILAR_TAKEOFFS:
        _rt, rz2, sz2 = takeoff_profile(flight_csv(name))
        assert math.sqrt(float(((sz2 - rz2) ** 2).mean())) < 0.05, name


def test_b_hover_std_with_mocap_noise() -> None:
    h = hover_positions(seed=2)
    std3 = math.sqrt(float(h.var(0).sum()))
    assert 0.01 <= std3 <= 0.05
    assert np.all(h.std(0) < 0.05)
    # The recorded clean hover for comparison (README: std ≈ 1 cm per axis).
    real = recorded_hover(flight_csv(CLEAN_TAKEOFF))
    real3 = math.sqrt(float(real.var(0).sum()))
    assert 0.5 * real3 < std3 < 2.5 * real3
