"""The mocap against the drone's own estimate, in flight.

The pose gate judges each mocap pose against the last one; it cannot see a
stream that is wrong from the start or walks away slowly (a swapped rigid
body, Motive re-solving onto another object, an estimator that diverged).
The vehicle's own position estimate (CRTP `stateEstimate`, MAVLink
`LOCAL_POSITION_NED`, both in the world frame) is an independent witness:
when the two disagree by more than `limit_m` — plus what the drone flies in
the age of the telemetry — for `hold_s`, one of them is wrong and neither can
be steered by: the named fault "mocap and the drone's estimate disagree"
lands in place. Stale telemetry or an untracked drone judges nothing (the
link and dropout faults own those).

Sans-IO: `update(...)` takes the values and `now`.
"""

from __future__ import annotations

import math

import numpy as np

from falconryd.geometry import is_finite, norm
from falconryd.scene import BodyState
from falconryd.setpoint import Telemetry

FAULT = "mocap and the drone's estimate disagree"
LIMIT_M = 0.3  # the estimator converges onto the mocap within a few cm in steady flight
HOLD_S = 0.5  # a re-converging estimator (after a dropout) is back well within this
FRESH_S = 0.3  # telemetry older than this judges nothing
TELEMETRY_PERIOD_S = 0.1  # the estimate in the last datagram may be this much older


class EstimateCheck:
    """Sustained disagreement between the tracked drone and the vehicle's estimate."""

    def __init__(self, limit_m: float = LIMIT_M, hold_s: float = HOLD_S) -> None:
        self.limit_m = limit_m
        self.hold_s = hold_s
        self._since: float | None = None
        self.error_m: float | None = None  # the last judged disagreement (status)

    def update(
        self, drone: BodyState | None, tel: Telemetry | None, now: float, airborne: bool
    ) -> str | None:
        """The fault's reason while the disagreement has lasted `hold_s`, else None."""
        est = None if tel is None else tel.position
        if (
            not airborne
            or drone is None
            or not drone.trusted
            or est is None
            or tel is None
            or tel.age(now) > FRESH_S
            or not is_finite(np.asarray(est, dtype=float), drone.position, drone.velocity)
        ):
            self._since = self.error_m = None
            return None
        err = norm(np.asarray(est, dtype=float) - drone.position)
        self.error_m = err
        age = tel.age(now) + TELEMETRY_PERIOD_S
        if err <= self.limit_m + norm(drone.velocity) * age:
            self._since = None
            return None
        if self._since is None:
            self._since = now
        if now - self._since < self.hold_s:
            return None
        return f"{FAULT} by {err:.2f} m" if math.isfinite(err) else FAULT
