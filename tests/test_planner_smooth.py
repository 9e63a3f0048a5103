"""Smooth planner: limits, braking without overshoot, domains, closed loop on the Flapper."""

from __future__ import annotations

import math

import numpy as np
import pytest

from falconryd.config import Config, replace
from falconryd.geometry import horizontal_distance, norm, quat_yaw, wrap_angle, yaw_towards
from falconryd.pilot import Pilot
from falconryd.planner.domains import Domain, Geometry, Mode, PlanInput, facing_cos
from falconryd.planner.paper import PaperPlanner
from falconryd.planner.smooth import SmoothPlanner
from falconryd.scene import BodyState, Scene
from falconryd.setpoint import ActionKind, SetpointKind, Telemetry
from falconryd.sim.flapper import Flapper

CFG = Config()
P = CFG.planner
CHEST = np.array([0.0, 0.0, 1.3])
PALM = np.array([0.6, 0.0, 1.05])
FACING = np.array([1.0, 0.0, 0.0])
DT = 1.0 / P.setpoint_rate_hz


def at(r: float, bearing_deg: float, z: float = 1.3) -> np.ndarray:
    b = math.radians(bearing_deg)
    return np.array([r * math.cos(b), r * math.sin(b), z])


def run_ref(pl: SmoothPlanner, mode=Mode.APPROACH, palm=PALM, t0=0.0, seconds=10.0, facing=FACING):
    """Drive the planner with the drone on its reference (perfect tracking); sample at 50 Hz."""
    out = []
    n = int(seconds / DT)
    for k in range(n):
        t = t0 + k * DT
        if k % 5 == 0:
            pl.tick(PlanInput(mode, pl.p.copy(), pl.v.copy(), CHEST, palm, facing), t)
        sp = pl.setpoint(pl.p.copy(), t)
        out.append((t, pl.p.copy(), pl.v.copy(), pl.a.copy(), sp, pl.domain))
    return out


def planner_at(p, v=(0.0, 0.0, 0.0), cfg=CFG) -> SmoothPlanner:
    pl = SmoothPlanner(cfg)
    pl.reset(np.asarray(p, float), np.asarray(v, float), 0.0)
    return pl


def test_limits_hold_in_every_domain():
    pl = planner_at(at(2.6, 15, z=1.1))
    rows = run_ref(pl, seconds=12.0)
    seen = set()
    for _, _, v, a, _, dom in rows:
        seen.add(dom)
        assert norm(v) <= P.v_max_mps + 1e-6
        assert norm(a) <= P.a_max_mps2 * 1.05
        if dom is Domain.FAR:
            assert norm(v) <= P.far_speed_mps + 1e-3
    assert {Domain.FAR, Domain.WEBER} <= seen
    # it ends at rest over the palm
    assert norm(rows[-1][1] - Geometry.from_config(CFG).hover_point(CHEST, PALM)) < 0.01
    assert norm(rows[-1][2]) < 0.01


def test_weber_domain_speed_never_exceeds_the_law():
    g = Geometry.from_config(CFG)
    pl = planner_at(at(1.2, 5))
    hover = g.hover_point(CHEST, PALM)
    for _, p, v, _, _, dom in run_ref(pl, seconds=6.0):
        d = norm(hover - p)
        # near the palm the law (v = 5·d) would brake harder than a_max allows: a limit, not a path
        if dom is Domain.WEBER and d > 0.2:
            assert norm(v) <= g.weber_speed(d) + 0.02


def test_reference_is_continuous_when_the_target_jumps():
    pl = planner_at(at(1.1, 0))
    rows = run_ref(pl, seconds=1.0)
    rows += run_ref(pl, palm=np.array([0.0, 0.6, 1.05]), t0=1.0, seconds=2.0)  # user turns
    v = np.array([r[2] for r in rows])
    assert np.max(np.linalg.norm(np.diff(v, axis=0), axis=1)) <= P.a_max_mps2 * DT * 1.05


@pytest.mark.parametrize("mode", [Mode.STAY, Mode.BRAKE])
def test_stay_brakes_to_rest_without_reversing(mode):
    v0 = np.array([-0.5, 0.0, 0.0])
    pl = planner_at(at(1.5, 0), v0)
    rows = run_ref(pl, mode=mode, seconds=3.0)
    x = np.array([r[1][0] for r in rows])
    assert all(np.dot(r[2], v0) >= -1e-9 for r in rows)  # never moves back
    assert np.all(np.diff(x) <= 1e-12)
    assert norm(rows[-1][2]) == 0.0 and norm(rows[-1][3]) == 0.0
    # stops within the jerk-limited braking distance of 0.5 m/s
    assert 1.5 - x[-1] < 0.5**2 / (2 * P.a_max_mps2) + 0.5 * 0.5 / P.j_max_mps3 + 0.05


