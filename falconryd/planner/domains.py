"""The approach geometry of paper §IV, shared by both planners.

r is the horizontal drone–chest distance (as the authors' code measured
it: the altitude is governed separately by the elbow–eye band, so a 3-D r
would let the altitude leak into the domain choice). The domains:

1. r > r_v (1.25 m): straight toward the palm at constant speed;
2. r_v ≥ r > r_p: straight toward the palm, Weber speed v = k'·d/Δt (k' = 0.2,
   0.5 within 0.3 m of the palm), capped at v_max;
3. r_p ≥ r: along the circle of radius r_p around the chest toward the palm's
   bearing (no radial velocity toward the chest), then in to the palm;
4. palm within r_s of the chest (horizontally): hold still and wait.

Plus §IV-B/C: yaw always toward the chest; altitude inside [elbow, eye];
never from behind — a drone behind the chest's facing direction first flies
around the user on a circle outside r_v (`AROUND`).

`aim(...)` turns one scene into an `Aim`: the domain, the point to head for
now, the speed the law allows there, and the final hover point over the palm.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from falconryd.config import Config
from falconryd.geometry import Vec, horizontal, horizontal_distance, norm, yaw_towards

# Beyond r_v, how far out the go-around circle lies (m).
AROUND_MARGIN_M = 0.25
# Largest bearing step toward the target along a circle (rad): the chord of
# this step sags r·(1 − cos(step/2)) ≈ 0.7 cm inside an r_p = 0.65 m circle.
CIRCLE_STEP_RAD = 0.3
# A drone counts as behind the user when the cosine of its bearing from the
# facing direction is below BEHIND_COS, and in front again above FRONT_COS
# (hysteresis, so the go-around does not chatter on the side line).
BEHIND_COS = -0.05
FRONT_COS = 0.15
# Along the circle, once the arc left to the palm's bearing is this short,
# head for the palm itself (m).
CIRCLE_DONE_M = 0.06


class Domain(enum.Enum):
    FAR = 1  # r > r_v
    WEBER = 2  # r_v ≥ r > r_p
    CIRCLE = 3  # r_p ≥ r
    HOLD = 4  # palm within r_s of the chest
    AROUND = 5  # behind the user: go around outside r_v


@dataclass(frozen=True, slots=True)
class Aim:
    """Where to head now, by the paper's geometry."""

    domain: Domain
    target: Vec  # the point to head for now (world frame)
    hover: Vec  # the final point over the palm (where the descent starts)
    speed_limit: float  # what the domain's speed law allows now (m/s)
    yaw: float  # toward the chest (rad)
    d: float  # remaining path length to the hover point (m)


