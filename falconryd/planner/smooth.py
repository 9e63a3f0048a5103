"""The default planner: a jerk-limited reference, tracked on the PC with feed-forward.

Same domain geometry as the paper (`domains.py`), but instead of a goal
that jumps every Δt the planner keeps a continuous reference state
(p_ref, v_ref, a_ref). `ruckig` advances it in fixed steps of the
setpoint period toward the live target, with hard limits on speed,
acceleration and jerk; the Weber law v = k'·d/Δt enters as the speed
limit, re-evaluated on every step from the reference's own distance to the
palm, so the speed falls smoothly instead of in 10 Hz stairs. The tick
(10 Hz) only moves the target and the mode; `setpoint(now)` samples.

Output is a VELOCITY setpoint g·v_ref + k_a·a_ref + K_p·(p_ref − p) + I: the
Flapper firmware's velocity loop has feed-forward but its position loop
does not, so commanding velocity removes the ≈ 1/Kp lag of
position setpoints; the PC-side K_p term removes drift, g (adapted) the
firmware's speed deficit against drag, I (conditional) its thrust offset.
A drone pushed far off its reference (by the safety monitor) re-anchors it.

STAY (and an anticipated bend) switch ruckig to its velocity interface with
target velocity zero: the reference brakes to rest from its current state
within the jerk limit, and the rest point is then held — no overshoot,
because the reference never reverses. Braking and holding use stiffer
horizontal gains (`planner.kp_hold`, and `kd_hold` on the drone's measured
velocity) so the drone neither runs past the braking reference nor wanders
off the rest point in hover turbulence.
"""

from __future__ import annotations

import math

import numpy as np
from ruckig import (
    ControlInterface,
    InputParameter,
    OutputParameter,
    Result,
    Ruckig,
    RuckigError,
    Synchronization,
)

from falconryd.config import Config
from falconryd.fsm.gesture import bend_predicted
from falconryd.geometry import Vec, horizontal_distance, is_finite, norm
from falconryd.planner.domains import (
    Domain,
    Geometry,
    Mode,
    PlanInput,
    chest_yaw,
    facing_cos,
    final_target,
)
from falconryd.safety.monitor import SafetyMonitor, allowed_closing_speed
from falconryd.scene import Scene
from falconryd.setpoint import Setpoint, SetpointKind

# Floor of the per-axis share of a limit (ruckig limits are per axis; the
# share follows the direction of travel so the 3-D norm stays at the limit).
_AXIS_FLOOR = 0.08
_AXIS_FLOOR_ACCEL = 0.5
# Below this speed and acceleration the reference counts as at rest.
_REST_V, _REST_A = 1e-3, 1e-2
# Cap of the yaw-rate feed-forward (rad/s).
YAW_RATE_MAX = 1.5
# PC-side integral gain on (p_ref − p) (1/s²) and its bound (m/s): the firmware's
# velocity loop holds a small steady offset (thrust base, drag); this removes it.
KI_TRACK, I_MAX_MPS, I_STILL_MPS = np.array([0.5, 0.5, 1.5]), 0.3, 0.05
# Adaptive velocity feed-forward gain g in g·v_ref: the firmware's velocity loop
# reaches only part of a commanded speed against the body drag (its KFF does not
# cancel it all; ~75 % in the simulator), which would show as a steady lag. The
# along-track tracking error adapts g while the reference moves; because the
# correction scales with v_ref it vanishes as the reference stops, so it cannot
# cause the overshoot a position integrator would. Rate (1/(m·s)) and bounds.
FF_ADAPT_RATE, FF_GAIN_MIN, FF_GAIN_MAX, FF_MOVING_MPS = 4.0, 0.8, 1.8, 0.1
# FINAL: below this height above the palm (m) the descent continues only within
# FINAL_NEAR_TOL × final_align of the palm centre.
FINAL_NEAR_M, FINAL_NEAR_TOL = 0.12, 0.4
# Inside r_v the speed limit is at most this times the far-domain speed, plus the user's
# own walking speed (so the drone can follow a walking user; what the person feels is
# the speed relative to them, which the separation rule bounds).
WEBER_CAP_FACTOR = 1.0
# Toward the chest, fly at most this share of the closing speed the safety monitor's
# separation rule allows, with the keep-out grown by a margin for data age (m).
SEPARATION_SHARE, SEPARATION_MARGIN_M = 0.7, 0.06
# Entering the landing corridor, the safety monitor caps the speed at its corridor speed:
# the reference arrives at this share of it, braking at a_max on the way (a speed limit
# that falls as sqrt(v_c² + 2·a·s) with the horizontal distance s to the corridor's edge).
CORRIDOR_ARRIVAL_SHARE = 0.85
# FINAL: the descent onto the palm at this share of the corridor speed (the paper's
# descent speed, `planner.descent_speed_mps`, if that is faster): the jerk-limited
# reference tracked with feed-forward touches down gently at it.
DESCENT_SHARE = 0.85
# Braking (STAY, an anticipated bend, the user turning away): brisker than starting off —
# a person who bends the arm wants the drone to stop now; the jerk limit is what made the
# old reference coast 0.25 m. Well inside the safety monitor's a_max (3 m/s²).
BRAKE_ACCEL_MPS2, BRAKE_JERK_MPS3 = 2.0, 12.0
# Inside r_v, a drone the user cannot see (bearing beyond this from the facing direction,
# cos 75°) does not close in. While the user walks (chest faster than USER_STILL_MPS) it
# rests and waits: moving while they walk at it brought it inside the keep-out (moving-user
# seed 1004). Once they stand it moves sideways along its circle into view
# (`Geometry.into_view`): resting then never ended if they kept facing the palm. Beyond the
# paper's side line it goes around (domains.AROUND).
SEEN_COS = 0.26
USER_STILL_MPS = 0.15
# Tracking error beyond which the reference is re-anchored at the drone (m).
RESYNC_M = 0.15
# More than this many missed steps at once (a stalled loop): jump, do not replay.
_MAX_CATCHUP_STEPS = 50
# The command envelope (`_envelope`): the safety monitor's own rules, with margins, so the
# monitor never has to act in normal flight. Shares of its speed cap and of its change
# of commanded velocity per step; extra keep-out radius (m); share of the closing speed its
# separation rule allows; margin inside the fence and the ceiling (m).
ENV_SPEED_SHARE, ENV_ACCEL_SHARE = 0.96, 0.95
ENV_KEEP_OUT_M, ENV_CLOSING_SHARE, ENV_FENCE_M = 0.06, 0.75, 0.05