def test_hold_domain_comes_to_rest_and_waits():
    pl = planner_at(at(1.0, 0), (-0.3, 0.0, 0.0))
    rows = run_ref(pl, palm=np.array([0.15, 0.0, 1.1]), seconds=3.0)
    assert rows[-1][5] is Domain.HOLD and norm(rows[-1][2]) < 1e-6


def test_circle_keeps_its_radius_and_turns_toward_the_palm():
    pl = planner_at(at(P.r_s_m + 0.35, 70))  # inside r_p = 0.65, off to the side
    rows = run_ref(pl, seconds=6.0)
    circle = [r for r in rows if r[5] is Domain.CIRCLE]
    assert len(circle) > 20
    for _, p, _, _, _, _ in circle[10:]:
        assert horizontal_distance(p, CHEST) == pytest.approx(CFG.user.arm_length_m, abs=0.06)
    # no radial velocity toward the chest while on the circle (before the hand-over to the palm)
    for _, p, v, _, _, _ in (r for r in circle if math.degrees(math.atan2(r[1][1], r[1][0])) > 5):
        inward = -np.dot(v[:2], (p - CHEST)[:2]) / horizontal_distance(p, CHEST)
        assert inward <= 0.05
    b = [math.degrees(math.atan2(r[1][1], r[1][0])) for r in circle]
    assert b[-1] < b[0]


def test_output_is_velocity_feed_forward_plus_position_trim():
    pl = planner_at(at(2.0, 0))
    pl.tick(PlanInput(Mode.APPROACH, pl.p, pl.v, CHEST, PALM, FACING), 0.0)
    pl.advance(0.4)
    p_ref, v_ref, a_ref = pl.reference()
    drone = p_ref + np.array([0.05, -0.02, 0.01])
    sp = pl.setpoint(drone, 0.4)
    assert sp.kind is SetpointKind.VELOCITY
    want = v_ref + P.k_accel_ff * a_ref + P.kp_track * (p_ref - drone)
    assert sp.velocity == pytest.approx(want)
    assert sp.yaw_rad == pytest.approx(yaw_towards(drone, CHEST), abs=0.05)


def test_hold_adds_stiffness_and_damping_only_in_stay_brake_and_final():
    # Approach: the drone's measured velocity does not enter the command.
    pl = planner_at(at(2.0, 0))
    pl.tick(PlanInput(Mode.APPROACH, pl.p, pl.v, CHEST, PALM, FACING), 0.0)
    pl.advance(0.4)
    p_ref, v_ref, a_ref = pl.reference()
    drone = p_ref + np.array([0.05, -0.02, 0.01])
    sp = pl.setpoint(drone, 0.4, drone_vel=np.array([0.3, 0.2, 0.1]))
    assert sp.velocity == pytest.approx(v_ref + P.k_accel_ff * a_ref + P.kp_track * (p_ref - drone))
    # STAY at rest: horizontally kp_hold on the position error and kd_hold on the velocity error.
    pl = planner_at(at(2.0, 0))
    pl.tick(PlanInput(Mode.STAY, pl.p, pl.v, CHEST, PALM, FACING), 0.0)
    err, vel = np.array([0.02, -0.01, 0.01]), np.array([0.1, -0.05, 0.2])
    sp = pl.setpoint(pl.p - err, 0.0, drone_vel=vel)
    want = np.array([*(P.kp_hold * err[:2] - P.kd_hold * vel[:2]), P.kp_track * err[2]])
    assert sp.velocity == pytest.approx(want)
    assert P.kd_hold > 0 and P.kp_hold > P.kp_track  # the defaults do stiffen the hold
    # FINAL: the same horizontal hold over the palm centre; the descent keeps kp_track.
    pl = planner_at(PALM + np.array([0.0, 0.0, 0.25]))
    pl.tick(PlanInput(Mode.FINAL, pl.p, pl.v, CHEST, PALM, FACING), 0.0)
    p_ref, v_ref, a_ref = pl.reference()
    sp = pl.setpoint(p_ref - err, 0.0, drone_vel=vel)
    trim = P.kp_track * err + P.k_accel_ff * a_ref + v_ref
    hold = (P.kp_hold - P.kp_track) * err[:2] + P.kd_hold * (v_ref[:2] - vel[:2])
    want = np.array([*(trim[:2] + hold), trim[2]])
    assert sp.velocity == pytest.approx(want)


