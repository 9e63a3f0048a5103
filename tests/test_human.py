"""The simulated human: gestures, timing, walking, tremor, the palm as a landing surface."""

from __future__ import annotations

import math

import numpy as np
import pytest

from falconryd.sim.human import BENT, STRETCHED, Human, HumanSpec, ScriptStep
from falconryd.sim.recorded import load_flight


def run(h: Human, until: float, dt: float = 0.01) -> list[tuple[float, float]]:
    out = []
    t = h.t
    while t < until - 1e-9:
        t = round(t + dt, 9)
        h.step_to(t)
        out.append((t, h.hand_distance))
    return out


@pytest.mark.parametrize("arm", [0.55, 0.65, 0.75])
def test_stretch_puts_palm_at_arms_length_and_elbow_height(arm: float) -> None:
    spec = HumanSpec(height_m=1.75, arm_length_m=arm, tremor_m=0.0, sway_m=0.0,
                     script=[ScriptStep(1.0, "stretch")])  # fmt: skip
    h = Human(spec)
    run(h, 0.5)
    assert h.gesture == BENT and h.hand_distance < 0.28
    run(h, 3.0)
    assert h.gesture == STRETCHED
    assert h.hand_distance == pytest.approx(arm, abs=1e-6)
    assert h.palm_position[2] == pytest.approx(spec.elbow_height_m, abs=1e-6)
    # In front of the chest (facing +x), a little to the right.
    rel = h.palm_position - h.chest_position
    assert rel[0] > 0.4 and rel[1] < 0


def test_bend_takes_human_time() -> None:
    spec = HumanSpec(gesture=STRETCHED, tremor_m=0.0, sway_m=0.0,
                     script=[ScriptStep(1.0, "bend", duration_s=0.4)])  # fmt: skip
    h = Human(spec)
    trace = run(h, 2.0, dt=0.005)
    crossing = next(t for t, d in trace if d < 0.30)
    done = next(t for t, d in trace if d <= trace[-1][1] + 1e-4)
    assert 1.1 < crossing < 1.4  # d_th is crossed part-way, not instantly
    assert 1.3 <= done <= 1.45
    assert h.gesture == BENT


def test_reach_holds_the_palm_at_a_given_distance() -> None:
    spec = HumanSpec(tremor_m=0.0, sway_m=0.0, script=[ScriptStep(0.5, "reach", d_m=0.30)])
    h = Human(spec)
    run(h, 2.0)
    assert h.hand_distance == pytest.approx(0.30, abs=1e-4)


def test_tremor_is_small_and_fast() -> None:
    spec = HumanSpec(gesture=STRETCHED, tremor_m=0.002, sway_m=0.0)
    h = Human(spec, seed=4)
    ps = []
    for k in range(1, 201):
        h.step_to(k * 0.005)
        ps.append(h.palm_position)
    ps = np.array(ps)
    span = ps.max(0) - ps.min(0)
    assert np.all(span < 0.0045) and np.all(span > 0.002)


def test_walk_reaches_waypoint_below_speed_limit_and_turns() -> None:
    spec = HumanSpec(tremor_m=0.0, sway_m=0.0,
                     script=[ScriptStep(0.0, "walk", to=(2.0, 2.0), speed_mps=3.0)])  # fmt: skip
    h = Human(spec)
    speeds = []
    for k in range(1, 801):
        h.step_to(k * 0.01)
        speeds.append(h.speed)
    assert max(speeds) <= 1.5 + 1e-9
    assert h.chest_position[:2] == pytest.approx([2.0, 2.0], abs=0.02)
    assert math.degrees(h.yaw) == pytest.approx(45.0, abs=1.0)


def test_turn_and_face_drone() -> None:
    spec = HumanSpec(script=[ScriptStep(0.0, "turn", facing_deg=90.0, rate_dps=90.0)])
    h = Human(spec)
    h.step_to(0.5)
    assert math.degrees(h.yaw) == pytest.approx(45.0, abs=2.0)
    h.step_to(2.0)
    assert math.degrees(h.yaw) == pytest.approx(90.0, abs=0.5)
    g = Human(HumanSpec(script=[ScriptStep(0.0, "face_drone", rate_dps=180.0)]))
    g.drone_xy = (-2.0, 0.0)
    for k in range(1, 301):
        g.step_to(k * 0.01)
    assert abs(abs(math.degrees(g.yaw)) - 180.0) < 1.0


def test_palm_is_a_landing_surface_only_over_it() -> None:
    h = Human(HumanSpec(gesture=STRETCHED, tremor_m=0.0, sway_m=0.0))
    p = h.palm_position
    assert h.support_height(p[0], p[1]) == pytest.approx(p[2])
    assert h.support_height(p[0] + 0.04, p[1]) == pytest.approx(p[2])
    assert h.support_height(p[0] + 0.2, p[1]) is None


def test_same_seed_same_tremor() -> None:
    a, b, c = (Human(HumanSpec(), seed=s) for s in (1, 1, 2))
    for h in (a, b, c):
        h.step_to(0.37)
    assert np.array_equal(a.palm_position, b.palm_position)
    assert not np.array_equal(a.palm_position, c.palm_position)


def test_replay_follows_the_recorded_chest() -> None:
    flight = load_flight("2025-02-28-15-28-16")
    tr = flight.tracks["chest"]
    h = Human(HumanSpec(replay=tr, replay_offset_s=50.0, sway_m=0.0))
    h.step_to(8.0)
    want = tr.position_at(58.0)
    assert h.chest_position[:2] == pytest.approx(want[:2], abs=1e-6)
    # A real walk: the chest moved by metres over the recording.
    assert np.ptp(tr.position[:, 1]) > 3.0


def test_walk_a_path_without_stopping_at_corners() -> None:
    path = ((1.0, 0.0), (1.0, 1.0), (0.0, 1.0))
    spec = HumanSpec(tremor_m=0.0, sway_m=0.0,
                     script=[ScriptStep(0.0, "walk", path=path, speed_mps=0.8)])  # fmt: skip
    h = Human(spec)
    trace = []
    for k in range(1, 801):
        h.step_to(k * 0.01)
        trace.append((h.chest_position[:2].copy(), h.speed))
    near_corner = [v for p, v in trace if np.hypot(p[0] - 1.0, p[1] - 1.0) < 0.15]
    assert near_corner and min(near_corner) > 0.7  # rounds the corner at walking speed
    assert h.chest_position[:2] == pytest.approx([0.0, 1.0], abs=0.02)
    assert h.speed == 0.0
    assert max(v for _p, v in trace) <= 0.8 + 1e-9
