"""Did the on-board land take? The drone's height against the land it was sent.

A land is a hand-over: the daemon stops streaming and the on-board commander
flies the descent. A streamed setpoint that reaches the drone after the LAND
(a radio that reorders: the stress harness's proxy, udp://) wins on board —
commander.c lets the newest streamed setpoint take priority, and the high-level
planner forgets its land — so the drone holds (or climbs back to) the last
setpoint, and 2 s later the firmware's streamed-setpoint watchdog cuts the
motors in the air. Nothing on the link says so; the mocap does.

The check, from the LAND on (height `z0`, ground `zg`, duration `D`):

* *rising*: the drone more than `RISE_M` above the lowest height seen since;
* *not descending*: the drop so far is less than `DROP_SHARE` of what the slowest
  plausible land would have descended `LAG_S` (plus the link's measured round trip: a slow
  link hands the LAND over late) ago, once that is at least `JUDGE_DROP_M`.
  The slowest plausible land is the high-level commander's 7th-order profile
  (zero speed at both ends) over `max(D, (z0 − zg) / landing speed)`: PX4 lands at
  its own speed, not in `D`.

Either must hold for `PERSIST_S` (two 10 Hz ticks: one noisy pose never decides).
A drone resting on the palm is not judged (it stopped above the ground on purpose).
For 1 m above the floor the verdict comes ≈ 1.1 s after the LAND, before the
firmware's 2 s watchdog.

A backend whose vehicle acknowledges the LAND (MAVLink's COMMAND_ACK; `Telemetry.land_unconfirmed`
until then) starts the land's clock at the acknowledgement (`wait` on every tick before it): under
loss the LAND, queued behind its speed parameter and resent, may reach the drone a second late,
and the descent judged from the send time looked "not taken" (the lockstep loss battery's seed 31).

Sans-IO: `begin(...)`, then `check(height, now, resting)` on every tick (`wait` instead while
the vehicle has not confirmed the land).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

RISE_M = 0.08  # the momentum of a climb braked by the land stays below this
LAG_S = 0.3  # the drone follows the on-board descent this late at most
DROP_SHARE = 0.5  # of the expected drop, the least a land that took has made
JUDGE_DROP_M = 0.06  # a smaller expected drop is within the noise: judge nothing yet
PERSIST_S = 0.1  # a verdict must hold this long


def smooth_fraction(tau: float) -> float:
    """The share of the way a 7th-order rest-to-rest segment has gone at `tau` = t / T."""
    x = min(max(tau, 0.0), 1.0)
    return x**4 * (35.0 - 84.0 * x + 70.0 * x * x - 20.0 * x**3)


@dataclass
class LandWatch:
    """One on-board land under watch (None before `begin`)."""

    landing_speed_mps: float
    t0: float | None = None
    z0: float | None = None
    ground_m: float = 0.0
    duration_s: float = 0.0
    lag_s: float = LAG_S  # how late the drone may follow the land (LAG_S + the link's delay)
    _z_min: float = math.inf
    _since: float | None = None  # the current verdict holds since then
    rising: bool = False  # the last verdict was "climbs" (not "not descending")

    def begin(
        self,
        now: float,
        height: float | None,
        ground: float,
        duration: float,
        link_lag_s: float = 0.0,
    ) -> None:
        """A LAND was sent at `now` from `height` (None: no pose; the first one counts);
        `link_lag_s`: how late the link may deliver it (the measured round trip)."""
        self.ground_m = ground
        self.duration_s = duration
        self.lag_s = LAG_S + max(0.0, min(link_lag_s, 1.0))
        self.t0, self.z0 = (now, height) if height is not None else (None, None)
        self._z_min = math.inf if height is None else height
        self._since = None

    def wait(self, now: float, height: float | None) -> None:
        """The vehicle has not confirmed the land yet (its acknowledgement is on the way): the
        land's clock starts later, from where the drone is then; nothing is judged meanwhile."""
        if height is None or not math.isfinite(height):
            self.t0 = self.z0 = None
        else:
            self.t0, self.z0, self._z_min = now, height, height
        self._since = None
        self.rising = False

    def expected_drop(self, now: float) -> float:
        """How far the slowest plausible land has descended by `now` − `lag_s` (m)."""
        if self.t0 is None or self.z0 is None:
            return 0.0
        span = max(self.z0 - self.ground_m, 0.0)
        dur = max(self.duration_s, span / max(self.landing_speed_mps, 1e-3), 1e-3)
        return span * smooth_fraction((now - self.lag_s - self.t0) / dur)

    def check(self, height: float | None, now: float, resting: bool = False) -> str | None:
        """The reason the land did not take (held `PERSIST_S`), or None."""
        if height is None or not math.isfinite(height) or resting:
            self._since = None
            return None
        if self.t0 is None or self.z0 is None:  # the first pose since the LAND
            self.t0, self.z0, self._z_min = now, height, height
            return None
        self._z_min = min(self._z_min, height)
        reason = None
        expected = self.expected_drop(now)
        drop = self.z0 - height
        self.rising = height - self._z_min > RISE_M
        if self.rising:
            reason = f"the drone climbs {height - self._z_min:.2f} m during the land"
        elif expected >= JUDGE_DROP_M and drop < DROP_SHARE * expected:
            reason = (f"the drone descended {max(drop, 0.0):.2f} m in {now - self.t0:.1f} s "
                      f"of the land (at least {DROP_SHARE * expected:.2f} m expected)")  # fmt: skip
        if reason is None:
            self._since = None
            return None
        if self._since is None:
            self._since = now
        return reason if now - self._since >= PERSIST_S - 1e-9 else None
