"""The safety monitor: properties under hypothesis, faults → actions, the most severe wins."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from falconryd.config import Config, replace
from falconryd.geometry import horizontal_distance, norm
from falconryd.safety.monitor import RESPONSE_S, Action, Fault, SafetyMonitor
from falconryd.scene import BodyState, Scene
from falconryd.setpoint import Setpoint, SetpointKind, Telemetry

CFG = Config()
S = CFG.safety
Q = np.array([0.0, 0.0, 0.0, 1.0])
T = S.reaction_time_s
FMIN, FMAX = np.array(S.fence.min_m), np.array(S.fence.max_m)


def body(p, v=(0.0, 0.0, 0.0), age=0.01, trusted=True, q=Q) -> BodyState:
    return BodyState(np.asarray(p, float), np.asarray(v, float), np.asarray(q, float), age, trusted)


def nominal(now=10.0, **over) -> Scene:
    parts = {
        "chest": body([0.0, 0.0, 1.3]),
        "palm": body([0.6, 0.0, 1.05]),
        "drone": body([1.5, 0.0, 1.3]),
    }
    parts.update(over)
    return Scene(now, parts["chest"], parts["palm"], parts["drone"])


def link(now=10.0) -> Telemetry:
    return Telemetry(connected=True, last_rx_s=now - 0.01)


# --- strategies ------------------------------------------------------------------------

coord = st.floats(-4.0, 4.0, allow_nan=False)
pos = st.tuples(coord, coord, st.floats(-0.5, 3.0, allow_nan=False)).map(np.array)
small_v = st.tuples(*[st.floats(-2.0, 2.0)] * 3).map(np.array)
hostile = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-100.0, 100.0),
    st.sampled_from([0.0, 1e300, -1e300, float("nan"), float("inf")]),
)
hostile_vec = st.tuples(hostile, hostile, hostile).map(np.array)
ages = st.floats(0.0, 0.5)


@st.composite
def scenes(draw):
    chest = draw(pos)
    near = draw(st.booleans())
    # half of the drones near the chest, where keep-out matters
    if near:
        off = draw(st.tuples(*[st.floats(-1.0, 1.0)] * 3).map(np.array))
        drone = chest + off
    else:
        drone = draw(pos)
    palm = chest + draw(st.tuples(*[st.floats(-0.8, 0.8)] * 3).map(np.array))
    if draw(st.booleans()):  # sometimes put the drone in the landing corridor
        drone = palm + np.array([draw(st.floats(-0.15, 0.15)), 0.0, draw(st.floats(0.0, 0.4))])
    return Scene(
        10.0,
        body(chest, draw(small_v), draw(ages)),
        body(palm, draw(small_v), draw(ages), draw(st.booleans())),
        body(drone, draw(small_v), draw(ages)),
    )


def corridor(scene: Scene, p) -> bool:
    """Independent statement of the landing corridor."""
    palm, chest = scene.palm, scene.chest
    return (
        palm.trusted
        and horizontal_distance(palm.position, chest.position) > CFG.planner.r_s_m
        and horizontal_distance(p, palm.position) <= S.corridor_radius_m
        and p[2] >= palm.position[2] - 0.05
    )


def in_fence(p, tol=1e-6) -> bool:
    return bool(np.all(p >= FMIN - tol) and np.all(p <= FMAX + tol))


# --- properties --------------------------------------------------------------------------


# The scene of issue 10: the drone at the fence's edge (y = -3.0), the palm at the same
# place and untrusted, the chest 0.375 m away and rising at 1 m/s, a zero command. The
# keep-out says "away from the chest", which is through the wall.
ISSUE10_WALL = Scene(
    10.0,
    body([0.0, -2.625, 1.0], v=(0.0, 0.0, 1.0)),
    body([0.0, -3.0, 1.0], trusted=False),
    body([0.0, -3.0, 1.0]),
)


@settings(max_examples=300, deadline=None)
@given(scenes(), hostile_vec, st.floats(0.0, 0.2))
@example(ISSUE10_WALL, np.zeros(3), 0.1)
@example(ISSUE10_WALL, np.zeros(3), 0.0)
def test_velocity_outputs_are_always_safe(scene, v, dt):
    """Speed and fence always hold; the keep-out too, but down the corridor over the palm
    or when it conflicts with the fence — then the monitor says so and never closes in."""
    mon = SafetyMonitor(CFG)
    mon.filter(Setpoint(SetpointKind.VELOCITY, velocity=np.zeros(3)), scene, 10.0 - dt)
    mon.drain_events()
    out = mon.filter(Setpoint(SetpointKind.VELOCITY, velocity=v), scene, 10.0)
    if out.kind is SetpointKind.HOVER:
        assert not np.all(np.isfinite(v))  # only a non-finite command is replaced by HOVER
        return
    assert out.kind is SetpointKind.VELOCITY
    w = out.velocity
    assert np.all(np.isfinite(w))
    p, c, vc = scene.drone.position, scene.chest.position, scene.chest.velocity
    assert norm(w) <= S.v_max_mps + 1e-9
    q = p + w * T
    if in_fence(p):
        assert in_fence(q)
    if norm(p - c) >= S.keep_out_radius_m:  # relative to where the chest will be
        kept_out = norm(q - (c + vc * T)) >= S.keep_out_radius_m - 1e-6
    else:  # already inside (the user stepped in): never close on the chest
        kept_out = np.dot(w - vc, p - c) >= -1e-9
    if kept_out:
        return
    if corridor(scene, p) and norm(w) <= S.corridor_speed_mps + 1e-9:
        return  # the only way in: slowly, down the corridor over the palm
    # No velocity keeps out inside the fence: a controlled stop or a fenced escape, logged.
    kinds = {e.intervention for e in mon.drain_events()}
    assert "conflict" in kinds, kinds
    assert np.dot(w, p - c) >= -1e-9  # it never flies toward the chest


def test_conflict_keep_out_against_the_wall_flees_along_it():
    """Pinned against the wall by a user walking in: the escape slides along the wall."""
    mon = SafetyMonitor(CFG)
    s = Scene(
        10.0,
        body([0.2, -2.6, 1.3], v=(0.0, -1.5, 0.0)),  # a user faster than v_max, toward the wall
        body([0.0, 0.0, 1.0], trusted=False),
        body([0.0, -3.0, 1.3]),
    )
    out = mon.filter(Setpoint(SetpointKind.VELOCITY, velocity=np.zeros(3)), s, 10.0)
    w = out.velocity
    assert in_fence(s.drone.position + w * T) and norm(w) <= S.v_max_mps + 1e-9
    assert w[1] >= -1e-9 and w[0] < -0.3  # along the wall, away from the chest's side
    kinds = {e.intervention for e in mon.drain_events()}
    assert kinds & {"fallback", "conflict"}, kinds


def test_conflict_with_no_way_out_is_a_controlled_stop():
    """Cornered (the chest straight through the corner's diagonal): stop, named `conflict`."""
    mon = SafetyMonitor(CFG)
    corner = np.array([-3.0, -3.0, -0.1])
    s = Scene(
        10.0,
        body(corner + np.array([0.2, 0.2, 0.2]), v=(-1.5, -1.5, -1.5)),
        body([0.0, 0.0, 1.0], trusted=False),
        body(corner),
    )
    out = mon.filter(Setpoint(SetpointKind.VELOCITY, velocity=np.zeros(3)), s, 10.0)
    assert out.velocity == pytest.approx(np.zeros(3))
    assert "conflict" in {e.intervention for e in mon.drain_events()}


def test_measured_overspeed_brakes_and_above_ceiling_descends():
    mon = SafetyMonitor(CFG)
    fast = nominal(drone=body([1.5, 0.0, 1.3], v=(S.v_max_mps + 0.5, 0.0, 0.0)))
    a = mon.assess(fast, link(), 10.0)
    assert a.action is Action.BRAKE and a.worst.kind == "overspeed"
    ok = nominal(drone=body([1.5, 0.0, 1.3], v=(S.v_max_mps, 0.0, 0.0)))
    assert mon.assess(ok, link(), 10.0).action is Action.NONE
    high = nominal(drone=body([2.5, 2.5, FMAX[2] + 0.05]))  # far from the user, over the room
    a = mon.assess(high, link(), 10.0)
    assert a.action is Action.LAND and a.worst.kind == "above_ceiling"
    loom = nominal(drone=body([0.8, 0.0, 2.35]))  # over the head: eye 1.6 + 0.2 + 0.3 < 2.35
    assert mon.assess(loom, link(), 10.0).worst.kind == "above_ceiling"
    assert mon.assess(nominal(drone=body([0.8, 0.0, 1.9])), link(), 10.0).action is Action.NONE


def test_a_user_walking_into_the_drone_pushes_it_away():
    mon = SafetyMonitor(CFG)
    far_palm = body([0.0, 0.6, 1.05])
    s = nominal(
        drone=body([0.7, 0.0, 1.3]), chest=body([0.0, 0.0, 1.3], v=(0.5, 0, 0)), palm=far_palm
    )
    out = mon.filter(Setpoint(SetpointKind.VELOCITY, velocity=np.zeros(3)), s, 10.0)
    # a hover closes at the user's 0.5 m/s; that grows the protective distance past the
    # separation, so the drone must recede faster than the user walks
    r_sep = mon.separation_radius(s, s.drone.position)
    assert r_sep == pytest.approx(mon.base_radius(s) + 0.5 * RESPONSE_S) and r_sep > 0.7
    assert out.velocity[0] > 0.5
    s = nominal(
        drone=body([0.55, 0.0, 1.3]), chest=body([0.0, 0.0, 1.3], v=(0.8, 0, 0)), palm=far_palm
    )
    out = mon.filter(Setpoint(SetpointKind.VELOCITY, velocity=np.zeros(3)), s, 10.1)
    assert out.velocity[0] > 0.4  # it backs away from the walking user


def test_a_user_faster_than_v_max_gets_a_full_speed_escape():
    mon = SafetyMonitor(CFG)
    s = nominal(
        drone=body([0.5, 0.0, 1.3]),
        chest=body([0.0, 0.0, 1.3], v=(3.0, 0, 0)),
        palm=body([0.0, 0.6, 1.05]),
    )
    out = mon.filter(Setpoint(SetpointKind.VELOCITY, velocity=np.zeros(3)), s, 10.0)
    assert out.velocity == pytest.approx([S.v_max_mps, 0.0, 0.0])


@settings(max_examples=300, deadline=None)
@given(scenes(), hostile_vec)
def test_position_outputs_are_always_safe(scene, target):
    mon = SafetyMonitor(CFG)
    out = mon.filter(Setpoint(SetpointKind.POSITION, position=target), scene, 10.0)
    if out.kind is SetpointKind.HOVER:
        assert not np.all(np.isfinite(target))
        return
    g = out.position
    p, c = scene.drone.position, scene.chest.position
    assert np.all(np.isfinite(g))
    in_corr = corridor(scene, p) and corridor(scene, g)
    implied = norm(g - p) * CFG.radio.crazyflie.pos_kp_xy
    assert implied <= S.v_max_mps + 1e-6
    if in_fence(p):
        assert in_fence(g)
    if norm(p - c) >= S.keep_out_radius_m and norm(g - c) < S.keep_out_radius_m - 1e-6:
        assert in_corr and implied <= S.corridor_speed_mps + 1e-6


@settings(max_examples=100, deadline=None)
@given(scenes(), hostile_vec, hostile)
def test_nan_anywhere_in_a_setpoint_becomes_hover(scene, v, yaw):
    mon = SafetyMonitor(CFG)
    sp = Setpoint(SetpointKind.VELOCITY, velocity=np.zeros(3), acceleration=v, yaw_rad=yaw)
    out = mon.filter(sp, scene, 10.0)
    finite = bool(np.all(np.isfinite(v))) and math.isfinite(yaw)
    assert (out.kind is SetpointKind.HOVER) is (not finite)


def test_non_finite_drone_pose_becomes_hover():
    mon = SafetyMonitor(CFG)
    s = nominal(drone=body([float("nan"), 0.0, 1.0]))
    out = mon.filter(Setpoint(SetpointKind.VELOCITY, velocity=np.ones(3)), s, 10.0)
    assert out.kind is SetpointKind.HOVER and mon.interventions == 1


# --- the clamps, by example ---------------------------------------------------------------


def test_speed_is_clamped_along_its_direction_and_logged():
    mon = SafetyMonitor(CFG)
    s = nominal(drone=body([2.0, 2.0, 1.3]))
    out = mon.filter(Setpoint(SetpointKind.VELOCITY, velocity=np.array([0.0, 3.0, 0.0])), s, 10.0)
    assert out.velocity == pytest.approx([0.0, S.v_max_mps, 0.0])
    ev = mon.drain_events()
    assert mon.interventions == 1 and ev[0].intervention == "speed" and ev[0].value == 3.0


def test_acceleration_is_limited_between_commands():
    mon = SafetyMonitor(CFG)
    s = nominal(drone=body([2.0, 2.0, 1.3]))
    mon.filter(Setpoint(SetpointKind.VELOCITY, velocity=np.zeros(3)), s, 10.0)
    out = mon.filter(Setpoint(SetpointKind.VELOCITY, velocity=np.array([0.0, 1.0, 0])), s, 10.02)
    assert out.velocity[1] == pytest.approx(S.a_max_mps2 * 0.02)


def test_closing_on_the_chest_is_allowed_only_as_fast_as_the_separation_allows():
    mon = SafetyMonitor(CFG)
    d0 = 0.7
    s = nominal(drone=body([d0, 0.0, 1.3]), palm=body([0.6, 1.0, 1.05]))
    out = mon.filter(Setpoint(SetpointKind.VELOCITY, velocity=np.array([-1.0, 0, 0])), s, 10.0)
    r_prot = mon.protective_radius(s, s.drone.position)
    assert -out.velocity[0] == pytest.approx((d0 - r_prot) / T)
    assert r_prot > S.keep_out_radius_m  # grown by the chest data's age


def test_protective_distance_grows_with_data_age_and_chest_closing_speed():
    mon = SafetyMonitor(CFG)
    p = np.array([1.0, 0.0, 1.3])
    fresh = mon.protective_radius(nominal(chest=body([0, 0, 1.3], age=0.0)), p)
    old = mon.protective_radius(nominal(chest=body([0, 0, 1.3], age=0.2)), p)
    walking = mon.protective_radius(nominal(chest=body([0, 0, 1.3], v=(1.0, 0, 0), age=0.0)), p)
    assert fresh == pytest.approx(S.keep_out_radius_m)
    assert old == pytest.approx(S.keep_out_radius_m + 1.6 * 0.2)
    assert walking == pytest.approx(S.keep_out_radius_m + 1.0 * T)


def test_inside_the_keep_out_the_drone_backs_out():
    mon = SafetyMonitor(CFG)
    s = nominal(drone=body([0.3, 0.0, 1.3]), palm=body([0.0, 0.6, 1.05]))
    out = mon.filter(Setpoint(SetpointKind.VELOCITY, velocity=np.zeros(3)), s, 10.0)
    assert out.velocity[0] > 0.0


def test_the_landing_corridor_lets_the_drone_descend_slowly_onto_a_palm_near_the_chest():
    mon = SafetyMonitor(CFG)
    palm = body([0.40, 0.0, 1.05])
    s = nominal(drone=body([0.41, 0.0, 1.15]), palm=palm)
    assert norm(s.drone.position - s.chest.position) < mon.protective_radius(s, s.drone.position)
    out = mon.filter(Setpoint(SetpointKind.VELOCITY, velocity=np.array([0, 0, -1.0])), s, 10.0)
    assert out.velocity == pytest.approx([0, 0, -S.corridor_speed_mps])
    # an untrusted palm opens no corridor: the same command may not close on the chest
    s2 = nominal(drone=s.drone, palm=body([0.40, 0.0, 1.05], trusted=False))
    out2 = mon.filter(Setpoint(SetpointKind.VELOCITY, velocity=np.array([0, 0, -1.0])), s2, 10.1)
    rel = s.drone.position - s.chest.position
    assert np.dot(out2.velocity, rel) >= -1e-9


def test_position_target_is_pulled_toward_the_drone_and_out_of_keep_out():
    mon = SafetyMonitor(CFG)
    s = nominal(drone=body([1.5, 0.0, 1.3]))
    out = mon.filter(Setpoint(SetpointKind.POSITION, position=np.array([0.0, 0, 1.3])), s, 10.0)
    assert norm(out.position - s.drone.position) <= S.v_max_mps + 1e-9
    assert norm(out.position - s.chest.position) >= S.keep_out_radius_m
    out = mon.filter(Setpoint(SetpointKind.POSITION, position=np.array([9.0, 0, 1.3])), s, 10.1)
    assert out.position[0] <= S.fence.max_m[0]


def test_hover_and_none_pass_through():
    mon = SafetyMonitor(CFG)
    assert mon.filter(None, nominal(), 10.0) is None
    assert mon.filter(Setpoint(SetpointKind.HOVER), nominal(), 10.0).kind is SetpointKind.HOVER
    assert mon.interventions == 0


# --- faults and their ranking ---------------------------------------------------------------

FAULT_CASES = [
    ("nominal", {}, Action.NONE, None),
    ("drone_stale", {"drone": body([1.5, 0, 1.3], age=0.2)}, Action.BRAKE, "drone_stale"),
    ("drone_untrusted", {"drone": body([1.5, 0, 1.3], trusted=False)}, Action.BRAKE, "drone_stale"),
    ("drone_lost", {"drone": body([1.5, 0, 1.3], age=0.8)}, Action.LAND, "drone_lost"),
    ("drone_none", {"drone": None}, Action.LAND, "drone_lost"),
    ("drone_nan", {"drone": body([float("nan"), 0, 1.3])}, Action.HOLD, "not_finite"),
    ("chest_stale", {"chest": body([0, 0, 1.3], age=0.5)}, Action.STAY, "user_stale"),
    ("palm_lost", {"palm": None}, Action.STAY, "user_stale"),
    ("palm_untrusted", {"palm": body([0.6, 0, 1.05], trusted=False)}, Action.STAY, "user_stale"),
]


@pytest.mark.parametrize(
    ("name", "over", "action", "kind"), FAULT_CASES, ids=[c[0] for c in FAULT_CASES]
)
def test_each_fault_maps_to_its_action(name, over, action, kind):
    a = SafetyMonitor(CFG).assess(nominal(**over), link(), 10.0)
    assert a.action is action
    assert (a.worst.kind if a.worst else None) == kind


def test_link_lost_holds():
    a = SafetyMonitor(CFG).assess(nominal(), Telemetry(connected=False, last_rx_s=8.0), 10.0)
    assert a.action is Action.HOLD and a.worst.kind == "link_lost"


@settings(max_examples=200, deadline=None)
@given(
    st.sampled_from([0.01, 0.2, 0.8]),
    st.booleans(),
    st.sampled_from([0.01, 0.5]),
    st.sampled_from([0.0, 5.0]),
)
def test_the_most_severe_fault_wins(drone_age, nan, chest_age, link_age):
    drone = body([float("nan") if nan else 1.5, 0, 1.3], age=drone_age)
    scene = nominal(drone=drone, chest=body([0, 0, 1.3], age=chest_age))
    a = SafetyMonitor(CFG).assess(scene, Telemetry(last_rx_s=10.0 - link_age), 10.0)
    expected = [Action.NONE]
    if drone_age > S.drone_stale_land_s:
        expected.append(Action.LAND)
    elif drone_age > S.drone_stale_brake_s:
        expected.append(Action.BRAKE)
    if nan or link_age > CFG.radio.link_timeout_s:
        expected.append(Action.HOLD)
    if chest_age > S.user_stale_s:
        expected.append(Action.STAY)
    assert a.action is max(expected)
    assert {f.action for f in a.faults} == set(expected) - {Action.NONE}


def test_thresholds_follow_the_config():
    cfg = replace(CFG, **{"safety.drone_stale_brake_s": 0.3, "safety.drone_stale_land_s": 1.0})
    a = SafetyMonitor(cfg).assess(nominal(drone=body([1.5, 0, 1.3], age=0.2)), link(), 10.0)
    assert a.action is Action.NONE


def test_near_the_user_the_drone_stays_below_eye_level():
    mon = SafetyMonitor(CFG)
    ceiling = 1.3 + 0.30 + 0.2  # derived eye height (chest + 0.30) + the looming margin
    near = nominal(drone=body([1.0, 0.0, 1.7]))
    out = mon.filter(Setpoint(SetpointKind.VELOCITY, velocity=np.array([0, 0, 1.0])), near, 10.0)
    assert 1.7 + out.velocity[2] * T <= ceiling + 1e-9
    out = mon.filter(Setpoint(SetpointKind.POSITION, position=np.array([1.0, 0, 2.4])), near, 10.1)
    assert out.position[2] == pytest.approx(ceiling)
    # far from the user only the room fence applies
    far = nominal(drone=body([2.8, 2.8, 1.7]))
    mon2 = SafetyMonitor(CFG)
    out = mon2.filter(
        Setpoint(SetpointKind.POSITION, position=np.array([2.8, 2.8, 2.4])), far, 10.0
    )
    assert out.position[2] == pytest.approx(2.4)


def test_over_the_palm_the_user_may_not_walk_into_the_drone_fast():
    mon = SafetyMonitor(CFG)
    # drone hovering in the corridor over the palm; the user steps forward at 0.6 m/s
    s = nominal(drone=body([0.6, 0.0, 1.2]), chest=body([0.0, 0.0, 1.3], v=(0.6, 0, 0)))
    assert mon.in_corridor(s, s.drone.position)
    out = mon.filter(Setpoint(SetpointKind.VELOCITY, velocity=np.zeros(3)), s, 10.0)
    rel = s.drone.position - s.chest.position
    closing = -np.dot(out.velocity - s.chest.velocity, rel / norm(rel))
    assert closing <= S.corridor_speed_mps + 1e-9 and out.velocity[0] > 0.0


def test_a_reported_timing_fault_ranks_with_the_others_while_it_holds():
    mon = SafetyMonitor(CFG)
    scene = nominal(drone=body([1.5, 0, 1.3]))
    assert mon.assess(scene, link(), 10.0).action is Action.NONE
    mon.report(Fault("loop_stall", Action.BRAKE, "the daemon stalled for 0.30 s", 0.3), 10.0, 0.5)
    a = mon.assess(scene, link(10.2), 10.2)
    assert a.action is Action.BRAKE and a.worst.kind == "loop_stall"
    mon.report(Fault("loop_stall_long", Action.LAND, "stalled 0.8 s", 0.8), 10.2, 0.5)
    assert mon.assess(scene, link(10.3), 10.3).action is Action.LAND
    assert mon.assess(scene, link(10.8), 10.8).action is Action.NONE  # both expired


def test_a_vehicle_that_stopped_answering_is_a_lost_link_even_if_heard():
    tel = Telemetry(connected=False, last_rx_s=9.95, last_ack_s=8.5)  # the backend's verdict
    a = SafetyMonitor(CFG).assess(nominal(drone=body([1.5, 0, 1.3])), tel, 10.0)
    assert a.action is Action.HOLD and a.worst.kind == "link_lost"
    assert a.worst.value == pytest.approx(1.5)