@dataclass(frozen=True, slots=True)
class Geometry:
    """The numbers of §IV, from the config."""

    r_v: float
    r_p: float
    r_s: float
    k_prime: float
    k_prime_near: float
    k_prime_switch: float
    dt: float
    v_max: float
    far_speed: float
    hover_above_palm: float
    final_align: float
    elbow_height: float | None
    eye_height: float | None

    @classmethod
    def from_config(cls, cfg: Config) -> Geometry:
        p, u = cfg.planner, cfg.user
        return cls(
            r_v=p.r_v_m,
            r_p=u.arm_length_m,
            r_s=p.r_s_m,
            k_prime=p.k_prime,
            k_prime_near=p.k_prime_near,
            k_prime_switch=p.k_prime_switch_m,
            dt=p.dt_s,
            v_max=p.v_max_mps,
            far_speed=min(p.far_speed_mps, p.v_max_mps),
            hover_above_palm=p.hover_above_palm_m,
            final_align=p.final_align_m,
            elbow_height=u.elbow_height_m,
            eye_height=u.eye_height_m,
        )

    # --- pieces -------------------------------------------------------------

    def band(self, chest: Vec) -> tuple[float, float]:
        """The altitude band [elbow, eye] (configured, or derived from the chest height)."""
        lo = self.elbow_height if self.elbow_height is not None else float(chest[2]) - 0.25
        hi = self.eye_height if self.eye_height is not None else float(chest[2]) + 0.30
        return (lo, hi) if lo <= hi else (hi, lo)

    def cruise_z(self, chest: Vec, palm: Vec) -> float:
        """Approach altitude: the hover height over the palm, kept inside the band."""
        lo, hi = self.band(chest)
        return min(max(float(palm[2]) + self.hover_above_palm, lo), hi)

    def hover_point(self, chest: Vec, palm: Vec) -> Vec:
        """Where the final descent starts: over the palm, at the cruise altitude."""
        return np.array([palm[0], palm[1], self.cruise_z(chest, palm)], dtype=float)

    def weber_k(self, d: float) -> float:
        """k' for a drone d metres from the palm (§V-B2: 0.5 near the palm)."""
        return self.k_prime_near if d < self.k_prime_switch else self.k_prime

    def weber_speed(self, d: float) -> float:
        """v = k'·d/Δt, capped at v_max (eq. 5)."""
        return min(self.v_max, self.weber_k(d) * d / self.dt)

    def domain(self, drone: Vec, chest: Vec, palm: Vec) -> Domain:
        """Domain 1–4 by r (ignoring the approach direction)."""
        if horizontal_distance(palm, chest) <= self.r_s:
            return Domain.HOLD
        r = horizontal_distance(drone, chest)
        if r > self.r_v:
            return Domain.FAR
        if r > self.r_p:
            return Domain.WEBER
        return Domain.CIRCLE

    def aligned(self, drone: Vec, palm: Vec) -> bool:
        """Over the palm, within `final_align` horizontally: the descent may start."""
        return horizontal_distance(drone, palm) <= self.final_align

    def aim(
        self, drone: Vec, chest: Vec, palm: Vec, facing: Vec | None, around: bool = False
    ) -> Aim:
        """Where to head now. `around` is the previous call's `domain is AROUND` (hysteresis)."""
        hover = self.hover_point(chest, palm)
        yaw = yaw_towards(drone, chest)
        z = float(hover[2])
        if behind(drone, chest, facing, around):
            target = _around_target(drone, chest, palm, facing, self.r_v + AROUND_MARGIN_M, z)
            d = _path_length(drone, chest, hover, self.r_v + AROUND_MARGIN_M)
            return Aim(Domain.AROUND, target, hover, self.far_speed, yaw, d)
        dom = self.domain(drone, chest, palm)
        d = norm(hover - drone)
        if dom is Domain.HOLD:
            return Aim(dom, drone.copy(), hover, 0.0, yaw, d)
        if dom is Domain.FAR:
            return Aim(dom, hover, hover, self.far_speed, yaw, d)
        if dom is Domain.WEBER:
            return Aim(dom, hover, hover, self.weber_speed(d), yaw, d)
        # Domain 3: along the circle of radius r_p toward the palm's bearing.
        th_d = _bearing(drone, chest)
        dth = _angle_diff(_bearing(palm, chest), th_d)
        arc = self.r_p * abs(dth)
        if arc <= CIRCLE_DONE_M:
            return Aim(dom, hover, hover, self.weber_speed(d), yaw, d)
        step = math.copysign(min(abs(dth), CIRCLE_STEP_RAD), dth)
        target = _on_circle(chest, self.r_p, th_d + step, z)
        rest = arc + abs(self.r_p - horizontal_distance(palm, chest)) + abs(float(drone[2]) - z)
        return Aim(dom, target, hover, self.weber_speed(rest), yaw, rest)

    def into_view(self, drone: Vec, chest: Vec, palm: Vec, facing: Vec | None) -> Aim:
        """Inside r_v but out of the user's sight (at their side): along the circle through
        the drone — never closer to the chest than it is, nor than r_p — toward the front,
        where the user sees it. Waiting there instead never ends if the user, arm out,
        keeps facing the palm: the drone must come into view by itself."""
        hover = self.hover_point(chest, palm)
        z = float(hover[2])
        r = max(horizontal_distance(drone, chest), self.r_p)
        th_d = _bearing(drone, chest)
        f = np.asarray(facing, dtype=float) if facing is not None else palm - chest
        turn = _angle_diff(math.atan2(float(f[1]), float(f[0])), th_d)
        step = math.copysign(min(abs(turn), CIRCLE_STEP_RAD), turn)
        target = _on_circle(chest, r, th_d + step, z)
        rest = r * abs(turn) + norm(hover - target)
        return Aim(
            Domain.CIRCLE, target, hover, self.weber_speed(rest), yaw_towards(drone, chest), rest
        )


