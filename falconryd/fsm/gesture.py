"""The arm gesture of paper §III, made robust for real users.

The paper compares the chest–hand distance d with d_th = 0.30 m: a
stretched arm (d > d_th) means APPROACH, a bent arm means STAY. On top of
that:

* a hysteresis band (d_th ± `hysteresis_m`) and a debounce (`debounce_s`):
  a hand held at the threshold, with tracker noise on d, never chatters;
* an untrusted or stale chest or palm means STAY at once (never approach a
  person you cannot see);
* anticipation (the paper's future work, §V-C): while APPROACH, a falling d
  whose linear prediction `anticipation_s` ahead crosses the lower band edge
  flags `bend_anticipated`, so the planner can brake before the bend lands.

Pure: `GestureDetector.update(scene, now)` returns a `GestureReading`.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from falconryd.config import GestureSettings
from falconryd.scene import Scene

# A falling d slower than this is noise or a slow drift, not the start of a bend (m/s).
MIN_BEND_RATE_MPS = 0.15


class Gesture(enum.Enum):
    STAY = "stay"
    APPROACH = "approach"


@dataclass(frozen=True, slots=True)
class GestureReading:
    """The debounced gesture at one instant, and what it was read from."""

    gesture: Gesture
    d: float | None  # chest–palm distance (m), None when not measurable
    d_rate: float | None  # its rate (m/s)
    bend_anticipated: bool  # APPROACH, but a bend is predicted within the horizon
    trusted: bool  # chest and palm present, trusted and fresh
    reason: str  # why: "stretched", "bent", "hysteresis", "debounce", "untrusted: ..."


class GestureDetector:
    """Debounced, hysteretic gesture with bend anticipation."""

    def __init__(self, settings: GestureSettings, user_stale_s: float = 0.2) -> None:
        self.settings = settings
        self.user_stale_s = user_stale_s
        self.gesture = Gesture.STAY
        self._candidate: Gesture | None = None
        self._candidate_since = 0.0

    def reset(self) -> None:
        """Back to STAY, forgetting any pending change."""
        self.gesture = Gesture.STAY
        self._candidate = None

    def _untrusted_reason(self, scene: Scene) -> str | None:
        for role in ("chest", "palm"):
            body = getattr(scene, role)
            if body is None:
                return f"untrusted: no {role}"
            if not body.trusted:
                return f"untrusted: {role} not tracked"
            if not (body.age_s <= self.user_stale_s):  # also catches NaN ages
                return f"untrusted: {role} stale ({body.age_s:.3f} s)"
        return None

    def update(self, scene: Scene, now: float) -> GestureReading:
        """Read the gesture from `scene` at `now`."""
        s = self.settings
        bad = self._untrusted_reason(scene)
        d = scene.hand_distance
        rate = scene.hand_distance_rate
        if bad is None and (d is None or not math.isfinite(d)):
            bad = "untrusted: d not finite"
        if bad is not None:
            self.gesture = Gesture.STAY  # no debounce: losing sight of the user stops at once
            self._candidate = None
            return GestureReading(Gesture.STAY, None, None, False, False, bad)
        assert d is not None
        if rate is not None and not math.isfinite(rate):
            rate = None

        lo, hi = s.d_th_m - s.hysteresis_m, s.d_th_m + s.hysteresis_m
        if d > hi:
            raw, why = Gesture.APPROACH, "stretched"
        elif d < lo:
            raw, why = Gesture.STAY, "bent"
        else:
            raw, why = self.gesture, "hysteresis"  # inside the band: keep the current value

        if raw is self.gesture:
            self._candidate = None
        elif self._candidate is not raw:
            self._candidate, self._candidate_since = raw, now
            why = "debounce"
        if self._candidate is raw:
            if now - self._candidate_since >= s.debounce_s - 1e-9:  # float-safe
                self.gesture = raw
                self._candidate = None
            else:
                why = "debounce"

        anticipated = self.gesture is Gesture.APPROACH and (
            bend_predicted(d, rate, s) or (raw is Gesture.STAY and bending(rate))
        )
        return GestureReading(self.gesture, d, rate, anticipated, True, why)


def bending(rate: float | None) -> bool:
    """The hand is moving toward the chest faster than the noise floor."""
    return rate is not None and math.isfinite(rate) and rate < -MIN_BEND_RATE_MPS


def bend_predicted(d: float | None, rate: float | None, s: GestureSettings) -> bool:
    """A bend predicted within `anticipation_s`: d's linear prediction crosses the lower
    band edge. Pure, so the planner can ask it at the setpoint rate between ticks."""
    if d is None or not math.isfinite(d) or not bending(rate):
        return False
    assert rate is not None
    return d + rate * s.anticipation_s < s.d_th_m - s.hysteresis_m
