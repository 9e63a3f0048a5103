"""The sans-IO glue between mocap, the Pilot and the radio: what the daemon and the lockstep
simulation both drive.

    frame ─▶ Core.on_frame ─▶ Tracker.ingest           ─▶ drone pose to forward (decimated)
    10 Hz ─▶ Core.on_tick(now, telemetry) ─▶ Pilot.tick ─▶ RadioActions
    50 Hz ─▶ Core.setpoint(now)           ─▶ Pilot.setpoint ─▶ Setpoint | None
    operator ─▶ Core.command(name, now)   ─▶ Pilot.command  ─▶ reply dict (never raises)

Nothing here touches a socket or a clock: every call takes `now`. When a
recorder is given, the Core writes the flight-log channels of interfaces.md.
A failing recorder (disk full) is logged once and dropped; it never stops a flight.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Mapping
from typing import Any, Protocol

from falconryd.config import Config
from falconryd.flightlog.messages import (
    mocap_msgs,
    reference_msg,
    scene_msg,
    setpoint_msg,
    telemetry_msg,
)
from falconryd.fsm.flight import OPERATOR_COMMANDS, FlightError, FlightState, refusal
from falconryd.geometry import Quat, Vec
from falconryd.loop_watchdog import FAULT_HOLD_S
from falconryd.mocap.tracker import Tracker
from falconryd.pilot import Pilot
from falconryd.radio.base import Telemetry
from falconryd.safety.monitor import Action, Fault
from falconryd.scene import MocapFrame, Scene, finite_or_none
from falconryd.setpoint import RadioAction, Setpoint

log = logging.getLogger("falconryd.core")

ROLES = ("drone", "palm", "chest")
# Decimation tolerance: a frame up to this fraction of a period early still counts as due,
# so mocap at exactly the forwarding rate is not halved by arrival jitter.
EARLY_FRACTION = 0.2
SCENE_LOG_RATE_HZ = 250.0  # metrics want ≥ 100 Hz: every frame of a 120 Hz stream
RECENT_EVENTS = 20
# States in which nothing is flying and `shutdown` has nothing to land.
_AT_REST = (FlightState.IDLE, FlightState.ESTOP, FlightState.LANDING, FlightState.HALTED)


class _Writer(Protocol):
    def write(self, channel: str, t: float, msg: Mapping[str, Any]) -> None: ...


class _Decimator:
    """Lets through at most one event per period, newest wins (no queue)."""

    def __init__(self, rate_hz: float) -> None:
        self.period = 1.0 / rate_hz
        self.next_s = -math.inf

    def due(self, t: float) -> bool:
        if t < self.next_s:
            return False
        # Follow a grid (at most one per period on average), never closer than
        # (1 - EARLY_FRACTION) periods, and build no credit after a gap.
        self.next_s = max(self.next_s + self.period, t + (1.0 - EARLY_FRACTION) * self.period)
        return True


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
    """Tracker + Pilot on one clock (the caller's `now`), with flight-log recording."""

    def __init__(
        self,
        cfg: Config,
        recorder: _Writer | None = None,
        *,
        pose_rate_hz: float | None = None,
    ) -> None:
        self.cfg = cfg
        self.recorder = recorder
        self.tracker = Tracker(cfg.mocap, cfg.tracker)
        self.pilot = Pilot(cfg)
        self._pose = _Decimator(pose_rate_hz or cfg.radio.pose_rate_hz)
        self._scene_log = _Decimator(SCENE_LOG_RATE_HZ)
        self.role_ids: dict[str, int] = {}
        self.unresolved: list[str] = []
        self.telemetry: Telemetry | None = None
        self.recent_events: deque[dict[str, Any]] = deque(maxlen=RECENT_EVENTS)
        self.counters = dict.fromkeys(("frames", "poses", "ticks", "setpoints", "commands"), 0)
        self.timing: dict[str, float] = {}  # the daemon's own timing faults: counts, worst
        self._names_by_id: dict[int, str] = {}
        self._last_tick_s: float | None = None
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

    def on_frame(self, frame: MocapFrame) -> tuple[Vec, Quat, float] | None:
        """Ingest one mocap frame; the drone pose to forward now (decimated), or None."""
        self.counters["frames"] += 1
        self.tracker.ingest(frame)
        t = frame.received_s
        if self.recorder is not None:
            for msg in mocap_msgs(frame, self._names_by_id):
                self._record("/mocap/bodies", t, msg)
            if self._scene_log.due(t):
                self._record("/scene", t, scene_msg(self.tracker.scene(t)))
        drone_id = self.role_ids.get("drone")
        sample = frame.body(drone_id) if drone_id is not None else None
        if sample is None or not sample.tracking_valid:
            return None  # never forward a lost body: the firmware has no ext-pose timeout
        if not _finite(sample.position, sample.quaternion) or not self._pose.due(t):
            return None
        self.counters["poses"] += 1
        return sample.position, sample.quaternion, t

    def scene(self, now: float) -> Scene:
        return self.tracker.scene(now)

    def on_tick(self, now: float, telemetry: Telemetry | None) -> list[RadioAction]:
        """The 10 Hz tick: the Pilot's actions to perform now."""
        self.counters["ticks"] += 1
        self.telemetry = telemetry
        self._last_tick_s = now
        actions = self.pilot.tick(self.tracker.scene(now), telemetry, now)
        self._drain(now)
        if self.recorder is not None:
            if telemetry is not None:
                self._record("/radio/telemetry", now, telemetry_msg(telemetry))
            for a in actions:
                self._record("/events", now, {"kind": "action", "action": a.kind.value})
        return actions

    def setpoint(self, now: float) -> Setpoint | None:
        """The setpoint to stream now (None: the on-board commander flies, or on the ground)."""
        sp = self.pilot.setpoint(self.tracker.scene(now), now)
        if sp is not None:
            self.counters["setpoints"] += 1
        if self.recorder is not None:
            ref = reference_msg(self.pilot.reference(), self.cfg.planner.kind)
            if ref is not None:
                self._record("/planner/reference", now, ref)
            if sp is not None:
                self._record("/setpoint", now, setpoint_msg(sp))
        return sp

    def command(self, name: str, now: float) -> dict[str, Any]:
        """An operator command; {"ok", "command", "state", "prev"} and "error" when refused."""
        self.counters["commands"] += 1
        prev = self.pilot.state.value
        try:
            self.pilot.command(name, now)
        except FlightError as exc:
            # The operator reads this: their words, not the table's event names.
            why = refusal(name, self.pilot.state) if name in OPERATOR_COMMANDS else str(exc)
            reply = {"ok": False, "command": name, "state": prev, "prev": prev, "error": why}
        else:
            reply = {"ok": True, "command": name, "state": self.pilot.state.value, "prev": prev}
        self._drain(now)
        self._record("/events", now, {"kind": "command", **reply})
        return reply

    def timing_fault(
        self, kind: str, action: Action, reason: str, value: float, now: float
    ) -> None:
        """The daemon's own timing went wrong (a stall, a late tick, a thin setpoint stream):
        a fault in the monitor's ranked table for `FAULT_HOLD_S`, counted and logged."""
        self.timing[kind] = self.timing.get(kind, 0) + 1
        key = f"{kind}_max_s"
        self.timing[key] = round(max(float(self.timing.get(key, 0.0)), value), 4)
        self.pilot.safety.report(Fault(kind, action, reason, value), now, FAULT_HOLD_S)
        ev = {"t": now, "kind": "timing", "fault": kind, "reason": reason,
              "value": round(value, 4), "action": action.name.lower()}  # fmt: skip
        self.recent_events.append(ev)
        self._record("/events", now, ev)
        level = logging.WARNING if self.flying else logging.INFO
        log.log(level, "timing: %s (%s)", reason, action.name.lower() if self.flying else "idle")

    def action_failed(self, action: RadioAction, error: str, now: float) -> None:
        """A radio action the vehicle refused or never confirmed: a fault for the Pilot."""
        self.pilot.action_failed(action, error, now)
        self._drain(now)

    def shutdown(self, now: float) -> list[RadioAction]:
        """SIGTERM: land if anything flies (or disarm on the palm); the actions to send now."""
        if self.pilot.state in _AT_REST:
            return []
        reply = self.command("land", now)
        if not reply["ok"]:
            log.warning("shutdown: %s", reply["error"])
            return []
        # Run a tick now so the landing actions go out at once, not at the next tick.
        return self.on_tick(now, self.telemetry)

    # ------------------------------------------------------------------ outputs

    @property
    def flying(self) -> bool:
        return self.pilot.state not in (
            FlightState.IDLE,
            FlightState.ESTOP,
            FlightState.HALTED,
            FlightState.LANDED_ON_PALM,
        )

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
            "distances": {
                "d_hand_m": finite_or_none(scene.hand_distance),
                "r_drone_chest_m": finite_or_none(scene.drone_chest_distance),
                "drone_palm_m": finite_or_none(scene.drone_palm_distance),
            },
            "link": link,
            "bodies": bodies,
            "unresolved_bodies": list(self.unresolved),
            "counters": dict(self.counters),
            "timing": dict(self.timing),
            "recent_events": list(self.recent_events)[-5:],
        }

    # ------------------------------------------------------------------ recording

    def _drain(self, now: float) -> None:
        for ev in self.pilot.drain_events():
            self.recent_events.append(ev)
            if self.recorder is None:
                continue
            t = float(ev.get("t", now))
            kind = ev.get("kind")
            if kind == "state":
                self._record(
                    "/flight/state",
                    t,
                    {"state": ev["state"], "prev": ev.get("prev"), "event": ev.get("event")},
                )
                log.info("flight: %s → %s (%s)", ev.get("prev"), ev["state"], ev.get("event"))
            elif kind == "gesture":
                msg = {k: ev.get(k) for k in ("gesture", "d", "d_rate", "reason")}
                self._record("/gesture", t, msg)
            elif kind == "safety":
                msg = {
                    "kind": ev.get("intervention"),
                    "reason": ev.get("reason"),
                    "value": ev.get("value"),
                }
                self._record("/safety/intervention", t, msg)
            self._record("/events", t, ev)

    def _record(self, channel: str, t: float, msg: Mapping[str, Any]) -> None:
        if self.recorder is None:
            return
        try:
            self.recorder.write(channel, max(0.0, t), msg)
        except Exception:
            log.exception("flight log: writing %s failed; recording stops, flight goes on", channel)
            self.recorder = None