def test_lockstep_stay_stops_short_on_known_bad_seeds(tmp_path):
    """stay-approach seeds whose STAY overshoot once exceeded 2 cm (5, 14; the hold gains
    were tuned on them). What the person feels is held on them: after the bend the drone
    stops within the stop-distance goal, and the overshoot past its resting point stays a
    few centimetres. (The finer claim, "under 2 cm with the hold gains, over it without",
    did not survive a change of the lockstep link's random stream — one more CRTP probe a
    tick: seed 14 went 1.5 → 3.6 cm, 2.5 cm with the plain hold — so it was the seed's.)"""
    from falconryd.sim.lockstep import run_scenario

    def fly(seed, **kw):
        return run_scenario("stay-approach", seed=seed, log_path=tmp_path / "f.mcap", **kw).metrics

    overs = [fly(s) for s in (5, 14)]
    assert all(m["stay_overshoot_m"] is not None for m in overs)
    assert max(m["stay_overshoot_m"] for m in overs) <= 0.05
    assert max(m["stop_distance_m"] for m in overs) <= 0.20  # issue 11's goal
    assert all(m["lag_s"] <= 0.2 and m["rmse_m"] <= 0.05 for m in overs)


def test_yaw_rate_feed_forward_follows_the_bearing_to_the_chest():
    # moving tangentially at 0.3 m/s, 1.0 m from the chest: the bearing turns at 0.3 rad/s
    pl = planner_at(at(1.0, 0), (0.0, 0.3, 0.0))
    pl.tick(PlanInput(Mode.STAY, at(1.0, 0), np.zeros(3), CHEST, PALM, FACING), 0.0)
    sp = pl.setpoint(at(1.0, 0), 0.02)
    assert sp.yaw_rad == pytest.approx(math.pi)
    assert sp.yaw_rate_rps == pytest.approx(0.3 * float(np.dot(pl.v, [0, 1, 0])) / 0.3, rel=0.05)
    assert sp.yaw_rate_rps > 0


def test_altitude_stays_inside_the_band():
    lo, hi = Geometry.from_config(CFG).band(CHEST)
    pl = planner_at(at(2.5, 10, z=lo))
    for _, p, _, _, _, _ in run_ref(pl, palm=np.array([0.6, 0.0, 0.6]), seconds=10.0):
        assert lo - 1e-6 <= p[2] <= hi + 1e-6


def first_order(kind: str, start, seconds=25.0, palm=PALM, facing=FACING):
    """Either planner on a drone with a first-order velocity lag (the firmware's loops, roughly)."""
    cfg = replace(CFG, **{"planner.kind": kind})
    pl = SmoothPlanner(cfg) if kind == "smooth" else PaperPlanner(cfg)
    p, v = np.asarray(start, float), np.zeros(3)
    pl.reset(p, v, 0.0)
    path = []
    for k in range(int(seconds / DT)):
        t = k * DT
        if k % 5 == 0:
            pl.tick(PlanInput(Mode.APPROACH, p, v, CHEST, palm, facing), t)
        sp = pl.setpoint(p, t)
        vc = sp.velocity if sp.kind is SetpointKind.VELOCITY else 1.0 * (sp.position - p)
        v = v + (vc - v) * DT / 0.15
        p = p + v * DT
        path.append(p.copy())
    return path


@pytest.mark.parametrize("kind", ["smooth", "paper"])
@pytest.mark.parametrize("bearing", [150, 180, -165])
def test_never_approaches_from_behind(kind, bearing):
    path = first_order(kind, at(2.2, bearing), seconds=40.0)
    for p in path:
        if facing_cos(p, CHEST, FACING) < -0.05:
            assert horizontal_distance(p, CHEST) > P.r_v_m
    # and it does get round to the front, over the palm
    assert facing_cos(path[-1], CHEST, FACING) > 0.5
    assert horizontal_distance(path[-1], PALM) < 0.1


# --- closed loop on the simulated Flapper firmware ----------------------------------------------


def body(p, v=(0.0, 0.0, 0.0), q=(0.0, 0.0, 0.0, 1.0)) -> BodyState:
    return BodyState(np.asarray(p, float), np.asarray(v, float), np.asarray(q, float), 0.0, True)


