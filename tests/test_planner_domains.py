"""The shared geometry of §IV: domains, Weber law, circle, never from behind, altitude band."""

from __future__ import annotations

import math

import numpy as np
import pytest

from falconryd.config import Config, replace
from falconryd.geometry import horizontal_distance, yaw_towards
from falconryd.planner.domains import Domain, Geometry, behind, facing_cos

CFG = Config()
G = Geometry.from_config(CFG)
CHEST = np.array([0.0, 0.0, 1.3])
PALM = np.array([0.6, 0.0, 1.05])  # arm stretched forward (+x), hand below the chest
FACING = np.array([1.0, 0.0, 0.0])


def at(r: float, bearing_deg: float, z: float = 1.3) -> np.ndarray:
    b = math.radians(bearing_deg)
    return np.array([r * math.cos(b), r * math.sin(b), z])


@pytest.mark.parametrize(
    ("drone", "palm", "domain"),
    [
        (at(2.0, 10), PALM, Domain.FAR),
        (at(1.0, 10), PALM, Domain.WEBER),
        (at(0.6, 40), PALM, Domain.CIRCLE),
        (at(1.0, 10), np.array([0.2, 0.0, 1.1]), Domain.HOLD),
    ],
)
def test_domains_by_horizontal_distance(drone, palm, domain):
    assert G.domain(drone, CHEST, palm) is domain
    assert G.aim(drone, CHEST, palm, FACING).domain is domain


def test_r_is_horizontal():
    # 1.0 m out but 1.0 m above the chest: still domain 2 (3-D distance would be 1.41 > r_v)
    assert G.domain(at(1.0, 0, z=2.3), CHEST, PALM) is Domain.WEBER


def test_far_heads_straight_for_the_palm_at_constant_speed():
    a = G.aim(at(2.5, 20), CHEST, PALM, FACING)
    assert a.speed_limit == CFG.planner.far_speed_mps
    assert np.allclose(a.target, a.hover) and np.allclose(a.hover[:2], PALM[:2])


def test_weber_speed_law():
    d = 0.4
    assert G.weber_speed(d) == pytest.approx(0.2 * d / 0.1)
    assert G.weber_speed(0.2) == pytest.approx(0.5 * 0.2 / 0.1)  # k' = 0.5 near the palm
    assert G.weber_speed(3.0) == CFG.planner.v_max_mps  # capped


def test_circle_moves_along_r_p_toward_the_palm_bearing():
    drone = at(CFG.user.arm_length_m, 60)
    a = G.aim(drone, CHEST, PALM, FACING)
    assert a.domain is Domain.CIRCLE
    # target on the circle of radius r_p, at a bearing between the drone's and the palm's
    assert horizontal_distance(a.target, CHEST) == pytest.approx(CFG.user.arm_length_m)
    b = math.degrees(math.atan2(a.target[1], a.target[0]))
    assert 0.0 < b < 60.0
    # the chord to it hugs the circle: it sags less than 1 cm inside r_p
    mid = (a.target + drone) / 2
    assert CFG.user.arm_length_m - horizontal_distance(mid, CHEST) < 0.01


def test_circle_hands_over_to_the_palm_once_the_bearing_matches():
    a = G.aim(at(0.62, 1.0, z=1.3), CHEST, PALM, FACING)
    assert np.allclose(a.target, a.hover)


def test_hold_when_the_palm_is_against_the_chest():
    drone = at(1.0, 0)
    a = G.aim(drone, CHEST, np.array([0.1, 0.1, 1.0]), FACING)
    assert a.domain is Domain.HOLD and a.speed_limit == 0.0 and np.allclose(a.target, drone)


@pytest.mark.parametrize("bearing", [0, 45, -45, 90, 135, 180, -135, 30])
def test_yaw_always_toward_the_chest(bearing):
    drone = at(1.1, bearing)
    a = G.aim(drone, CHEST, PALM, FACING)
    assert a.yaw == pytest.approx(yaw_towards(drone, CHEST))


@pytest.mark.parametrize("bearing", [120, 180, -150, 160])
def test_from_behind_it_goes_around_outside_r_v(bearing):
    drone = at(1.6, bearing)
    a = G.aim(drone, CHEST, PALM, FACING)
    assert a.domain is Domain.AROUND
    assert horizontal_distance(a.target, CHEST) > CFG.planner.r_v_m
    # and it turns toward the front: the target is more in front than the drone
    assert facing_cos(a.target, CHEST, FACING) > facing_cos(drone, CHEST, FACING)


def test_behind_inside_r_v_heads_out_first():
    drone = at(0.8, 170)
    a = G.aim(drone, CHEST, PALM, FACING)
    assert a.domain is Domain.AROUND
    assert horizontal_distance(a.target, CHEST) > horizontal_distance(drone, CHEST) + 0.5


def test_behind_has_hysteresis_and_follows_the_facing():
    side = at(1.6, 92)
    assert not behind(side, CHEST, FACING)
    assert behind(side, CHEST, FACING, was_behind=True)
    # the user turns around: the same drone is now in front
    assert not behind(at(1.6, 180), CHEST, -FACING)
    assert behind(at(1.6, 180), CHEST, FACING)


def test_altitude_band_derived_from_the_chest_or_configured():
    assert G.band(CHEST) == pytest.approx((1.05, 1.60))
    cfg = replace(CFG, **{"user.elbow_height_m": 1.0, "user.eye_height_m": 1.5})
    g = Geometry.from_config(cfg)
    assert g.band(CHEST) == (1.0, 1.5)
    # a hand held low: the cruise altitude stays at the elbow, not below it
    assert g.cruise_z(CHEST, np.array([0.6, 0.0, 0.3])) == 1.0
    # a hand held high: capped at eye level
    assert g.cruise_z(CHEST, np.array([0.6, 0.0, 1.6])) == 1.5
    for a in (g.aim(at(r, 10, z=0.5), CHEST, PALM, FACING) for r in (2.0, 1.0, 0.6)):
        assert 1.0 <= a.target[2] <= 1.5
