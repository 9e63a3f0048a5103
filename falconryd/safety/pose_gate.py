"""The pose gate: every drone pose sent to the drone's estimator is physically plausible.

Motive is trusted for *where* a body is, but one bad solve, a swapped rigid
body or a forged datagram must not steer the on-board estimator. A pose is
accepted only if

* it is tracked (Motive's tracking-valid flag) and finite;
* it is fresh enough: the frame's age when read (Motive's own latency plus
  how much later than the link's usual latency it was read,
  `MocapFrame.age_s`) ≤ `refuse_age_s` — the receiver's own limit for a
  frame that waited (`mocap.staleness`), for which a pose moved on by the
  tracked velocity (the Station) is still within centimetres;
* it lies inside the room fence grown by `fence_margin_m`;
* it is reachable from the last accepted pose: within `jitter_m` plus what a
  Flapper can fly in the elapsed time — at most `v_max_mps` from the last pose,
  and at most ½·`a_max_mps2`·dt² from where the last velocity would have taken it.

A rejected pose is neither forwarded nor given to the tracker, so the drone's
track ages exactly as in a mocap dropout: the monitor brakes on the on-board
estimate, then lands in place. A run of `fault_after` rejections is the named
fault "mocap pose implausible" (`fault`), shown in status and the log.

A stream late as a whole — poses older than `max_age_s` (the monitor's
`drone_stale_brake_s`), or holes longer than `refuse_age_s` between them, kept coming
for `late_span_s`: a starved receiver, frames in bursts (of which the Station
takes the newest, fresh, every burst), not the one burst read at once after a
stall nor one dropout — is the fault
"mocap stream late" (`late_fault`) until none was that old for `late_hold_s`:
the monitor brakes and hovers on the on-board estimate, which the poses,
moved on to the present, keep feeding. Refusing them instead left the drone
on dead reckoning, and a stream that flickers across the limit made the
estimate jump at each return (a landing at 2.5 m/s in lockstep).

Sans-IO: `check(...)` takes the pose and its times as values.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from falconryd.config import Config
from falconryd.geometry import Vec
from falconryd.mocap.staleness import MAX_DELAY_S

# A Flapper Nimble+ flies ≲ 3 m/s and its thrust/drag bound its acceleration well below
# 10 m/s²; the gate uses these physical bounds, not the (lower) configured flight caps.
FLAPPER_MAX_SPEED_MPS = 4.0
FLAPPER_MAX_ACCEL_MPS2 = 10.0
FAULT = "mocap pose implausible"
LATE_FAULT = "mocap stream late"


@dataclass(frozen=True)
class GateLimits:
    """What a plausible drone pose satisfies."""

    fence_min: tuple[float, float, float]
    fence_max: tuple[float, float, float]
    fence_margin_m: float = 0.5
    v_max_mps: float = FLAPPER_MAX_SPEED_MPS
    a_max_mps2: float = FLAPPER_MAX_ACCEL_MPS2
    jitter_m: float = 0.05  # marker noise and Motive re-solves
    max_age_s: float = 0.1  # older: a late pose (the stream late as a whole, if it lasts)
    refuse_age_s: float = MAX_DELAY_S  # older: refused
    late_span_s: float = 0.1  # late poses for this long: the stream is late (s)
    late_hold_s: float = 0.5  # ... until none was late for this long (s)
    fault_after: int = 6  # ≈ 50 ms of rejections at 120 Hz

    @classmethod
    def from_config(cls, cfg: Config) -> GateLimits:
        f = cfg.safety.fence
        return cls(
            fence_min=(float(f.min_m[0]), float(f.min_m[1]), float(f.min_m[2])),
            fence_max=(float(f.max_m[0]), float(f.max_m[1]), float(f.max_m[2])),
            max_age_s=cfg.safety.drone_stale_brake_s,
        )


@dataclass(frozen=True, slots=True)
class Verdict:
    accepted: bool
    reason: str | None = None


ACCEPT = Verdict(True)


class PoseGate:
    """Accept/reject each drone pose against the last accepted one (see the module doc)."""

    def __init__(self, limits: GateLimits) -> None:
        self.limits = limits
        m = limits.fence_margin_m
        self._lo = tuple(x - m for x in limits.fence_min)
        self._hi = tuple(x + m for x in limits.fence_max)
        self._p: tuple[float, float, float] | None = None
        self._v = (0.0, 0.0, 0.0)
        self._t = 0.0
        self.rejects_in_row = 0
        self.accepted = 0
        self.rejected = 0
        self.last_reason: str | None = None
        self._late_first = self._late_last = -math.inf  # an episode of late poses (s)
        self._late_worst = 0.0
        self.late_poses = 0

    @property
    def last_accepted_s(self) -> float:
        """When the last pose was accepted (-inf before any)."""
        return self._t if self._p is not None else -math.inf

    def late_for(self, now: float) -> float | None:
        """How long the stream has been late as a whole (s), None while it is not."""
        lim = self.limits
        span = self._late_last - self._late_first
        if now - self._late_last > lim.late_hold_s or span < lim.late_span_s:
            return None
        return span

    def late_fault(self, now: float) -> str | None:
        """ "mocap stream late: …" while the stream is late as a whole (see the module doc)."""
        span = self.late_for(now)
        if span is None:
            return None
        return f"{LATE_FAULT}: poses up to {self._late_worst:.3f} s old for {span:.1f} s"

    @property
    def fault(self) -> str | None:
        """The named fault while a run of rejections lasts, with the last reason."""
        if self.rejects_in_row < self.limits.fault_after:
            return None
        return f"{FAULT}: {self.last_reason}"

    def check(
        self,
        position: Vec,
        *,
        t: float,
        tracking_valid: bool = True,
        latency_s: float | None = None,
    ) -> Verdict:
        """Judge one pose observed at `t` (the frame's receive time, s)."""
        lim = self.limits
        try:
            p = (float(position[0]), float(position[1]), float(position[2]))
        except (TypeError, ValueError, IndexError):
            return self._reject("not a position")
        if not tracking_valid:
            return self._reject("tracking not valid")
        if not (math.isfinite(p[0] + p[1] + p[2]) and math.isfinite(t)):
            return self._reject("not finite")
        if self._p is not None and t - self._t > lim.refuse_age_s:
            self._late(t, t - self._t)  # a hole: the last pose was that old when this came
        if latency_s is not None and not latency_s <= lim.max_age_s:
            self._late(t, latency_s)
            if not latency_s <= lim.refuse_age_s:
                return self._reject(f"stale: {latency_s:.3f} s old")
        lo, hi = self._lo, self._hi
        if not (lo[0] <= p[0] <= hi[0] and lo[1] <= p[1] <= hi[1] and lo[2] <= p[2] <= hi[2]):
            i = next(i for i in range(3) if not lo[i] <= p[i] <= hi[i])
            return self._reject(f"outside the fence: {'xyz'[i]} = {_short(p[i])} m")
        last = self._p
        if last is not None:
            dt = max(0.0, t - self._t)
            dx, dy, dz = p[0] - last[0], p[1] - last[1], p[2] - last[2]
            moved = math.sqrt(dx * dx + dy * dy + dz * dz)
            reach = lim.jitter_m + lim.v_max_mps * dt
            if moved > reach:
                return self._reject(f"jump of {_short(moved)} m in {dt:.3f} s (≤ {reach:.2f})")
            v = self._v
            ox, oy, oz = dx - v[0] * dt, dy - v[1] * dt, dz - v[2] * dt
            off = math.sqrt(ox * ox + oy * oy + oz * oz)  # from where its velocity led
            if off > lim.jitter_m + 0.5 * lim.a_max_mps2 * dt * dt:
                return self._reject(f"off its course by {_short(off)} m in {dt:.3f} s")
        self._accept(p, t)
        return ACCEPT

    def _late(self, t: float, age: float) -> None:
        """A pose this old when read, or a hole that long before it: part of a late episode."""
        if t - self._late_last > self.limits.late_hold_s:
            self._late_first, self._late_worst = t, 0.0  # a new episode
        self._late_last = t
        self._late_worst = max(self._late_worst, age)
        self.late_poses += 1

    def _accept(self, p: tuple[float, float, float], t: float) -> None:
        if self._p is not None and t > self._t:
            dt = t - self._t
            vmax = self.limits.v_max_mps
            raw = [max(-vmax, min(vmax, (p[i] - self._p[i]) / dt)) for i in range(3)]
            # Smoothed: 120 Hz differences of 0.5 mm noise are ±0.1 m/s each.
            k = min(1.0, dt / 0.05)
            self._v = (
                self._v[0] + k * (raw[0] - self._v[0]),
                self._v[1] + k * (raw[1] - self._v[1]),
                self._v[2] + k * (raw[2] - self._v[2]),
            )
        self._p, self._t = p, t
        self.accepted += 1
        self.rejects_in_row = 0

    def _reject(self, reason: str) -> Verdict:
        self.rejected += 1
        self.rejects_in_row += 1
        self.last_reason = reason
        return Verdict(False, reason)

    def stats(self) -> dict[str, object]:
        return {
            "accepted": self.accepted,
            "rejected": self.rejected,
            "rejects_in_row": self.rejects_in_row,
            "late_poses": self.late_poses,
            "last_reason": self.last_reason,
            "fault": self.fault,
        }


def _short(x: float) -> str:
    return f"{x:.3g}" if abs(x) < 1e6 else f"{x:.1e}"