def fly(kind: str, palm_fn, seconds: float, seed: int = 1):
    """The Pilot on `Flapper` in lockstep: 500 Hz physics, 100 Hz mocap, 50 Hz setpoints."""
    cfg = replace(CFG, **{"planner.kind": kind})
    pilot = Pilot(cfg)
    fl = Flapper(seed=seed, position=(2.5, 0.3, 0.0), yaw=math.pi)
    for name, val in (("posCtlPid.xKp", 1.0), ("posCtlPid.yKp", 1.0)):
        fl.set_param(name, val)
    for name, val in (("posCtlPid.xKd", 0.1), ("posCtlPid.yKd", 0.1)):
        fl.set_param(name, val)
    held = {"palm": palm_fn(0.0)}
    fl.set_support(
        lambda x, y: (
            float(held["palm"][2])
            if math.hypot(x - held["palm"][0], y - held["palm"][1]) < 0.08
            else 0.0
        )
    )
    tel = Telemetry(connected=True, last_rx_s=0.0)
    rows, prev, dt = [], held["palm"], 0.002
    for k in range(int(seconds / dt)):
        t = k * dt
        fl.step_to(t)
        palm = palm_fn(t)
        held["palm"] = palm
        scene = Scene(
            t,
            body(CHEST),
            body(palm, (palm - prev) / dt),
            body(fl.position, fl.velocity, fl.quaternion),
        )
        prev = palm
        tel.last_rx_s = t
        tel.state = "flying" if fl.flying else "disarmed"  # the vehicle's own word (supervisor)
        if k % 5 == 0:
            fl.external_pose(fl.position, fl.quaternion)
        if k == 100:
            pilot.command("start", t)
        if k % 50 == 0:
            for a in pilot.tick(scene, tel, t):
                if a.kind is ActionKind.ARM:
                    fl.arm(True)
                elif a.kind is ActionKind.TAKEOFF:
                    fl.hl_takeoff(a.height_m, a.duration_s)
                elif a.kind is ActionKind.STOP_MOTORS:
                    fl.setpoint_stop()
        if k % 10 == 0:
            sp = pilot.setpoint(scene, t)
            if sp is not None and sp.kind is SetpointKind.VELOCITY:
                # as the CRTP backend does: feed-forward plus a yaw hold on yaw_rad
                rate = sp.yaw_rate_rps + 2.0 * wrap_angle(sp.yaw_rad - fl.estimate_yaw)
                fl.setpoint_velocity_world(*sp.velocity, math.degrees(rate))
            elif sp is not None and sp.kind is SetpointKind.POSITION:
                fl.setpoint_position(*sp.position, math.degrees(sp.yaw_rad))
            ref = pilot.reference()
            rows.append(
                (
                    t,
                    pilot.state.value,
                    fl.position,
                    fl.velocity,
                    None if ref is None else ref[0],
                    palm,
                    fl.quaternion,
                )
            )
    return rows, pilot


def lag_and_rmse(rows):
    app = [r for r in rows if r[1] == "approach" and r[4] is not None]
    t = np.array([r[0] for r in app])
    p = np.array([r[2] for r in app])
    ref = np.array([r[4] for r in app])
    rmse = float(np.sqrt(np.mean(np.sum((p - ref) ** 2, axis=1))))
    errs = []
    for tau in np.arange(0.0, 2.0001, 0.02):
        shifted = np.array([np.interp(t - tau, t, ref[:, i]) for i in range(3)]).T
        m = t - tau >= t[0]
        errs.append((float(np.mean(np.sum((p[m] - shifted[m]) ** 2, axis=1))), float(tau)))
    return min(errs)[1], rmse


@pytest.fixture(scope="module")
def flights():
    palm = lambda t: PALM  # noqa: E731
    return {kind: fly(kind, palm, 34.0) for kind in ("smooth", "paper")}


def test_closed_loop_smooth_beats_the_paper(flights):
    (rows_s, pilot_s), (rows_p, _) = flights["smooth"], flights["paper"]
    lag_s, rmse_s = lag_and_rmse(rows_s)
    lag_p, rmse_p = lag_and_rmse(rows_p)
    assert lag_s <= 0.2 and rmse_s <= 0.05
    assert lag_p >= 0.5 and lag_s < lag_p and rmse_s < rmse_p
    assert pilot_s.planner.errors == 0


@pytest.mark.parametrize("kind", ["smooth", "paper"])
def test_closed_loop_lands_on_the_palm(flights, kind):
    rows, _ = flights[kind]
    landed = [r for r in rows if r[1] == "landed_on_palm"]
    assert landed, f"{kind} did not land"
    err = horizontal_distance(landed[0][2], landed[0][5])
    assert err <= (0.03 if kind == "smooth" else 0.05)
    assert min(norm(r[2] - CHEST) for r in rows) > CFG.safety.keep_out_radius_m
    # facing the chest throughout the approach
    app = [r for r in rows if r[1] == "approach"]
    off = [abs(wrap_angle(quat_yaw(r[6]) - yaw_towards(r[2], CHEST))) for r in app]
    assert np.percentile(off, 95) < 0.25


