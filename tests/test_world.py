"""The world: human + drone in lockstep, mocap with noise and faults, palm landing, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from falconryd.sim.scenarios import load_scenario
from falconryd.sim.world import BODY_IDS, World


def feed_pose(w: World, t: float) -> None:
    for s in w.mocap_samples(t):
        if s.body_id == 1 and s.tracking_valid:
            w.flapper.external_pose(s.position, s.quaternion)


def test_mocap_samples_ids_noise_and_frames() -> None:
    w = World(load_scenario("palm-landing"), seed=1)
    w.step_to(1.0)
    s = {x.body_id: x for x in w.mocap_samples(1.0)}
    assert set(s) == {1, 2, 3}
    tr = w.truth()
    noise = w.scenario.mocap.noise_m
    assert np.linalg.norm(s[1].position - np.array(tr["drone"])) < 6 * noise
    assert np.linalg.norm(s[3].position - np.array(tr["chest"])) < 6 * noise
    assert not np.array_equal(s[1].position, np.array(tr["drone"]))  # noise is on
    assert all(x.tracking_valid for x in s.values())


def test_dropout_and_occlusion_faults() -> None:
    w = World(load_scenario("user-occluded"), seed=0, randomize=False)
    w.step_to(10.4)
    before = {x.body_id: x for x in w.mocap_samples(10.4)}
    w.step_to(11.0)
    s = {x.body_id: x for x in w.mocap_samples(11.0)}
    assert not s[BODY_IDS["palm"]].tracking_valid
    assert np.array_equal(s[2].position, before[2].position)  # last valid pose
    assert s[1].tracking_valid and s[3].tracking_valid
    d = World(load_scenario("drone-mocap-dropout"), seed=0, randomize=False)
    t_f = d.scenario.faults[0].t
    d.step_to(t_f + 0.5)
    assert {x.body_id for x in d.mocap_samples(t_f + 0.5)} == {2, 3}
    assert d.body_dropped("drone", t_f + 0.5) and not d.body_dropped("drone", t_f + 2.0)


def test_link_fault_queries() -> None:
    w = World(load_scenario("radio-loss"), seed=0)
    assert w.link_loss_rate("radio", 10.0) == 0.0
    assert w.radio_silent(11.0) and w.link_loss_rate("radio", 11.0) == 1.0
    assert w.link_loss_rate("mocap", 11.0) == 0.0
    assert not w.radio_silent(11.8)
    assert 0.0 <= w.link_delay("radio", 1.0) < 0.01
    assert w.sigterm_time() is None
    assert World(load_scenario("sigterm-in-flight"), seed=2).sigterm_time() is not None


def test_drone_lands_on_palm_and_rides_it() -> None:
    w = World(load_scenario("palm-landing"), seed=0, randomize=False)
    f = w.flapper
    w.step_to(9.5)  # the arm is out
    palm = w.human.palm_position
    # Put the drone just above the palm, motors off: it drops onto the palm and stays there.
    f.px, f.py, f.pz = float(palm[0]), float(palm[1]), float(palm[2]) + 0.05
    f.resting = False
    w.step_to(10.5)
    assert w.drone_on_palm and w.touchdowns[-1][1] == "palm"
    assert f.pz == pytest.approx(w.human.palm_position[2], abs=1e-6)
    # The user walks away with the drone on the palm.
    from falconryd.sim.human import ScriptStep

    w.human._script.append(ScriptStep(10.6, "walk", to=(1.0, 0.0), speed_mps=0.5))
    w.step_to(16.0)
    assert w.drone_on_palm
    assert np.linalg.norm(f.position[:2] - w.human.palm_position[:2]) < 0.01


def test_takeoff_and_hover_in_world_with_noisy_mocap() -> None:
    w = World(load_scenario("palm-landing"), seed=5)
    f = w.flapper
    t = 0.0
    while t < 12.0:
        t = round(t + 0.01, 9)
        w.step_to(t)
        feed_pose(w, t)
        if abs(t - 2.0) < 1e-9:
            assert f.arm(True) and f.hl_takeoff(1.0, 3.0)
    assert f.pz == pytest.approx(1.0, abs=0.1) and f.flying


def test_same_seed_same_world() -> None:
    def run(seed: int) -> tuple:
        w = World(load_scenario("moving-user"), seed=seed)
        t = 0.0
        while t < 12.0:
            t = round(t + 0.01, 9)
            w.step_to(t)
            feed_pose(w, t)
            if abs(t - 2.0) < 1e-9:
                w.flapper.arm(True)
                w.flapper.hl_takeoff(1.0, 3.0)
        s = w.mocap_samples(t)
        return tuple(w.flapper.position) + tuple(w.human.palm_position) + tuple(s[0].position)

    assert run(11) == run(11)
    assert run(11) != run(12)


def _custom(faults: list, **top) -> World:
    from falconryd.sim.scenarios import build_scenario

    raw = {"name": "custom", "human": {"gesture": "stretched"}, "faults": faults, **top}
    return World(build_scenario(raw, "custom.yaml"), seed=4)


def test_battery_sag_fault_lowers_voltage_and_costs_thrust() -> None:
    w = _custom([{"kind": "battery_sag", "t": 8.0, "volts": 0.8}])
    f = w.flapper
    t, pwm = 0.0, {}
    while t < 14.0:
        t = round(t + 0.01, 9)
        w.step_to(t)
        feed_pose(w, t)
        if abs(t - 1.0) < 1e-9:
            f.arm(True)
            f.hl_takeoff(1.0, 2.0)
        if abs(t - 7.9) < 1e-9:
            pwm["before"], v_before = f.thrust_pwm, f.battery_v
    # The fault's 0.8 V, plus the sag of the higher current it takes to hold the thrust.
    assert v_before - 1.0 < f.battery_v < v_before - 0.8
    assert f.thrust_pwm > pwm["before"] * 1.05  # the integrators found the extra thrust
    assert f.pz == pytest.approx(1.0, abs=0.1)


def test_mocap_freeze_drop_rate_and_delays() -> None:
    w = _custom(
        [
            {"kind": "mocap_freeze", "t": 1.0, "duration_s": 0.5},
            {"kind": "mocap_latency", "t": 2.0, "duration_s": 1.0, "extra_s": 0.05},
            {"kind": "packet_loss", "link": "mocap", "t": 2.0, "duration_s": 1.0, "rate": 0.3},
        ],
        mocap={"drop_rate": 0.2},
    )
    w.step_to(0.99)
    a = w.mocap_samples(0.99)
    w.step_to(1.2)
    b = w.mocap_samples(1.2)
    assert all(np.array_equal(x.position, y.position) for x, y in zip(a, b, strict=True))
    w.step_to(1.6)
    assert not np.array_equal(w.mocap_samples(1.6)[2].position, a[2].position)
    lost = sum(w.mocap_frame_lost(0.0) for _ in range(2000))
    assert 300 < lost < 500
    base = w.scenario.mocap.latency_s
    assert w.link_delay("mocap", 2.5) == pytest.approx(base + 0.05, abs=0.004)
    assert w.link_delay("mocap", 3.5) == pytest.approx(base, abs=0.004)
    assert w.link_loss_rate("mocap", 2.5) == pytest.approx(0.3)
    assert w.link_loss_rate("radio", 2.5) == 0.0


def _reference_frame(version: tuple[int, int], yup: bool, n: int, samples, t: float) -> bytes:
    """The fake Motive's frame as it was built before the one-struct fast path: `RigidBody`s
    from the samples, a `FrameOfData`, the codec's reference `encode`."""
    import math

    from falconryd.mocap import natnet

    bodies = []
    for s in samples:
        px, py, pz = np.asarray(s.position, dtype=float).tolist()
        qx, qy, qz, qw = np.asarray(s.quaternion, dtype=float).tolist()
        if yup:
            px, py, pz, qx, qy, qz = px, pz, -py, qx, qz, -qy
        valid = bool(s.tracking_valid) and all(map(math.isfinite, (px, py, pz)))
        if not valid:
            px = py = pz = qx = qy = qz = 0.0
            qw = 1.0
        err, flag = float(s.mean_error_m), 1 if valid else 0
        bodies.append(natnet.RigidBody(int(s.body_id), px, py, pz, qx, qy, qz, qw, err, flag))
    ticks = int(t * 10_000_000)
    frac, whole = math.modf(max(t, 0.0))
    msg = natnet.FrameOfData(
        frame_number=n, rigid_bodies=tuple(bodies), timestamp=t,
        stamp_mid_exposure=max(ticks - 20_000, 0), stamp_data_received=ticks,
        stamp_transmit=ticks, precision_timestamp_s=int(whole),
        precision_timestamp_frac=int(frac * 2**32) & 0xFFFFFFFF,
    )  # fmt: skip
    return natnet.encode(msg, version)


