"""Gesture: threshold with hysteresis and debounce, untrusted → STAY, bend anticipation."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from falconryd.config import Config
from falconryd.fsm.gesture import Gesture, GestureDetector
from falconryd.scene import BodyState, Scene

Q = np.array([0.0, 0.0, 0.0, 1.0])
CHEST = np.array([0.0, 0.0, 1.3])


def body(p, v=(0.0, 0.0, 0.0), age=0.01, trusted=True) -> BodyState:
    return BodyState(np.asarray(p, float), np.asarray(v, float), Q, age, trusted)


def scene_at(d: float, rate: float = 0.0, now: float = 0.0, **palm_kw) -> Scene:
    """Palm d metres in front of the chest, d changing at `rate`."""
    palm = body(CHEST + np.array([d, 0.0, 0.0]), (rate, 0.0, 0.0), **palm_kw)
    return Scene(now, body(CHEST), palm, body([2.0, 0.0, 1.3]))


@pytest.fixture
def det() -> GestureDetector:
    return GestureDetector(Config().gesture)


def run(det: GestureDetector, ds, dt=0.1, rates=None):
    out = []
    for k, d in enumerate(ds):
        rate = 0.0 if rates is None else rates[k]
        out.append(det.update(scene_at(d, rate, k * dt), k * dt))
    return out


def test_stretched_is_approach_after_debounce_bent_is_stay(det):
    r = run(det, [0.6] * 3 + [0.1] * 3)
    assert [x.gesture for x in r] == [Gesture.STAY] + [Gesture.APPROACH] * 3 + [Gesture.STAY] * 2
    assert r[0].reason == "debounce"


def test_a_blip_shorter_than_the_debounce_is_ignored(det):
    # one 50 ms frame above the band at 20 Hz
    r = run(det, [0.2, 0.6, 0.2, 0.2], dt=0.05)
    assert all(x.gesture is Gesture.STAY for x in r)


def test_inside_the_band_the_gesture_keeps_its_value(det):
    r = run(det, [0.6, 0.6, 0.31, 0.28, 0.31])
    assert [x.gesture for x in r][1:] == [Gesture.APPROACH] * 4
    det.reset()
    r = run(det, [0.1, 0.32, 0.29, 0.32])
    assert all(x.gesture is Gesture.STAY for x in r)


@pytest.mark.parametrize("start", [0.1, 0.6])
def test_a_hand_held_at_the_threshold_with_noise_never_chatters(det, start):
    rng = np.random.default_rng(4)
    d_th = Config().gesture.d_th_m
    # settle on one side, then hold the hand at d_th with 1 cm tracker noise for 60 s at 100 Hz
    ds = [start] * 30 + list(d_th + rng.normal(0.0, 0.01, 6000))
    r = run(det, ds, dt=0.01)
    changes = sum(a.gesture is not b.gesture for a, b in itertools.pairwise(r[30:]))
    assert changes == 0


def test_without_hysteresis_and_debounce_the_same_hand_would_chatter():
    """The previous test can fail: a bare threshold chatters on the same data."""
    from falconryd.config import replace

    cfg = replace(Config(), **{"gesture.hysteresis_m": 0.0, "gesture.debounce_s": 0.0})
    det = GestureDetector(cfg.gesture)
    rng = np.random.default_rng(4)
    r = run(det, list(0.30 + rng.normal(0.0, 0.01, 1000)), dt=0.01)
    assert sum(a.gesture is not b.gesture for a, b in itertools.pairwise(r)) > 100


@pytest.mark.parametrize(
    ("kw", "why"),
    [
        ({"trusted": False}, "palm not tracked"),
        ({"age": 0.5}, "palm stale"),
        ({"age": float("nan")}, "palm stale"),
    ],
)
def test_untrusted_or_stale_palm_means_stay_at_once(det, kw, why):
    run(det, [0.6, 0.6])
    assert det.gesture is Gesture.APPROACH
    r = det.update(scene_at(0.6, now=0.2, **kw), 0.2)
    assert r.gesture is Gesture.STAY and not r.trusted and why in r.reason


def test_missing_chest_means_stay(det):
    run(det, [0.6, 0.6])
    s = Scene(0.2, None, body(CHEST + np.array([0.6, 0.0, 0.0])), None)
    r = det.update(s, 0.2)
    assert r.gesture is Gesture.STAY and r.d is None and "no chest" in r.reason


def test_a_bend_is_anticipated_before_d_crosses_the_threshold(det):
    # arm bending at 1 m/s from 0.65 m: anticipated while d is still well above d_th
    ds = [0.65, 0.65] + [0.65 - 0.1 * k for k in range(1, 6)]
    rates = [0.0, 0.0] + [-1.0] * 5
    r = run(det, ds, rates=rates)
    first = next(k for k, x in enumerate(r) if x.bend_anticipated)
    assert r[first].gesture is Gesture.APPROACH and r[first].d > Config().gesture.d_th_m + 0.1
    stay = next(k for k, x in enumerate(r) if k > 2 and x.gesture is Gesture.STAY)
    assert first < stay


def test_slow_drift_or_a_steady_arm_is_not_a_bend(det):
    r = run(det, [0.6] * 5, rates=[0.0, 0.0, -0.05, -0.1, 0.2])
    assert not any(x.bend_anticipated for x in r)
