"""The paper's planner: P = P_c + k'·d every Δt, as a held POSITION setpoint, in each domain."""

from __future__ import annotations

import math

import numpy as np
import pytest

from falconryd.config import Config
from falconryd.geometry import horizontal_distance, norm, yaw_towards
from falconryd.planner.domains import Domain, Mode, PlanInput
from falconryd.planner.paper import PaperPlanner
from falconryd.setpoint import SetpointKind

CFG = Config()
CHEST = np.array([0.0, 0.0, 1.3])
PALM = np.array([0.6, 0.0, 1.05])
FACING = np.array([1.0, 0.0, 0.0])
HOVER = np.array([0.6, 0.0, 1.30])  # palm + 0.25 m, inside the derived band [1.05, 1.60]


def at(r: float, bearing_deg: float, z: float = 1.3) -> np.ndarray:
    b = math.radians(bearing_deg)
    return np.array([r * math.cos(b), r * math.sin(b), z])


def tick(pl: PaperPlanner, drone, mode=Mode.APPROACH, palm=PALM, now=0.0):
    pl.tick(PlanInput(mode, drone, np.zeros(3), CHEST, palm, FACING), now)
    sp = pl.setpoint(drone, now)
    assert sp.kind is SetpointKind.POSITION
    return sp


@pytest.fixture
def pl() -> PaperPlanner:
    p = PaperPlanner(CFG)
    p.reset(np.zeros(3), np.zeros(3), 0.0)
    return p


def test_domain_2_is_eq_6(pl):
    drone = at(1.0, 10)
    sp = tick(pl, drone)
    d = HOVER - drone
    k = 0.2 if norm(d) >= 0.3 else 0.5
    assert sp.position == pytest.approx(drone + k * d)
    assert pl.domain is Domain.WEBER


def test_k_prime_switches_near_the_palm(pl):
    drone = HOVER + np.array([0.2, 0.05, 0.0])
    # drone inside r_v but outside r_p (0.8 m from the chest)
    assert horizontal_distance(drone, CHEST) > CFG.user.arm_length_m
    sp = tick(pl, drone)
    assert sp.position == pytest.approx(drone + 0.5 * (HOVER - drone))


def test_domain_1_is_a_constant_speed_step(pl):
    drone = at(2.5, 20)
    sp = tick(pl, drone)
    step = sp.position - drone
    assert norm(step) == pytest.approx(CFG.planner.far_speed_mps * CFG.planner.dt_s)
    assert np.dot(step, HOVER - drone) / (norm(step) * norm(HOVER - drone)) == pytest.approx(1.0)


def test_domain_3_steps_along_the_circle(pl):
    drone = at(CFG.user.arm_length_m, 60)
    sp = tick(pl, drone)
    assert pl.domain is Domain.CIRCLE
    assert horizontal_distance(sp.position, CHEST) == pytest.approx(CFG.user.arm_length_m)
    b = math.degrees(math.atan2(sp.position[1], sp.position[0]))
    assert b == pytest.approx(60 - 0.2 * 60)  # k' of the remaining arc (palm bearing 0°)


def test_domain_4_holds_the_goal(pl):
    drone = at(1.0, 10)
    palm = np.array([0.2, 0.0, 1.0])
    g0 = tick(pl, drone, palm=palm).position
    g1 = tick(pl, drone + 0.1, palm=palm, now=0.1).position
    assert pl.domain is Domain.HOLD and np.array_equal(g0, drone) and np.array_equal(g1, g0)


def test_goal_is_held_between_ticks(pl):
    drone = at(1.0, 10)
    g = tick(pl, drone).position
    for k in range(1, 5):
        assert np.array_equal(pl.setpoint(drone + 0.01 * k, 0.02 * k).position, g)


def test_stay_freezes_the_goal_where_the_drone_was(pl):
    drone = at(1.0, 10)
    tick(pl, drone)
    g = tick(pl, drone, mode=Mode.STAY, now=0.1).position
    # the drone coasts on (inertia): the paper's goal stays put, so it swings back (§V-C)
    g2 = tick(pl, drone + np.array([-0.1, 0, 0]), mode=Mode.STAY, now=0.2).position
    assert np.array_equal(g, drone) and np.array_equal(g2, g)


@pytest.mark.parametrize("bearing", [0, 60, -60, 120])
def test_yaw_toward_the_chest(pl, bearing):
    drone = at(1.1, bearing)
    assert tick(pl, drone).yaw_rad == pytest.approx(yaw_towards(drone, CHEST))


def test_final_descends_over_the_palm(pl):
    drone = HOVER + np.array([0.02, 0.0, 0.0])
    z = [tick(pl, drone, mode=Mode.FINAL, now=0.1 * k).position[2] for k in range(3)]
    assert z[0] > z[1] > z[2] and z[0] - z[1] == pytest.approx(CFG.planner.descent_speed_mps * 0.1)
