"""The simulated user: chest, arm, palm and a script of gestures and walks.

Body proportions follow standard anthropometry (chest device at 0.735·H,
elbow at 0.63·H, eyes at 0.936·H of the standing height H). The arm length
is the chest→palm distance with the arm stretched (the paper's r_p, 0.55–0.75 m).

Gestures (paper §III): *stretch* holds the palm out at arm's length at elbow
height, in front of the chest and a little to the right (the right hand);
*bend* brings it back near the chest (d ≈ 0.25 m, below d_th = 0.30 m).
A gesture change follows a minimum-jerk profile over its duration (a bend
takes 0.3–0.5 s). Walking moves the chest toward a waypoint with limited
acceleration (≤ 1.5 m/s) and, by default, turns the chest toward the way it
walks at a limited rate. A physiological tremor (≈ 9 Hz, ~1 mm) and a slow
postural sway (≈ 0.3 Hz) move the palm; sway also moves the chest.

The palm is a landing surface: `support_height(x, y)` gives its height within
`palm_radius_m` of its centre, the floor elsewhere. The world carries a drone
that rests on it.

Sans-IO: `step_to(t)` advances the state; everything else reads it.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from falconryd.geometry import Quat, Vec, quat_from_yaw, wrap_angle
from falconryd.sim.recorded import RecordedTrack

STRETCHED = "stretched"
BENT = "bent"


@dataclass
class ScriptStep:
    """One step of the human's script, starting at `t`.

    action: "stand" | "stretch" | "bend" | "reach" (palm to chest–palm distance `d_m`)
    | "walk" | "turn" | "face_drone".
    """

    t: float
    action: str
    duration_s: float | None = None  # gesture change duration
    to: tuple[float, float] | None = None  # walk target (chest, floor plane)
    path: tuple[tuple[float, float], ...] = ()  # walk through these in order (instead of `to`)
    speed_mps: float = 1.0
    facing_deg: float | None = None  # turn target
    rate_dps: float = 120.0
    d_m: float | None = None  # reach: hold the palm at this chest–palm distance


@dataclass
class HumanSpec:
    """Everything that defines one simulated user (already resolved: no ranges)."""

    height_m: float = 1.70
    arm_length_m: float = 0.65
    position: tuple[float, float] = (0.0, 0.0)  # chest, floor plane
    facing_deg: float = 0.0
    gesture: str = BENT  # initial
    palm_lateral_m: float = 0.12  # right hand: palm this far right of the chest centre
    palm_radius_m: float = 0.06  # landing surface radius
    stretch_s: float = 0.6
    bend_s: float = 0.4
    tremor_m: float = 0.001
    sway_m: float = 0.004
    accel_mps2: float = 1.0
    face_travel: bool = True
    script: list[ScriptStep] = field(default_factory=list)
    replay: RecordedTrack | None = None  # chest path replayed from a recorded flight
    replay_offset_s: float = 0.0

    @property
    def chest_height_m(self) -> float:
        return 0.735 * self.height_m

    @property
    def elbow_height_m(self) -> float:
        return 0.63 * self.height_m

    @property
    def eye_height_m(self) -> float:
        return 0.936 * self.height_m


def _minjerk(s: float) -> float:
    s = 0.0 if s < 0.0 else (1.0 if s > 1.0 else s)
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


class Human:
    """One scripted user; `step_to(t)` then read chest, palm, gesture."""

    def __init__(self, spec: HumanSpec, seed: int = 0) -> None:
        self.spec = spec
        rng = random.Random(seed)
        self._phase = [rng.uniform(0, 2 * math.pi) for _ in range(9)]
        self._freq = (
            rng.uniform(8.0, 11.0),
            rng.uniform(8.0, 11.0),
            rng.uniform(8.0, 11.0),
            rng.uniform(0.2, 0.4),
            rng.uniform(0.2, 0.4),
        )
        self.t = 0.0
        self.x, self.y = (float(c) for c in spec.position)
        self.speed = 0.0
        self.yaw = math.radians(spec.facing_deg)
        self._script = sorted(spec.script, key=lambda s: s.t)
        self._next = 0
        self._walk_to: tuple[float, float] | None = None
        self._walk_queue: list[tuple[float, float]] = []
        self._walk_speed = 0.0
        self._turn_to: float | None = None
        self._turn_rate = math.radians(120.0)
        self._face_drone = False
        self.drone_xy: tuple[float, float] | None = None  # set by the world, for face_drone
        g0 = 1.0 if spec.gesture == STRETCHED else 0.0
        self._g_from = self._g_to = g0
        self._g_t0, self._g_dur = 0.0, 1e-9
        self.g = g0
        self.gesture = spec.gesture
        self._offset_cache: tuple[float, tuple[float, float, float]] | None = None
        # Bodies as float triples (the hot path reads them element-wise); arrays on demand.
        self._palm: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._chest: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._update_bodies(0.0)
        # The last step with dt > 0 (palm before, palm after, dt): palm_velocity, on demand.
        self._palm_step: tuple[tuple[float, ...], tuple[float, ...], float] | None = None

    # ----------------------------------------------------------------- derived geometry

    @property
    def chest_height(self) -> float:
        return self.spec.chest_height_m

    @property
    def elbow_height(self) -> float:
        return self.spec.elbow_height_m

    @property
    def eye_height(self) -> float:
        return self.spec.eye_height_m

    @property
    def arm_length(self) -> float:
        return self.spec.arm_length_m

    @property
    def chest_position(self) -> Vec:
        return np.array(self._chest)

    @property
    def palm_position(self) -> Vec:
        return np.array(self._palm)

    @property
    def chest_xyz(self) -> tuple[float, float, float]:
        """The chest as floats."""
        return self._chest

    @property
    def palm_xyz(self) -> tuple[float, float, float]:
        """The palm as floats (no array: the world reads it at the physics rate)."""
        return self._palm

    @property
    def palm_velocity(self) -> Vec:
        """Palm velocity over the last step that advanced time (m/s)."""
        if self._palm_step is None:
            return np.zeros(3)
        p0, p1, dt = self._palm_step
        return (np.array(p1) - np.array(p0)) / dt

    @property
    def facing(self) -> Vec:
        """Unit horizontal vector the chest faces."""
        return np.array([math.cos(self.yaw), math.sin(self.yaw), 0.0])

    @property
    def chest_quaternion(self) -> Quat:
        return quat_from_yaw(self.yaw)

    @property
    def palm_quaternion(self) -> Quat:
        return quat_from_yaw(self.yaw)

    @property
    def hand_distance(self) -> float:
        """d: chest–palm distance (m)."""
        v = np.array(self._palm) - np.array(self._chest)
        return math.sqrt(float(v @ v))  # = np.linalg.norm(v), without its overhead

    def palm_offset_local(self, g: float) -> tuple[float, float, float]:
        """Palm relative to the chest in the chest frame (forward, left, up) for gesture g∈[0,1]."""
        cached = self._offset_cache
        if cached is not None and cached[0] == g:  # g holds still between gestures
            return cached[1]
        out = self._palm_offset(g)
        self._offset_cache = (g, out)
        return out

    def _palm_offset(self, g: float) -> tuple[float, float, float]:
        s = self.spec
        lat = -s.palm_lateral_m
        # Bent: palm in front of the chest, lower (d ≈ 0.25 m).
        bf, bu = 0.16, -0.15
        # Stretched: arm's length, at elbow height.
        du = s.elbow_height_m - s.chest_height_m
        f2 = s.arm_length_m**2 - lat * lat - du * du
        sf = math.sqrt(max(f2, 0.01))
        return (bf + (sf - bf) * g, lat, bu + (du - bu) * g)

    # ----------------------------------------------------------------- stepping

    def g_for_distance(self, d: float) -> float:
        """The arm extension g whose chest–palm distance is d (bisection; clamped to [0, 1])."""
        lo, hi = 0.0, 1.0
        for _ in range(40):
            mid = (lo + hi) / 2
            if math.dist((0, 0, 0), self.palm_offset_local(mid)) < d:
                lo = mid
            else:
                hi = mid
        return (lo + hi) / 2

    def _start_gesture(
        self, target: str, dur: float | None, t: float, goal: float | None = None
    ) -> None:
        s = self.spec
        if goal is None:
            goal = 1.0 if target == STRETCHED else 0.0
        default = s.stretch_s if target == STRETCHED else s.bend_s
        span = abs(goal - self.g)
        self._g_from, self._g_to = self.g, goal
        self._g_t0 = t
        self._g_dur = max((dur if dur is not None else default) * max(span, 0.2), 1e-3)
        self.gesture = "moving"

    def _apply(self, step: ScriptStep, t: float) -> None:
        a = step.action
        if a == "stretch":
            self._start_gesture(STRETCHED, step.duration_s, t)
        elif a == "bend":
            self._start_gesture(BENT, step.duration_s, t)
        elif a == "reach" and step.d_m is not None:
            g = self.g_for_distance(step.d_m)
            self._start_gesture(STRETCHED if g >= 0.5 else BENT, step.duration_s, t, goal=g)
        elif a == "walk":
            self._walk_queue = list(step.path) if step.path else []
            self._walk_to = self._walk_queue.pop(0) if self._walk_queue else step.to
            self._walk_speed = min(step.speed_mps, 1.5)
            self._face_drone = False
        elif a == "turn":
            if step.facing_deg is not None:
                self._turn_to = math.radians(step.facing_deg)
            self._turn_rate = math.radians(step.rate_dps)
            self._face_drone = False
        elif a == "face_drone":
            self._face_drone = True
            self._turn_rate = math.radians(step.rate_dps)
        # "stand": nothing to start

    def step_to(self, t: float) -> None:
        """Advance to time t (s); call with non-decreasing t (typically every 10 ms)."""
        dt = t - self.t
        if dt < 0:
            return
        while self._next < len(self._script) and self._script[self._next].t <= t:
            self._apply(self._script[self._next], self._script[self._next].t)
            self._next += 1
        s = self.spec
        if s.replay is not None:
            self._replay(t)
        else:
            self._walk(dt)
        self._turn(dt)
        # Gesture.
        u = (t - self._g_t0) / self._g_dur
        self.g = self._g_from + (self._g_to - self._g_from) * _minjerk(u)
        if u >= 1.0:
            self.gesture = (
                STRETCHED if self._g_to >= 0.999 else (BENT if self._g_to <= 0.001 else "partial")
            )
        palm_prev = self._palm
        self.t = t
        self._update_bodies(t)
        if dt > 0:
            self._palm_step = (palm_prev, self._palm, dt)

    def _walk(self, dt: float) -> None:
        if self._walk_to is None:  # standing (what the code below comes to, without its work)
            self.speed = 0.0
            return
        s = self.spec
        target_speed = 0.0
        heading = None
        if self._walk_to is not None:
            ex, ey = self._walk_to[0] - self.x, self._walk_to[1] - self.y
            dist = math.hypot(ex, ey)
            if self._walk_queue and dist < 0.1:  # a path: round the corner, keep walking
                self._walk_to = self._walk_queue.pop(0)
                ex, ey = self._walk_to[0] - self.x, self._walk_to[1] - self.y
                dist = math.hypot(ex, ey)
            # Slow down to stop at the last waypoint: v ≤ sqrt(2·a·dist).
            target_speed = self._walk_speed
            if not self._walk_queue:
                target_speed = min(target_speed, math.sqrt(2 * s.accel_mps2 * dist))
            if dist < 0.01 and not self._walk_queue:
                self._walk_to = None
                target_speed = 0.0
            else:
                heading = math.atan2(ey, ex)
        dv = target_speed - self.speed
        lim = s.accel_mps2 * dt
        self.speed += max(-lim, min(lim, dv))
        if heading is not None and self.speed > 0:
            self.x += self.speed * dt * math.cos(heading)
            self.y += self.speed * dt * math.sin(heading)
            if s.face_travel and self._turn_to is None and not self._face_drone:
                self._turn_toward(heading, dt)
        elif self._walk_to is None:
            self.speed = 0.0

    def _replay(self, t: float) -> None:
        tr = self.spec.replay
        assert tr is not None
        p = tr.position_at(t + self.spec.replay_offset_s)
        vx = (p[0] - self.x) / max(t - self.t, 1e-6) if t > self.t else 0.0
        vy = (p[1] - self.y) / max(t - self.t, 1e-6) if t > self.t else 0.0
        self.x, self.y = float(p[0]), float(p[1])
        self.speed = math.hypot(vx, vy)
        if self.spec.face_travel and self.speed > 0.3 and self._turn_to is None:
            self._turn_toward(math.atan2(vy, vx), max(t - self.t, 0.0))

    def _turn_toward(self, goal: float, dt: float) -> None:
        err = wrap_angle(goal - self.yaw)
        step = self._turn_rate * dt
        self.yaw = wrap_angle(self.yaw + max(-step, min(step, err)))

    def _turn(self, dt: float) -> None:
        if self._face_drone and self.drone_xy is not None:
            goal = math.atan2(self.drone_xy[1] - self.y, self.drone_xy[0] - self.x)
            self._turn_toward(goal, dt)
        elif self._turn_to is not None:
            self._turn_toward(self._turn_to, dt)
            if abs(wrap_angle(self._turn_to - self.yaw)) < 1e-3:
                self._turn_to = None

    def _update_bodies(self, t: float) -> None:
        s = self.spec
        ph, fr = self._phase, self._freq
        w = 2 * math.pi
        sway_x = s.sway_m * math.sin(w * fr[3] * t + ph[3])
        sway_y = s.sway_m * math.sin(w * fr[4] * t + ph[4])
        cy, sy = math.cos(self.yaw), math.sin(self.yaw)
        chest = (self.x + sway_x, self.y + sway_y, s.chest_height_m)
        f, lft, up = self.palm_offset_local(self.g)
        tr = s.tremor_m
        self._chest = chest
        self._palm = (
            chest[0] + cy * f - sy * lft + tr * math.sin(w * fr[0] * t + ph[0]),
            chest[1] + sy * f + cy * lft + tr * math.sin(w * fr[1] * t + ph[1]),
            chest[2] + up + tr * math.sin(w * fr[2] * t + ph[2]),
        )

    # ----------------------------------------------------------------- landing surface

    def support_height(self, x: float, y: float) -> float | None:
        """Height of the palm's surface if (x, y) is over it, else None."""
        p = self._palm
        if math.hypot(x - p[0], y - p[1]) <= self.spec.palm_radius_m:
            return p[2]
        return None

    def state(self) -> dict[str, Any]:
        """A JSON-able snapshot (for logs and the world's status)."""
        return {
            "chest": list(self._chest),
            "palm": list(self._palm),
            "facing": self.facing.tolist(),
            "gesture": self.gesture,
            "d": self.hand_distance,
            "speed": self.speed,
        }
