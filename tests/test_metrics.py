"""The metrics (docs/metrics.md) on synthetic logs whose answers are known in closed form."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from _synthlog import write_log

from falconryd.config import Config, replace, to_mapping
from falconryd.flightlog.metrics import KEYS, compute_metrics, key_times, planned_speed
from falconryd.flightlog.reader import load_log
from falconryd.planner.domains import Domain, Geometry


def ref(t: float) -> tuple[float, float, float]:
    return (2.5 - 0.4 * t + 0.1 * math.sin(1.3 * t), 0.3 * math.sin(0.7 * t), 1.0 + 0.05 * t)


def ref_v(t: float) -> tuple[float, float, float]:
    return (-0.4 + 0.13 * math.cos(1.3 * t), 0.21 * math.cos(0.7 * t), 0.05)


def test_lag_of_a_copy_delayed_by_0_73_s(tmp_path: Path) -> None:
    lag = 0.73
    path = write_log(
        tmp_path / "lag.mcap",
        duration=8.0,
        drone=lambda t: ref(t - lag),
        drone_vel=lambda t: ref_v(t - lag),
        reference=ref,
        reference_v=ref_v,
        states=[(0.0, "hover"), (1.0, "approach")],
        d=lambda t: 0.6,
    )
    m = compute_metrics(path)
    assert m["lag_s"] == pytest.approx(lag, abs=0.01)
    # RMSE: the delay's own error, integrated densely here over the APPROACH span [1, 8]
    ts = np.linspace(1.0, 8.0, 70001)
    e = np.array([np.subtract(ref(t - lag), ref(t)) for t in ts])
    want = math.sqrt(np.mean(np.sum(e * e, axis=1)))
    assert m["rmse_m"] == pytest.approx(want, abs=2e-3)
    assert m["approach_onset_s"] == pytest.approx(1.0)
    assert m["source"] == "truth"
    assert set(KEYS) <= set(m)
    json.dumps(m)  # JSON-able as it is


def test_lag_of_the_paper_planners_held_goal(tmp_path: Path) -> None:
    """Paper planner: the goal is held between 10 Hz updates; the copy lags it by 1.0 s."""

    def held(t: float) -> tuple[float, float, float]:
        return ref(math.floor(t * 10 + 1e-9) / 10)

    path = write_log(
        tmp_path / "paper.mcap",
        duration=8.0,
        drone=lambda t: held(t - 1.0),
        reference=held,
        ref_hz=10.0,
        planner="paper",
        d=lambda t: 0.6,
    )
    m = compute_metrics(path)
    assert m["planner"] == "paper"
    assert m["lag_s"] == pytest.approx(1.0, abs=0.01)


def test_rmse_of_a_constant_offset_is_its_length(tmp_path: Path) -> None:
    path = write_log(
        tmp_path / "off.mcap",
        duration=5.0,
        drone=lambda t: np.add(ref(t), (0.0, 0.0, 0.05)),  # across the motion: no lag
        drone_vel=ref_v,
        reference=ref,
        reference_v=ref_v,
        d=lambda t: 0.6,
    )
    m = compute_metrics(path)
    assert m["rmse_m"] == pytest.approx(0.05, abs=5e-4)
    assert m["lag_s"] == pytest.approx(0.0, abs=0.011)


def _rippled(f_hz: float, amp: float):
    def pos(t: float):
        return (0.5 * t - amp / (2 * math.pi * f_hz) * math.cos(2 * math.pi * f_hz * t), 0, 1.0)

    def vel(t: float):
        return (0.5 + amp * math.sin(2 * math.pi * f_hz * t), 0, 0)

    return pos, vel


@pytest.mark.parametrize(("f_hz", "in_band"), [(10.0, True), (2.0, False)])
def test_speed_ripple_of_known_rms(tmp_path: Path, f_hz: float, in_band: bool) -> None:
    pos, vel = _rippled(f_hz, 0.06)
    path = write_log(
        tmp_path / "ripple.mcap",
        duration=6.0,
        drone=lambda t: np.add(pos(t), (-3.0, 0.0, 0.0)),
        drone_vel=vel,
        chest=lambda t: (5.0, 0.0, 1.3),
        palm=lambda t: (4.4, 0.0, 1.0),
        d=lambda t: 0.6,
    )
    m = compute_metrics(path)
    assert m["ripple_mps"] == pytest.approx(0.06 / math.sqrt(2), rel=0.03)
    if in_band:
        assert m["ripple_band_share"] > 0.9
    else:
        assert m["ripple_band_share"] < 0.1


def test_steady_speed_has_no_ripple(tmp_path: Path) -> None:
    path = write_log(
        tmp_path / "steady.mcap",
        duration=6.0,
        drone=lambda t: (-3.0 + 0.5 * t, 0.0, 1.0),
        drone_vel=lambda t: (0.5, 0.0, 0.0),
        chest=lambda t: (5.0, 0.0, 1.3),
        d=lambda t: 0.6,
    )
    assert compute_metrics(path)["ripple_mps"] == pytest.approx(0.0, abs=1e-6)


def _overshoot_track(t_s: float):
    """Approach at +x; after t_s: proj = 0.06 sin(πτ/0.4) for τ ≤ 0.2, then
    0.02 + 0.04 exp(-(τ-0.2)/0.2). Peak 0.06, final 0.02 → overshoot 0.04;
    |proj − final| ≤ 0.02 from τ = 0.2 + 0.2 ln 2 on."""
    v0 = 0.06 * math.pi / 0.4

    def proj(tau: float) -> float:
        if tau <= 0:
            return v0 * tau
        if tau <= 0.2:
            return 0.06 * math.sin(math.pi * tau / 0.4)
        return 0.02 + 0.04 * math.exp(-(tau - 0.2) / 0.2)

    def dproj(tau: float) -> float:
        if tau <= 0:
            return v0
        if tau <= 0.2:
            return 0.06 * math.pi / 0.4 * math.cos(math.pi * tau / 0.4)
        return -0.2 * math.exp(-(tau - 0.2) / 0.2)

    return (lambda t: (1.5 + proj(t - t_s), 0.5, 1.0)), (lambda t: (dproj(t - t_s), 0.0, 0.0))


def test_stay_overshoot_and_settling(tmp_path: Path) -> None:
    pos, vel = _overshoot_track(3.0)
    path = write_log(
        tmp_path / "stay.mcap",
        duration=6.0,
        drone=pos,
        drone_vel=vel,
        states=[(0.0, "approach"), (3.0, "stay")],
        d=lambda t: 0.6 if t < 2.95 else 0.2,
    )
    m = compute_metrics(path)
    assert m["stay_overshoot_m"] == pytest.approx(0.04, abs=1e-3)
    assert m["stay_settle_s"] == pytest.approx(0.2 + 0.2 * math.log(2), abs=0.011)


def test_no_stay_no_overshoot_and_a_clean_stop_has_none(tmp_path: Path) -> None:
    path = write_log(tmp_path / "no.mcap", duration=2.0, drone=lambda t: (2, 0, 1))
    assert compute_metrics(path)["stay_overshoot_m"] is None
    path = write_log(
        tmp_path / "clean.mcap",
        duration=5.0,
        drone=lambda t: (2.0 - 0.3 * min(t, 2.0), 0.5, 1.0),
        drone_vel=lambda t: (-0.3 if t < 2.0 else 0.0, 0, 0),
        states=[(0.0, "approach"), (2.0, "stay")],
    )
    m = compute_metrics(path)
    assert m["stay_overshoot_m"] == pytest.approx(0.0, abs=1e-9)
    assert m["stay_settle_s"] == pytest.approx(0.0, abs=1e-9)


def test_violations_of_each_kind(tmp_path: Path) -> None:
    def drone(t: float):
        if t < 2.0:  # passes 0.40 m in front of the chest at t = 1
            return (0.40, 1.0 - t, 1.3)
        if t < 3.0:  # 1.2 m/s dash (above v_max = 1.0)
            return (0.40 + 1.2 * (t - 2.0), -1.0, 1.3)
        return (1.6 + 0.0 * t, -1.0, min(2.5 + 0.1 * (t - 3.0) * 2, 2.7))  # climbs above the fence

    def vel(t: float):
        if t < 2.0:
            return (0.0, -1.0, 0.0)  # exactly v_max: not a violation
        if t < 3.0:
            return (1.2, 0.0, 0.0)
        return (0.0, 0.0, 0.2 if t < 4.0 else 0.0)

    path = write_log(
        tmp_path / "viol.mcap",
        duration=6.0,
        drone=drone,
        drone_vel=vel,
        states=[(0.0, "approach"), (5.5, "landed")],
    )
    m = compute_metrics(path)
    kinds = [(v["kind"], v["t"], v["value"]) for v in m["violations"]]
    keep_out = [k for k in kinds if k[0] == "keep_out"]
    assert len(keep_out) == 1
    # inside 0.45 m while |1 - t| < sqrt(0.45² - 0.40²)
    assert keep_out[0][1] == pytest.approx(1.0 - math.sqrt(0.45**2 - 0.40**2), abs=0.011)
    assert keep_out[0][2] == pytest.approx(0.40, abs=1e-3)
    speed = [k for k in kinds if k[0] == "speed"]
    assert len(speed) == 1 and speed[0][1] == pytest.approx(2.0) and speed[0][2] == 1.2
    fence = [k for k in kinds if k[0] == "fence"]
    assert len(fence) == 1
    assert fence[0][1] == pytest.approx(3.01, abs=0.011)
    assert fence[0][2] == pytest.approx(0.2, abs=1e-3)  # at most 2.7 m, fence top 2.5 m
    assert m["min_chest_distance_m"] == pytest.approx(0.40, abs=1e-3)
    assert not m["landing_success"]


def test_reported_times_count_from_the_run_start_or_a_given_zero(tmp_path: Path) -> None:
    """A daemon's log is on the monotonic clock: its violations, onset and touchdown are
    reported from the /run record (the start), or from `t0` (the sim's world zero)."""

    def drone(t: float):  # a 1.2 m/s dash from 2 s to 3 s (above v_max = 1.0)
        return (0.4 + 1.2 * min(max(t - 2.0, 0.0), 1.0), -1.0, 1.3)

    def vel(t: float):
        return (1.2, 0.0, 0.0) if 2.0 <= t < 3.0 else (0.0, 0.0, 0.0)

    kw = dict(duration=5.0, drone=drone, drone_vel=vel, states=[(0.0, "approach")])
    plain = compute_metrics(write_log(tmp_path / "a.mcap", **kw))
    path = write_log(tmp_path / "b.mcap", t_shift=5000.0, **kw)
    shifted = compute_metrics(path)
    assert [v["t"] for v in plain["violations"]] == [2.0]
    assert shifted["violations"] == plain["violations"]
    assert shifted["approach_onset_s"] == plain["approach_onset_s"]
    given = compute_metrics(path, t0=5001.5)  # e.g. the world's zero in `falconryd sim`
    assert [v["t"] for v in given["violations"]] == [0.5]


def test_violations_on_the_ground_do_not_count_and_clean_flight_has_none(tmp_path: Path) -> None:
    path = write_log(
        tmp_path / "ground.mcap",
        duration=4.0,
        drone=lambda t: (0.3, 0.0, 1.0) if t < 2 else (2.0, 0.0, 1.0),  # near chest on the palm
        states=[(0.0, "landed_on_palm"), (2.0, "hover")],
    )
    m = compute_metrics(path)
    # the jump at t = 2 has a huge numerical speed, but in "landed_on_palm" → uncounted
    assert [v for v in m["violations"] if v["t"] < 1.99] == []
    assert m["min_chest_distance_m"] == pytest.approx(math.hypot(2.0, 0.3), abs=1e-3)
    path = write_log(
        tmp_path / "clean.mcap",
        duration=4.0,
        drone=lambda t: (2.0 - 0.2 * t, 0.5, 1.0),
        drone_vel=lambda t: (-0.2, 0.0, 0.0),
    )
    assert compute_metrics(path)["violations"] == []


def test_the_limits_come_from_the_runs_config(tmp_path: Path) -> None:
    cfg = replace(Config(), **{"safety.v_max_mps": 1.5, "planner.v_max_mps": 1.0})
    path = write_log(
        tmp_path / "cfg.mcap",
        duration=3.0,
        drone=lambda t: (-2.0 + 1.2 * t, 0.5, 1.0),
        drone_vel=lambda t: (1.2, 0.0, 0.0),
        config=to_mapping(cfg),
    )
    assert compute_metrics(path)["violations"] == []
    assert [v["kind"] for v in compute_metrics(path, Config())["violations"]] == ["speed"]


def test_landing_error_and_time_to_land(tmp_path: Path) -> None:
    palm = (0.65, 0.1, 1.0)

    start, end = np.array([2.0, 0.1, 1.0]), np.add(palm, (0.018, 0.024, 0.02))

    def drone(t: float):
        return start + (end - start) * min(t / 4.0, 1.0)

    path = write_log(
        tmp_path / "land.mcap",
        duration=5.0,
        drone=drone,
        palm=lambda t: palm,
        states=[(0.0, "hover"), (0.5, "approach"), (4.5, "landed_on_palm")],
        d=lambda t: 0.2 if t < 1.2 else 0.65,
    )
    m = compute_metrics(path)
    assert m["landed"] is True
    assert m["landing_error_m"] == pytest.approx(0.03, abs=1e-4)
    assert m["approach_onset_s"] == pytest.approx(1.2, abs=1e-6)  # d > d_th only from 1.2 s
    assert m["time_to_land_s"] == pytest.approx(4.5 - 1.2, abs=1e-6)
    assert m["landing_success"] is True
    assert m["touchdown_s"] == pytest.approx(4.5)


def test_not_landed(tmp_path: Path) -> None:
    path = write_log(tmp_path / "nl.mcap", duration=2.0, drone=lambda t: (2, 0, 1))
    m = compute_metrics(path)
    assert m["landed"] is False and m["landing_error_m"] is None and m["time_to_land_s"] is None


@pytest.mark.parametrize("factor", [1.0, 1.2])
def test_speed_law_relative_error(tmp_path: Path, factor: float) -> None:
    """The drone flies straight at the palm, at the hover height, at `factor` × the law."""
    geo = Geometry.from_config(Config())
    chest, palm = np.array([0.0, 0.0, 1.2]), np.array([0.65, 0.0, 1.2])
    z = geo.cruise_z(chest, palm)  # 1.45: the law's d runs to the hover point
    dt, xs, vs = 0.001, [1.40], []
    for _ in range(3000):
        x = np.array([xs[-1], 0.0, z])
        v = factor * float(planned_speed(geo, x[None], chest[None], palm[None])[0][0])
        vs.append(v)
        xs.append(xs[-1] - v * dt)
    xs_a, vs_a = np.array(xs[:-1]), np.array(vs)
    ts = np.arange(len(xs_a)) * dt
    path = write_log(
        tmp_path / "law.mcap",
        duration=2.9,
        drone=lambda t: (float(np.interp(t, ts, xs_a)), 0.0, z),
        drone_vel=lambda t: (-float(np.interp(t, ts, vs_a)), 0.0, 0.0),
        chest=lambda t: chest,
        palm=lambda t: palm,
        rate_hz=200.0,
    )
    m = compute_metrics(path)
    assert m["speed_law_rel_err"] == pytest.approx(factor - 1.0, abs=0.01)


def test_planned_speed_is_the_papers_law() -> None:
    geo = Geometry.from_config(Config())
    chest, palm = np.array([0.0, 0.0, 1.3]), np.array([0.65, 0.0, 1.0])
    hover_z = geo.cruise_z(chest, palm)
    assert hover_z == pytest.approx(1.25)
    dx = np.array([2.0, 0.4, 0.25, 0.1])
    drone = np.stack([0.65 + dx, np.zeros(4), np.full(4, hover_z)], axis=1)
    speed, doms = planned_speed(geo, drone, np.tile(chest, (4, 1)), np.tile(palm, (4, 1)))
    # far: 0.5 m/s; k' = 0.2 → 2d = 0.8; within 0.3 m k' = 0.5 → 5d, capped at 1.0 → 1.0, 0.5
    assert speed == pytest.approx([0.5, 0.8, 1.0, 0.5])
    assert doms == [Domain.FAR, Domain.WEBER, Domain.WEBER, Domain.WEBER]
    behind = planned_speed(
        geo, np.array([[-1.0, 0.0, 1.25]]), chest[None], palm[None], np.array([[1.0, 0.0, 0.0]])
    )
    assert behind[1] == [Domain.AROUND] and behind[0][0] == pytest.approx(0.5)


def test_accel_jerk_tilt_and_time_to_collision(tmp_path: Path) -> None:
    a, w = 0.2, 2.0
    tilt = 0.1

    def drone(t: float):
        return (0.3, a * math.sin(w * t), 1.3)

    def vel(t: float):
        return (0.0, a * w * math.cos(w * t), 0.0)

    q = (math.sin(tilt / 2), 0.0, 0.0, math.cos(tilt / 2))
    path = write_log(
        tmp_path / "dyn.mcap",
        duration=2 * math.pi / w * 2,
        drone=drone,
        drone_vel=vel,
        drone_q=lambda t: q,
        chest=lambda t: (0.0, 0.0, 1.3),
    )
    m = compute_metrics(path)
    assert m["peak_speed_mps"] == pytest.approx(a * w, rel=1e-3)
    assert m["peak_accel_mps2"] == pytest.approx(a * w * w, rel=0.02)
    assert m["rms_jerk_mps3"] == pytest.approx(a * w**3 / math.sqrt(2), rel=0.03)
    assert m["rms_tilt_rad"] == pytest.approx(tilt, abs=1e-6)
    # the swing closes on the chest at up to ~0.13 m/s: min of d/v_r over the closing samples
    ts = np.linspace(0, 2 * math.pi / w * 2, 20001)
    y = a * np.sin(w * ts)
    vy = a * w * np.cos(w * ts)
    dist = np.hypot(0.3, y)
    closing = -(y * vy) / dist
    ok = closing > 0.05
    assert m["min_ttc_s"] == pytest.approx(float(np.min(dist[ok] / closing[ok])), rel=0.02)


def test_straight_at_the_chest_time_to_collision(tmp_path: Path) -> None:
    path = write_log(
        tmp_path / "ttc.mcap",
        duration=2.4,
        drone=lambda t: (2.0 - 0.5 * t, 0.0, 1.3),
        drone_vel=lambda t: (-0.5, 0.0, 0.0),
        chest=lambda t: (0.0, 0.0, 1.3),
    )
    m = compute_metrics(path)
    assert m["min_chest_distance_m"] == pytest.approx(0.8, abs=1e-3)
    assert m["min_ttc_s"] == pytest.approx(0.8 / 0.5, abs=0.02)


def test_scene_is_used_without_truth(tmp_path: Path) -> None:
    args = dict(
        duration=4.0,
        drone=lambda t: np.add(ref(t - 0.4), (0.0, 0.02, 0.0)),
        drone_vel=lambda t: ref_v(t - 0.4),
        reference=ref,
        reference_v=ref_v,
        d=lambda t: 0.6,
    )
    a = compute_metrics(write_log(tmp_path / "t.mcap", truth=True, **args))
    b = compute_metrics(write_log(tmp_path / "s.mcap", truth=False, **args))
    assert b["source"] == "scene" and a["source"] == "truth"
    for k in ("rmse_m", "lag_s", "ripple_mps", "min_chest_distance_m", "peak_speed_mps"):
        assert a[k] == b[k], k


def test_ideal_path_rmse_is_zero_for_a_drone_that_flies_it(tmp_path: Path) -> None:
    """A drone that flies the geometry's path at its law (static user) scores ~0;
    one 0.1 m to the side of it does not."""
    geo = Geometry.from_config(Config())
    chest, palm = np.array([0.0, 0.0, 1.3]), np.array([0.65, 0.2, 1.0])
    x = np.array([2.4, -0.6, 1.0])
    xs = []
    for _ in range(801):
        xs.append(x.copy())
        aim = geo.aim(x, chest, palm, None)
        to = aim.target - x
        d = float(np.linalg.norm(to))
        if d > 1e-9:
            x = x + to / d * min(aim.speed_limit * 0.01, d)
    xs_a = np.array(xs)
    ts = np.arange(len(xs_a)) * 0.01
    assert np.hypot(*(xs_a[-1] - palm)[:2]) < 0.01  # it got there, along the domains

    def flown(off: float):
        return lambda t: [
            float(np.interp(t, ts, xs_a[:, k])) + (off if k == 2 else 0.0) for k in range(3)
        ]

    kw = dict(duration=8.0, palm=lambda t: palm, chest=lambda t: chest)
    on = write_log(tmp_path / "ideal.mcap", drone=flown(0.0), **kw)
    assert compute_metrics(on)["rmse_ideal_m"] == pytest.approx(0.0, abs=3e-3)
    off = write_log(tmp_path / "side.mcap", drone=flown(0.1), **kw)
    assert compute_metrics(off)["rmse_ideal_m"] > 0.03


def test_key_times_for_the_figures(tmp_path: Path) -> None:
    path = write_log(
        tmp_path / "kt.mcap",
        duration=6.0,
        drone=lambda t: (2.5 - 0.4 * t, 0.0, 1.25),  # at the hover height: d = dx
        palm=lambda t: (0.6, 0.0, 1.0),
        states=[(0.0, "hover"), (1.0, "approach")],
        d=lambda t: 0.6,
    )
    kt = key_times(load_log(path))
    assert kt["approach_onset_s"] == pytest.approx(1.0)
    assert kt["decel_start_s"] == pytest.approx((2.5 - 1.25) / 0.4, abs=0.011)
    assert kt["k_switch_s"] == pytest.approx((2.5 - 0.6 - 0.3) / 0.4, abs=0.011)


def test_truncated_log_still_gives_metrics(tmp_path: Path) -> None:
    path = write_log(
        tmp_path / "full.mcap", duration=6.0, drone=lambda t: (2.0 - 0.2 * t, 0.5, 1.0)
    )
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    m = compute_metrics(cut)
    assert m["truncated_log"] is True
    assert m["peak_speed_mps"] == pytest.approx(0.2, abs=1e-3)


def test_log_metrics_command(tmp_path: Path) -> None:
    import subprocess
    import sys

    path = write_log(
        tmp_path / "cli.mcap",
        duration=4.0,
        drone=lambda t: ref(t - 0.5),
        drone_vel=lambda t: ref_v(t - 0.5),
        reference=ref,
        reference_v=ref_v,
        d=lambda t: 0.6,
    )
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run(
        [sys.executable, "-m", "falconryd", "log", "metrics", str(path), "--json"],
        capture_output=True,
        text=True,
        cwd=root,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    m = json.loads(proc.stdout)
    assert set(KEYS) <= set(m) and m["lag_s"] == pytest.approx(0.5, abs=0.01)
    table = subprocess.run(
        [sys.executable, "-m", "falconryd", "log", "metrics", str(path)],
        capture_output=True,
        text=True,
        cwd=root,
        timeout=60,
    )
    assert table.returncode == 0
    assert "lag_s" in table.stdout and "0.5" in table.stdout


@pytest.mark.parametrize("where", ["drone_quat", "mocap"])
def test_tilt_from_the_worlds_truth_or_the_mocap_bodies(tmp_path: Path, where: str) -> None:
    from falconryd.flightlog.recorder import Recorder

    tilt = 0.2
    q = [0.0, math.sin(tilt / 2), 0.0, math.cos(tilt / 2)]  # pitched by 0.2 rad
    path = tmp_path / "q.mcap"
    with Recorder(path) as rec:
        rec.write("/flight/state", 0.0, {"state": "approach"})
        for i in range(300):
            t = i / 100
            truth = {"drone": [2.0 - 0.1 * t, 0.0, 1.0], "chest": [0, 0, 1.3], "palm": [0.6, 0, 1]}
            if where == "drone_quat":
                truth["drone_quat"] = q
            else:
                rec.write(
                    "/mocap/bodies", t, {"body": "hand", "qx": 0.7, "qy": 0.0, "qz": 0.0, "qw": 0.7}
                )
                rec.write(
                    "/mocap/bodies",
                    t,
                    {
                        "body": "flapper",
                        "qx": 2 * q[0],
                        "qy": 2 * q[1],
                        "qz": 2 * q[2],
                        "qw": 2 * q[3],
                    },
                )  # not unit
            rec.write("/truth", t, truth)
            rec.write("/gesture", t, {"d": 0.6})
    assert compute_metrics(path)["rms_tilt_rad"] == pytest.approx(tilt, abs=1e-6)


def test_a_real_hover_flight_logs_and_reads_back_without_false_violations(
    tmp_path: Path, test_data: Path
) -> None:
    """The authors' clean takeoff–hover–land (Nimble+, mocap ~100 Hz), logged as a run would
    log it: read back exactly; no false violation from real mocap noise and timing."""
    import csv

    from falconryd.flightlog.recorder import Recorder

    stem = test_data / "flapper-flights" / "2025-02-28-13-49-18"
    with open(f"{stem}.poses.csv", newline="") as f:
        poses = [r for r in csv.DictReader(f) if r["body"] == "flapper"]
    with open(f"{stem}.events.csv", newline="") as f:
        states = [r for r in csv.DictReader(f) if r["kind"] == "state"]
    path = tmp_path / "real.mcap"
    with Recorder(path) as rec:
        rec.write("/flight/state", 0.0, {"state": "idle"})
        for r in states:
            rec.write("/flight/state", float(r["t"]), {"state": r["value"].lower()})
        for r in poses:
            p = [float(r[k]) for k in ("x", "y", "z")]
            q = {k: float(r[k]) for k in ("qx", "qy", "qz", "qw")}
            rec.write("/mocap/bodies", float(r["t_recv"]), {"body": "flapper", **q, "valid": True})
            rec.write("/scene", float(r["t_recv"]), {"drone": p})
    log = load_log(path)
    drone = log.channel("/scene").vec("drone")
    assert len(drone) == len(poses) == 2795  # the bundled slice, 70–98 s of the flight
    assert drone[1500] == pytest.approx([float(poses[1500][k]) for k in ("x", "y", "z")])
    m = compute_metrics(log)
    assert m["source"] == "scene"
    assert m["landed"] is False and m["approach_onset_s"] is None
    # no fence or keep-out; the receive times bunch (frames 60 ms late, then 6 within 2 ms),
    # which makes the ~0.7 m/s climb of the takeoff look faster: at most a few % over 1 m/s,
    # and never while hovering
    st = {r["value"]: float(r["t"]) for r in states}
    for v in m["violations"]:
        assert v["kind"] == "speed" and st["TAKEOFF"] <= v["t"] < st["HOVER"], v
        assert v["value"] < 1.1
    # the hover really is at ~1.0 m: the log's view of it, not an empty channel
    t = log.channel("/scene").t
    hover = (t > st["HOVER"] + 2.0) & (
        t < float(next(r["t"] for r in states if r["value"] == "LAND"))
    )
    assert np.mean(drone[hover, 2]) == pytest.approx(1.0, abs=0.1)
    assert np.std(drone[hover, 2]) < 0.05


def test_hover_wander_late_in_a_stay_is_not_overshoot(tmp_path: Path) -> None:
    """A clean stop, then the hover wanders ±3 cm from 4 s into the STAY: overshoot ~0."""

    def pos(t: float):
        if t < 3.0:
            return (1.0 + 0.3 * t, 0.5, 1.0)
        tau = t - 3.0
        x = 1.9 + 0.3 * 0.2 * (1 - math.exp(-tau / 0.2))  # first order: no overshoot
        if tau > 4.0:
            x += 0.03 * math.sin(2 * math.pi * 0.3 * (tau - 4.0))
        return (x, 0.5, 1.0)

    path = write_log(
        tmp_path / "wander.mcap",
        duration=10.0,
        drone=pos,
        states=[(0.0, "approach"), (3.0, "stay")],
    )
    m = compute_metrics(path)
    assert m["stay_overshoot_m"] == pytest.approx(0.0, abs=2e-3)
    assert m["stay_settle_s"] < 0.5


def test_empty_and_tiny_logs_give_nulls_not_errors(tmp_path: Path) -> None:
    from falconryd.flightlog.recorder import Recorder

    with Recorder(tmp_path / "empty.mcap"):
        pass
    m = compute_metrics(tmp_path / "empty.mcap")
    assert m["rmse_m"] is None and m["violations"] == [] and m["landed"] is False
    with Recorder(tmp_path / "two.mcap") as rec:  # shorter than every smoothing window
        rec.write("/flight/state", 0.0, {"state": "approach"})
        rec.write("/gesture", 0.0, {"d": 0.5})
        rec.write("/scene", 0.0, {"drone": [1, 2, 1]})
        rec.write("/scene", 0.01, {"drone": [1, 2, 1.001]})
    m = compute_metrics(tmp_path / "two.mcap")
    assert m["peak_speed_mps"] == pytest.approx(0.1, abs=1e-6)
    json.dumps(m)