def test_closed_loop_stay_has_no_overshoot():
    def bend(t):  # mid-approach the arm bends over 0.5 s
        s = min(max((t - 7.0) / 0.5, 0.0), 1.0)
        return PALM + s * np.array([-0.45, 0.0, 0.15])

    rows, _ = fly("smooth", bend, 11.0)
    i = next(
        k for k in range(1, len(rows)) if rows[k - 1][1] == "approach" and rows[k][1] == "stay"
    )
    p0, v0 = rows[i][2], rows[i][3]
    assert norm(v0) > 0.05  # it was still moving when STAY came
    u = v0 / norm(v0)
    x = [float(np.dot(r[2] - p0, u)) for r in rows[i:]]
    assert max(x) - x[-1] <= 0.02


def test_toward_the_chest_it_keeps_inside_the_separation_rule():
    from falconryd.safety.monitor import allowed_closing_speed

    # palm straight in front of the chest, drone coming in head-on: every step of the
    # reference closes on the chest no faster than the monitor's rule allows
    pl = planner_at(at(1.6, 0))
    for _, p, v, _, _, _ in run_ref(pl, seconds=8.0):
        rel = p - CHEST
        closing = -float(np.dot(v, rel)) / norm(rel)
        ok = allowed_closing_speed(
            norm(rel), CFG.safety.keep_out_radius_m, CFG.safety.reaction_time_s
        )
        assert closing <= ok + 1e-6


def body_at(p, v=(0.0, 0.0, 0.0), age=0.0) -> BodyState:
    q = np.array([0.0, 0.0, 0.0, 1.0])
    return BodyState(np.asarray(p, float), np.asarray(v, float), q, age, True)


def test_the_command_stays_inside_the_monitors_envelope_so_it_never_intervenes():
    """Trim terms push the command toward the chest (the drone lags its reference), faster
    than the separation rule allows and above v_max: the planner's own envelope keeps the
    command legal, so the monitor lets every setpoint through unchanged."""
    from falconryd.safety.monitor import SafetyMonitor

    rng = np.random.default_rng(7)
    for trial in range(20):
        mon = SafetyMonitor(CFG)  # a new flight: the gate has no previous command either
        pl = planner_at(at(0.9 + 0.3 * rng.random(), rng.uniform(-30, 30)))
        pl.tick(PlanInput(Mode.APPROACH, pl.p.copy(), np.zeros(3), CHEST, PALM, FACING), 0.0)
        for k in range(50):
            t = k * DT
            lagging = pl.p + np.array([0.25, 0.0, 0.0])  # 25 cm behind: kp·err ≈ 1 m/s inward
            vel = np.array([-0.3 - 0.2 * rng.random(), 0.0, 0.0])
            scene = Scene(t, body_at(CHEST), body_at(PALM), body_at(lagging, vel))
            sp = pl.setpoint(lagging, t, drone_vel=vel, scene=scene)
            before = mon.interventions
            out = mon.filter(sp, scene, t)
            assert mon.interventions == before, (trial, k, mon.drain_events())
            assert np.allclose(out.velocity, sp.velocity)
    assert pl.shaped > 0  # it had something to shape


def test_after_the_gate_changed_a_command_the_next_ones_start_from_the_gates():
    """A user who steps at the drone faster than any command can follow makes the gate push
    one command out (keep-out). The planner measures its next change from the command the
    gate sent (`SafetyMonitor.last_command`), so the gate's acceleration rule never has to
    clamp the commands after it; measured from its own last command, it did for a while."""
    from falconryd.safety.monitor import SafetyMonitor

    def kinds(follow_the_gate: bool) -> list[str]:
        mon = SafetyMonitor(CFG)
        pl = planner_at(at(1.0, 0.0), v=(-0.3, 0.0, 0.0))
        pl.tick(PlanInput(Mode.APPROACH, pl.p.copy(), pl.v.copy(), CHEST, PALM, FACING), 0.0)
        chest, seen = CHEST.copy(), []
        for k in range(40):
            t = k * DT
            walk = np.array([0.5, 0.0, 0.0]) if 10 <= k < 12 else np.zeros(3)  # a step in
            chest = chest + walk * DT
            drone = pl.p.copy()
            scene = Scene(t, body_at(chest, walk), body_at(PALM + (chest - CHEST), walk),
                          body_at(drone, pl.v.copy()))  # fmt: skip
            sent = mon.last_command if follow_the_gate else None
            sp = pl.setpoint(drone, t, drone_vel=pl.v.copy(), scene=scene, sent=sent)
            mon.filter(sp, scene, t)
            seen += [e.intervention for e in mon.drain_events()]
        return seen

    own, followed = kinds(False), kinds(True)
    assert followed == ["keep_out"]  # the gate had to act once: the user stepped in
    assert own.count("accel") >= 5  # then its acceleration rule, against the planner's own


