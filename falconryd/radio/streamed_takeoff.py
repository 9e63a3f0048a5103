"""A take-off flown by streamed position setpoints, for vehicles whose dead-man watches the stream.

Why not the Crazyflie's on-board high-level take-off: while the high-level
commander flies, no firmware timer watches the host. The only dead-man for
that phase is the supervisor's emergency-stop watchdog, which is a 1 s
compile-time constant and, once armed, stays armed for the session — so a host
that freezes for 1 s anywhere in the flight cuts the motors in the air. A
streamed take-off leaves the drone under the commander's own watchdog in
every airborne phase (level out after 0.5 s without a setpoint, motors off
after 2 s): a freeze shorter than that is ridden out, and a host that dies
still stops the drone. The on-board land stays high-level: if the host dies
during it, the drone lands by itself.

`StreamedTakeoff` is sans-IO: `point(now)` is where the drone should be at
`now` — a climb straight up from where it stood, on the same 7th-order profile
as the firmware's planner (no velocity, acceleration or jerk at either end),
then a hold at the top until the flight's own setpoints take over.
"""

from __future__ import annotations

import math

import numpy as np

from falconryd.geometry import Vec

STREAM_PERIOD_S = 0.02  # 50 Hz, the rate cflib's examples stream position setpoints at


def smoothstep7(s: float) -> float:
    """0 → 1 on s ∈ [0, 1] with zero first, second and third derivatives at both ends."""
    s = min(max(s, 0.0), 1.0)
    return s**4 * (35.0 + s * (-84.0 + s * (70.0 - 20.0 * s)))


# The profile's peak slope, d smoothstep7/ds at s = ½: the climb's top speed is this × Δz / T.
PEAK_SLOPE = 35.0 / 16.0


class StreamedTakeoff:
    """Straight up from `start` to height `height_m` (absolute z) in `duration_s`, then hold."""

    def __init__(
        self, start: Vec, height_m: float, duration_s: float, yaw_rad: float, now: float
    ) -> None:
        if not (math.isfinite(height_m) and math.isfinite(duration_s) and math.isfinite(yaw_rad)):
            raise ValueError("take-off: non-finite height, duration or yaw")
        self.start = np.array(start, dtype=float)
        self.height_m = float(height_m)
        self.duration_s = max(float(duration_s), STREAM_PERIOD_S)
        self.yaw_rad = float(yaw_rad)
        self.t0 = now
        self.next_s = now  # the next setpoint is due then

    def point(self, now: float) -> Vec:
        """Where the drone is to be at `now`."""
        s = smoothstep7((now - self.t0) / self.duration_s)
        z0 = float(self.start[2])
        return np.array([self.start[0], self.start[1], z0 + (self.height_m - z0) * s])

    def restart(self, now: float) -> None:
        """Start the climb again from `now` (the drone is not yet armed: it waits there)."""
        self.t0 = now

    def is_due(self, now: float) -> bool:
        """A setpoint is due at `now` (a microsecond early counts: float grid times)."""
        return now >= self.next_s - 1e-6

    def due(self, now: float) -> bool:
        """True when a setpoint is due at `now`; then the next one is scheduled on the grid."""
        if not self.is_due(now):
            return False
        periods = math.floor((now - self.t0) / STREAM_PERIOD_S + 1e-6) + 1
        self.next_s = self.t0 + periods * STREAM_PERIOD_S
        return True
