"""What the core sees: mocap samples in, a filtered Scene out.

`MocapFrame` is the neutral form of one motion-capture frame, already in
the world frame (Z up, metres, quaternions xyzw): the receiver (real
sockets) and the lockstep driver (simulated time) both turn NatNet bytes
into it, and the tracker consumes it. `Scene` is what the tracker hands to
the rest of the daemon on every tick.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from falconryd.geometry import Quat, Vec, horizontal_distance, norm


@dataclass(frozen=True, slots=True)
class RigidBodySample:
    """One rigid body of one mocap frame, world frame."""

    body_id: int
    position: Vec
    quaternion: Quat
    mean_error_m: float = 0.0
    tracking_valid: bool = True


@dataclass(frozen=True, slots=True)
class MocapFrame:
    """One motion-capture frame in the world frame.

    `timestamp_s` is the server's own frame time (NatNet `fTimestamp`) and
    drives the filters' dt; `received_s` is the local monotonic time the
    datagram arrived, for ages and latency. `latency_s` is Motive's own
    (exposure → send), `wait_s` how much later than the link's usual latency the
    datagram was read (`mocap.staleness`): together, the frame's age when read.
    """

    frame_number: int
    timestamp_s: float
    received_s: float
    bodies: tuple[RigidBodySample, ...]
    latency_s: float | None = None
    wait_s: float = 0.0

    @property
    def age_s(self) -> float:
        """How old the frame was when read: Motive's latency plus the extra wait (s)."""
        return (self.latency_s or 0.0) + self.wait_s

    def body(self, body_id: int) -> RigidBodySample | None:
        """The sample of body `body_id`, if this frame has it."""
        for b in self.bodies:
            if b.body_id == body_id:
                return b
        return None


@dataclass(frozen=True, slots=True)
class BodyState:
    """A filtered body: position, velocity and attitude, with how fresh and trusted it is."""

    position: Vec
    velocity: Vec
    quaternion: Quat
    age_s: float
    trusted: bool

    @property
    def speed(self) -> float:
        return norm(self.velocity)


@dataclass(frozen=True, slots=True)
class Scene:
    """The three bodies the daemon cares about, at time `now` (loop clock, s).

    `palm` is the wrist body moved by the configured offset to the palm
    centre. A body that was never seen is None.
    """

    now: float
    chest: BodyState | None
    palm: BodyState | None
    drone: BodyState | None
    extras: dict[str, float] = field(default_factory=dict)

    @property
    def hand_distance(self) -> float | None:
        """Chest–palm distance d (3-D, m): the gesture signal of paper §III."""
        if self.chest is None or self.palm is None:
            return None
        return norm(self.palm.position - self.chest.position)

    @property
    def hand_distance_rate(self) -> float | None:
        """d/dt of the chest–palm distance (m/s), from the filtered velocities."""
        if self.chest is None or self.palm is None:
            return None
        rel = self.palm.position - self.chest.position
        d = norm(rel)
        if d < 1e-6:
            return 0.0
        return float(np.dot(rel, self.palm.velocity - self.chest.velocity)) / d

    @property
    def drone_chest_distance(self) -> float | None:
        """Horizontal drone–chest distance r (m), as the authors' code measured it."""
        if self.chest is None or self.drone is None:
            return None
        return horizontal_distance(self.drone.position, self.chest.position)

    @property
    def drone_palm_distance(self) -> float | None:
        """3-D drone–palm distance (m)."""
        if self.palm is None or self.drone is None:
            return None
        return norm(self.drone.position - self.palm.position)

    def all_trusted(self) -> bool:
        """True when chest, palm and drone are all present and trusted."""
        return all(b is not None and b.trusted for b in (self.chest, self.palm, self.drone))


def finite_or_none(x: float | None) -> float | None:
    """x if it is a finite number, else None (for status output)."""
    return x if x is not None and math.isfinite(x) else None