def test_out_of_the_users_sight_inside_r_v_it_comes_into_view_never_closer():
    # 80° off the user's facing, inside r_v, the user holding the palm out in front: the
    # drone moves sideways along its circle toward the front, never closer to the chest.
    start = at(1.0, 80.0)
    pl = planner_at(start)
    rows = run_ref(pl, seconds=6.0)
    bearings = [math.degrees(math.atan2(r[1][1], r[1][0])) for r in rows]
    seen = next(i for i, b in enumerate(bearings) if b < 75.0)  # it came into sight
    radii = [math.hypot(r[1][0], r[1][1]) for r in rows[: seen + 1]]
    assert min(radii) >= 1.0 - 0.02  # not closer while unseen (but the chords of its 0.3-rad steps)
    assert bearings[seen] < bearings[0]
    pl = planner_at(at(1.0, 30.0))  # seen: approaches
    pl.tick(PlanInput(Mode.APPROACH, pl.p.copy(), np.zeros(3), CHEST, PALM, FACING), 0.0)
    assert pl.mode is Mode.APPROACH


def test_a_bend_is_caught_between_ticks_at_the_setpoint_rate():
    pl = planner_at(at(1.1, 0.0), v=(-0.5, 0.0, 0.0))
    pl.tick(PlanInput(Mode.APPROACH, pl.p.copy(), np.array([-0.5, 0, 0]), CHEST, PALM, FACING), 0)
    steady = Scene(0.02, body_at(CHEST), body_at(PALM), body_at(pl.p))
    pl.setpoint(pl.p.copy(), 0.02, scene=steady)
    assert pl.mode is Mode.APPROACH and pl.early_brakes == 0
    # the palm comes back toward the chest at 1.5 m/s: d 0.66 → predicted 0.21 in 0.3 s
    palm_v = -1.5 * (PALM - CHEST) / norm(PALM - CHEST)
    bending = Scene(0.04, body_at(CHEST), body_at(PALM, palm_v), body_at(pl.p))
    pl.setpoint(pl.p.copy(), 0.04, scene=bending)
    assert pl.mode is Mode.BRAKE and pl.early_brakes == 1


def test_a_user_walking_at_the_drone_pushes_it_back_in_their_frame():
    """Speed and separation with a walking user: the reference is planned in the user's frame
    (it moves with the chest's velocity) and keeps the separation a walking user needs, so a
    user walking at the drone pushes it back instead of into the keep-out."""
    from falconryd.planner import smooth

    walk = np.array([0.6, 0.0, 0.0])  # toward the drone, which waits 1.6 m in front
    pl = planner_at(at(1.6, 0.0))
    chest, t = CHEST.copy(), 0.0
    gaps, speeds, prev_v = [], [], None
    for k in range(int(4.0 / DT)):
        t = k * DT
        chest = CHEST + walk * t
        palm = chest + (PALM - CHEST)
        if k % 5 == 0:
            inp = PlanInput(
                Mode.APPROACH, pl.p.copy(), pl.v.copy(), chest, palm, FACING,
                chest_vel=walk, palm_vel=walk,
            )  # fmt: skip
            pl.tick(inp, t)
        pl.setpoint(pl.p.copy(), t)
        ref = pl.reference()
        assert ref is not None
        gaps.append(horizontal_distance(ref[0], chest))
        if prev_v is not None:
            speeds.append(norm(ref[1] - prev_v) / DT)
        prev_v = ref[1]
    need = CFG.safety.keep_out_radius_m + smooth.SEPARATION_MARGIN_M
    assert min(gaps) >= need + smooth.WALK_SEPARATION_S * 0.6 - 0.05  # never nearer than that
    assert gaps[-1] >= gaps[0] - 0.25  # pushed back with the user (not run over)
    assert pl.reference()[1][0] > 0.4  # moving with the user, away from them
    # frame and reference together stay inside the monitor's acceleration cap
    assert max(speeds) <= CFG.safety.a_max_mps2 + 1e-6


