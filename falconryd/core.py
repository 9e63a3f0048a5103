"""The sans-IO glue between the tracker and the Pilot: values and `now` in, outputs out.

    frame    ─▶ Core.on_frame(frame)          ─▶ Tracker.ingest ─▶ drone pose to forward
    10 Hz    ─▶ Core.on_tick(now, telemetry)  ─▶ Pilot.tick     ─▶ RadioActions
    setpoint ─▶ Core.setpoint(now)            ─▶ Pilot.setpoint ─▶ Setpoint | None (before the gate)
    operator ─▶ Core.command(name, now)       ─▶ Pilot.command  ─▶ a CommandHandled record
    user set ─▶ Core.set_user(now, arm, h)    ─▶ a new Pilot    ─▶ a UserChanged record (idle only)

Every call returns a `CoreOutput` (actions, setpoint, pose, records). Nothing
here touches a socket, a clock or the flight log: the Station gates the
commands and the drivers record the records.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from falconryd.config import Config
from falconryd.errors import ConfigError
from falconryd.events import (
    CommandHandled,
    FlightEvent,
    FrameSample,
    Record,
    ReferenceSample,
    SafetyIntervention,
    SceneSample,
    StateChanged,
    TelemetrySample,
    UserChanged,
)
from falconryd.fsm.flight import ROWS, FlightError, FlightState
from falconryd.fsm.refusal import operator_refusal
from falconryd.geometry import Quat, Vec
from falconryd.loop_watchdog import FAULT_HOLD_S
from falconryd.mocap.tracker import Tracker
from falconryd.pilot import Pilot
from falconryd.safety.estimate_check import EstimateCheck
from falconryd.safety.monitor import Action, Fault
from falconryd.safety.pose_gate import GateLimits, PoseGate
from falconryd.scene import MocapFrame, Scene, finite_or_none
from falconryd.setpoint import RadioAction, Setpoint, Telemetry
from falconryd.ticker import Decimator
from falconryd.user import user_config, user_status

log = logging.getLogger("falconryd.core")

ROLES = ("drone", "palm", "chest")
SCENE_LOG_RATE_HZ = 250.0  # metrics want ≥ 100 Hz: every frame of a 120 Hz stream
RECENT_EVENTS = 20
# A drone pose older than this when read is late: the vehicle, which fuses it on arrival,
# gets it moved on by the tracked velocity × its age (the Station). Below it (the link's
# jitter) it goes as it is: a few millimetres at the drone's speed.
LATE_POSE_S = 0.02
# ... and only along an unbroken track: the drone's previous pose at most this long before (s).
LATE_POSE_HOLE_S = 0.05
# The mocap stream late as a whole for this long (s): no longer a pause to hover through, LAND.
LATE_STREAM_LAND_S = 3.0

Pose = tuple[Vec, Quat, float]  # position, quaternion, capture time


@dataclass(slots=True)
class CoreOutput:
    """What one Core call decided: actions and a setpoint (both before the gate), the drone
    pose to forward, and the records of what happened."""

    actions: list[RadioAction] = field(default_factory=list)
    setpoint: Setpoint | None = None
    pose: Pose | None = None
    pose_velocity: Vec | None = None  # the tracked drone's velocity, for a late pose
    records: list[Record] = field(default_factory=list)


def _finite(*vectors: Any) -> bool:
    """geometry.is_finite for flat vectors, without numpy's per-call overhead (mocap rate)."""
    return all(all(map(math.isfinite, v)) for v in vectors)


def resolve_body(ref: int | str, names: Mapping[str, int]) -> int | None:
    """A config body reference (NatNet id, digit string or name) → id, if known."""
    if isinstance(ref, int):
        return ref
    if ref.strip().lstrip("-").isdigit():
        return int(ref)
    return names.get(ref)


