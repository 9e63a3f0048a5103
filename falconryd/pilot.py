"""The Pilot: gesture, flight state machine, planner and safety monitor in one sans-IO object.

The daemon (and the lockstep simulation) call it with the scene and `now`:

* `command(name, now)` — operator commands; illegal ones raise `FlightError`;
* `tick(scene, telemetry, now)` at 10 Hz — returns the discrete `RadioAction`s
  to perform now (ARM + TAKEOFF on start, LAND, STOP_MOTORS on touchdown,
  EMERGENCY_STOP ...);
* `setpoint(scene, now)` at `planner.setpoint_rate_hz` — the planned reference
  sampled at `now`, through the safety monitor; None while the on-board
  high-level commander flies (takeoff, land) or the drone sits on the ground
  or the palm.

`setpoint` is the plan's; the Station's gate (`safety.gate.Gate`) filters it,
and every action, before the radio.

Events (`drain_events()`) are typed records of `falconryd.events`:
`StateChanged`, `GestureChanged`, `SafetyIntervention`, in time order.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from falconryd.config import Config
from falconryd.events import FlightEvent, GestureChanged, SafetyIntervention, StateChanged
from falconryd.fsm.flight import (
    OPERATOR_COMMANDS,
    ROWS,
    Act,
    Event,
    FlightError,
    FlightMachine,
    FlightState,
    Guard,
)
from falconryd.fsm.gesture import Gesture, GestureDetector, GestureReading, bending
from falconryd.geometry import (
    Vec,
    horizontal,
    horizontal_distance,
    is_finite,
    norm,
    quat_normalize,
    quat_rotate,
    quat_yaw,
)
from falconryd.planner.domains import Domain, Geometry, Mode, PlanInput
from falconryd.planner.drift import Drift
from falconryd.planner.paper import PaperPlanner
from falconryd.planner.smooth import PALM_FAST_MPS, SmoothPlanner
from falconryd.safety.land_watch import LandWatch
from falconryd.safety.monitor import Action, Assessment, SafetyMonitor
from falconryd.scene import Scene, finite_or_none
from falconryd.setpoint import ActionKind, RadioAction, Setpoint, SetpointKind, Telemetry

S = FlightState
G = Guard
# After the takeoff duration, let the on-board commander settle this long (s).
TAKEOFF_SETTLE_S = 0.5
# After takeoff, hover this long in STAY before an APPROACH is honoured: the
# PC-side tracking settles (velocity-mode thrust offset) before nearing a person.
HOVER_SETTLE_S = 1.5
# A relaunch from the palm climbs at least this far above it (m).
RELAUNCH_CLIMB_M = 0.3
# `stop`: the return leg ends this close (horizontally) to the takeoff point (m),
# or after this long (s), whichever comes first; then the on-board land.
RETURN_DONE_M = 0.10
RETURN_TIMEOUT_S = 30.0
# Landed on the ground: this close above the landing height and this slow.
GROUND_HEIGHT_M = 0.05
GROUND_SPEED_MPS = 0.1
# A fault must stay cleared this long before the flight resumes (STAY).
RECOVER_S = 0.5
# Low over the palm but further than this multiple of `planner.final_align_m` from its
# centre while still moving: misaligned (re-centre before touching down).
TOUCHDOWN_XY_FACTOR = 0.45
# Touchdown: in contact and slow anywhere on the palm, within this share of the corridor
# radius (0.06 m: a palm's half-width). Not tighter: the flight log must be able to show a
# bad landing (the metrics call > 3 cm off the centre a miss); not wider: the motors stop
# only over the palm, never beside it.
TOUCHDOWN_CONTACT_SHARE = 0.5
# Touchdown: the palm's tremor and the tracker's noise allowed on top of
# `planner.touchdown_speed_mps` against the tracker's palm velocity (m/s; `_touchdown`).
TOUCHDOWN_TREMOR_MPS = 0.2
# FINAL: aligned when the altitude is within this of the hover point (m).
ALIGN_HEIGHT_M = 0.08
# Takeoff: airborne only when the vehicle says it flies and the mocap sees it this far up the
# climb; not confirmed this long after the takeoff should have ended: a fault (land).
TAKEOFF_CONFIRM_FRACTION = 0.5
TAKEOFF_CONFIRM_S = 2.0
# A land the vehicle did not take (command failed) is sent again this often (s); a failed
# STOP_MOTORS / DISARM at most this many times per state.
LAND_RETRY_S = 1.0
MAX_RETRIES = 5
# A land the vehicle did not follow (`safety.land_watch`: a late streamed setpoint won on board)
# is sent again at once, this many times (each an event); then the fault `land_not_taken`: the
# daemon streams the descent itself (the stream is what wins on board) — at once when the land
# fails this close above the ground, unless the drone climbs (a takeoff the vehicle still
# flies: the LAND again). The streamed descent slows to DESCENT_SLOW_MPS through the last
# LAND_SLOW_HEIGHT_M and ends as a landing does: the motors stop once the drone is down (within
# DESCENT_DOWN_M of the ground and still: GROUND_SPEED_MPS; without a fresh pose, the vehicle's
# word), never in the air. Still not down DESCENT_FLOOR_TIMEOUT_S after passing below
# LAND_SLOW_HEIGHT_M, it rests on something higher than the ground: the motors stop then.
MAX_LAND_TRIES = 2
LAND_SLOW_HEIGHT_M = 0.15
DESCENT_SLOW_MPS = 0.15
DESCENT_DOWN_M = 0.03
DESCENT_FLOOR_TIMEOUT_S = 3.0
# After the motors were stopped (a touchdown, a landing, a halt) the vehicle must stop flying.
# A setpoint that overtook the stop on the link, or a stop that was lost, starts them again:
# once the vehicle still says it flies this long after the stop (its state reports come at
# 20 Hz), the stop is sent again, every MOTORS_OFF_RETRY_S, MAX_RETRIES times; then an
# emergency stop (the drone is on or just over the palm, or on the ground).
MOTORS_OFF_GRACE_S = 0.3
MOTORS_OFF_RETRY_S = 0.3
# What the vehicle says when it rests (its own telemetry: the CRTP supervisor, PX4's state).
VEHICLE_DOWN = frozenset({"disarmed", "armed", "locked", "crashed", "terminated"})
VEHICLE_LOCKED = frozenset({"locked", "crashed", "terminated"})


class _Tick(NamedTuple):
    """What a guard sees of the tick: the scene, the time, whether the gesture says go."""

    scene: Scene
    now: float
    go: bool  # the gesture says approach and nothing forces STAY


class Pilot:
    """The interaction core. Pure: no sockets, no clocks."""

    def __init__(self, cfg: Config, *, position_gain_per_s: float | None = None) -> None:
        self.cfg = cfg
        self.fsm = FlightMachine()
        self.geo = Geometry.from_config(cfg)
        self.gesture = GestureDetector(cfg.gesture, cfg.safety.user_stale_s)
        self.planner: SmoothPlanner | PaperPlanner = (
            PaperPlanner(cfg) if cfg.planner.kind == "paper" else SmoothPlanner(cfg)
        )
        self.safety = SafetyMonitor(cfg, position_gain_per_s=position_gain_per_s)
        self._events: list[FlightEvent] = []
        self._actions: list[RadioAction] = []
        self._entered = 0.0
        self._scene: Scene | None = None
        self._reading: GestureReading | None = None
        self._assessment: Assessment | None = None
        self._takeoff_point: Vec | None = None
        self._return = False  # LANDING: flying back to the takeoff point first
        self._hl_land_until: float | None = None  # on-board land in progress until then
        self._failsafe: Action = Action.NONE
        self._clear_since: float | None = None
        self._last_fault: str | None = None
        self._planning = False  # the planner owns the setpoints
        self._settle_until: float | None = None
        self._telemetry: Telemetry | None = None
        # A flight that lost its link or had a command fail never resumes by itself: it ends
        # HALTED (needs `reset`), not IDLE; why, for status.
        self._needs_reset: str | None = None
        self._land_retry_at: float | None = None
        self._land_watch = LandWatch(cfg.flight.landing_speed_mps)
        self._land_tries = 0  # LANDs sent again because the last one did not take
        self._descent = False  # `land_not_taken`: the PC streams the descent
        self._descent_low_since: float | None = None  # ... below LAND_SLOW_HEIGHT_M since then
        self._motors_cut = False  # ... and stopped the motors on the floor
        self._retry: list[RadioAction] = []  # STOP_MOTORS / DISARM to send again
        self._retries = 0
        self._motors_off_retry_at = 0.0  # the next "motors still on" stop, at the earliest
        # Touchdown counts only this close to the palm centre (horizontally): the motors stop
        # over the palm, never beside it.
        self._touch_xy = cfg.planner.final_align_m * TOUCHDOWN_XY_FACTOR
        self._contact_xy = cfg.safety.corridor_radius_m * TOUCHDOWN_CONTACT_SHARE
        self.guards = self._guards()  # the table's guards (fsm.flight.Guard), evaluated here
        # Where the palm goes (its drift, blind to tremor), for the smooth planner's stand-off
        # and the FINAL gate; the tracker's velocity includes the tremor.
        self._palm_drift = Drift()
        self._palm_v: Vec | None = None

    # --- public API --------------------------------------------------------------

    @property
    def state(self) -> FlightState:
        return self.fsm.state

    def command(self, name: str, now: float) -> None:
        """An operator command: start | stop | land | estop | reset."""
        if name not in OPERATOR_COMMANDS:
            raise FlightError(name, self.state)
        self._fire(Event(name), now)

    def tick(self, scene: Scene, telemetry: Telemetry | None, now: float) -> list[RadioAction]:
        """The 10 Hz tick; returns the discrete actions to perform now."""
        self._scene = scene
        self._palm_v = self._palm_drift.update(_pos(scene.palm), now)
        reading = self.gesture.update(scene, now)
        if self._reading is None or reading.gesture is not self._reading.gesture:
            self._events.append(
                GestureChanged(
                    now,
                    reading.gesture.value,
                    finite_or_none(reading.d),
                    finite_or_none(reading.d_rate),
                    reading.reason,
                )
            )
        self._reading = reading
        # The battery is watched on the ground too (status, the pre-flight check).
        self.safety.watch_battery(telemetry, now, landed=not ROWS[self.state].airborne)
        self._telemetry = telemetry
        if self._retry:
            self._actions += self._retry
            self._retry = []
        if ROWS[self.state].airborne:
            self._check_vehicle(telemetry, now)
        else:
            self._check_motors_off(now)
        if ROWS[self.state].airborne:
            self._check_faults(scene, telemetry, now)
        if ROWS[self.state].airborne and self._hl_land_until is not None:
            self._check_land(scene, now)
        self._advance(scene, reading, now)
        self._plan(scene, reading, now)
        out, self._actions = self._actions, []
        return out

    def setpoint(self, scene: Scene, now: float) -> Setpoint | None:
        """The setpoint to stream now, before the gate (None: don't stream)."""
        st = self.state
        if st is S.FAILSAFE and self._failsafe in (Action.HOLD, Action.BRAKE):
            return Setpoint(SetpointKind.HOVER)
        if self._descent and not self._motors_cut and ROWS[st].airborne:
            return self._descent_setpoint(scene)
        if not self._planning or self._hl_land_until is not None:
            return None
        d = scene.drone
        if d is None or not is_finite(d.position) or d.age_s > self.cfg.safety.drone_stale_brake_s:
            # Between ticks, a stale drone pose brakes at once; the tick escalates.
            return Setpoint(SetpointKind.HOVER)
        yaw = quat_yaw(d.quaternion) if is_finite(d.quaternion) else None
        if isinstance(self.planner, SmoothPlanner):
            return self.planner.setpoint(
                d.position, now, yaw, drone_vel=d.velocity, scene=scene,
                sent=self.safety.last_command,
            )  # fmt: skip
        return self.planner.setpoint(d.position, now, yaw)

    def reference(self) -> tuple[Vec, Vec, Vec] | None:
        """The planner's (p, v, a) for the log, while it flies."""
        return self.planner.reference() if self._planning else None

    @property
    def last_fault(self) -> str | None:
        """The kind of the newest fault (`status`'s `last_fault`)."""
        return self._last_fault

    def drain_events(self) -> list[FlightEvent]:
        """State changes, gesture changes and safety interventions since the last call."""
        out: list[FlightEvent] = list(self._events)
        out += self.safety.drain_events()
        self._events = []
        return sorted(out, key=lambda e: e.t)

    def status(self) -> dict[str, Any]:
        """JSON-able summary for `falconryd status`."""
        r = self._reading
        sc = self._scene
        return {
            "state": self.state.value,
            "gesture": r.gesture.value if r else None,
            "bend_anticipated": bool(r and r.bend_anticipated),
            "d": finite_or_none(r.d) if r else None,
            "r": finite_or_none(sc.drone_chest_distance) if sc else None,
            "domain": _domain_name(getattr(self.planner, "domain", None)),
            "planner": self.planner.kind,
            "failsafe": self._failsafe.name.lower(),
            "last_fault": self._last_fault,
            "needs_reset": self._needs_reset,
            "interventions": self.safety.interventions,
            "battery": self.safety.battery.status(),
        }

    # --- state machine ----------------------------------------------------------

    def _fire(self, event: Event, now: float) -> None:
        tr = self.fsm.handle(event)  # raises FlightError, state unchanged
        self._entered = now
        self._retries = 0
        self._motors_off_retry_at = 0.0
        self._events.append(StateChanged(now, tr.state.value, tr.prev.value, tr.event.value))
        self._on_enter(tr.prev, event, tr.state, now)

    def _on_enter(self, prev: FlightState, event: Event, st: FlightState, now: float) -> None:
        """Interpret the state's row (entry actions), then what entering it means here."""
        row = ROWS[st]
        drone = self._drone_pos()
        if st is not S.FAILSAFE:
            self._failsafe = Action.NONE
        if not row.airborne or st is S.TAKEOFF:
            self._planning = False  # the on-board commander flies, or nothing does
            self._hl_land_until = None
            self._land_retry_at = None
            self._land_tries = 0
            self._descent = self._motors_cut = False
            self._descent_low_since = None
        if prev not in row.quiet_after:
            self._actions += [self._entry_action(kind, prev, drone) for kind in row.on_entry]
        if st is S.TAKEOFF and prev is not S.LANDED_ON_PALM and drone is not None:
            self._takeoff_point = drone.copy()
        elif st is S.STAY and prev in (S.TAKEOFF, S.FAILSAFE):
            self._reset_planner(now)
            self._settle_until = now + HOVER_SETTLE_S
        elif st is S.LANDING:
            if event is Event.STOP and self._takeoff_point is not None and drone is not None:
                self._return = True
                if not self._planning:
                    self._reset_planner(now)
            else:
                self._land_in_place(now)
        elif st in (S.IDLE, S.HALTED):
            if st is S.IDLE:
                self._needs_reset = None
            self.gesture.reset()

    def _entry_action(self, kind: ActionKind, prev: FlightState, drone: Vec | None) -> RadioAction:
        """The RadioAction of a row's entry action, with its parameters filled in."""
        if kind is not ActionKind.TAKEOFF:
            return RadioAction(kind)
        fl = self.cfg.flight
        height = fl.takeoff_height_m
        if prev is S.LANDED_ON_PALM and drone is not None:
            height = max(height, float(drone[2]) + RELAUNCH_CLIMB_M)
        return RadioAction(ActionKind.TAKEOFF, height_m=height, duration_s=fl.takeoff_duration_s)

    def _reset_planner(self, now: float) -> None:
        d = self._scene.drone if self._scene else None
        if d is None or not is_finite(d.position):
            return
        v = d.velocity if is_finite(d.velocity) else np.zeros(3)
        yaw = quat_yaw(d.quaternion) if is_finite(d.quaternion) else 0.0
        self.planner.reset(d.position, v, now, yaw)
        self._planning = True

    def _land_in_place(self, now: float, slow: bool = False) -> None:
        """Hand over to the on-board commander: land where the drone is."""
        self._return = False
        self._planning = False
        ground = float(self._takeoff_point[2]) if self._takeoff_point is not None else 0.0
        ground = max(ground, self.cfg.safety.fence.min_m[2])
        drone = self._drone_pos()
        height = float(drone[2]) - ground if drone is not None else self.cfg.flight.takeoff_height_m
        fl = self.cfg.flight
        duration = fl.landing_duration_s
        if slow:
            duration = max(duration, max(height, 0.0) / fl.landing_speed_mps)
        self._actions.append(RadioAction(ActionKind.LAND, height_m=ground, duration_s=duration))
        if self._hl_land_until is None:
            self._land_tries = 0  # a new land, not one sent again
        self._hl_land_until = now + duration
        self._land_retry_at = None
        # On a slow link the LAND reaches the drone a round trip late at most (radio.round_trip).
        tel = self._telemetry
        late = tel.rtt_s if tel is not None and tel.rtt_s is not None else 0.0
        self._land_watch.begin(now, None if drone is None else float(drone[2]), ground, duration,
                               link_lag_s=late)  # fmt: skip

    # --- the vehicle's word ------------------------------------------------------------

    def action_failed(self, action: RadioAction, error: str, now: float) -> None:
        """The vehicle refused or never confirmed `action`: a fault, never a success."""
        kind = action.kind
        st = self.state
        tel = self._telemetry
        down = tel is not None and tel.state == "disarmed" and not ROWS[st].airborne
        if kind is ActionKind.LAND and down:
            # A land sent again (the land watch, a lossy link's resends) that reached a drone
            # already down and disarmed: PX4 denies it, and nothing failed. The refusal itself
            # is on record (the Station's `vehicle_refused`); it is not a fault.
            return
        self._last_fault = "command_failed"
        self._events.append(
            SafetyIntervention(now, "command_failed", f"{kind.value} failed: {error}", None)
        )
        if st in (S.IDLE, S.ESTOP, S.HALTED, S.LANDED_ON_PALM) and kind in (
            ActionKind.STOP_MOTORS,
            ActionKind.DISARM,
        ):
            if self._retries < MAX_RETRIES:  # the motors must stop: ask again next tick
                self._retries += 1
                self._retry.append(action)
            return
        if not ROWS[st].airborne:
            return
        self._needs_reset = self._needs_reset or f"{kind.value} failed"
        if kind is ActionKind.LAND:
            self._land_retry_at = now + LAND_RETRY_S  # keep asking; never "landed" meanwhile
        elif kind in (ActionKind.ARM, ActionKind.TAKEOFF) or st is not S.FAILSAFE:
            self._fail(now, "command_failed", f"{kind.value} failed: {error}")

    def _fail(self, now: float, kind: str, reason: str) -> None:
        """A fault that lands in place (FAILSAFE, on-board land) and ends the flight HALTED."""
        self._last_fault = kind
        self._needs_reset = self._needs_reset or reason
        self.safety.interventions += 1
        self._events.append(SafetyIntervention(now, kind, f"{reason}: land", None))
        if self.state is not S.FAILSAFE or self._failsafe is not Action.LAND:
            self._fire(Event.FAULT, now)
            self._failsafe = Action.LAND
            self._planning = False
            self._land_in_place(now, slow=True)

    def _check_land(self, scene: Scene, now: float) -> None:
        """During an on-board land: did the vehicle take it (`safety.land_watch`)?"""
        d = scene.drone
        fresh = (
            d is not None
            and d.trusted
            and is_finite(d.position)
            and d.age_s <= self.cfg.safety.drone_stale_brake_s
        )
        z = float(d.position[2]) if fresh and d is not None else None
        above = None if z is None else z - self._land_watch.ground_m
        near_floor = above is not None and above <= LAND_SLOW_HEIGHT_M
        if self._descent:
            if not self._motors_cut:
                speed = d.speed if fresh and d is not None else None
                self._check_descent(speed, above, now, on_palm=self._resting_on_palm(scene))
            return
        tel = self._telemetry
        if tel is not None and tel.land_unconfirmed:
            self._land_watch.wait(now, z)  # its clock starts when the vehicle has it
            return
        reason = self._land_watch.check(z, now, resting=self._resting_on_palm(scene))
        if reason is None:
            return
        self.safety.interventions += 1
        # Near the floor the daemon's slow descent is the shortest way down; but a drone that
        # climbs away (a takeoff the vehicle still flies) gets the LAND again, as higher up.
        if near_floor and not self._land_watch.rising:
            self._stream_descent(now, f"the land did not take near the floor ({reason})", above)
            return
        if self._land_tries < MAX_LAND_TRIES:
            self._land_tries += 1
            self._land_retry_at = now  # the table's LAND_UNCONFIRMED sends it again, this tick
            what = f"LAND sent again ({self._land_tries} of {MAX_LAND_TRIES})"
            self._events.append(SafetyIntervention(now, "land_not_taken", f"{reason}: {what}",
                                                   above))  # fmt: skip
            return
        # The vehicle keeps following something else: fly the descent from here, streamed.
        self._stream_descent(now, f"{reason} after {MAX_LAND_TRIES + 1} LANDs", above)

    def _stream_descent(self, now: float, why: str, above: float | None) -> None:
        """The fault `land_not_taken`: the daemon streams the descent to the floor itself."""
        self._last_fault = "land_not_taken"
        self._needs_reset = self._needs_reset or "a land did not take"
        self._descent = True
        self._events.append(SafetyIntervention(
            now, "land_not_taken", f"{why}: the daemon streams the descent", above,
        ))  # fmt: skip

    def _check_descent(
        self, speed: float | None, above: float | None, now: float, *, on_palm: bool = False
    ) -> None:
        """The streamed descent ends on the floor (or the palm it came down on): the motors
        stop once the drone is down (`speed`, `above`: the fresh pose's, None without one)."""
        if above is not None and above <= LAND_SLOW_HEIGHT_M and self._descent_low_since is None:
            self._descent_low_since = now
        if above is not None and speed is not None:
            if speed <= GROUND_SPEED_MPS and above <= DESCENT_DOWN_M:
                self._cut_motors(now, "the daemon's own descent reached the floor", above)
                return
            if speed <= GROUND_SPEED_MPS and on_palm:  # no more pushing down onto the hand
                self._cut_motors(now, "the daemon's own descent came down on the palm", above)
                return
        elif self._vehicle_down():  # no fresh pose: the vehicle says it rests
            self._cut_motors(now, "the daemon's own descent ended (the drone says it rests)", above)
            return
        low = self._descent_low_since
        if low is not None and now - low >= DESCENT_FLOOR_TIMEOUT_S:
            self._cut_motors(now, f"the daemon's own descent stopped short of the floor for "
                                  f"{now - low:.1f} s (resting on something)", above)  # fmt: skip

    def _cut_motors(self, now: float, why: str, above: float | None) -> None:
        """The streamed descent is down: the motors stop (stream nothing more after)."""
        self._motors_cut = True
        self._descent = True  # stream nothing more (the stop is a streamed setpoint on CRTP)
        self._last_fault = "land_not_taken"
        self._needs_reset = self._needs_reset or "a land did not take"
        where = "" if above is None else f" {above:.2f} m above the floor"
        self._events.append(SafetyIntervention(
            now, "land_not_taken", f"{why}: motors stopped{where}", above,
        ))  # fmt: skip
        self._actions.append(RadioAction(ActionKind.STOP_MOTORS))

    def _descent_setpoint(self, scene: Scene) -> Setpoint:
        """`land_not_taken`: straight down at the failsafe landing speed, slowing through the
        last LAND_SLOW_HEIGHT_M (no pose: slowly), heading held."""
        d = scene.drone
        yaw = quat_yaw(d.quaternion) if d is not None and is_finite(d.quaternion) else 0.0
        high = (
            d is not None
            and is_finite(d.position)
            and float(d.position[2]) - self._land_watch.ground_m > LAND_SLOW_HEIGHT_M
        )
        speed = self.cfg.flight.landing_speed_mps
        speed = speed if high else min(speed, DESCENT_SLOW_MPS)
        return Setpoint(SetpointKind.VELOCITY, velocity=np.array([0.0, 0.0, -speed]), yaw_rad=yaw)

    def _resting_on_palm(self, scene: Scene) -> bool:
        """Down on the palm (a land may end there): it stopped above the ground on purpose."""
        d, palm = scene.drone, scene.palm
        if d is None or palm is None or not is_finite(d.position, palm.position):
            return False
        dz = float(d.position[2]) - float(palm.position[2])
        return (
            dz <= self.cfg.planner.touchdown_height_m
            and horizontal_distance(d.position, palm.position) <= self.cfg.safety.corridor_radius_m
        )

    def _check_vehicle(self, tel: Telemetry | None, now: float) -> None:
        """What the vehicle itself reports: a lock it did not get from us is an event."""
        if tel is None or not tel.connected or tel.state not in VEHICLE_LOCKED:
            return
        reason = (f"the drone reports itself {tel.state}: its firmware stopped the motors "
                  "(no setpoint for 2 s, an emergency stop, or a crash)")  # fmt: skip
        self._last_fault = "vehicle_locked"
        self.safety.interventions += 1
        self._events.append(SafetyIntervention(now, "vehicle_locked", reason, None))
        self._fire(Event.ESTOP, now)  # latched: `reset`, then a power cycle before `start`

    def _check_motors_off(self, now: float) -> None:
        """On the ground or the palm with the motors stopped, the vehicle flies no more."""
        row = ROWS[self.state]
        if ActionKind.STOP_MOTORS not in row.on_entry or not self._vehicle_flying():
            return
        if now - self._entered < MOTORS_OFF_GRACE_S or now < self._motors_off_retry_at:
            return
        self._motors_off_retry_at = now + MOTORS_OFF_RETRY_S
        self._last_fault = "motors_still_on"
        self.safety.interventions += 1
        if self._retries < MAX_RETRIES:
            self._retries += 1
            kind, what = ActionKind.STOP_MOTORS, "stop sent again"
        else:
            kind, what = ActionKind.EMERGENCY_STOP, "emergency stop"
        self._events.append(
            SafetyIntervention(
                now,
                "motors_still_on",
                f"the drone still flies {now - self._entered:.1f} s after its motors were "
                f"stopped ({self.state.value}): {what}",
                None,
            )
        )
        self._actions.append(RadioAction(kind))

    def _vehicle_flying(self) -> bool:
        tel = self._telemetry
        return tel is not None and tel.connected and tel.state == "flying"

    def _vehicle_down(self) -> bool:
        tel = self._telemetry
        return tel is not None and tel.connected and tel.state in VEHICLE_DOWN

    # --- each tick ----------------------------------------------------------------

    def _check_faults(self, scene: Scene, telemetry: Telemetry | None, now: float) -> None:
        a = self.safety.assess(scene, telemetry, now)
        self._assessment = a
        if any(f.kind == "link_lost" for f in a.faults):
            self._needs_reset = self._needs_reset or "the radio link was lost"
        if a.action >= Action.HOLD:
            self._clear_since = None
            worst = a.worst
            assert worst is not None
            if self.state is S.LANDING and self._hl_land_until is not None:
                return  # already landing on board: that is the safe action
            if self.state is S.FINAL and all(
                f.kind == "battery_low" for f in a.faults if f.action >= Action.HOLD
            ):
                # A low battery lets a descent onto the palm finish (critical does not), and
                # does not force STAY either: that would climb back off the palm to land.
                rest = tuple(f for f in a.faults if f.kind != "battery_low")
                self._assessment = Assessment(max((f.action for f in rest), default=Action.NONE),
                                              rest)  # fmt: skip
                return
            if self.state is not S.FAILSAFE or a.action > self._failsafe:
                self._last_fault = worst.kind
                self.safety.record_fault(worst, now)
                self._fire(Event.FAULT, now)
                self._failsafe = a.action
                self._planning = False
                if a.action is Action.LAND:
                    self._land_in_place(now, slow=True)
        elif self.state is S.FAILSAFE and self._failsafe is not Action.LAND:
            if self._needs_reset is not None:
                # The link is back, but a flight that lost it never resumes: land in place.
                self._fail(now, "link_lost", f"{self._needs_reset}; back now")
            elif self._clear_since is None:
                self._clear_since = now
            elif now - self._clear_since >= RECOVER_S:
                self._clear_since = None
                self._fire(Event.RECOVERED, now)

    def _advance(self, scene: Scene, reading: GestureReading, now: float) -> None:
        """The state's rules (`fsm.flight.ROWS`), in order: the first whose guard holds acts."""
        stay_forced = self._assessment is not None and self._assessment.action >= Action.STAY
        tick = _Tick(scene, now, reading.gesture is Gesture.APPROACH and not stay_forced)
        for rule in ROWS[self.state].rules:
            if self.guards[rule.guard](tick):
                if rule.event is not None:
                    self._fire(rule.event, now)
                elif rule.act is not None:
                    self._act(rule.act, now)
                return

    def _act(self, act: Act, now: float) -> None:
        if act is Act.FAIL_TAKEOFF:
            tel = self._telemetry
            said = tel.state if tel is not None else "nothing"
            self._fail(now, "takeoff_failed", f"takeoff not confirmed (the drone says {said})")
        elif act is Act.LAND_IN_PLACE:
            self._land_in_place(now)
        elif act is Act.LAND_AGAIN:
            self._land_in_place(now, slow=True)  # the last one failed: again

    def _guards(self) -> dict[Guard, Callable[[_Tick], bool]]:
        """Each guard of the table as a predicate on this Pilot and the tick."""
        return {
            G.TAKEOFF_CONFIRMED: lambda t: (
                t.now >= self._takeoff_due() and self._airborne_confirmed(t.scene)
            ),
            G.TAKEOFF_OVERDUE: lambda t: t.now >= self._takeoff_due() + TAKEOFF_CONFIRM_S,
            # No new approach while the battery is below low, even before the hold confirms it.
            G.STRETCHED: lambda t: (
                t.go and not self._settling(t.now) and not self.safety.battery.below_low
            ),
            G.NOT_STRETCHED: lambda t: not t.go,
            G.ALIGNED: lambda t: self._aligned(t.scene),
            G.TOUCHED_DOWN: lambda t: self._touchdown(t.scene),
            G.MISALIGNED: lambda t: self._misaligned(t.scene),
            G.RETURNED: lambda t: self._return and self._return_over(t.now),
            G.RETURNING: lambda t: self._return,
            G.LAND_UNCONFIRMED: lambda t: (
                self._hl_land_until is not None
                and self._land_retry_at is not None
                and t.now >= self._land_retry_at
            ),
            G.DOWN_AFTER_FAULT: lambda t: (
                self._hl_land_until is not None
                and bool(self._needs_reset)
                and self._on_ground(t.scene, t.now)
            ),
            G.DOWN: lambda t: self._hl_land_until is not None and self._on_ground(t.scene, t.now),
        }

    def _plan(self, scene: Scene, reading: GestureReading, now: float) -> None:
        if not self._planning:
            return
        d = scene.drone
        if d is None or not is_finite(d.position, d.velocity):
            return
        chest = _pos(scene.chest)
        palm = _pos(scene.palm)
        facing_v = chest_facing(scene, self.cfg.mocap.chest_forward_axis)
        mode = ROWS[self.state].planner or Mode.STAY
        goal = None
        if mode is Mode.APPROACH:
            if chest is None or palm is None:
                mode = Mode.STAY
            elif reading.bend_anticipated:
                mode = Mode.BRAKE
        elif mode is Mode.FINAL and palm is None:
            mode = Mode.STAY
        elif mode is Mode.GOTO:
            if self._return and self._takeoff_point is not None:
                goal = np.array([*self._takeoff_point[:2], float(d.position[2])])
            else:
                mode = Mode.STAY
        chest_vel = palm_vel = None
        if mode in (Mode.APPROACH, Mode.BRAKE, Mode.FINAL):
            chest_vel = _vel(scene.chest)
            palm_vel = self._palm_v
        inp = PlanInput(
            mode, d.position, d.velocity, chest, palm, facing_v, goal,
            chest_vel=chest_vel, palm_vel=palm_vel,
        )  # fmt: skip
        self.planner.tick(inp, now)

    # --- predicates ---------------------------------------------------------------

    def _takeoff_due(self) -> float:
        """When the climb (and the on-board commander's settling) should be over."""
        return self._entered + self.cfg.flight.takeoff_duration_s + TAKEOFF_SETTLE_S

    def _settling(self, now: float) -> bool:
        """Just after takeoff (or a recovery): the hover settles before an APPROACH."""
        return self._settle_until is not None and now < self._settle_until

    def _return_over(self, now: float) -> bool:
        """`stop`'s return leg ends: at the takeoff point, or after RETURN_TIMEOUT_S."""
        p = self._drone_pos()
        tp = self._takeoff_point
        return (
            p is None
            or tp is None
            or horizontal_distance(p, tp) < RETURN_DONE_M
            or now - self._entered > RETURN_TIMEOUT_S
        )

    def _drone_pos(self) -> Vec | None:
        d = self._scene.drone if self._scene else None
        return d.position.copy() if d is not None and is_finite(d.position) else None

    def _aligned(self, scene: Scene) -> bool:
        d, palm, chest = scene.drone, scene.palm, scene.chest
        if d is None or palm is None or chest is None:
            return False
        if self.geo.domain(d.position, chest.position, palm.position) is Domain.HOLD:
            return False
        hover = self.geo.hover_point(chest.position, palm.position)
        # The smooth planner: not onto a palm moving faster than the corridor lets it follow.
        pv = self._palm_v
        fast = pv is not None and math.hypot(pv[0], pv[1]) > PALM_FAST_MPS
        if fast and isinstance(self.planner, SmoothPlanner):
            return False
        return (
            self.geo.aligned(d.position, palm.position)
            and abs(float(d.position[2]) - float(hover[2])) <= ALIGN_HEIGHT_M
        )

    def _misaligned(self, scene: Scene) -> bool:
        """Off the palm: out of the corridor, or down at palm level but not over it."""
        d, palm = scene.drone, scene.palm
        if d is None or palm is None:
            return True
        off = horizontal_distance(d.position, palm.position)
        low = float(d.position[2]) - float(palm.position[2]) <= self.cfg.planner.touchdown_height_m
        return off > self.cfg.safety.corridor_radius_m or (low and off > self._touch_xy)

    def _touchdown(self, scene: Scene) -> bool:
        """Resting on the palm: just above it, within the corridor, slow relative to it, and
        the arm not being pulled in.

        Slow relative to where the palm goes (its drift), with TOUCHDOWN_TREMOR_MPS more
        allowed against the tracker's palm velocity: that carries 0.1–0.2 m/s of tremor and
        noise, which took a drone descending at 0.13 m/s over `touchdown_speed_mps` and into
        a go-around (palm-landing, tuning seed 2009: 3.3 s). The drift lags a palm that starts
        to move by up to its window: the tracker's bound and the bend (`gesture.bending`)
        keep the motors on over a palm pulled away (stay-approach, tuning seed 2001: stopped
        as the scripted bend began, the drone slid off the palm)."""
        d, palm = scene.drone, scene.palm
        if d is None or palm is None:
            return False
        p = self.cfg.planner
        dz = float(d.position[2]) - float(palm.position[2])
        pv = self._palm_v if self._palm_v is not None else palm.velocity
        return (
            dz <= p.touchdown_height_m
            and horizontal_distance(d.position, palm.position) <= self._contact_xy
            and norm(d.velocity - pv) <= p.touchdown_speed_mps
            and norm(d.velocity - palm.velocity) <= p.touchdown_speed_mps + TOUCHDOWN_TREMOR_MPS
            and not bending(scene.hand_distance_rate)
        )

    def _airborne_confirmed(self, scene: Scene) -> bool:
        """The vehicle says it flies, and the mocap (when it sees the drone) that it climbed."""
        if not self._vehicle_flying():
            return False
        d, tp = scene.drone, self._takeoff_point
        if d is None or not d.trusted or tp is None:
            return True
        climb = self.cfg.flight.takeoff_height_m - float(tp[2])
        return float(d.position[2]) - float(tp[2]) >= TAKEOFF_CONFIRM_FRACTION * climb

    def _on_ground(self, scene: Scene, now: float) -> bool:
        """Down: the vehicle says it rests; and the mocap, when it sees the drone, that it
        is still (low near the takeoff point, or the landing time is over)."""
        assert self._hl_land_until is not None
        if not self._vehicle_down():
            return False
        d = scene.drone
        if d is None or not d.trusted:
            return True
        if d.speed > GROUND_SPEED_MPS:
            return False
        if now >= self._hl_land_until + TAKEOFF_SETTLE_S or self._takeoff_point is None:
            return True
        return float(d.position[2]) - float(self._takeoff_point[2]) <= GROUND_HEIGHT_M


def _pos(b: Any) -> Vec | None:
    return b.position if b is not None and is_finite(b.position) else None


def _vel(b: Any) -> Vec | None:
    v = b.velocity if b is not None else None
    return v if v is not None and is_finite(v) else None


def chest_facing(scene: Scene, forward_axis: tuple[float, float, float]) -> Vec | None:
    """Unit horizontal direction the user faces: the chest body's forward axis in the world."""
    c = scene.chest
    if c is None or not is_finite(c.quaternion) or norm(c.quaternion) < 1e-6:
        return None
    f = quat_rotate(quat_normalize(c.quaternion), np.asarray(forward_axis, dtype=float))
    f = horizontal(f)
    n = norm(f)
    return f / n if n > 1e-6 and math.isfinite(n) else None


def _domain_name(d: Domain | None) -> str | None:
    return d.name.lower() if d is not None else None