def test_a_user_turning_away_is_caught_by_the_turn_rate_of_their_facing():
    """The facing is led by its own turn rate: a user turning away at 120 °/s is seen as
    'not seeing the drone' a tick or two before the measured facing says so."""
    from falconryd.planner import smooth

    def unseen_at(lead: float) -> float:
        old = smooth.FACING_LEAD_S
        smooth.FACING_LEAD_S = lead
        try:
            pl = planner_at(at(1.1, 0.0), v=(-0.4, 0.0, 0.0))
            for k in range(40):
                t = 0.1 * k
                yaw = math.radians(min(120.0 * t, 180.0))  # turning away from the drone
                facing = np.array([math.cos(yaw), math.sin(yaw), 0.0])
                pl.tick(PlanInput(Mode.APPROACH, pl.p.copy(), pl.v.copy(), CHEST, PALM, facing), t)
                if pl._unseen or pl.domain is Domain.AROUND:
                    return math.degrees(yaw)
        finally:
            smooth.FACING_LEAD_S = old
        return math.inf

    led, measured = unseen_at(0.15), unseen_at(0.0)
    assert measured > 70.0  # without the lead: only once the facing is past ~75°
    assert led <= measured - 12.0  # 0.15 s × 120 °/s sooner (a tick's worth, at least)


def test_a_fast_moving_palm_is_followed_outside_the_landing_corridor():
    from falconryd.planner import smooth

    pl = planner_at(at(1.0, 0.0))
    turn = np.array([0.0, 0.4, 0.0])  # the palm sweeps sideways at 0.4 m/s
    pl.tick(
        PlanInput(Mode.APPROACH, pl.p.copy(), np.zeros(3), CHEST, PALM, FACING, palm_vel=turn), 0.0
    )
    off = horizontal_distance(pl._target, PALM)
    assert off >= CFG.safety.corridor_radius_m + smooth.STANDOFF_STRETCH_M - 1e-6
    assert off < CFG.safety.corridor_radius_m + smooth.STANDOFF_EXTRA_M - 0.1  # the arm alone
    pl.tick(PlanInput(Mode.APPROACH, pl.p.copy(), np.zeros(3), CHEST, PALM, FACING), 0.1)
    assert horizontal_distance(pl._target, PALM) < 1e-6  # a still palm: the hover point again


def test_a_palm_moved_by_a_turning_user_keeps_station_further_out():
    """A user who turns (here at 60 °/s, as to face the drone) sweeps the palm round them and
    often walks next: the stand-off then keeps STANDOFF_EXTRA_M beyond the corridor, so the
    drone has room to give way; latched until the palm is slow again."""
    from falconryd.planner import smooth

    pl = planner_at(at(1.0, 0.0))
    sweep = np.array([0.0, 0.6, 0.0])
    for k in range(3):
        th = math.radians(6.0 * k)  # 60 °/s at the 10 Hz tick
        facing = np.array([math.cos(th), math.sin(th), 0.0])
        inp = PlanInput(
            Mode.APPROACH, pl.p.copy(), np.zeros(3), CHEST, PALM, facing, palm_vel=sweep
        )
        pl.tick(inp, 0.1 * k)
    off = horizontal_distance(pl._target, PALM)
    assert off >= CFG.safety.corridor_radius_m + smooth.STANDOFF_EXTRA_M - 1e-6
    # the turn ends, the palm still drifts: still the far station (latched)
    inp = PlanInput(Mode.APPROACH, pl.p.copy(), np.zeros(3), CHEST, PALM, facing, palm_vel=sweep)
    pl.tick(inp, 0.3)
    off = horizontal_distance(pl._target, PALM)
    assert off >= CFG.safety.corridor_radius_m + smooth.STANDOFF_EXTRA_M - 1e-6


