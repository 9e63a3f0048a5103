"""Kalman tracker on synthetic trajectories: accuracy, gaps, outliers, bad frames, the Scene."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from falconryd.config import MocapSettings, TrackerSettings
from falconryd.geometry import quat_from_yaw
from falconryd.mocap.tracker import Tracker
from falconryd.scene import MocapFrame, RigidBodySample

RATE = 120.0
W = 2 * math.pi * 0.3  # a hand-like loop: 0.8 m radius, 1.5 m/s, 2.8 m/s² centripetal
IDQ = np.array([0.0, 0.0, 0.0, 1.0])


def truth(t: float) -> tuple[np.ndarray, np.ndarray]:
    p = np.array([0.8 * math.cos(W * t), 0.8 * math.sin(W * t), 1.0 + 0.2 * math.sin(2 * W * t)])
    v = np.array(
        [-0.8 * W * math.sin(W * t), 0.8 * W * math.cos(W * t), 0.4 * W * math.cos(2 * W * t)]
    )
    return p, v


def frame(
    k: int, pos: np.ndarray, valid: bool = True, q: np.ndarray = IDQ, body: int = 1
) -> MocapFrame:
    t = k / RATE
    return MocapFrame(k, t, t, (RigidBodySample(body, pos, q, 0.0004, valid),))


def tracker(**kw: object) -> Tracker:
    t = Tracker(MocapSettings(), dataclasses.replace(TrackerSettings(), **kw))
    t.set_body_ids({"drone": 1})
    return t


@pytest.mark.parametrize("model", ["ca", "cv"])
def test_accuracy_with_noise_and_dropped_frames(model: str) -> None:
    rng = np.random.default_rng(7)
    trk = tracker(model=model)
    perr, verr = [], []
    for k in range(int(10 * RATE)):
        if rng.random() < 0.05:
            continue  # 5 % of frames lost
        p, v = truth(k / RATE)
        trk.ingest(frame(k, p + rng.normal(0.0, 0.0005, 3)))
        if k > RATE:  # after a second of convergence
            b = trk.body("drone", k / RATE)
            perr.append(np.sum((b.position - p) ** 2))
            verr.append(np.sum((b.velocity - v) ** 2))
    p_rms, v_rms = math.sqrt(np.mean(perr)), math.sqrt(np.mean(verr))
    assert p_rms < 0.002
    if model == "ca":  # the default; CV lags the curve (measured ≈ 0.07 m/s here)
        assert v_rms < 0.05
    else:
        assert v_rms < 0.1


def test_gap_is_predicted_then_recovered() -> None:
    trk = tracker()
    gap = range(int(3 * RATE), int(3.2 * RATE))  # 200 ms without the body
    worst_in_gap = 0.0
    for k in range(int(4 * RATE)):
        p, _ = truth(k / RATE)
        now = k / RATE
        if k in gap:
            b = trk.body("drone", now)
            worst_in_gap = max(worst_in_gap, float(np.linalg.norm(b.position - p)))
            if now - gap.start / RATE > 0.11:
                assert not b.trusted  # old data is predicted but not trusted
            continue
        trk.ingest(frame(k, p))
        b = trk.body("drone", now)
        assert b.trusted or k < 3  # trusted from the third fix on
        if k == gap.stop + 3:
            assert np.linalg.norm(b.position - p) < 0.002  # recovered within 25 ms
    assert worst_in_gap < 0.02  # predicted through the gap to within 2 cm
    assert trk.stats(4.0)["drone"]["resets"] == 0


def test_outlier_is_rejected_and_a_real_jump_is_accepted_after_a_run() -> None:
    trk = tracker(reset_after_rejects=5)
    for k in range(240):
        trk.ingest(frame(k, truth(k / RATE)[0]))
    before = trk.body("drone", 239 / RATE).position.copy()
    p, _ = truth(240 / RATE)
    trk.ingest(frame(240, p + np.array([0.5, 0.0, 0.0])))
    b = trk.body("drone", 240 / RATE)
    assert np.linalg.norm(b.position - p) < 0.01  # the 0.5 m outlier did not pull it
    assert trk.stats(2.0)["drone"]["rejects"] == 1
    assert np.linalg.norm(before - p) < 0.05
    # The body really moved 1 m: after 5 rejects in a row the filter restarts there.
    for k in range(241, 247):
        trk.ingest(frame(k, np.array([5.0, 5.0, 1.0])))
    assert np.linalg.norm(trk.body("drone", 247 / RATE).position - [5, 5, 1]) < 0.01
    assert trk.stats(2.1)["drone"]["resets"] == 1


def test_invalid_repeated_and_backwards_frames() -> None:
    trk = tracker()
    for k in range(200):
        trk.ingest(frame(k, np.array([k * 0.01, 0.0, 1.0])))
    at = trk.body("drone", 199 / RATE).position.copy()
    trk.ingest(frame(200, np.array([9.0, 9.0, 9.0]), valid=False))  # tracking_valid = 0
    trk.ingest(frame(199, np.array([9.0, 9.0, 9.0])))  # repeated
    trk.ingest(frame(190, np.array([9.0, 9.0, 9.0])))  # backwards (UDP reordering)
    s = trk.stats(1.0)
    assert s["drone"]["invalid"] == 1 and s["frames_ignored"] == 2
    assert np.allclose(trk.body("drone", 199 / RATE).position, at)
    # A Motive restart (frame numbers start again) is not "backwards": the tracks restart.
    trk.ingest(MocapFrame(3, 0.025, 2.0, (RigidBodySample(1, np.array([1.0, 2.0, 1.0]), IDQ),)))
    assert trk.stats(2.0)["restarts"] == 1
    assert np.allclose(trk.body("drone", 2.0).position, [1.0, 2.0, 1.0])
    # A restart whose frame numbers are close to the old ones is told by the clock going back.
    for k in range(4, 10):
        trk.ingest(
            MocapFrame(k, k / RATE + 5.0, 2.0 + k / RATE, (RigidBodySample(1, np.zeros(3), IDQ),))
        )
    trk.ingest(MocapFrame(2, 0.01, 2.2, (RigidBodySample(1, np.ones(3), IDQ),)))
    assert trk.stats(2.2)["restarts"] == 2


def test_scene_palm_offset_chest_forward_and_quaternion_continuity() -> None:
    mocap = dataclasses.replace(MocapSettings(), palm_offset_m=(0.1, 0.0, 0.0))
    trk = Tracker(mocap, TrackerSettings())
    trk.set_body_ids({"chest": 3, "palm": 2, "drone": 1})
    yaw = math.pi / 2
    for k in range(10):
        t = k / RATE
        q = quat_from_yaw(yaw)
        if k % 2:
            q = -q  # Motive may flip the sign; it is the same rotation
        samples = (
            RigidBodySample(3, np.array([0.0, 0.0, 1.4]), quat_from_yaw(yaw)),
            RigidBodySample(2, np.array([0.0, 0.5, 1.2]), q),
            RigidBodySample(1, np.array([1.0, 1.0, 1.0]), IDQ),
        )
        trk.ingest(MocapFrame(k, t, t, samples))
    sc = trk.scene(9 / RATE)
    assert np.allclose(sc.palm.position, [0.0, 0.6, 1.2], atol=1e-3)  # wrist + R(q)·(0.1, 0, 0)
    assert sc.hand_distance == pytest.approx(math.hypot(0.6, 0.2), abs=1e-3)
    assert np.allclose(trk.chest_forward(9 / RATE), [0.0, 1.0, 0.0], atol=1e-6)
    assert sc.palm.quaternion[3] > 0  # sign kept continuous with the first sample
    assert sc.all_trusted()
    later = trk.scene(9 / RATE + 0.5)
    assert not later.all_trusted() and later.drone.age_s == pytest.approx(0.5)
    assert Tracker(MocapSettings(), TrackerSettings()).scene(0.0).drone is None


def test_non_finite_samples_never_reach_the_filter() -> None:
    trk = tracker()
    for k in range(10):
        trk.ingest(frame(k, np.array([0.0, 0.0, 1.0])))
    trk.ingest(frame(10, np.array([np.nan, 0.0, 1.0])))
    trk.ingest(frame(11, np.array([0.0, 0.0, 1.0]), q=np.zeros(4)))
    trk.ingest(frame(12, np.array([0.0, 0.0, 1.0]), q=np.array([0.0, 0.0, 0.0, 2.0])))
    b = trk.body("drone", 12 / RATE)
    assert np.all(np.isfinite(b.position)) and np.allclose(b.position, [0, 0, 1], atol=1e-3)
    assert np.allclose(b.quaternion, [0, 0, 0, 1])  # normalised
    assert trk.stats(0.1)["drone"]["invalid"] == 2


def test_unknown_role_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown body role"):
        tracker().set_body_ids({"wing": 4})


@pytest.mark.parametrize("model", ["ca", "cv"])
def test_the_float_prediction_is_numpys_to_the_bit(model: str) -> None:
    """body() predicts on floats: the numbers of numpy's x[0] + h·x[1] (+ h²/2·x[2])."""
    rng = np.random.default_rng(3)
    trk = tracker(model=model)
    for k in range(1, 200):
        p, _ = truth(k / RATE)
        trk.ingest(frame(k, p + rng.normal(0.0, 0.0004, 3)))
        x = trk._tracks["drone"].x
        assert x is not None
        for ahead in (0.0, rng.uniform(0.0, 0.02), 0.7):  # 0.7: clamped at MAX_EXTRAPOLATION_S
            now = k / RATE + ahead
            b = trk.body("drone", now)
            assert b is not None
            h = min(now - k / RATE, 0.5)  # the frame's time is its received time here
            if model == "ca":
                want_p, want_v = x[0] + h * x[1] + (0.5 * h * h) * x[2], x[1] + h * x[2]
            else:
                want_p, want_v = x[0] + h * x[1], x[1]
            assert b.position.tolist() == want_p.tolist()
            assert b.velocity.tolist() == want_v.tolist()