@pytest.mark.parametrize(("version", "up"), [((4, 1), "y"), ((3, 0), "z"), ((4, 2), "y")])
def test_lockstep_mocap_rows_make_the_reference_frames(version, up) -> None:
    """World.mocap_rows → MotiveServer.frame_of_rows (lockstep's hot path) gives the bytes of
    mocap_samples → the reference encoder, through occlusion, dropout, freeze and offset."""
    from falconryd.sim.motive import MotiveServer, MotiveSettings

    OFFSET = [0.1, 0, -0.05]
    faults = [
        {"kind": "occlusion", "body": "palm", "t": 0.3, "duration_s": 0.2},
        {"kind": "mocap_dropout", "body": "drone", "t": 0.6, "duration_s": 0.2},
        {"kind": "mocap_freeze", "t": 0.9, "duration_s": 0.1},
        {"kind": "mocap_offset", "body": "chest", "t": 1.1, "duration_s": 0.2, "offset": OFFSET},
        {"kind": "occlusion", "body": "drone", "t": 0.0, "duration_s": 0.05},  # none valid yet
    ]
    fast, ref = _custom(faults), _custom(faults)  # the same seed: the same noise draws
    motive = MotiveServer(MotiveSettings(version=version, up_axis=up))
    kinds = set()
    for k in range(1, 180):
        t = k / 120
        fast.step_to(t)
        ref.step_to(t)
        rows, samples = fast.mocap_rows(t), ref.mocap_samples(t)
        kinds.add((len(rows), all(r[4] for r in rows)))
        want = _reference_frame(version, up == "y", k, samples, t)
        assert motive.frame_of_rows(rows, t) == want
    assert kinds >= {(3, True), (3, False), (2, True)}  # every fault was seen
