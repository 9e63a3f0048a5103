"""How slow the radio link is: the round trips of the protocol's probes.

Both protocols time a probe the vehicle answers at once — CRTP an echo on the
link-control port carrying its send time, MAVLink the TIMESYNC request PX4
answers — and hand each answer's round trip here. What the daemon acts on is a
high percentile of the newest few: a link whose commands and poses reach the
drone 100 ms late is one the on-board estimator flies badly on (the stress
harness measured 1.3–2.2 m/s overspeed in the take-off at 100–160 ms one way),
while one late answer in ten (a busy host, a retried radio packet) is not.

Sans-IO: `add(rtt_s, now)` per answer, `value(now)` when judged.
"""

from __future__ import annotations

import math
from collections import deque

WINDOW = 10  # answers kept: 1 s of a 10 Hz probe
PERCENTILE = 0.9  # one slow answer in ten is noise; two are the link
MAX_AGE_S = 3.0  # answers older than this say nothing about the link now


class RoundTrips:
    """The newest probe round trips and their high percentile."""

    def __init__(self) -> None:
        self._rtts: deque[tuple[float, float]] = deque(maxlen=WINDOW)  # (when, rtt)

    def add(self, rtt_s: float, now: float) -> None:
        """One probe answered, `rtt_s` after it was sent (a negative or absurd one is
        a clock or packet fault: dropped)."""
        if math.isfinite(rtt_s) and 0.0 <= rtt_s < 60.0:
            self._rtts.append((now, rtt_s))

    def value(self, now: float) -> float | None:
        """The `PERCENTILE` round trip of the answers of the last `MAX_AGE_S` (s), or None
        with fewer than half a window of them (nothing to judge by yet)."""
        recent = sorted(r for t, r in self._rtts if now - t <= MAX_AGE_S)
        if len(recent) < WINDOW // 2:
            return None
        k = min(len(recent) - 1, math.ceil(PERCENTILE * len(recent)) - 1)
        return recent[k]
