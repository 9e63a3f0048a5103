"""The safety monitor: the last gate before the radio. Small on purpose.

Two jobs, both pure:

* `assess(scene, telemetry, now)` turns faults into one ranked failsafe
  action, the most severe active one winning (as PX4's failsafe framework):

  ====================  ==========================================  ==============
  fault                 condition                                   action
  ====================  ==========================================  ==============
  drone_lost            drone pose older than `drone_stale_land_s`  LAND (in place)
  drone_stale           drone pose older than `drone_stale_brake_s` BRAKE (hover on
                                                                    the on-board
                                                                    estimate)
  not_finite            NaN/inf in the drone's pose                 HOLD
  link_lost             no telemetry for radio.link_timeout_s       HOLD (the backend
                                                                    reconnects; the
                                                                    firmware watchdog
                                                                    acts on board)
  link_slow             the link's probe round trip (90th           LAND (in place:
                        percentile) > radio.link_rtt_max_s          the drone flies on
                                                                    late poses)
  user_stale            chest or palm missing/untrusted/stale       STAY
  outside_fence         the drone's pose outside the fence (+ 5 cm) LAND (whatever
                                                                    the planner says)
  mocap_implausible     a run of drone poses the pose gate refused  BRAKE (then the
                                                                    pose ages: LAND)
  mocap_late            the mocap stream late as a whole: poses     BRAKE (the poses,
                        older than drone_stale_brake_s, or holes    moved on to now,
                        over 0.15 s, for 0.1 s (a starved receiver, still feed the
                        bunched frames)                             estimate); 3 s: LAND
  mocap_corrupt         a burst of malformed NatNet datagrams       BRAKE
  estimate_disagrees    mocap and the drone's own estimate > 0.3 m  LAND (in place)
                        apart (+ speed × telemetry age) for 0.5 s
  overspeed             measured drone speed > v_max + 0.3 m/s      BRAKE
  above_ceiling         drone above the room's ceiling, or 0.3 m    LAND (descend
                        above the ceiling over the user's head      in place)
  battery_critical      filtered voltage < safety.battery_critical  LAND in place now
  battery_low           filtered voltage < safety.battery_low_v     LAND (the Pilot
                        for safety.battery_hold_s (below it, before finishes a descent
                        the hold: no new approach, the Pilot's)     onto the palm)
  loop_stall_long       the daemon's event loop stalled ≥ 0.5 s     LAND (in place)
  loop_stall            it stalled > 150 ms (a watchdog thread)     BRAKE
  tick_late             a planner tick a whole period late          BRAKE
  setpoint_gap          no setpoint for 150 ms while streaming      BRAKE
  ====================  ==========================================  ==============

  The mocap faults are found at the edges (`safety.pose_gate`,
  `mocap.stream_guard`, `safety.estimate_check`) and handed in as `mocap_faults`
  before each tick.

  overspeed and above_ceiling watch the drone itself, not the commands: whatever the
  planner wants, a drone measured breaking the caps is braked or brought
  down (a starved host, a wound-up controller, a stale pose fed on board).

  The daemon's own timing faults (`falconryd/loop_watchdog.py`) are reported
  with `report(fault, now, hold_s)` and stay active for `hold_s`.

* `filter(sp, scene, now)` makes any setpoint safe: speed ≤ v_max, change
  of commanded velocity ≤ a_max, the room fence, and a keep-out sphere
  around the chest with a speed-and-separation term in the spirit of
  ISO/TS 15066: the drone may close on the chest only as fast as
  (separation − protective distance) / reaction time allows, and the
  protective distance grows with the user's possible motion during the age
  of the chest data (ISO 13855 walking speed) and with the chest's own
  closing speed. The only way in is the landing corridor: a narrow vertical
  cylinder above a trusted palm, flown at `corridor_speed_mps` at most.

  Near the user (within r_v) the fence gets a ceiling at eye level + 0.2 m:
  the top of the altitude band, so the drone never looms over the head.

  VELOCITY: the drone, flying the command for the reaction time, must not
  enter the protective sphere (or, if already inside, must not close on
  the chest) and must stay inside the fence. POSITION: the target must be
  outside the sphere and inside the fence, and its implied speed (target
  distance × on-board position gain) within v_max — the target is pulled
  toward the drone. Anything not finite becomes HOVER.

  When the rules conflict (no velocity meets them all: a user walking the
  drone into a wall), they are given up in a fixed order, the hard ones
  kept: the speed cap and the room fence always hold; the acceleration cap
  goes first, then the ceiling over the user's head, then the keep-out.
  The drone then stops if stopping keeps out; else it flees the chest at
  up to v_max along what the fence leaves open (along the wall); with no
  way left open, it stops — a controlled stop, logged as `conflict`
  (docs/interaction.md).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from falconryd.config import Config
from falconryd.events import SafetyIntervention
from falconryd.geometry import Vec, horizontal_distance, is_finite, norm
from falconryd.safety.battery import CRITICAL, LOW, OK, BatteryWatch
from falconryd.scene import Scene
from falconryd.setpoint import Setpoint, SetpointKind, Telemetry

# ISO 13855 approach speed of a walking person (m/s): how far the user may have
# moved toward the drone during the age of the chest data.
HUMAN_SPEED_MPS = 1.6
# Near the user the ceiling is eye level plus this (m): the top of the altitude band.
LOOM_MARGIN_M = 0.2
# How long the drone may keep closing at its actual speed before a new velocity
# command takes hold (s): the firmware's velocity loop (~0.12 s), radio and mocap
# latency, and the stopping time. Tuned on the moving-user scenario (a user walking
# into the drone after turning a corner): 0.25 s left a 5 cm keep-out violation.
RESPONSE_S = 0.6
# Measured speed above v_max by more than this is a fault (m/s): the tracker's velocity
# noise and the firmware's overshoot stay well below it in normal flight.
OVERSPEED_MARGIN_MPS = 0.3
# Above the ceiling over the user's head by more than this is a fault (m).
LOOM_FAULT_MARGIN_M = 0.3
# Slack for float rounding in the geometric guarantees (m).
_EPS = 1e-6
# The drone this far outside the fence is a fault whatever the planner says (m): mocap noise
# and a drone resting on the fence's edge stay below it.
FENCE_FAULT_MARGIN_M = 0.05
# The landing corridor reaches this far below the palm (m): a drone just under the palm is in it.
CORRIDOR_BELOW_PALM_M = 0.05
# Any setpoint number beyond this is hostile; it is bounded before any geometry.
_BIG = 1e4


def allowed_closing_speed(separation: float, radius: float, reaction_s: float) -> float:
    """The closing speed toward the chest the separation rule allows a drone that is
    already flying it: s ≥ R + c·(T + RESPONSE_S) ⇒ c ≤ (s − R)/(T + RESPONSE_S).
    Planners keep below it, so the gate need not step in during normal flight."""
    return max(0.0, separation - radius) / (reaction_s + RESPONSE_S)


class Action(enum.IntEnum):
    """Failsafe actions, ranked: the larger wins."""

    NONE = 0
    STAY = 1  # do not approach: hold position (user unseen)
    HOLD = 2  # hover in place on the on-board estimate
    BRAKE = 3  # brake and hover on the on-board estimate (drone pose stale)
    LAND = 4  # descend slowly and land in place (drone pose lost)


@dataclass(frozen=True, slots=True)
class Fault:
    kind: str
    action: Action
    reason: str
    value: float | None = None


@dataclass(frozen=True, slots=True)
class Assessment:
    action: Action
    faults: tuple[Fault, ...]

    @property
    def worst(self) -> Fault | None:
        return max(self.faults, key=lambda f: f.action) if self.faults else None


class SafetyMonitor:
    """Fault ranking and the setpoint gate. Counts and logs every intervention."""

    def __init__(self, cfg: Config, *, position_gain_per_s: float | None = None) -> None:
        """`position_gain_per_s`: the active backend's position-loop gain (default: the
        Crazyflie's posCtlPid.xKp from the config)."""
        s = cfg.safety
        self.s = s
        self.v_max = s.v_max_mps
        self.a_max = s.a_max_mps2
        self.keep_out = s.keep_out_radius_m
        self.horizon = max(s.reaction_time_s, 0.05)
        gain = cfg.radio.crazyflie.pos_kp_xy if position_gain_per_s is None else position_gain_per_s
        self.pos_gain = max(gain, 1e-3)
        # One link timeout for the whole daemon: the backend's (radio.link_timeout_s).
        self.link_timeout_s = cfg.radio.link_timeout_s
        self.link_rtt_max_s = cfg.radio.link_rtt_max_s
        self.r_s = cfg.planner.r_s_m
        self.fmin = np.array(s.fence.min_m, dtype=float)
        self.fmax = np.array(s.fence.max_m, dtype=float)
        self.eye_height = cfg.user.eye_height_m
        self.near_r = cfg.planner.r_v_m
        self.battery = BatteryWatch.from_config(cfg)
        self._link_up = False  # the battery watch's view of the link (a drop may be a swap)
        self.interventions = 0
        self.mocap_faults: tuple[Fault, ...] = ()  # set by the Core before each tick
        self._events: list[SafetyIntervention] = []
        self._last_v: Vec | None = None
        self._last_t: float | None = None
        self._reported: dict[str, tuple[Fault, float]] = {}  # kind → (fault, active until)

    # --- faults ----------------------------------------------------------------

    def assess(self, scene: Scene, telemetry: Telemetry | None, now: float) -> Assessment:
        """Every active fault and the action that wins."""
        s = self.s
        # The edges' named mocap faults first: among equal actions the first is the one named.
        faults: list[Fault] = list(self.mocap_faults)
        d = scene.drone
        if d is None:
            faults.append(Fault("drone_lost", Action.LAND, "no drone pose", None))
        else:
            age = d.age_s
            if not (math.isfinite(age) and is_finite(d.position, d.velocity, d.quaternion)):
                faults.append(Fault("not_finite", Action.HOLD, "drone pose not finite", None))
            if not math.isfinite(age) or age > s.drone_stale_land_s:
                faults.append(Fault("drone_lost", Action.LAND, "drone pose lost", age))
            elif age > s.drone_stale_brake_s or not d.trusted:
                faults.append(Fault("drone_stale", Action.BRAKE, "drone pose stale", age))
            out = self.fence_excess(d.position)
            if out > FENCE_FAULT_MARGIN_M:
                faults.append(Fault("outside_fence", Action.LAND, "drone outside the fence", out))
            faults.extend(self._drone_out_of_bounds(scene))
        if telemetry is not None:
            level = self.watch_battery(telemetry, now)
            fv = self.battery.filtered_v
            if level == CRITICAL:
                faults.append(Fault("battery_critical", Action.LAND, "battery critical", fv))
            elif level == LOW:
                faults.append(Fault("battery_low", Action.LAND, "battery low", fv))
            link_age = telemetry.age(now)
            if link_age > self.link_timeout_s:
                faults.append(Fault("link_lost", Action.HOLD, "radio link silent", link_age))
            elif telemetry.last_ack_s is not None and not telemetry.connected:
                # heard, but the vehicle no longer answers what we send (the backend's verdict)
                ack = telemetry.ack_age(now)
                faults.append(Fault("link_lost", Action.HOLD, "the drone does not answer", ack))
            rtt = telemetry.rtt_s
            if rtt is not None and rtt > self.link_rtt_max_s:
                faults.append(Fault("link_slow", Action.LAND, "radio link slow", rtt))
        for role in ("chest", "palm"):
            b = getattr(scene, role)
            if b is None:
                faults.append(Fault("user_stale", Action.STAY, f"no {role}", None))
            elif not b.trusted or not (b.age_s <= s.user_stale_s):
                faults.append(Fault("user_stale", Action.STAY, f"{role} stale", b.age_s))
            elif not is_finite(b.position, b.velocity):
                faults.append(Fault("not_finite", Action.STAY, f"{role} not finite", None))
        for kind, (fault, until) in list(self._reported.items()):
            if now < until:
                faults.append(fault)
            else:
                del self._reported[kind]
        action = max((f.action for f in faults), default=Action.NONE)
        return Assessment(action, tuple(faults))

    def fence_excess(self, p: Vec) -> float:
        """How far `p` lies outside the room fence (0 inside; a pose that is not finite is
        the `not_finite` fault's, 0 here)."""
        try:
            q = np.asarray(p, dtype=float)
        except (TypeError, ValueError):
            return 0.0
        if q.shape != (3,) or not np.all(np.isfinite(q)):
            return 0.0
        return float(np.max(np.maximum(self.fmin - q, q - self.fmax).clip(min=0.0)))

    def watch_battery(self, telemetry: Telemetry | None, now: float, landed: bool = False) -> str:
        """Feed the battery watch (every tick, on the ground too; `landed`: the drone is on
        the ground); a new level is logged. A link that drops on the ground may be a battery
        swap (`BatteryWatch.link_dropped`); readings while it is down are stale."""
        b = self.battery
        connected = telemetry is not None and telemetry.connected
        if self._link_up and not connected and landed:
            b.link_dropped()
        self._link_up = connected
        before, was_below = b.level, b.below_low
        level = b.update(telemetry.battery_v if telemetry and connected else None, now, landed)
        fv = b.filtered_v
        if level != before and level == OK:
            reason = (f"battery swapped: {fv:.2f} V (filtered) for {b.hold_s:g} s after a "
                      f"reconnect on the ground; the {before} level is cleared")  # fmt: skip
            self._events.append(SafetyIntervention(now, "battery_swapped", reason, fv))
        elif level != before:
            reason = f"battery {level}: {fv:.2f} V (filtered)"
            self._events.append(SafetyIntervention(now, f"battery_{level}", reason, fv))
        elif level == OK and b.below_low and not was_below:
            reason = (f"battery below {b.low_v:.2f} V ({fv:.2f} V filtered): no new approach; "
                      f"low if it stays there {b.hold_s:g} s")  # fmt: skip
            self._events.append(SafetyIntervention(now, "battery_below_low", reason, fv))
        return level

    def _drone_out_of_bounds(self, scene: Scene) -> list[Fault]:
        """The measured drone breaking the speed cap or the ceiling (whatever was commanded)."""
        d = scene.drone
        assert d is not None
        out: list[Fault] = []
        if not is_finite(d.position, d.velocity):
            return out
        speed = norm(d.velocity)
        if speed > self.v_max + OVERSPEED_MARGIN_MPS:
            out.append(Fault("overspeed", Action.BRAKE, "drone faster than v_max", speed))
        z = float(d.position[2])
        _, hi = self.box(scene, d.position)
        over_user = hi[2] < self.fmax[2]
        if z > self.fmax[2] or (over_user and z > hi[2] + LOOM_FAULT_MARGIN_M):
            out.append(Fault("above_ceiling", Action.LAND, "drone above the ceiling", z))
        return out

    def report(self, fault: Fault, now: float, hold_s: float) -> None:
        """A fault seen outside the scene (the daemon's own timing), active for `hold_s`."""
        prev = self._reported.get(fault.kind)
        if prev is None or prev[0].action <= fault.action or prev[1] <= now:
            self._reported[fault.kind] = (fault, now + hold_s)
        val = fault.value if fault.value is None or math.isfinite(fault.value) else None
        self._events.append(
            SafetyIntervention(now, fault.kind, f"{fault.reason}: {fault.action.name.lower()}", val)
        )

    def held_faults(self, now: float) -> tuple[Fault, ...]:
        """The faults `report`ed from outside the scene that are still held at `now` — what
        would act on a flight starting now (the pre-flight checklist refuses `start` on them)."""
        return tuple(fault for fault, until in self._reported.values() if now < until)

    # --- the gate ------------------------------------------------------------------

    def base_radius(self, scene: Scene) -> float:
        """Keep-out radius grown by how far the user may have moved since the chest was seen."""
        c = scene.chest
        if c is None:
            return self.keep_out
        age = c.age_s if math.isfinite(c.age_s) else 1.0
        return self.keep_out + HUMAN_SPEED_MPS * min(max(age, 0.0), 1.0)

    def separation_radius(self, scene: Scene, p: Vec) -> float:
        """For VELOCITY commands: the base radius plus what the drone still closes while it
        responds (its actual closing speed relative to the chest × `RESPONSE_S`)."""
        r = self.base_radius(scene)
        c, d = scene.chest, scene.drone
        if c is None or d is None or not is_finite(d.velocity):
            return r
        rel = p - c.position
        dist = norm(rel)
        if dist < 1e-9:
            return r
        vd = np.clip(np.asarray(d.velocity, dtype=float), -5.0, 5.0)
        closing = -float(np.dot(vd - self._chest_velocity(scene), rel)) / dist
        return r + max(0.0, closing) * RESPONSE_S

    def _chest_velocity(self, scene: Scene) -> Vec:
        c = scene.chest
        if c is None or not is_finite(c.velocity):
            return np.zeros(3)
        clipped: Vec = np.clip(np.asarray(c.velocity, dtype=float), -3.0, 3.0)
        return clipped

    def protective_radius(self, scene: Scene, drone: Vec) -> float:
        """For POSITION targets: the base radius plus the chest's closing speed × T."""
        c = scene.chest
        r = self.base_radius(scene)
        if c is None:
            return r
        rel = drone - c.position
        n = norm(rel)
        if n > 1e-9 and is_finite(c.velocity):
            closing = float(np.dot(c.velocity, rel)) / n  # chest moving toward the drone
            r += max(0.0, min(closing, 3.0)) * self.horizon
        return r

    def in_corridor(self, scene: Scene, p: Vec) -> bool:
        """Inside the landing corridor: over a trusted palm that is not against the chest."""
        palm, chest = scene.palm, scene.chest
        if palm is None or chest is None or not palm.trusted or not is_finite(palm.position):
            return False
        if horizontal_distance(palm.position, chest.position) <= self.r_s:
            return False
        return (
            horizontal_distance(p, palm.position) <= self.s.corridor_radius_m
            and float(p[2]) >= float(palm.position[2]) - CORRIDOR_BELOW_PALM_M
        )

    def box(self, scene: Scene, p: Vec) -> tuple[Vec, Vec]:
        """The allowed box: the room fence, with a ceiling over the user's head when near.

        Within r_v of the chest the drone stays below eye level + `LOOM_MARGIN_M` (the top
        of the altitude band): it never looms over the person.
        """
        hi = self.fmax
        c = scene.chest
        if c is not None and horizontal_distance(p, c.position) < self.near_r:
            eye = self.eye_height if self.eye_height is not None else float(c.position[2]) + 0.30
            ceiling = max(eye + LOOM_MARGIN_M, float(self.fmin[2]) + 0.1)
            if ceiling < hi[2]:
                hi = np.array([hi[0], hi[1], ceiling])
        return self.fmin, hi

    def _near_keep_out(self, scene: Scene, p: Vec) -> bool:
        """Within reach of the protective sphere in one reaction time at full speed."""
        c = scene.chest
        if c is None:
            return False
        return norm(p - c.position) < self.protective_radius(scene, p) + self.v_max * self.horizon

    def filter(self, sp: Setpoint | None, scene: Scene, now: float) -> Setpoint | None:
        """A safe version of `sp` (None passes through: the on-board commander flies)."""
        if sp is None or sp.kind in (SetpointKind.HOVER, SetpointKind.STOP):
            self._remember(None, now)
            return sp
        drone = scene.drone
        if drone is None or not is_finite(drone.position) or np.any(np.abs(drone.position) > _BIG):
            return self._intervene("no_pose", "no finite drone pose: hover", now, None)
        fields = (sp.position, sp.velocity, sp.acceleration, sp.yaw_rad, sp.yaw_rate_rps)
        if not is_finite(*fields):
            return self._intervene("not_finite", "setpoint not finite: hover", now, None)
        if scene.chest is not None and not is_finite(scene.chest.position):
            return self._intervene("not_finite", "chest not finite: hover", now, None)
        # Finite but absurd numbers (1e300) would overflow the geometry: bound them first.
        sp = Setpoint(
            sp.kind,
            position=np.clip(sp.position, -_BIG, _BIG),
            velocity=np.clip(sp.velocity, -_BIG, _BIG),
            acceleration=np.clip(sp.acceleration, -_BIG, _BIG),
            yaw_rad=sp.yaw_rad,
            yaw_rate_rps=sp.yaw_rate_rps,
        )
        if sp.kind is SetpointKind.VELOCITY:
            return self._filter_velocity(sp, scene, drone.position, now)
        return self._filter_position(sp, scene, drone.position, now)

    def _filter_velocity(self, sp: Setpoint, scene: Scene, p: Vec, now: float) -> Setpoint:
        v = np.array(sp.velocity, dtype=float)
        reasons: list[tuple[str, str, float]] = []
        # The corridor only matters where the keep-out would bite: near the protective sphere.
        corridor = self.in_corridor(scene, p) and self._near_keep_out(scene, p)
        cap = self.s.corridor_speed_mps if corridor else self.v_max
        v = self._clamp_speed(v, cap, reasons)
        # acceleration: limit the change from the previous command
        if self._last_v is not None and self._last_t is not None:
            dt = min(max(now - self._last_t, 0.0), 0.5)
            dv = v - self._last_v
            lim = self.a_max * max(dt, 1e-3)
            if norm(dv) > lim + _EPS:
                reasons.append(("accel", "acceleration clamped", norm(dv) / max(dt, 1e-3)))
                v = self._last_v + dv * (lim / norm(dv))
        T = self.horizon
        bmin, bmax = self.box(scene, p)
        # fence: the command flown for T must stay inside the box
        for i in range(3):
            hi = (bmax[i] - p[i]) / T
            lo = (bmin[i] - p[i]) / T
            if v[i] > hi:
                reasons.append(("fence", f"fence: axis {'xyz'[i]} toward max", float(p[i])))
                v[i] = hi
            elif v[i] < lo:
                reasons.append(("fence", f"fence: axis {'xyz'[i]} toward min", float(p[i])))
                v[i] = lo
        # keep-out, speed and separation: the closing speed relative to the (moving) chest
        # may not exceed (separation − R)/T, i.e. separation ≥ R + closing·T
        if scene.chest is not None:
            c, vc = scene.chest.position, self._chest_velocity(scene)
            rel = p - c
            dist = norm(rel)
            R = self.base_radius(scene)
            n = rel / dist if dist > 1e-9 else np.array([1.0, 0.0, 0.0])
            closing = -float(np.dot(v - vc, n))
            R = self.separation_radius(scene, p)
            if corridor:  # over the palm: no distance rule, but only a slow relative approach
                allowed = self.s.corridor_speed_mps
            elif dist >= R:
                allowed = (dist - R) / T
            else:  # inside (the user stepped in): recede, gently
                allowed = -min(self.v_max, (R - dist) / T) * 0.5
            if closing > allowed + _EPS:
                reasons.append(("keep_out", "closing on the chest", dist))
                v = v + (closing - allowed) * n
        v = self._clamp_speed(v, cap, reasons)
        if not self._velocity_ok(v, scene, p, corridor):
            v = self._resolve_conflict(scene, p, corridor, reasons)
        out = Setpoint(
            SetpointKind.VELOCITY,
            position=np.array(sp.position, dtype=float),
            velocity=v,
            acceleration=np.array(sp.acceleration, dtype=float),
            yaw_rad=sp.yaw_rad,
            yaw_rate_rps=sp.yaw_rate_rps,
        )
        self._record(reasons, now)
        self._remember(v, now)
        return out

    def _resolve_conflict(
        self, scene: Scene, p: Vec, corridor: bool, reasons: list[tuple[str, str, float]]
    ) -> Vec:
        """No velocity meets every rule: give them up in order, keeping speed and fence.

        Candidates, first acceptable wins: stop (gives up the acceleration cap); flee the
        chest at v_max inside the box (fence + ceiling over the user); flee inside the room
        fence alone (gives up the ceiling). None keeps out (gives up the keep-out): the
        fenced escape, or a stop if the fence leaves no way away — a controlled stop.
        """
        stop = np.zeros(3)
        if self._velocity_ok(stop, scene, p, corridor):
            reasons.append(("fallback", "no fully safe velocity: stop", 0.0))
            return stop
        away = self.v_max * _away(p, scene.chest.position) if scene.chest is not None else stop
        bmin, bmax = self.box(scene, p)
        for lo, hi, ceiling in ((bmin, bmax, True), (self.fmin, self.fmax, False)):
            flee = self._fenced(away, p, lo, hi)
            if self._velocity_ok(flee, scene, p, corridor, ceiling=ceiling):
                reasons.append(("fallback", "no fully safe velocity: flee the chest", norm(flee)))
                return flee
        flee = self._fenced(away, p, self.fmin, self.fmax)
        if scene.chest is not None and float(np.dot(flee, _away(p, scene.chest.position))) <= 0:
            flee = stop
        reasons.append(("conflict", "keep-out and fence conflict: controlled stop", norm(flee)))
        return flee

    def _fenced(self, v: Vec, p: Vec, lo: Vec, hi: Vec) -> Vec:
        """v with every axis cut so that, flown for T, it stays in [lo, hi] (or, from outside,
        does not go further out)."""
        T = self.horizon
        fenced: Vec = np.clip(v, np.minimum((lo - p) / T, 0.0), np.maximum((hi - p) / T, 0.0))
        return fenced

    def _velocity_ok(
        self, v: Vec, scene: Scene, p: Vec, corridor: bool, *, ceiling: bool = True
    ) -> bool:
        """The guarantees the velocity filter promises (checked, never assumed).

        `ceiling` False: the ceiling over the user's head is given up (room fence only).
        """
        cap = self.s.corridor_speed_mps if corridor else self.v_max
        if not is_finite(v) or norm(v) > cap + 1e-9:
            return False
        q = p + v * self.horizon
        bmin, bmax = self.box(scene, p) if ceiling else (self.fmin, self.fmax)
        # The room fence (hard), and the box when the drone is inside it.
        for lo, hi in ((self.fmin, self.fmax), (bmin, bmax)):
            inside = np.all(p >= lo - _EPS) and np.all(p <= hi + _EPS)
            if inside and not (np.all(q >= lo - 1e-6) and np.all(q <= hi + 1e-6)):
                return False
        if not np.all(np.abs(self._fenced(v, p, self.fmin, self.fmax) - v) <= 1e-9):
            return False  # from outside the fence, going further out
        if scene.chest is None:
            return True
        c, vc = scene.chest.position, self._chest_velocity(scene)
        if corridor:
            n = _away(p, c)
            return -float(np.dot(v - vc, n)) <= self.s.corridor_speed_mps + 1e-9
        R = self.separation_radius(scene, p)
        dist = norm(p - c)
        if dist >= R:  # flown for T, still outside the sphere around where the chest will be
            return norm(q - (c + vc * self.horizon)) >= R - 1e-6
        n = (p - c) / dist if dist > 1e-9 else np.array([1.0, 0.0, 0.0])
        return float(np.dot(v - vc, n)) >= -1e-9

    def _filter_position(self, sp: Setpoint, scene: Scene, p: Vec, now: float) -> Setpoint:
        reasons: list[tuple[str, str, float]] = []
        target = np.array(sp.position, dtype=float)
        corridor = (
            self.in_corridor(scene, p)
            and self.in_corridor(scene, target)
            and self._near_keep_out(scene, p)
        )
        cap = self.s.corridor_speed_mps if corridor else self.v_max
        # implied speed: the on-board position loop flies at gain × distance
        reach = cap / self.pos_gain
        step = target - p
        if norm(step) > reach + _EPS:
            reasons.append(("speed", "target too far: pulled toward the drone", norm(step)))
            target = p + step * (reach / norm(step))
        bmin, bmax = self.box(scene, p)
        clipped = np.clip(target, bmin, bmax)
        if not np.array_equal(clipped, target):
            reasons.append(
                ("fence", "target outside the fence: clipped", float(norm(target - clipped)))
            )
            target = clipped
        if scene.chest is not None and not corridor:
            c = scene.chest.position
            R = self.protective_radius(scene, p)
            rel = target - c
            dist = norm(rel)
            if dist < R:
                reasons.append(("keep_out", "target inside keep-out: pushed out", dist))
                n = rel / dist if dist > 1e-9 else _away(p, c)
                target = c + n * (R + 1e-3)
        if not self._position_ok(target, scene, p, corridor, cap):
            reasons.append(("fallback", "no safe target found: hold the drone's position", 0.0))
            target = p.copy()
        self._record(reasons, now)
        self._remember(None, now)
        return Setpoint(
            SetpointKind.POSITION,
            position=target,
            velocity=np.zeros(3),
            acceleration=np.zeros(3),
            yaw_rad=sp.yaw_rad,
            yaw_rate_rps=sp.yaw_rate_rps,
        )

    def _position_ok(self, target: Vec, scene: Scene, p: Vec, corridor: bool, cap: float) -> bool:
        if norm(target - p) * self.pos_gain > cap + 1e-6:
            return False
        bmin, bmax = self.box(scene, p)
        if not (np.all(target >= bmin - _EPS) and np.all(target <= bmax + _EPS)):
            return False
        if scene.chest is None or corridor:
            return True
        return norm(target - scene.chest.position) >= self.protective_radius(scene, p) - 1e-6

    # --- bookkeeping ------------------------------------------------------------

    def _clamp_speed(self, v: Vec, cap: float, reasons: list[tuple[str, str, float]]) -> Vec:
        s = norm(v)
        if s > cap:
            reasons.append(("speed", "speed clamped", s))
            return v * (cap / s)
        return v

    @property
    def last_command(self) -> tuple[Vec | None, float | None]:
        """The velocity the gate last let out and when (None: a hover, a stop, nothing yet):
        what its acceleration rule measures the next command against."""
        return self._last_v, self._last_t

    def _remember(self, v: Vec | None, now: float) -> None:
        self._last_v = None if v is None else v.copy()
        self._last_t = now

    def _intervene(self, kind: str, reason: str, now: float, value: float | None) -> Setpoint:
        self._record([(kind, reason, value)], now)
        self._remember(None, now)
        return Setpoint(SetpointKind.HOVER)

    def _record(self, reasons: Sequence[tuple[str, str, float | None]], now: float) -> None:
        if not reasons:
            return
        self.interventions += 1
        kinds = []
        for kind, reason, value in reasons:
            if kind in kinds:
                continue
            kinds.append(kind)
            val = value if value is None or math.isfinite(value) else None
            self._events.append(SafetyIntervention(now, kind, reason, val))

    def record_fault(self, fault: Fault, now: float) -> None:
        """Log a failsafe action taking over (called by the Pilot on a new fault)."""
        self.interventions += 1
        val = fault.value if fault.value is None or math.isfinite(fault.value) else None
        self._events.append(
            SafetyIntervention(now, fault.kind, f"{fault.reason}: {fault.action.name.lower()}", val)
        )

    def drain_events(self) -> list[SafetyIntervention]:
        """The interventions and failsafe actions since the last call, typed records."""
        out, self._events = self._events, []
        return out


def _away(p: Vec, c: Vec) -> Vec:
    rel = p - c
    n = norm(rel)
    return rel / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])
