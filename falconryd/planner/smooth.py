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
off the rest point in hover turbulence; so does the final descent, which
holds the drone over the palm's centre.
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
from falconryd.geometry import Vec, horizontal, horizontal_distance, is_finite, norm
from falconryd.planner.domains import (
    AROUND_MARGIN_M,
    Domain,
    Geometry,
    Mode,
    PlanInput,
    chest_yaw,
    facing_cos,
    final_target,
)
from falconryd.safety.monitor import (
    CORRIDOR_BELOW_PALM_M,
    RESPONSE_S,
    SafetyMonitor,
    allowed_closing_speed,
)
from falconryd.scene import Scene
from falconryd.setpoint import Setpoint, SetpointKind

# Floor of the per-axis share of a limit (ruckig limits are per axis; the
# share follows the direction of travel so the 3-D norm stays at the limit).
_AXIS_FLOOR = 0.08
_AXIS_FLOOR_ACCEL = 0.5
# Below this speed and acceleration the reference counts as at rest.
_REST_V, _REST_A = 1e-3, 1e-2
# A speed limit below this (m/s) toward the target: brake instead of planning a move.
_MIN_PLAN_MPS = 0.01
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
# separation rule allows, with the keep-out grown by a margin (m) for the data's age and
# for the noise of the drone's measured velocity: the monitor's radius grows with it × 0.6 s,
# and ±0.2 m/s of tracker noise in hover turbulence moved it 0.1 m in one setpoint step.
SEPARATION_SHARE, SEPARATION_MARGIN_M = 0.7, 0.08
# Entering the landing corridor, the safety monitor caps the speed at its corridor speed:
# the reference arrives at this share of it, braking at a_max on the way (a speed limit
# that falls as sqrt(v_c² + 2·a·s) with the horizontal distance s to the corridor's edge).
CORRIDOR_ARRIVAL_SHARE = 0.85
# The separation limit gives way to the corridor's this far inside its edge (m): the drone
# trails its reference by a centimetre or two, and the gate judges the drone.
CORRIDOR_INSIDE_M = 0.03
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
# The user's frame (issue 11: speed and separation with a walking user). Near the user the
# reference is planned relative to them: it moves with a frame velocity v_f (horizontal) and
# ruckig plans the motion relative to it, so a user walking at the drone pushes the drone
# back instead of into the monitor's keep-out. v_f is the chest's velocity within
# r_v + FRAME_NEAR_M (fading out over FRAME_FADE_M beyond). It changes at most
# FRAME_ACCEL_MPS2 (with the reference's own a_max inside the monitor's a_max) and is at most
# FRAME_MAX_MPS; a soft dead band (FRAME_DEADBAND_MPS) keeps the tracker's noise and the
# body's sway out of a standing user's frame. STAY, a bend and domain 4 brake in the room.
# Not the palm's velocity: its tremor and noise (~0.1 m/s) shook the final descent, and a
# user who turns to face the drone moves a palm held beside the line they face, which a drone
# following it would chase round them.
FRAME_NEAR_M, FRAME_FADE_M = 0.25, 0.5
FRAME_ACCEL_MPS2, FRAME_MAX_MPS, FRAME_DEADBAND_MPS = 1.5, 0.9, 0.06
# A palm moving faster than this (m/s; back below PALM_SLOW_MPS) cannot be followed inside the
# landing corridor (the monitor caps the speed there at its corridor speed): the reference
# keeps station outside it, the corridor's radius + STANDOFF_EXTRA_M further out from the
# chest than the palm (and the Pilot does not start FINAL). The palm's speed is its drift
# (`planner/drift.py`, `PlanInput.palm_vel`), not the tracker's velocity: a tremor moves the
# palm fast but nowhere (threshold-chatter never landed on the tracker's velocity). A palm
# that moves while the user stands (turning to face the drone) often starts a walk: 0.7 m out
# the drone has the room to give way once they walk at it (0.1 m: tuning seeds 0–29 of
# moving-user, 163 interventions, 45 of them `conflict`; 0.7 m with WALK_SEPARATION_S 1.3 s:
# 47 and 11). That while the user walks or turns (faster than TURN_SWEEP_RPS) in the stand-off;
# a palm moved by the arm alone (a stretch, which ends where the drone lands) keeps the near
# station, STANDOFF_STRETCH_M (0.7 m there: stay-approach path error 0.24 → 0.29 m, stop
# distance up to 2 cm worse, on tuning seeds 0–2).
PALM_FAST_MPS, PALM_SLOW_MPS, STANDOFF_EXTRA_M = 0.22, 0.12, 0.7
STANDOFF_STRETCH_M, TURN_SWEEP_RPS = 0.1, 0.35
# While the user walks (faster than USER_STILL_MPS) the reference keeps this many seconds of
# their speed beyond the keep-out (and SEPARATION_MARGIN_M) from the chest: the monitor's
# separation radius grows by the closing speed × (T + RESPONSE_S) = 0.9 s, and a walking user
# who turns a corner at the drone closes at their full speed before any command can respond;
# the drone, fleeing along their old line at its top speed (~0.86 m/s against the 1.0 m/s
# command cap), still loses ground to one faster than that, hence 0.4 s more.
WALK_SEPARATION_S = 1.3
# Giving way to a walking user (`_give_way`): while the chest moves faster than
# GIVE_WAY_MIN_MPS and the reference is nearer it than keep-out + SEPARATION_MARGIN_M +
# GIVE_WAY_S × their speed (the monitor's T + RESPONSE_S: what its separation radius needs
# when a corner turns them straight at the drone), the reference moves out to that
# (GIVE_WAY_BAND_M beyond), in the user's frame, at up to v_max relative to them, seen or not
# (moving away is never closing in). Resting in the frame at whatever distance the walk
# began left the drone 0.8–1.0 m beside a user walking at 0.7–1.0 m/s, and a corner turned
# them at it faster than the drone can fly (moving-user, tuning seeds 2000–2009: all 20
# interventions, none from walks slower than 0.6 m/s). A drone in their walking line (within
# GIVE_WAY_AHEAD_COS of their heading) moves out along a circle toward the side of the line it
# is on (the side with more room inside the fence when it is on the line), GIVE_WAY_STEP_RAD
# at a time: a user faster than the drone is passed beside, not fled ahead of. Tuning seeds
# 2000–2009: 1.3 s of their speed and from 0.15 m/s, path error 0.636 → 0.826 m (paper 0.876);
# from 0.6 m/s, 0.752 m; and 0.9 s, 0.691 m; 0.7 s, 0.652 m but 3 interventions.
GIVE_WAY_BAND_M, GIVE_WAY_AHEAD_COS, GIVE_WAY_STEP_RAD = 0.1, 0.5, 0.5
GIVE_WAY_MIN_MPS, GIVE_WAY_S = 0.6, 0.9
# The facing direction is led by its own turn rate over this time (s) when that makes the
# drone less visible: the tick's phase and the tracker's filter made a user turning away at
# 90–180 °/s see the drone keep closing for 0.4 s (turn-away).
FACING_LEAD_S = 0.15
# While the landing corridor is no place to be (`_avoid_corridor`), the command keeps this
# far (m) outside its cylinder, against the palm's drift.
CORRIDOR_KEEP_M = 0.08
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
# Toward the landing corridor the speed cap falls to the corridor's as a braking curve at this
# deceleration to its edge (m/s²), inside the change of command the envelope allows.
ENV_CORRIDOR_DECEL = 2.0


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
        # the position error is then still well damped. Also in FINAL: with the plain gain the
        # drone descended 1.5–2 cm off the palm centre (the firmware's loop is that soft), and a
        # palm that moved as the motors stopped made that a miss (tuning seeds 2000–2014 of
        # stay-approach and palm-landing: landing error mean 1.41 → 1.00 cm). Not used while
        # moving toward the palm.
        self.kp_hold = p.kp_hold
        self.kd_hold = p.kd_hold
        self.descent_speed = max(p.descent_speed_mps, DESCENT_SHARE * cfg.safety.corridor_speed_mps)
        self.corridor_r = cfg.safety.corridor_radius_m
        self.corridor_v = CORRIDOR_ARRIVAL_SHARE * cfg.safety.corridor_speed_mps
        self._palm: Vec | None = None
        self._palm_vel = np.zeros(3)  # the palm's drift at the last tick (horizontal)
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
        self.gave_way = 0  # ticks spent moving out of a walking user's way
        self._vf = np.zeros(3)  # the user's frame: velocity of the frame the reference moves in
        self._vf_goal = np.zeros(3)
        self._carry_target = False  # the target moves with the frame between ticks
        self._standoff = False  # the palm moves too fast to follow in the corridor
        self._unseen = False  # inside r_v out of the user's sight (brakes at BRAKE limits)
        self._walk = 0.0  # the user's walking speed (m/s) when above USER_STILL_MPS, else 0
        self._facing_prev: Vec | None = None
        self._turn_rate = 0.0  # the user's turn rate (rad/s) at the last tick
        self._sweep = False  # this stand-off: the palm moves with the user or round them
        self._t_facing: float | None = None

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
        self._vf = np.zeros(3)
        self._vf_goal = np.zeros(3)
        self._unseen = self._standoff = False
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
            v = np.where(np.isfinite(inp.drone_vel), np.asarray(inp.drone_vel, float), 0.0)
            self.v = v - self._vf  # relative to the frame, which keeps its velocity
            self.a = np.zeros(3)
            self._i = np.zeros(3)
            self._otg.reset()
            self.resyncs += 1
        self.mode = inp.mode
        self.yaw = chest_yaw(inp.drone, inp.chest, self.yaw)
        self._chest = None if inp.chest is None else np.array(inp.chest, dtype=float)
        self._palm = None if inp.palm is None else np.array(inp.palm, dtype=float)
        drift = inp.palm_vel
        self._palm_vel = (
            horizontal(np.asarray(drift, dtype=float))
            if drift is not None and is_finite(drift)
            else np.zeros(3)
        )
        self._weber = self._lateral = False
        self._carry_target = self._unseen = False
        self.domain = None
        walk = 0.0 if inp.chest_vel is None else math.hypot(*inp.chest_vel[:2])
        self._walk = min(walk, 1.5) if walk > USER_STILL_MPS and math.isfinite(walk) else 0.0
        facing = self._led_facing(inp, now)
        rest_in_frame = False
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
            self._lateral = self._carry_target = True
        elif inp.mode is Mode.APPROACH:
            assert inp.chest is not None and inp.palm is not None
            # Plan from where the reference is, so the geometry sees the commanded path.
            aim = self.geo.aim(self.p, inp.chest, inp.palm, facing, self._around)
            self._around = aim.domain is Domain.AROUND
            self.domain = aim.domain
            # Out of sight inside r_v — or just outside it, where braking would end inside.
            near = horizontal_distance(self.p, inp.chest) <= self.geo.r_v + AROUND_MARGIN_M
            unseen = (
                aim.domain in (Domain.WEBER, Domain.CIRCLE) or (aim.domain is Domain.FAR and near)
            ) and facing_cos(self.p, inp.chest, facing) < SEEN_COS
            self._unseen = unseen
            walking = inp.chest_vel is not None and math.hypot(*inp.chest_vel[:2]) > USER_STILL_MPS
            if unseen and not walking:  # at the side of a user who stands: sideways into sight
                aim = self.geo.into_view(self.p, inp.chest, inp.palm, facing)
            wait = aim.domain is Domain.HOLD or (unseen and walking)
            give_way = self._give_way(inp, float(aim.target[2]))
            if give_way is not None:  # a walking user: out of their way first
                if not wait:
                    self._standoff_target(aim.target, aim.hover, inp)  # its latches, as on the way
                self._target, self._limit = give_way, self.geo.v_max
                self._carry_target = True
                self.gave_way += 1
            elif wait:
                self.mode = Mode.BRAKE  # domain 4, or unseen by a walking user: rest and wait
                rest_in_frame = unseen  # at rest relative to the walking user
            else:
                self._target = self._standoff_target(aim.target, aim.hover, inp)
                self._carry_target = True
                self._limit = aim.speed_limit
                walk = 0.0 if inp.chest_vel is None else math.hypot(*inp.chest_vel[:2])
                self._cap = min(
                    self.geo.v_max, WEBER_CAP_FACTOR * self.geo.far_speed + min(walk, 1.5)
                )
                # Weber speed law tracks the reference's own distance on every step.
                self._weber = aim.domain in (Domain.WEBER, Domain.CIRCLE)
        self._vf_goal = self._frame_goal(inp, rest_in_frame)
        if not np.any(self._vf_goal) and self.mode in (Mode.STAY, Mode.BRAKE, Mode.GOTO, None):
            # Braking in the room: the frame's velocity becomes the reference's own, which
            # brakes it at the braking limits (continuous: no jump in the command).
            self.v = self.v + self._vf
            self._vf = np.zeros(3)

    def _frame_goal(self, inp: PlanInput, rest_in_frame: bool) -> Vec:
        """The frame velocity to head for (see FRAME_NEAR_M): the user's, near the user."""
        zero = np.zeros(3)
        if self.p is None or inp.chest is None or inp.chest_vel is None:
            return zero
        if not (self.mode in (Mode.APPROACH, Mode.FINAL) or rest_in_frame):
            return zero  # STAY, a bend, domain 4, the return leg: brake in the room
        r = horizontal_distance(self.p, inp.chest)
        w_c = min(max((self.geo.r_v + FRAME_NEAR_M + FRAME_FADE_M - r) / FRAME_FADE_M, 0.0), 1.0)
        vc = horizontal(np.asarray(inp.chest_vel, dtype=float))
        goal = w_c * vc
        s = norm(goal)
        if not math.isfinite(s) or s <= FRAME_DEADBAND_MPS:
            return zero
        # Soft: nothing up to the dead band, the full velocity from twice it.
        fade = min((s - FRAME_DEADBAND_MPS) / FRAME_DEADBAND_MPS, 1.0)
        scaled: Vec = goal * (fade * min(s, FRAME_MAX_MPS) / s)
        return scaled

    def _give_way(self, inp: PlanInput, z: float) -> Vec | None:
        """Where to move out of a walking user's way (see GIVE_WAY_BAND_M), or None when the
        user stands or the reference is already as far out as their speed needs."""
        if self._walk <= GIVE_WAY_MIN_MPS or inp.chest is None or inp.chest_vel is None:
            return None
        if self.p is None:
            return None
        chest = np.asarray(inp.chest, dtype=float)
        need = self.keep_out + SEPARATION_MARGIN_M + GIVE_WAY_S * self._walk
        rel = horizontal(self.p - chest)
        r = norm(rel)
        if r >= need:
            return None
        w = horizontal(np.asarray(inp.chest_vel, dtype=float))
        w = w / max(norm(w), 1e-9)
        e = rel / r if r > 1e-6 else -w
        th = math.atan2(float(e[1]), float(e[0]))
        if float(e @ w) > GIVE_WAY_AHEAD_COS:
            # In their walking line: round toward the side it is on, or with more room.
            side = float(w[0] * e[1] - w[1] * e[0])
            if abs(side) < 0.1:
                side = self._roomier_side(chest, w, need)
            th += math.copysign(GIVE_WAY_STEP_RAD, side)
        radius = need + GIVE_WAY_BAND_M
        target = np.array([chest[0] + radius * math.cos(th), chest[1] + radius * math.sin(th), z])
        lo, hi = self._gate.fmin + ENV_FENCE_M, self._gate.fmax - ENV_FENCE_M
        clipped: Vec = np.clip(target, lo, hi)
        return clipped

    def _roomier_side(self, chest: Vec, w: Vec, radius: float) -> float:
        """+1 for the left of the heading `w` (counter-clockwise), −1 for the right: the side
        whose point `radius` out of the walking line is further inside the fence."""
        room = []
        for sign in (1.0, -1.0):
            q = chest + radius * sign * np.array([-w[1], w[0], 0.0])
            lo, hi = self._gate.fmin, self._gate.fmax
            room.append(float(min(np.min(q[:2] - lo[:2]), np.min(hi[:2] - q[:2]))))
        return 1.0 if room[0] >= room[1] else -1.0

    def _standoff_target(self, target: Vec, hover: Vec, inp: PlanInput) -> Vec:
        """Keep station further out while the user moves: never nearer the chest
        (horizontally) than the separation a walking user needs (WALK_SEPARATION_S × their
        speed beyond the keep-out and its margin), and outside the landing corridor while the
        palm moves faster than the corridor lets the drone follow (hysteresis on both)."""
        if inp.chest is None or inp.palm is None:
            self._standoff = False
            return target
        chest = np.asarray(inp.chest, dtype=float)
        radius = 0.0
        if self._walk > 0.0:
            radius = self.keep_out + SEPARATION_MARGIN_M + WALK_SEPARATION_S * self._walk
        palm_speed = 0.0 if inp.palm_vel is None else math.hypot(*inp.palm_vel[:2])
        if palm_speed > PALM_FAST_MPS:
            self._standoff = True
        elif palm_speed < PALM_SLOW_MPS:
            self._standoff = False
        if self._standoff:
            arm = horizontal_distance(inp.palm, chest)
            # Latched for the stand-off: the palm moves with the user or round them, not
            # along the arm (a stretch ends at the palm where the drone lands).
            self._sweep |= self._walk > 0.0 or self._turn_rate > TURN_SWEEP_RPS
            extra = STANDOFF_EXTRA_M if self._sweep else STANDOFF_STRETCH_M
            radius = max(radius, arm + self.corridor_r + extra)
        else:
            self._sweep = False
        out = horizontal(target - chest)
        n = norm(out)
        if n >= radius:
            return target
        if n < 1e-6:
            out, n = horizontal(np.asarray(inp.palm, dtype=float) - chest), 1.0
            n = max(norm(out), 1e-6)
        pushed: Vec = target + out / n * (radius - norm(horizontal(target - chest)))
        return pushed

    def _led_facing(self, inp: PlanInput, now: float) -> Vec | None:
        """The facing direction, led by its turn rate (FACING_LEAD_S) when that hides the
        drone more (from the reference): never less careful than the measured facing."""
        self._turn_rate = 0.0
        if inp.facing is None:
            self._facing_prev = self._t_facing = None
            return None
        f = np.asarray(inp.facing, dtype=float)
        prev, t_prev = self._facing_prev, self._t_facing
        self._facing_prev, self._t_facing = f, now
        if prev is None or t_prev is None or not (0.0 < now - t_prev <= 0.3) or self.p is None:
            return inp.facing
        turn = math.atan2(float(prev[0] * f[1] - prev[1] * f[0]), float(np.dot(prev[:2], f[:2])))
        rate = max(-math.pi, min(math.pi, turn / (now - t_prev)))
        self._turn_rate = abs(rate)
        th = math.atan2(float(f[1]), float(f[0])) + rate * FACING_LEAD_S
        led = np.array([math.cos(th), math.sin(th), 0.0])
        if inp.chest is not None and facing_cos(self.p, inp.chest, led) < facing_cos(
            self.p, inp.chest, f
        ):
            return led
        return inp.facing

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
            self._move_frame()
            self.t += self.step_s

    def _move_frame(self) -> None:
        """The frame's own step: its velocity slews toward the goal; the reference (and the
        target, which belongs to the user) move with it."""
        assert self.p is not None
        dt = self.step_s
        dv = self._vf_goal - self._vf
        lim = FRAME_ACCEL_MPS2 * dt
        n = norm(dv)
        self._vf = self._vf_goal.copy() if n <= lim else self._vf + dv * (lim / n)
        if not np.any(self._vf):
            return
        self.p = self.p + self._vf * dt
        if self._carry_target:
            self._target = self._target + self._vf * dt

    def _step(self) -> None:
        assert self.p is not None
        inp = self._inp
        inp.current_position = self.p.tolist()
        inp.current_velocity = self.v.tolist()
        inp.current_acceleration = self.a.tolist()
        braking = self.mode in (None, Mode.STAY, Mode.BRAKE)
        delta = self._target - self.p
        limit = 0.0
        if not braking:
            limit = self._limit
            if self._weber:
                # Inside r_v the Weber law is a limit that never exceeds the speed the
                # drone arrived with (§IV-A: slow down near a person, never speed up).
                limit = min(self.geo.weber_speed(norm(delta)), self._cap)
            limit = max(min(limit, self.geo.v_max), 0.0)
            limit = min(limit, self._separation_limit(delta), self._corridor_limit())
            # No speed left toward the target (a walking user's separation): stop, relative to
            # the user, at the braking limits — a position move at ~0 m/s has no solution.
            braking = limit < _MIN_PLAN_MPS and not self._lateral
        if braking:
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
            inp.control_interface = ControlInterface.Position
            inp.target_position = self._target.tolist()
            inp.target_velocity = [0.0, 0.0, 0.0]
            inp.target_acceleration = [0.0, 0.0, 0.0]
            if self._lateral:
                # The descent and the frame's motion (a walking user's) share the corridor's cap.
                room = (0.9 * self.corridor_speed) ** 2 - float(self._vf @ self._vf)
                descent = min(self.descent_speed, math.sqrt(max(room, 0.0)))
                vmax = np.array([limit, limit, descent])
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
            if (self._around or self._unseen) and closing:
                a, j = BRAKE_ACCEL_MPS2, BRAKE_JERK_MPS3  # unseen by the user: stop closing now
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
        palm = self._palm
        if (
            palm is not None
            and horizontal_distance(self.p, palm) < self.corridor_r - CORRIDOR_INSIDE_M
            and float(self.p[2]) >= float(palm[2])
        ):
            return math.inf  # in the landing corridor: its own speed cap governs, as in the gate
        rel = self.p - self._chest
        dist, n_d = norm(rel), norm(delta)
        if dist < 1e-6 or n_d < 1e-9:
            return math.inf
        share = -float(np.dot(delta, rel)) / (n_d * dist)  # cos of heading toward the chest
        if share <= 0.05:
            return math.inf
        # The command flies g·v_ref (the adapted feed-forward gain), and the monitor's rule
        # judges the command's closing speed over T: slower by (T + R)/(g·T + R), extra = (g − 1)·T.
        reaction = self.reaction * max(self.ff_gain, 1.0) - self.reaction
        radius = self.keep_out + SEPARATION_MARGIN_M + WALK_SEPARATION_S * self._walk
        allowed = allowed_closing_speed(dist, radius, self.reaction)
        allowed *= (self.reaction + RESPONSE_S) / (self.reaction + RESPONSE_S + reaction)
        return SEPARATION_SHARE * allowed / share

    def _update(self, inp: InputParameter) -> Result:
        """One ruckig step; if time synchronisation fails, retry per axis unsynchronised."""
        for sync in (Synchronization.Time, Synchronization.No):
            inp.synchronization = sync
            try:
                return self._otg.update(inp, self._out)
            except (RuckigError, ValueError):  # ValueError: a result code the binding lacks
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
        sent: tuple[Vec | None, float | None] | None = None,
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
        v_ref = self.v + self._vf  # in the room
        if self._t_sp is not None and 0.0 < now - self._t_sp <= 0.2:
            dt = now - self._t_sp
            speed = math.hypot(v_ref[0], v_ref[1])
            if speed > FF_MOVING_MPS:  # horizontal motion only: the drag deficit is horizontal
                along = float(err[0] * v_ref[0] + err[1] * v_ref[1]) / speed
                g = self.ff_gain + FF_ADAPT_RATE * along * dt
                self.ff_gain = min(max(g, FF_GAIN_MIN), FF_GAIN_MAX)
            # Conditional integration. Vertically always: the offset there is the firmware's
            # velocity-mode thrust offset, present at any speed. Horizontally only while the
            # reference is nearly still, so the lag of a moving reference cannot wind it up.
            still = np.array([math.hypot(v_ref[0], v_ref[1]) < I_STILL_MPS] * 2 + [True])
            di = np.where(still, KI_TRACK * err * dt, 0.0)
            self._i = np.clip(self._i + di, -I_MAX_MPS, I_MAX_MPS)
        self._t_sp = now
        ff = v_ref * np.array([self.ff_gain, self.ff_gain, 1.0])
        v_cmd = ff + self.ka * self.a + self.kp * err + self._i
        if self.mode in (None, Mode.STAY, Mode.BRAKE, Mode.FINAL):
            hold = np.zeros(3)
            hold[:2] = (self.kp_hold - self.kp) * err[:2]
            if drone_vel is not None and is_finite(drone_vel):
                hold[:2] += self.kd_hold * (v_ref[:2] - np.asarray(drone_vel, dtype=float)[:2])
            v_cmd = v_cmd + hold
        # Stay inside what the safety monitor allows, so it has nothing to clamp in normal
        # flight: the corridor's speed over the palm, v_max elsewhere.
        cap = self.corridor_speed if self.mode is Mode.FINAL else self.geo.v_max
        s = norm(v_cmd)
        if s > cap:
            v_cmd = v_cmd * (cap / s)
        if scene is not None:
            v_cmd = self._envelope(v_cmd, scene, np.asarray(drone, dtype=float), now, sent)
        # Yaw toward the chest from where the drone is; the rate is the feed-forward of
        # that bearing as the reference moves (the backend closes the yaw loop on yaw_rad).
        rate = 0.0
        if self._chest is not None:
            self.yaw = chest_yaw(drone, self._chest, self.yaw)
            d = self._chest - drone
            r2 = float(d[0] ** 2 + d[1] ** 2)
            if r2 > 0.01:
                rate = float(-d[0] * v_ref[1] + d[1] * v_ref[0]) / r2
                rate = max(-YAW_RATE_MAX, min(YAW_RATE_MAX, rate))
        return Setpoint(
            SetpointKind.VELOCITY,
            position=self.p.copy(),
            velocity=v_cmd,
            acceleration=self.a.copy(),
            yaw_rad=self.yaw,
            yaw_rate_rps=rate,
        )

    def _envelope(
        self,
        v: Vec,
        scene: Scene,
        p: Vec,
        now: float,
        sent: tuple[Vec | None, float | None] | None = None,
    ) -> Vec:
        """The command, inside the safety monitor's envelope with margins.

        The same rules the gate enforces (`SafetyMonitor._filter_velocity`), each with a
        margin: speed (the corridor's near the palm), the room fence with the ceiling over
        the user, speed-and-separation toward the chest, and last the change of commanded
        velocity per step. The reference is planned inside these already (its speed limit
        includes the separation rule); this catches what the trim terms add.

        `sent` is the gate's own last command (`SafetyMonitor.last_command`), which its
        acceleration rule measures against: after the gate changed one command (a keep-out
        push), a change measured from the planner's own last command ran into that rule for
        the next 0.1–0.2 s (moving-user, tuning seed 3: 23 acceleration clamps after 4
        keep-out pushes).
        """
        g = self._gate
        v = np.array(v, dtype=float)
        before = v.copy()
        near = scene.chest is not None and norm(p - scene.chest.position) < (
            g.protective_radius(scene, p) + g.v_max * g.horizon + ENV_KEEP_OUT_M
        )
        corridor = near and g.in_corridor(scene, p)
        cap = gate_cap = ENV_SPEED_SHARE * (g.s.corridor_speed_mps if corridor else self._v_cap)
        stretch = self._walk == 0.0  # the palm moves by the arm alone (or not at all)
        if near and not corridor and scene.palm is not None:
            # Toward the corridor the cap falls to the corridor's with the distance to it
            # (ENV_CORRIDOR_DECEL): a cap that dropped at its edge would be a step in the
            # command. The distance to the corridor's cylinder, its floor included, and closed
            # by the palm's own drift toward the drone too: a drone held just under the palm
            # fled a 1.3 m/s stretch at 0.45 m/s and slipped into the corridor by a centimetre
            # of height (stay-approach, tuning seed 2007: the gate's speed and acceleration
            # clamps). The cap then falls at ENV_CORRIDOR_DECEL whatever closes the gap — for
            # a user who stands: one who walks at the drone (the palm leading) must be fled at
            # full speed for the keep-out (moving-user, tuning seed 2009: 4 → 8 keep-out pushes).
            palm = scene.palm.position
            floor = float(palm[2]) - CORRIDOR_BELOW_PALM_M
            edge = np.array([palm[0], palm[1], max(float(p[2]), floor)], dtype=float)
            if g.in_corridor(scene, edge):
                gap_h = max(horizontal_distance(p, palm) - g.s.corridor_radius_m, 0.0)
                gap = math.hypot(gap_h, max(floor - float(p[2]), 0.0))
                v_c = ENV_SPEED_SHARE * g.s.corridor_speed_mps
                cap = min(cap, math.sqrt(v_c**2 + 2.0 * ENV_CORRIDOR_DECEL * gap))
                away = horizontal(p - palm)
                n_away = norm(away)
                u = float(self._palm_vel @ away) / n_away if n_away > 1e-6 else 0.0
                if u > 1e-3 and stretch:  # the palm closes the gap at u: be at v_c by then
                    cap = min(cap, v_c + ENV_CORRIDOR_DECEL * gap / u)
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
        if near and not corridor and scene.palm is not None and self._avoid_corridor():
            # Away from a palm swept at the drone; from a stretching arm within the cap toward
            # the corridor: it catches the drone anyway, and inside the corridor the gate allows
            # only its corridor speed (stay-approach, tuning seed 2007: a 1.3 m/s stretch
            # overtook the drone fleeing at 0.5 m/s).
            v = self._outside_corridor(v, scene.palm.position, p)
            if stretch:
                v = _cap_norm(v, cap)
        last, t_last = self._last_cmd, self._t_cmd
        if sent is not None and sent[0] is not None and sent[1] is not None:
            last, t_last = np.asarray(sent[0], dtype=float), sent[1]
        lim = math.inf
        if last is not None and t_last is not None:
            dt = min(max(now - t_last, 1e-3), 0.5)
            lim = ENV_ACCEL_SHARE * self._a_cmd * dt
            v = _step_toward(last, v, lim)
        # Last the gate's own speed cap, not the ramp toward the corridor (a palm walking at
        # the drone shortens the ramp faster than its deceleration: capping after the
        # acceleration rule broke that rule by millimetres per second, and the gate clamped).
        # Within `lim` of the gate's last command again, the speed is at most the larger of the
        # two, inside the gate's cap either way.
        v = _cap_norm(v, gate_cap)
        if last is not None:
            v = _step_toward(last, v, lim)
        if norm(v - before) > 0.01:
            self.shaped += 1
        self._last_cmd, self._t_cmd = v.copy(), now
        return v

    def _avoid_corridor(self) -> bool:
        """The landing corridor is no place to be now: on the approach, with the palm moving
        faster than the corridor's speed cap lets the drone follow (`_standoff`)."""
        return self.mode in (Mode.APPROACH, Mode.BRAKE) and self._standoff

    def _outside_corridor(self, v: Vec, palm: Vec, p: Vec) -> Vec:
        """v, with its horizontal closing speed on the moving palm cut so that, flown for the
        gate's horizon, it stays CORRIDOR_KEEP_M outside the landing corridor's cylinder.

        Inside the corridor the gate caps the speed at its corridor speed (0.3 m/s): a palm
        walked under the drone at 0.5–1 m/s left no velocity that kept out of the keep-out
        as well, and the gate made a controlled stop (`conflict`; moving-user, tuning seeds
        6 and 9)."""
        T = self._gate.horizon
        rel = horizontal(p - palm)
        s = norm(rel)
        if s < 1e-6:
            return v
        n = rel / s
        edge = self.corridor_r + CORRIDOR_KEEP_M
        allowed = (
            ENV_CLOSING_SHARE * (s - edge) / T
            if s >= edge
            else -0.5 * min(self._v_cap, (edge - s) / T)
        )
        closing = -float(np.dot(v - self._palm_vel, n))
        if closing > allowed:
            v = v + (closing - allowed) * n
        return v

    def reference(self) -> tuple[Vec, Vec, Vec] | None:
        """(p_ref, v_ref, a_ref) now."""
        if self.p is None:
            return None
        return self.p.copy(), self.v + self._vf, self.a.copy()


def _step_toward(last: Vec, v: Vec, lim: float) -> Vec:
    """v, or the point `lim` from `last` on the way to it."""
    dv = v - last
    n = norm(dv)
    return last + dv * (lim / n) if n > lim else v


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