class SmoothPlanner:
    """ruckig reference re-planned toward the live target; velocity feed-forward output."""

    kind = "smooth"

    def __init__(self, cfg: Config) -> None:
        p = cfg.planner
        self.geo = Geometry.from_config(cfg)
        self.step_s = 1.0 / p.setpoint_rate_hz
        self.a_max = p.a_max_mps2
        self.j_max = p.j_max_mps3
        self.kp = p.kp_track
        self.ka = p.k_accel_ff
        # STAY/BRAKE (braking and holding the rest point), horizontally: the firmware's velocity
        # loop alone is soft (≈ 2.6 and 1.7 1/s on x and y with the Flapper gains), so the drone
        # ran past the braking reference and hover turbulence walked it a couple of cm off the
        # rest point. Damping on the measured velocity stiffens that loop; the higher gain on
        # the position error is then still well damped. Not used while moving toward the palm.
        self.kp_hold = p.kp_hold
        self.kd_hold = p.kd_hold
        self.descent_speed = max(p.descent_speed_mps, DESCENT_SHARE * cfg.safety.corridor_speed_mps)
        self.corridor_r = cfg.safety.corridor_radius_m
        self.corridor_v = CORRIDOR_ARRIVAL_SHARE * cfg.safety.corridor_speed_mps
        self._palm: Vec | None = None
        self.final_lateral = 0.5 * cfg.safety.corridor_speed_mps
        self.corridor_speed = 0.95 * cfg.safety.corridor_speed_mps
        self.keep_out = cfg.safety.keep_out_radius_m
        self.reaction = cfg.safety.reaction_time_s
        self._otg = Ruckig(3, self.step_s)
        self._inp = InputParameter(3)
        self._out = OutputParameter(3)
        self.p: Vec | None = None
        self.v = np.zeros(3)
        self.a = np.zeros(3)
        self.t = 0.0
        self.yaw = 0.0
        self.mode: Mode | None = None
        self.domain: Domain | None = None
        self._target = np.zeros(3)
        self._chest: Vec | None = None
        self._descend = True  # FINAL: descending (over the palm) or holding height (off it)
        self._limit = 0.0  # speed limit (m/s); re-evaluated per step in the Weber domains
        self._weber = False
        self._cap = WEBER_CAP_FACTOR * self.geo.far_speed  # speed cap inside r_v
        self._lateral = False  # FINAL: separate limits on the horizontal and the descent
        self._around = False
        self._i = np.zeros(3)  # integral of the tracking error, as a velocity (m/s)
        self._t_sp: float | None = None
        self.ff_gain = 1.0  # adapted velocity feed-forward gain (a property of the vehicle)
        self.resyncs = 0  # re-anchorings of the reference at the drone
        self.errors = 0  # ruckig failures (that step brakes at a_max instead)
        # The monitor's envelope geometry (pure methods only: radii, box, corridor), so the
        # planner's command and the gate agree on what is allowed.
        self._gate = SafetyMonitor(cfg)
        self._a_cmd = cfg.safety.a_max_mps2
        self._v_cap = cfg.safety.v_max_mps
        self._last_cmd: Vec | None = None
        self._t_cmd: float | None = None
        self.shaped = 0  # commands the envelope changed by more than 1 cm/s (for status)
        self._gesture = cfg.gesture
        self.early_brakes = 0  # bends caught between ticks (at the setpoint rate)

    # --- lifecycle -----------------------------------------------------------

    def reset(self, p: Vec, v: Vec, now: float, yaw: float = 0.0) -> None:
        """Start the reference at the drone's state (after takeoff, after a failsafe)."""
        self.p = np.array(p, dtype=float)
        self.v = np.where(np.isfinite(v), np.asarray(v, dtype=float), 0.0)
        self.a = np.zeros(3)
        self.t = now
        self.yaw = yaw
        self.mode = None
        self._i = np.zeros(3)
        self._t_sp = None
        self._target = self.p.copy()
        self._limit = 0.0
        self._last_cmd = None
        self._t_cmd = None
        self._otg.reset()

    # --- the 10 Hz tick: move the target -----------------------------------

    def tick(self, inp: PlanInput, now: float) -> None:
        """Update mode, target and limits from this tick's scene."""
        if self.p is None:
            self.reset(inp.drone, inp.drone_vel, now)
        assert self.p is not None
        self.advance(now)
        if norm(self.p - inp.drone) > RESYNC_M:
            # The drone is far off its reference (the safety monitor pushed it away from a
            # user walking into it, a gust): re-anchor at the drone, or the reference would
            # run on alone and the trim would yank the drone back along a stale path.
            self.p = np.array(inp.drone, dtype=float)
            self.v = np.where(np.isfinite(inp.drone_vel), np.asarray(inp.drone_vel, float), 0.0)
            self.a = np.zeros(3)
            self._i = np.zeros(3)
            self._otg.reset()
            self.resyncs += 1
        self.mode = inp.mode
        self.yaw = chest_yaw(inp.drone, inp.chest, self.yaw)
        self._chest = None if inp.chest is None else np.array(inp.chest, dtype=float)
        self._palm = None if inp.palm is None else np.array(inp.palm, dtype=float)
        self._weber = self._lateral = False
        self.domain = None
        if inp.mode is Mode.GOTO:
            assert inp.goal is not None
            self._target, self._limit = np.asarray(inp.goal, dtype=float), self.geo.far_speed
        elif inp.mode is Mode.FINAL:
            assert inp.palm is not None
            # Descend only while the drone is over the palm; drifted off, hold the height and
            # re-centre first (hysteresis: pause beyond final_align, resume within 70 % of it).
            off = horizontal_distance(inp.drone, inp.palm)
            tol = self.geo.final_align
            if float(inp.drone[2]) - float(inp.palm[2]) < FINAL_NEAR_M:
                tol *= FINAL_NEAR_TOL  # the last centimetres: stricter, so it lands centred
            if off > tol:
                self._descend = False
            elif off < 0.7 * tol:
                self._descend = True
            target = final_target(inp.palm)
            if not self._descend:
                target[2] = max(float(inp.drone[2]), float(self.p[2]))  # hold where it is
            self._target, self._limit = target, self.final_lateral
            self._lateral = True
        elif inp.mode is Mode.APPROACH:
            assert inp.chest is not None and inp.palm is not None
            # Plan from where the reference is, so the geometry sees the commanded path.
            aim = self.geo.aim(self.p, inp.chest, inp.palm, inp.facing, self._around)
            self._around = aim.domain is Domain.AROUND
            self.domain = aim.domain
            unseen = (
                aim.domain in (Domain.WEBER, Domain.CIRCLE)
                and facing_cos(self.p, inp.chest, inp.facing) < SEEN_COS
            )
            walking = inp.chest_vel is not None and math.hypot(*inp.chest_vel[:2]) > USER_STILL_MPS
            if unseen and not walking:  # at the side of a user who stands: sideways into sight
                aim = self.geo.into_view(self.p, inp.chest, inp.palm, inp.facing)
            if aim.domain is Domain.HOLD or (unseen and walking):
                self.mode = Mode.BRAKE  # domain 4, or unseen by a walking user: rest and wait
            else:
                self._target = aim.target
                self._limit = aim.speed_limit
                walk = 0.0 if inp.chest_vel is None else math.hypot(*inp.chest_vel[:2])
                self._cap = min(
                    self.geo.v_max, WEBER_CAP_FACTOR * self.geo.far_speed + min(walk, 1.5)
                )
                # Weber speed law tracks the reference's own distance on every step.
                self._weber = aim.domain in (Domain.WEBER, Domain.CIRCLE)

    # --- sampling -------------------------------------------------------------

    def advance(self, now: float) -> None:
        """Step the reference forward to `now` in fixed steps of the setpoint period."""
        if self.p is None:
            return
        n = math.floor((now - self.t) / self.step_s + 1e-9)
        if n <= 0:
            return
        if n > _MAX_CATCHUP_STEPS:
            self.t = now - _MAX_CATCHUP_STEPS * self.step_s
            n = _MAX_CATCHUP_STEPS
        for _ in range(n):
            self._step()
            self.t += self.step_s

    def _step(self) -> None:
        assert self.p is not None
        inp = self._inp
        inp.current_position = self.p.tolist()
        inp.current_velocity = self.v.tolist()
        inp.current_acceleration = self.a.tolist()
        if self.mode in (None, Mode.STAY, Mode.BRAKE):
            if norm(self.v) < _REST_V and norm(self.a) < _REST_A:
                self.v[:] = 0.0
                self.a[:] = 0.0
                return
            inp.control_interface = ControlInterface.Velocity
            inp.target_velocity = [0.0, 0.0, 0.0]
            inp.target_acceleration = [0.0, 0.0, 0.0]
            share = _shares(self.v)
            inp.max_velocity = [max(self.geo.v_max, abs(x) + 1e-3) for x in self.v]
            inp.max_acceleration = (BRAKE_ACCEL_MPS2 * share).tolist()
            inp.max_jerk = (BRAKE_JERK_MPS3 * share).tolist()
        else:
            delta = self._target - self.p
            limit = self._limit
            if self._weber:
                # Inside r_v the Weber law is a limit that never exceeds the speed the
                # drone arrived with (§IV-A: slow down near a person, never speed up).
                limit = min(self.geo.weber_speed(norm(delta)), self._cap)
            limit = max(min(limit, self.geo.v_max), 0.0)
            limit = min(limit, self._separation_limit(delta), self._corridor_limit())
            inp.control_interface = ControlInterface.Position
            inp.target_position = self._target.tolist()
            inp.target_velocity = [0.0, 0.0, 0.0]
            inp.target_acceleration = [0.0, 0.0, 0.0]
            if self._lateral:
                vmax = np.array([limit, limit, self.descent_speed])
                share = np.ones(3)
            else:
                vmax = limit * _shares(delta)
                # Acceleration and jerk shares are floored higher than speed: an axis whose
                # speed is above its (small) share must still brake briskly, or it overshoots.
                share = _shares(delta, _AXIS_FLOOR_ACCEL)
            # ruckig brakes a velocity above its limit itself, within a and j.
            inp.max_velocity = np.maximum(vmax, 1e-4).tolist()
            a, j = self.a_max, self.j_max
            closing = self._chest is not None and float(np.dot(self.v, self._chest - self.p)) > 0
            if self._around and closing:
                a, j = BRAKE_ACCEL_MPS2, BRAKE_JERK_MPS3  # behind the user: stop closing now
            inp.max_acceleration = (a * share).tolist()
            inp.max_jerk = (j * share).tolist()
        res = self._update(inp)
        if res not in (Result.Working, Result.Finished):
            self.errors += 1
            self._fallback_step()
            return
        out = self._out
        p, v, acc = (
            np.array(x, dtype=float)
            for x in (out.new_position, out.new_velocity, out.new_acceleration)
        )
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v)) and np.all(np.isfinite(acc))):
            self.errors += 1
            return
        self.p, self.v, self.a = p, v, acc

    def _corridor_limit(self) -> float:
        """Arrive at the landing corridor's edge slow enough for its speed cap."""
        if self._palm is None or self.p is None or self._lateral:
            return math.inf
        s = max(horizontal_distance(self.p, self._palm) - self.corridor_r, 0.0)
        return math.sqrt(self.corridor_v**2 + 2.0 * self.a_max * s)

    def _separation_limit(self, delta: Vec) -> float:
        """Speed limit along `delta` that keeps the closing speed toward the chest inside the
        safety monitor's speed-and-separation rule (with a margin)."""
        if self._chest is None or self.p is None or self._lateral:
            return math.inf
        rel = self.p - self._chest
        dist, n_d = norm(rel), norm(delta)
        if dist < 1e-6 or n_d < 1e-9:
            return math.inf
        share = -float(np.dot(delta, rel)) / (n_d * dist)  # cos of heading toward the chest
        if share <= 0.05:
            return math.inf
        allowed = allowed_closing_speed(dist, self.keep_out + SEPARATION_MARGIN_M, self.reaction)
        return SEPARATION_SHARE * allowed / share

    def _update(self, inp: InputParameter) -> Result:
        """One ruckig step; if time synchronisation fails, retry per axis unsynchronised."""
        for sync in (Synchronization.Time, Synchronization.No):
            inp.synchronization = sync
            try:
                return self._otg.update(inp, self._out)
            except RuckigError:
                self._otg.reset()
        return Result.Error

    def _fallback_step(self) -> None:
        """ruckig gave up (rare numerical corner): brake at a_max, no jerk limit, this step."""
        assert self.p is not None
        dt = self.step_s
        s = norm(self.v)
        dv = min(s, self.a_max * dt)
        v = self.v - (self.v / s) * dv if s > 0 else self.v
        self.p = self.p + 0.5 * (self.v + v) * dt
        self.a = (v - self.v) / dt
        self.v = v

    def setpoint(
        self,
        drone: Vec,
        now: float,
        drone_yaw: float | None = None,
        drone_vel: Vec | None = None,
        scene: Scene | None = None,
    ) -> Setpoint | None:
        """The reference at `now`, as a velocity command with feed-forward and position trim,
        kept inside the safety envelope when the `scene` is given (`_envelope`)."""
        if self.p is None:
            return None
        if (
            scene is not None
            and self.mode is Mode.APPROACH
            and bend_predicted(scene.hand_distance, scene.hand_distance_rate, self._gesture)
        ):
            # The tick's bend anticipation, asked at the setpoint rate: up to a tick (0.1 s)
            # sooner, 5 cm less travel at 0.5 m/s. The next tick confirms or resumes.
            self.mode = Mode.BRAKE
            self.early_brakes += 1
        self.advance(now)
        err = self.p - drone
        if self._t_sp is not None and 0.0 < now - self._t_sp <= 0.2:
            dt = now - self._t_sp
            speed = math.hypot(self.v[0], self.v[1])
            if speed > FF_MOVING_MPS:  # horizontal motion only: the drag deficit is horizontal
                along = float(err[0] * self.v[0] + err[1] * self.v[1]) / speed
                g = self.ff_gain + FF_ADAPT_RATE * along * dt
                self.ff_gain = min(max(g, FF_GAIN_MIN), FF_GAIN_MAX)
            # Conditional integration. Vertically always: the offset there is the firmware's
            # velocity-mode thrust offset, present at any speed. Horizontally only while the
            # reference is nearly still, so the lag of a moving reference cannot wind it up.
            still = np.array([math.hypot(self.v[0], self.v[1]) < I_STILL_MPS] * 2 + [True])
            di = np.where(still, KI_TRACK * err * dt, 0.0)
            self._i = np.clip(self._i + di, -I_MAX_MPS, I_MAX_MPS)
        self._t_sp = now
        ff = self.v * np.array([self.ff_gain, self.ff_gain, 1.0])
        v_cmd = ff + self.ka * self.a + self.kp * err + self._i
        if self.mode in (None, Mode.STAY, Mode.BRAKE):
            hold = np.zeros(3)
            hold[:2] = (self.kp_hold - self.kp) * err[:2]
            if drone_vel is not None and is_finite(drone_vel):
                hold[:2] += self.kd_hold * (self.v[:2] - np.asarray(drone_vel, dtype=float)[:2])
            v_cmd = v_cmd + hold
        # Stay inside what the safety monitor allows, so it has nothing to clamp in normal
        # flight: the corridor's speed over the palm, v_max elsewhere.
        cap = self.corridor_speed if self.mode is Mode.FINAL else self.geo.v_max
        s = norm(v_cmd)
        if s > cap:
            v_cmd = v_cmd * (cap / s)
        if scene is not None:
            v_cmd = self._envelope(v_cmd, scene, np.asarray(drone, dtype=float), now)
        # Yaw toward the chest from where the drone is; the rate is the feed-forward of
        # that bearing as the reference moves (the backend closes the yaw loop on yaw_rad).
        rate = 0.0
        if self._chest is not None:
            self.yaw = chest_yaw(drone, self._chest, self.yaw)
            d = self._chest - drone
            r2 = float(d[0] ** 2 + d[1] ** 2)
            if r2 > 0.01:
                rate = float(-d[0] * self.v[1] + d[1] * self.v[0]) / r2
                rate = max(-YAW_RATE_MAX, min(YAW_RATE_MAX, rate))
        return Setpoint(
            SetpointKind.VELOCITY,
            position=self.p.copy(),
            velocity=v_cmd,
            acceleration=self.a.copy(),
            yaw_rad=self.yaw,
            yaw_rate_rps=rate,
        )

    def _envelope(self, v: Vec, scene: Scene, p: Vec, now: float) -> Vec:
        """The command, inside the safety monitor's envelope with margins.

        The same rules the gate enforces (`SafetyMonitor._filter_velocity`), each with a
        margin: speed (the corridor's near the palm), the room fence with the ceiling over
        the user, speed-and-separation toward the chest, and last the change of commanded
        velocity per step. The reference is planned inside these already (its speed limit
        includes the separation rule); this catches what the trim terms add.
        """
        g = self._gate
        v = np.array(v, dtype=float)
        before = v.copy()
        near = scene.chest is not None and norm(p - scene.chest.position) < (
            g.protective_radius(scene, p) + g.v_max * g.horizon + ENV_KEEP_OUT_M
        )
        corridor = near and g.in_corridor(scene, p)
        cap = ENV_SPEED_SHARE * (g.s.corridor_speed_mps if corridor else self._v_cap)
        # Within a step of the corridor, the corridor's cap already applies.
        v = _cap_norm(v, cap)
        T = g.horizon
        bmin, bmax = g.box(scene, p)
        v = np.clip(v, (bmin + ENV_FENCE_M - p) / T, (bmax - ENV_FENCE_M - p) / T)
        c = scene.chest
        if c is not None and not corridor:
            rel = p - c.position
            dist = norm(rel)
            n = rel / dist if dist > 1e-9 else np.array([1.0, 0.0, 0.0])
            vc = g._chest_velocity(scene)
            R = g.separation_radius(scene, p) + ENV_KEEP_OUT_M
            allowed = (
                ENV_CLOSING_SHARE * (dist - R) / T
                if dist >= R
                else -0.5 * min(g.v_max, (R - dist) / T)
            )
            closing = -float(np.dot(v - vc, n))
            if closing > allowed:
                v = v + (closing - allowed) * n
        elif c is not None and corridor:
            n = (p - c.position) / max(norm(p - c.position), 1e-9)
            closing = -float(np.dot(v - g._chest_velocity(scene), n))
            if closing > cap:
                v = v + (closing - cap) * n
        if self._last_cmd is not None and self._t_cmd is not None:
            dt = min(max(now - self._t_cmd, 1e-3), 0.5)
            dv = v - self._last_cmd
            lim = ENV_ACCEL_SHARE * self._a_cmd * dt
            if norm(dv) > lim:
                v = self._last_cmd + dv * (lim / norm(dv))
        v = _cap_norm(v, cap)
        if norm(v - before) > 0.01:
            self.shaped += 1
        self._last_cmd, self._t_cmd = v.copy(), now
        return v

    def reference(self) -> tuple[Vec, Vec, Vec] | None:
        """(p_ref, v_ref, a_ref) now."""
        if self.p is None:
            return None
        return self.p.copy(), self.v.copy(), self.a.copy()


def _cap_norm(v: Vec, cap: float) -> Vec:
    s = norm(v)
    return v * (cap / s) if s > cap else v


def _shares(direction: Vec, floor: float = _AXIS_FLOOR) -> Vec:
    """Per-axis shares |u_i| of a unit direction, floored, so a straight move keeps the norm."""
    n = norm(direction)
    if n < 1e-9 or not math.isfinite(n):
        return np.ones(3)
    shares: Vec = np.maximum(np.abs(direction) / n, floor)
    return shares