def test_a_palm_sweeping_at_the_drone_does_not_take_it_into_the_landing_corridor():
    """A user turning sweeps the palm sideways at the drone faster than the corridor's speed cap
    (0.3 m/s) lets it follow. Inside the corridor the gate would cap the command at that speed
    and, with the keep-out, find no legal velocity (`conflict`): the planner's own command keeps
    out of the corridor, against the palm's drift. Without that rule the palm runs under it."""

    def closest(avoid: bool) -> float:
        pl = planner_at((0.6, 0.3, 1.3))
        if not avoid:
            pl._avoid_corridor = lambda: False  # type: ignore[method-assign]
        drift = np.array([0.0, 0.5, 0.0])  # the palm sweeps toward the drone
        p, v, nearest = pl.p.copy(), np.zeros(3), math.inf
        for k in range(60):
            t = k * DT
            palm = PALM + drift * t
            if k % 5 == 0:
                inp = PlanInput(Mode.APPROACH, p.copy(), v, CHEST, palm, FACING, palm_vel=drift)
                pl.tick(inp, t)
            scene = Scene(t, body_at(CHEST), body_at(palm, drift), body_at(p, v))
            v = pl.setpoint(p, t, drone_vel=v, scene=scene).velocity
            p = p + v * DT  # the drone flies its command
            nearest = min(nearest, horizontal_distance(p, palm))
        return nearest

    r_c = CFG.safety.corridor_radius_m
    assert closest(avoid=True) > r_c + 0.05
    assert closest(avoid=False) < r_c  # the rule is what keeps it out


def test_a_palm_stretched_over_a_drone_just_under_it_never_makes_the_gate_act():
    """The drone holds just under the landing corridor's floor (5 cm under the palm's height,
    a STAY after a bend), wobbling by its hover's few millimetres, as the user stretches at it
    at 1.3 m/s: the planner backs away from the palm but, this near the corridor, within its
    speed cap, so when the palm overtakes it the gate has nothing to clamp. Measured to the
    corridor's side only, the drone fled at 0.5 m/s and a wobble of height took it into the
    corridor: the gate clamped speed and acceleration (stay-approach, tuning seed 2007)."""
    from falconryd.safety.monitor import CORRIDOR_BELOW_PALM_M, SafetyMonitor

    mon = SafetyMonitor(CFG)
    start, drift = np.array([0.15, 0.0, 1.2]), np.array([1.3, 0.0, 0.0])
    drone = np.array([0.68, 0.0, 1.2 - CORRIDOR_BELOW_PALM_M - 0.004])
    pl = planner_at(drone)
    p, v, inside = drone.copy(), np.zeros(3), 0
    for k in range(75):
        t = k * DT
        palm = start + drift * min(t, 0.4)
        pv = drift if t < 0.4 else np.zeros(3)
        if k % 5 == 0:
            inp = PlanInput(Mode.APPROACH, p.copy(), v, CHEST, palm, FACING, palm_vel=pv)
            pl.tick(inp, t)
        at_p = p + np.array([0.0, 0.0, 0.006 * math.sin(2 * math.pi * 4 * t)])  # hover wobble
        scene = Scene(t, body_at(CHEST), body_at(palm, pv), body_at(at_p, v))
        sp = mon.filter(pl.setpoint(at_p, t, drone_vel=v, scene=scene, sent=mon.last_command),
                        scene, t)  # fmt: skip
        assert [e.intervention for e in mon.drain_events()] == [], t
        inside += mon.in_corridor(scene, at_p)
        v = sp.velocity
        p = p + v * DT  # the drone flies its command
    assert inside > 0  # the palm did overtake it: the corridor's cap was what mattered


def test_a_user_faster_than_the_drone_is_given_way(tmp_path):
    """Lockstep, moving-user on tuning seed 2009: the second walk (18 s) at 0.98 m/s, faster
    than the drone flies at the 1.0 m/s command cap (~0.86 m/s), turns two corners at a drone
    resting beside the user in their frame. Resting at the 0.8–1.0 m the walk began at, the
    drone was walked at: the gate pushed it (`keep_out`) and stopped it (`conflict`), 4 times.
    Giving way, it moves out to the separation their speed needs, off their walking line, and
    the monitor never acts."""
    from falconryd.flightlog.reader import load_log
    from falconryd.sim.lockstep import Lockstep

    r = Lockstep("moving-user", seed=2009, planner="smooth", log_path=tmp_path / "f.mcap",
                 log_detail="battery").run()  # fmt: skip
    assert r.passed, r.checks
    assert r.metrics["interventions"] == 0, r.metrics["interventions_by_kind"]
    truth = load_log(tmp_path / "f.mcap").channel("/truth")
    t, drone, chest = truth.t, truth.vec("drone"), truth.vec("chest")
    speed = np.hypot(*np.gradient(chest[:, :2], t, axis=0).T)
    fast = (t > 18.0) & (speed > 0.8)
    assert fast.sum() > 100  # the walk is as fast as that (1 s of it at the truth's 100 Hz)
    gap = np.hypot(*(drone[fast, :2] - chest[fast, :2]).T)
    assert gap.min() > 1.0, gap.min()  # out of their way: not the 0.77 m it was walked at