class Core:
    """Tracker + Pilot on one clock (the caller's `now`)."""

    def __init__(self, cfg: Config, *, position_gain_per_s: float | None = None) -> None:
        self.cfg = cfg
        self.tracker = Tracker(cfg.mocap, cfg.tracker)
        self._position_gain_per_s = position_gain_per_s
        self.pilot = Pilot(cfg, position_gain_per_s=position_gain_per_s)
        self._scene_log = Decimator(SCENE_LOG_RATE_HZ)
        self.role_ids: dict[str, int] = {}
        self.unresolved: list[str] = []
        self.telemetry: Telemetry | None = None
        self.recent_events: deque[FlightEvent] = deque(maxlen=RECENT_EVENTS)
        self.counters = dict.fromkeys(
            (
                "frames",
                "poses",
                "poses_refused",
                "poses_late_held",
                "ticks",
                "setpoints",
                "commands",
            ),
            0,
        )
        # Every drone pose passes the gate before the tracker and the drone's estimator.
        self.pose_gate = PoseGate(GateLimits.from_config(cfg))
        self.estimate_check = EstimateCheck()  # and the vehicle's estimate must agree, in flight
        self.mocap_fault: str | None = None  # the stream's own fault (receiver), set per tick
        self.timing: dict[str, float] = {}  # the daemon's own timing faults: counts, worst
        self._names_by_id: dict[int, str] = {}
        self._last_tick_s: float | None = None
        self.user_height_m: float | None = None
        self.user_source = "config"
        self.set_body_names({})

    # ------------------------------------------------------------------ bodies

    def set_body_names(self, names: Mapping[str, int]) -> None:
        """Resolve the configured bodies against the server's name → id table (MODELDEF)."""
        refs = self.cfg.mocap.bodies
        ids: dict[str, int] = {}
        missing = []
        for role in ROLES:
            ref = getattr(refs, role)
            body_id = resolve_body(ref, names)
            if body_id is None:
                missing.append(f"{role}={ref!r}")
            else:
                ids[role] = body_id
        if missing and names:
            log.warning(
                "mocap: rigid bodies %s not in Motive's model (has %s)",
                ", ".join(missing),
                ", ".join(f"{n}={i}" for n, i in sorted(names.items())) or "none",
            )
        self.unresolved = missing
        self.set_body_ids(ids)

    def set_body_ids(self, roles: Mapping[str, int]) -> None:
        """Which NatNet id plays each role, e.g. {"drone": 1, "palm": 2, "chest": 3}."""
        self.role_ids = dict(roles)
        self._names_by_id = {i: r for r, i in roles.items()}
        self.tracker.set_body_ids(roles)

    # ------------------------------------------------------------------ inputs

    def on_frame(self, frame: MocapFrame) -> CoreOutput:
        """Ingest one mocap frame; the drone pose to forward (the protocol decimates it)."""
        self.counters["frames"] += 1
        t = frame.received_s
        drone_id = self.role_ids.get("drone")
        sample = frame.body(drone_id) if drone_id is not None else None
        refused = False
        age = frame.age_s  # Motive's latency + the wait beyond the link's: old when read
        hole = t - self.pose_gate.last_accepted_s  # since the drone's previous pose
        if sample is not None and sample.tracking_valid:
            verdict = self.pose_gate.check(sample.position, t=t, latency_s=age)
            refused = not verdict.accepted
        # A refused pose reaches neither the tracker nor the drone: it ages as in a dropout.
        self.tracker.ingest(frame, skip=drone_id if refused else None)
        out = CoreOutput(records=[FrameSample(t, frame, self._names_by_id)])
        if self._scene_log.due(t):
            out.records.append(SceneSample(t, self.tracker.scene(t)))
        if sample is None or not sample.tracking_valid:
            return out  # never forward a lost body: the firmware has no ext-pose timeout
        if refused:
            self.counters["poses_refused"] += 1
            return out  # never forward an implausible one either
        if not _finite(sample.position, sample.quaternion):
            return out
        # Its capture time, not the time it was read: a late pose is forwarded as what it is.
        if age > LATE_POSE_S:
            drone = self.tracker.scene(t).drone
            if (
                hole > LATE_POSE_HOLE_S
                or drone is None
                or not drone.trusted
                or not _finite(drone.velocity)
            ):
                # No unbroken track to move it on by (a stray pose after a hole): fused as
                # current it would kick the on-board velocity by its error × the gain.
                self.counters["poses_late_held"] += 1
                return out
            out.pose_velocity = drone.velocity
        self.counters["poses"] += 1
        out.pose = (sample.position, sample.quaternion, t - age)
        return out

    def _mocap_faults(self, now: float) -> tuple[Fault, ...]:
        """The mocap path's own faults, ranked by the monitor like a dropout (BRAKE, then LAND
        once the refused drone pose is old enough); a sustained disagreement with the
        vehicle's own estimate lands in place at once."""
        faults = []
        drone = self.tracker.scene(now).drone
        disagree = self.estimate_check.update(drone, self.telemetry, now, self.flying)
        if disagree is not None:
            faults.append(
                Fault("estimate_disagrees", Action.LAND, disagree, self.estimate_check.error_m)
            )
        gate = self.pose_gate.fault
        if gate is not None:
            faults.append(Fault("mocap_implausible", Action.BRAKE, gate, None))
        late = self.pose_gate.late_fault(now)
        if late is not None:
            # Brake and hover while it may pass; a stream that stays late lands in place.
            long = (self.pose_gate.late_for(now) or 0.0) >= LATE_STREAM_LAND_S
            faults.append(Fault("mocap_late", Action.LAND if long else Action.BRAKE, late, None))
        if self.mocap_fault is not None:
            faults.append(Fault("mocap_corrupt", Action.BRAKE, self.mocap_fault, None))
        return tuple(faults)

    def scene(self, now: float) -> Scene:
        return self.tracker.scene(now)

    def on_tick(self, now: float, telemetry: Telemetry | None) -> CoreOutput:
        """The 10 Hz tick: the Pilot's actions to perform now (before the gate)."""
        self.counters["ticks"] += 1
        self.telemetry = telemetry
        self._last_tick_s = now
        self.tracker.airborne = self.flying
        self.pilot.safety.mocap_faults = self._mocap_faults(now)
        out = CoreOutput(actions=self.pilot.tick(self.tracker.scene(now), telemetry, now))
        out.records += self._drain()
        if telemetry is not None:
            out.records.append(TelemetrySample(now, telemetry))
        return out

    def setpoint(self, now: float) -> CoreOutput:
        """The plan's setpoint now, before the gate (None: the on-board commander flies, or on
        the ground)."""
        out = CoreOutput(setpoint=self.pilot.setpoint(self.tracker.scene(now), now))
        if out.setpoint is not None:
            self.counters["setpoints"] += 1
        ref = self.pilot.reference()
        if ref is not None:
            out.records.append(ReferenceSample(now, ref, self.cfg.planner.kind))
        return out

    def drain(self) -> list[Record]:
        """Events raised outside a Core call (the gate's interventions, via the monitor)."""
        return list(self._drain())

    def command(self, name: str, now: float) -> CommandHandled:
        """An operator command, never raising: the record says whether it was refused."""
        self.counters["commands"] += 1
        prev = self.pilot.state.value
        try:
            self.pilot.command(name, now)
        except FlightError as exc:
            # the operator's words, not internal events
            rec = CommandHandled(now, name, False, prev, prev, operator_refusal(name, exc.state))
        else:
            rec = CommandHandled(now, name, True, self.pilot.state.value, prev)
        self.recent_events.append(rec)
        return rec

    def set_user(
        self, now: float, arm_length_m: float | None = None, height_m: float | None = None
    ) -> UserChanged | str:
        """A new user's arm length (r_p) and height (altitude band), without a restart: the
        UserChanged record, or the one-line reason it was refused.

        Only while idle (on the ground, disarmed): the geometry of a flight in progress never
        changes under it. The caller re-points anything holding the old Pilot's monitor.
        """
        if self.pilot.state is not FlightState.IDLE:
            return (
                f"refusing 'user set' in state {self.pilot.state.value}: "
                "only while idle (landed and disarmed)"
            )
        try:
            cfg = user_config(self.cfg, arm_length_m, height_m)
        except ConfigError as exc:  # one line for the control socket's reply
            return "user set: " + "; ".join(exc.problems)
        self.cfg = cfg
        # idle either way: nothing of a flight is lost
        self.pilot = Pilot(cfg, position_gain_per_s=self._position_gain_per_s)
        if height_m is not None:
            self.user_height_m = float(height_m)
        self.user_source = "user set"
        rec = UserChanged(now, user_status(cfg, self.user_height_m, self.user_source))
        self.recent_events.append(rec)
        log.info("user: arm %.3f m, height %s", cfg.user.arm_length_m, self.user_height_m)
        return rec

    def timing_fault(
        self, kind: str, action: Action, reason: str, value: float, now: float
    ) -> None:
        """The daemon's own timing went wrong (a stall, a late tick, a thin setpoint stream):
        a fault in the monitor's ranked table for `FAULT_HOLD_S`, counted and logged."""
        self.timing[kind] = self.timing.get(kind, 0) + 1
        key = f"{kind}_max_s"
        self.timing[key] = round(max(float(self.timing.get(key, 0.0)), value), 4)
        # The monitor records it as an intervention (flight log, with the next tick's records).
        self.pilot.safety.report(Fault(kind, action, reason, value), now, FAULT_HOLD_S)
        level = logging.WARNING if self.flying else logging.INFO
        log.log(level, "timing: %s (%s)", reason, action.name.lower() if self.flying else "idle")

    def action_failed(self, action: RadioAction, error: str, now: float) -> None:
        """A radio action the vehicle refused or never confirmed: a fault for the Pilot."""
        log.error("radio: %s failed: %s", action.kind.value, error)
        self.pilot.action_failed(action, error, now)

    def shutdown(self, now: float) -> tuple[CommandHandled | None, CoreOutput]:
        """SIGTERM: land if anything flies (or disarm on the palm), by the state's row; the
        command it fired and the tick run at once so the landing actions go out now."""
        event = ROWS[self.pilot.state].on_shutdown
        if event is None:
            return None, CoreOutput()
        rec = self.command(event.value, now)
        if not rec.ok:
            log.warning("shutdown: %s", rec.error)
            return rec, CoreOutput()
        return rec, self.on_tick(now, self.telemetry)

    # ------------------------------------------------------------------ outputs

    @property
    def flying(self) -> bool:
        return ROWS[self.pilot.state].airborne

    def status(self, now: float) -> dict[str, Any]:
        """JSON-able status: flight, gesture, distances, link, mocap bodies, faults."""
        scene = self.tracker.scene(now)
        pilot = self.pilot.status()
        tel = self.telemetry
        link_timeout = self.cfg.radio.link_timeout_s
        link: dict[str, Any] = {"connected": False, "healthy": False}
        if tel is not None:
            age = tel.age(now)
            link = {
                "connected": tel.connected,
                "healthy": bool(tel.connected and age <= link_timeout),
                "age_s": finite_or_none(round(age, 4)),
                "quality": tel.link_quality,
                "rtt_s": finite_or_none(tel.rtt_s),
                "battery_v": tel.battery_v,
                "vehicle": tel.state,
                "last_error": tel.last_error,
                "counters": dict(tel.counters),
            }
        bodies = {}
        tstats = self.tracker.stats(now)
        for role in ROLES:
            b = getattr(scene, role)
            st = tstats.get(role, {})
            bodies[role] = {
                "id": self.role_ids.get(role),
                "ref": getattr(self.cfg.mocap.bodies, role),
                "rate_hz": st.get("rate_hz"),
                "age_s": None if b is None else round(b.age_s, 4),
                "trusted": bool(b is not None and b.trusted),
                "position": None if b is None else [round(float(x), 4) for x in b.position],
            }
        return {
            **pilot,
            "user": user_status(self.cfg, self.user_height_m, self.user_source),
            "distances": {
                "d_hand_m": finite_or_none(scene.hand_distance),
                "r_drone_chest_m": finite_or_none(scene.drone_chest_distance),
                "drone_palm_m": finite_or_none(scene.drone_palm_distance),
            },
            "link": link,
            "bodies": bodies,
            "unresolved_bodies": list(self.unresolved),
            "counters": dict(self.counters),
            "pose_gate": self.pose_gate.stats(),
            "mocap_fault": self.mocap_fault,
            "timing": dict(self.timing),
            "recent_events": [e.as_dict() for e in list(self.recent_events)[-5:]],
        }

    # ------------------------------------------------------------------ events

    def _drain(self) -> list[FlightEvent]:
        out = self.pilot.drain_events()
        # A fault's state change names the fault (kind and reason): "failsafe (fault)" alone
        # leaves whoever reads the journal guessing which of a dozen faults it was.
        faults = {
            e.t: e
            for e in out
            if isinstance(e, SafetyIntervention) and e.intervention == self.pilot.last_fault
        }
        for ev in out:
            self.recent_events.append(ev)
            if not isinstance(ev, StateChanged):
                continue
            why = faults.get(ev.t) if ev.event in ("fault", "estop") else None
            if why is None:
                log.info("flight: %s → %s (%s)", ev.prev, ev.state, ev.event)
            else:
                log.warning(
                    "flight: %s → %s (%s: %s — %s)",
                    ev.prev,
                    ev.state,
                    ev.event,
                    why.intervention,
                    why.reason,
                )
        return out