# --- helpers ------------------------------------------------------------------


def _bearing(p: Vec, centre: Vec) -> float:
    return math.atan2(float(p[1] - centre[1]), float(p[0] - centre[0]))


def _angle_diff(a: float, b: float) -> float:
    """a − b wrapped to (−π, π]."""
    return math.atan2(math.sin(a - b), math.cos(a - b))


def _on_circle(centre: Vec, radius: float, bearing: float, z: float) -> Vec:
    return np.array(
        [centre[0] + radius * math.cos(bearing), centre[1] + radius * math.sin(bearing), z]
    )


def facing_cos(drone: Vec, chest: Vec, facing: Vec | None) -> float:
    """cos of the drone's bearing from the user's facing direction (1: in front)."""
    if facing is None:
        return 1.0
    u = horizontal(drone - chest)
    f = horizontal(np.asarray(facing, dtype=float))
    nu, nf = norm(u), norm(f)
    if nu < 1e-6 or nf < 1e-6 or not (math.isfinite(nu) and math.isfinite(nf)):
        return 1.0
    return float(np.dot(u, f)) / (nu * nf)


def behind(drone: Vec, chest: Vec, facing: Vec | None, was_behind: bool = False) -> bool:
    """True when the drone is behind the user (with hysteresis on the side line)."""
    c = facing_cos(drone, chest, facing)
    return c < (FRONT_COS if was_behind else BEHIND_COS)


def _around_target(
    drone: Vec, chest: Vec, palm: Vec, facing: Vec | None, radius: float, z: float
) -> Vec:
    """A point ahead on the go-around circle, turning toward the front on the palm's side."""
    th_d = _bearing(drone, chest)
    f = np.asarray(facing, dtype=float) if facing is not None else np.array([1.0, 0.0, 0.0])
    th_f = math.atan2(float(f[1]), float(f[0]))
    # Turn the way that reaches the front sooner; at the exact back, the palm's side decides.
    turn = _angle_diff(th_f, th_d)
    if abs(abs(turn) - math.pi) < 0.2:
        turn = _angle_diff(_bearing(palm, chest), th_d) or 1.0
    r_now = horizontal_distance(drone, chest)
    # Inside the circle: head straight out first (radially), then along it.
    if r_now < radius - 0.05:
        return _on_circle(chest, radius, th_d + math.copysign(0.15, turn), z)
    return _on_circle(chest, radius, th_d + math.copysign(CIRCLE_STEP_RAD, turn), z)


def _path_length(drone: Vec, chest: Vec, hover: Vec, radius: float) -> float:
    """Rough remaining path length for a go-around (status only)."""
    return math.pi / 2 * radius + norm(hover - drone)


# --- what the Pilot hands a planner each tick --------------------------------


class Mode(enum.Enum):
    """What the flight state asks of the planner."""

    STAY = "stay"  # stop and hold where you are (arm bent, or the user unseen)
    APPROACH = "approach"  # follow the domains toward the palm
    BRAKE = "brake"  # APPROACH, but a bend is anticipated: slow to rest early
    FINAL = "final"  # over the palm: descend onto it
    GOTO = "goto"  # fly to `goal` (the return leg of `stop`)


@dataclass(frozen=True, slots=True)
class PlanInput:
    """One tick's view of the world, already checked for presence and finiteness."""

    mode: Mode
    drone: Vec
    drone_vel: Vec
    chest: Vec | None = None
    palm: Vec | None = None
    facing: Vec | None = None
    goal: Vec | None = None  # for GOTO
    chest_vel: Vec | None = None  # the user's own velocity (a walking user), when known
    palm_vel: Vec | None = None  # the palm's drift (walking, turning; not tremor), when known


# How far below the palm the final descent aims, so it presses on and touches down (m).
FINAL_SINK_M = 0.03


def final_target(palm: Vec) -> Vec:
    """Where the final descent aims: the palm centre, a little below it."""
    return np.array([palm[0], palm[1], float(palm[2]) - FINAL_SINK_M], dtype=float)


def chest_yaw(drone: Vec, chest: Vec | None, fallback: float) -> float:
    """Yaw toward the chest (§IV-A), or `fallback` when the chest is unknown or too close."""
    if chest is None or horizontal_distance(drone, chest) < 1e-3:
        return fallback
    return yaw_towards(drone, chest)
