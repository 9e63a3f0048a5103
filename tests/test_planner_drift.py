"""The palm's drift (`planner/drift.py`): where the palm goes, not how it trembles."""

from __future__ import annotations

import math

import numpy as np

from falconryd.planner.drift import DRIFT_WINDOW_S, Drift
from falconryd.planner.smooth import PALM_FAST_MPS, PALM_SLOW_MPS

PALM = np.array([0.7, -0.1, 1.1])
X = np.array([1.0, 0.0, 0.0])


def tremor(t: float, amp: float = 0.006, hz: float = 9.0) -> np.ndarray:
    w = 2 * math.pi * hz
    return amp * np.array([math.sin(w * t), math.sin(1.07 * w * t + 1.0), math.sin(w * t + 2.0)])


def test_a_strong_tremor_is_no_drift_though_its_velocity_is_fast() -> None:
    """threshold-chatter: 6 mm at 9 Hz moves the palm at ~0.3 m/s per axis; it goes nowhere."""
    d = Drift()
    speeds, tremor_speeds = [], []
    for k in range(100):  # 10 s of ticks at 10 Hz, at an odd phase to the tremor
        t = 0.1 * k + 0.013
        v = d.update(PALM + tremor(t), t)
        if v is not None:
            speeds.append(math.hypot(v[0], v[1]))
        tv = (tremor(t + 1e-4) - tremor(t)) / 1e-4
        tremor_speeds.append(math.hypot(tv[0], tv[1]))
    assert max(tremor_speeds) > PALM_FAST_MPS  # what the tracker's velocity gate saw
    bound = math.sqrt(2) * 2 * 0.006 / DRIFT_WINDOW_S  # 2A/W per axis, two axes
    assert max(speeds) <= bound + 1e-9
    assert max(speeds) < PALM_SLOW_MPS


def test_a_palm_that_moves_off_shows_its_speed_after_a_window() -> None:
    d = Drift()
    sweep = np.array([0.0, 0.4, 0.0])  # the user turns: the palm sweeps sideways at 0.4 m/s
    seen = None
    for k in range(30):
        t = 0.1 * k
        p = PALM + (sweep * (t - 1.0) if t > 1.0 else 0.0) + tremor(t)
        v = d.update(p, t)
        if t > 1.0 + DRIFT_WINDOW_S + 1e-9:
            assert v is not None and abs(v[1] - 0.4) < 0.05
        if seen is None and v is not None and math.hypot(v[0], v[1]) > PALM_FAST_MPS:
            seen = t
    assert seen is not None and seen - 1.0 <= DRIFT_WINDOW_S + 1e-9


def test_no_drift_from_too_little_or_stale_history() -> None:
    d = Drift()
    assert d.update(PALM, 0.0) is None  # one position: no velocity
    assert d.update(PALM + 0.1 * X, 0.1) is None  # under half a window
    assert d.update(PALM + 0.2 * X, 0.2) is not None
    assert d.update(None, 0.3) is None  # the palm lost: starts over
    assert d.update(PALM, 0.4) is None
    d.update(PALM, 0.5)
    assert d.update(PALM + 5.0 * X, 2.0) is None  # a gap: the old positions say nothing
    assert d.update(PALM + np.nan * X, 2.1) is None
