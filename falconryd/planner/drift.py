"""A body's drift: its mean velocity over a short window, blind to tremor.

The tracker's velocity of the palm is the palm's true velocity, tremor included: a 6 mm
tremor at 9 Hz moves the palm at up to 0.5 m/s while it stays within 6 mm of where it
was (threshold-chatter), and a gate on that speed ("too fast to follow into the landing
corridor") never let the drone land. What the corridor cares about is where the palm
goes: the displacement over a window W, divided by W. A tremor of amplitude A biases
that by at most 2·A/W per axis whatever the sampling, while a palm that moves off at
speed v shows v fully once W has passed.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from falconryd.geometry import Vec, is_finite

# The window (s): 2·A/W ≤ 0.04 m/s per axis for a 6 mm tremor, well below the planner's
# PALM_SLOW_MPS; a palm that starts to move is seen at full speed after W (3 ticks).
DRIFT_WINDOW_S = 0.3
# A sample gap longer than this (s: the body was lost, a stalled loop) starts over.
DRIFT_GAP_S = 0.5


class Drift:
    """Mean velocity over the last `window_s` of positions given at `now` (sans-IO)."""

    def __init__(self, window_s: float = DRIFT_WINDOW_S, gap_s: float = DRIFT_GAP_S) -> None:
        self.window_s = window_s
        self.gap_s = gap_s
        self._samples: deque[tuple[float, Vec]] = deque()

    def reset(self) -> None:
        self._samples.clear()

    def update(self, position: Vec | None, now: float) -> Vec | None:
        """Add this tick's position (None: unknown) and return the drift velocity, or None
        until half a window of positions is known."""
        if position is None or not is_finite(position):
            self._samples.clear()
            return None
        s = self._samples
        if s and not (0.0 < now - s[-1][0] <= self.gap_s):
            s.clear()  # a gap (or time going backwards): the old positions say nothing now
        s.append((now, np.array(position, dtype=float)))
        # Keep the newest sample at least a window old as the far end.
        while len(s) >= 2 and now - s[1][0] >= self.window_s:
            s.popleft()
        t0, p0 = s[0]
        dt = now - t0
        if dt < 0.5 * self.window_s or not math.isfinite(dt):
            return None
        v: Vec = (s[-1][1] - p0) / dt
        return v
