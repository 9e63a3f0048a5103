"""The simulated Flapper: firmware inputs, watchdog, estimator, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from falconryd.geometry import quat_tilt
from falconryd.sim.firmware import HighLevelPlanner, Lpf2p, _eval7, _poly7
from falconryd.sim.flapper import Flapper


def fly(f: Flapper, until: float, pose: bool = True, every: float = 0.01, hook=None) -> list:
    """Advance `f` to `until`, feeding it its own true pose at 100 Hz (perfect mocap)."""
    log = []
    t = f.t
    while t < until - 1e-9:
        t = round(t + every, 9)
        f.step_to(t)
        if pose:
            f.external_pose(f.position, f.quaternion)
        if hook is not None:
            hook(f, t)
        log.append((t, f.position.copy(), f.velocity.copy()))
    return log


def airborne(seed: int = 0, height: float = 1.0) -> Flapper:
    f = Flapper(seed=seed)
    f.arm(True)
    assert f.hl_takeoff(height, 2.0)
    fly(f, 5.0)
    return f


def test_takeoff_climbs_to_height_and_hovers() -> None:
    f = Flapper(seed=3, position=(0.5, -0.2, 0.0))
    assert f.arm(True)
    assert f.hl_takeoff(1.0, 3.0)
    log = fly(f, 8.0)
    z = np.array([p[2] for _t, p, _v in log])
    assert z[:20].max() < 0.2  # not instantaneous
    assert 1.0 <= z.max() < 1.15  # a small overshoot, as on the real drone
    hover = np.array([p for t, p, _v in log if t > 5.0])
    assert np.all(np.abs(hover[:, 2] - 1.0) < 0.1)
    assert np.all(np.hypot(hover[:, 0] - 0.5, hover[:, 1] + 0.2) < 0.15)
    assert f.flying and f.motors_on


def test_unarmed_drone_does_not_take_off() -> None:
    f = Flapper()
    f.hl_takeoff(1.0, 2.0)
    fly(f, 3.0)
    assert f.pz == pytest.approx(0.0) and not f.motors_on


def test_position_setpoint_tracks_with_lag_and_speed_cap() -> None:
    f = airborne()
    t0 = f.t
    seen = []

    def stream(fl: Flapper, t: float) -> None:
        fl.setpoint_position(3.0, 0.0, 1.0, 0.0)
        seen.append(float(np.hypot(fl.vx, fl.vy)))

    log = fly(f, t0 + 8.0, hook=stream)
    assert max(seen) <= 2.2 * 1.05  # position-mode cap ×1.1 overhead
    assert max(seen) > 1.0
    end = log[-1][1]
    assert abs(end[0] - 3.0) < 0.05 and abs(end[2] - 1.0) < 0.05


def test_moving_position_goal_lags_about_one_over_kp() -> None:
    """Position mode has no velocity feed-forward: a ramp goal is followed ~1/Kp behind."""
    f = airborne()
    f.set_param("posCtlPid.xKp", 1.0)
    f.set_param("posCtlPid.yKp", 1.0)
    t0 = f.t
    v = 0.3

    def stream(fl: Flapper, t: float) -> None:
        fl.setpoint_position(v * (t - t0), 0.0, 1.0, 0.0)

    log = fly(f, t0 + 10.0, hook=stream)
    t, p, vel = log[-1]
    lag = (v * (t - t0) - p[0]) / v
    assert 0.8 < lag < 1.6
    assert 0.2 < vel[0] < 0.35


def test_velocity_setpoint_reaches_speed_with_feed_forward() -> None:
    f = airborne()
    t0 = f.t

    def stream(fl: Flapper, t: float) -> None:
        fl.setpoint_velocity_world(0.0, 0.5, 0.0, 0.0)

    log = fly(f, t0 + 3.0, hook=stream)
    vy = np.array([v[1] for _t, _p, v in log])
    # Body drag is large: P + feed-forward get most of the way,
    # the slow integrator the rest.
    assert 0.3 < vy[-50:].mean() < 0.55
    g = airborne()
    g.set_param("velCtlPid.vyKFF", 0.0)
    log = fly(g, g.t + 3.0, hook=stream)
    assert np.mean([v[1] for _t, _p, v in log][-50:]) < vy[-50:].mean() - 0.05


def test_hover_setpoint_holds_height_and_flies_body_velocity() -> None:
    f = Flapper(seed=1, yaw=math.pi / 2)  # facing +y: body x is world +y
    f.arm(True)
    f.hl_takeoff(0.8, 2.0)
    fly(f, 4.0)

    def stream(fl: Flapper, t: float) -> None:
        fl.setpoint_hover(0.4, 0.0, 0.0, 1.2)

    log = fly(f, 8.0, hook=stream)
    _t, p, v = log[-1]
    assert p[2] == pytest.approx(1.2, abs=0.05)
    assert 0.25 < v[1] < 0.45 and abs(v[0]) < 0.06


def test_watchdog_levels_out_after_500ms_and_locks_after_2s() -> None:
    f = airborne()
    t0 = f.t

    def tilt_forward(fl: Flapper, t: float) -> None:
        fl.setpoint_velocity_world(1.0, 0.0, 0.0, 0.0)

    fly(f, t0 + 1.0, hook=tilt_forward)
    t_last = f.t
    fly(f, t_last + 0.45)
    assert f.setpoint_source == "crtp" and quat_tilt(f.quaternion) > math.radians(3)
    fly(f, t_last + 0.8)
    assert f.setpoint_source == "levelout"
    assert quat_tilt(f.quaternion) < math.radians(1.0)
    assert f.motors_on and f.pz > 0.8  # level-out keeps the height
    fly(f, t_last + 1.95)
    assert f.motors_on and not f.locked
    fly(f, t_last + 2.1)
    assert not f.motors_on and f.locked
    fly(f, t_last + 4.0)
    assert f.pz == pytest.approx(0.0) and not f.flying
    assert not f.arm(True)  # locked until reboot


def test_highlevel_commander_is_not_watched() -> None:
    f = airborne()
    fly(f, f.t + 5.0)  # nothing streamed for 5 s: the planner keeps the hover
    assert f.motors_on and not f.locked and f.pz == pytest.approx(1.0, abs=0.08)


def test_notify_stop_hands_over_to_highlevel_land() -> None:
    f = airborne()
    t0 = f.t
    fly(f, t0 + 1.0, hook=lambda fl, t: fl.setpoint_position(0.5, 0.0, 1.0, 0.0))
    x_handover = f.px
    f.notify_setpoint_stop(0)
    assert f.hl_land(0.0, 2.0)
    fly(f, f.t + 1.0)
    assert f.setpoint_source == "highlevel" and 0.05 < f.pz < 0.9
    fly(f, f.t + 2.0)
    assert f.hl_state == "idle" and not f.motors_on and not f.locked
    assert f.pz == pytest.approx(0.0) and abs(f.px - x_handover) < 0.1


def test_streamed_setpoint_preempts_and_disables_planner() -> None:
    f = airborne()
    f.setpoint_position(0.0, 0.0, 1.3, 0.0)
    assert f.hl_state == "disabled"
    assert not f.hl_goto(1.0, 0.0, 1.0, 0.0, 2.0)  # the planner forgot its plan


def test_goto_relative_moves_by_offset() -> None:
    f = airborne()
    assert f.hl_goto(0.5, -0.5, 0.2, 0.0, 2.0, relative=True)
    fly(f, f.t + 4.0)
    assert np.allclose(f.position, [0.5, -0.5, 1.2], atol=0.06)


def test_stop_setpoint_and_emergency_stop_cut_motors() -> None:
    f = airborne()
    f.setpoint_stop()
    fly(f, f.t + 0.05)
    assert not f.motors_on and not f.locked
    g = airborne()
    g.emergency_stop()
    fly(g, g.t + 1.0)
    assert g.locked and not g.motors_on and g.pz == pytest.approx(0.0)


def test_no_timeout_on_external_pose_estimate_drifts() -> None:
    f = airborne(seed=5)
    fly(f, f.t + 1.0)
    err0 = np.linalg.norm(f.estimate_position - f.position)
    fly(f, f.t + 6.0, pose=False)
    assert f.motors_on and f.flying  # the firmware keeps flying on its estimate
    err = np.linalg.norm(f.estimate_position - f.position)
    assert err0 < 0.01 and err > 0.05


def test_support_height_and_carry() -> None:
    f = Flapper(position=(0.0, 0.0, 1.2))
    f.set_support(lambda x, y: 1.0 if abs(x) < 0.1 and abs(y) < 0.1 else 0.0)
    fly(f, 1.0)
    assert f.pz == pytest.approx(1.0) and f.resting
    f.carry(0.05, 0.0, 0.02)
    assert f.px == pytest.approx(0.05) and f.pz == pytest.approx(1.02)


def test_same_seed_same_flight_other_seed_differs() -> None:
    def run(seed: int) -> np.ndarray:
        f = airborne(seed)
        fly(f, f.t + 2.0, hook=lambda fl, t: fl.setpoint_position(1.0, 1.0, 1.0, 30.0))
        return np.concatenate([f.position, f.velocity, f.quaternion])

    a, b, c = run(7), run(7), run(8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_yaw_setpoint_turns_the_drone() -> None:
    f = airborne()
    fly(f, f.t + 4.0, hook=lambda fl, t: fl.setpoint_position(0.0, 0.0, 1.0, 90.0))
    assert math.degrees(f.yaw) == pytest.approx(90.0, abs=3.0)


def test_poly7_boundary_conditions() -> None:
    c = _poly7(0.2, 0.5, -0.3, 1.7, 2.5)
    assert _eval7(c, 0.0) == pytest.approx((0.2, 0.5, -0.3))
    assert _eval7(c, 2.5) == pytest.approx((1.7, 0.0, 0.0), abs=1e-9)
    # Rest-to-rest: the firmware's symmetric S-curve, half-way at half time.
    c = _poly7(0.0, 0.0, 0.0, 1.0, 3.0)
    assert _eval7(c, 1.5)[0] == pytest.approx(0.5)


def test_planner_refuses_takeoff_while_flying() -> None:
    hl = HighLevelPlanner()
    assert hl.takeoff((0, 0, 0, 0), 1.0, 2.0, None, 0.0)
    assert not hl.takeoff((0, 0, 0, 0), 1.0, 2.0, None, 0.5)


def test_lpf2p_passes_dc_and_attenuates_nyquist() -> None:
    f = Lpf2p(100.0, 10.0)
    ys = [f.apply(1.0) for _ in range(200)]
    assert ys[-1] == pytest.approx(1.0, abs=1e-6)
    f.reset()
    ys = [f.apply((-1.0) ** k) for k in range(200)]
    assert max(abs(y) for y in ys[-20:]) < 0.01


def test_non_finite_inputs_are_dropped_not_flown() -> None:
    f = airborne()
    nan = float("nan")
    f.setpoint_position(nan, 0.0, 1.0, 0.0)
    f.setpoint_velocity_world(0.0, float("inf"), 0.0, 0.0)
    assert not f.hl_goto(0.0, 0.0, nan, 0.0, 2.0)
    assert not f.hl_land(0.0, nan)
    assert not f.hl_land(0.0, -1.0)
    assert not f.set_param("posCtlPid.xKp", nan)
    f.external_pose((nan, 0.0, 1.0), None)
    assert f.rejected == 6  # the negative duration is refused, not counted as non-finite
    fly(f, f.t + 2.0)
    assert np.all(np.isfinite(f.position)) and f.pz == pytest.approx(1.0, abs=0.08)
    assert f.hl_state == "flying"  # the planner still holds the hover
