"""The Station: everything between the sockets, sans-IO, in the style of aioquic's connection.

    Motive ─datagram─▶ NatNetClient ─frame─▶ Core (tracker, Pilot) ─▶ Gate ─▶ RadioProtocol ─▶ drone
    drone  ─datagram─▶ RadioProtocol (telemetry) ─────────────────────────┘

Both drivers — the daemon (real time, sockets) and lockstep (simulated
time, a seeded link model) — own one Station and do nothing but supply a
clock and transports:

* `start(now)`: begin the NatNet handshake and the timers;
* `datagram_received(source, data, now)`: a datagram from Motive or the drone;
* `next_deadline()` / `handle_deadline(now)`: the planner tick, the setpoint
  stream, the radio protocol's keep-alives and retries, the NatNet retries
  and silence watchdog — one timer, everything due by `now`;
* `command(request, now)`: an operator command (the reply is in the output);
* `shutdown(reason, now)`: SIGTERM or a failed task, the one landing path;
* `final_land(now)`: the last safe command of a forced exit.

Each returns an `Output`: the datagrams to send where (`Dest.MOCAP`: Motive's
command port, `Dest.RADIO`: the drone, with a lane saying how to queue them)
and the records of what happened, for the driver to write to the flight log.

One tick rate (`planner.dt_s`; `daemon.tick_hz` must agree), one frame
decoder, one poll rule (the protocol's `next_deadline`), one setpoint
trigger (`daemon.setpoint_trigger`: the timer, or the frame that makes one
due with the timer as fallback), one SIGTERM path, one gate in front of the
radio for every setpoint and every action.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from falconryd.config import Config
from falconryd.core import Core, CoreOutput
from falconryd.errors import BackendError, ConfigError
from falconryd.events import (
    ActionSent,
    CommandHandled,
    RadioError,
    Record,
    SetpointSample,
    ShutdownBegun,
)
from falconryd.fsm.flight import ROWS, FlightState
from falconryd.loop_watchdog import StreamMonitor, TimingFault, classify_tick
from falconryd.mocap.receiver import NatNetClient
from falconryd.radio.base import BackendRow, Lane, RadioProtocol
from falconryd.safety.gate import Gate
from falconryd.safety.monitor import Action
from falconryd.scene import MocapFrame
from falconryd.setpoint import ActionKind, RadioAction
from falconryd.ticker import Decimator, Schedule

# daemon.setpoint_trigger "frame": a frame up to this fraction of a period early makes a setpoint
# due (120 Hz mocap must not halve a 50 Hz stream); the timer sends only when nothing went out for
# FRAME_FALLBACK_PERIODS (a mocap gap).
FRAME_EARLY_FRACTION = 0.2
FRAME_FALLBACK_PERIODS = 1.5
OPERATOR_REQUESTS = ("start", "stop", "land", "estop", "reset")


class Source(enum.Enum):
    MOCAP = "mocap"  # from Motive (command or data socket)
    RADIO = "radio"  # from the drone


class Dest(enum.Enum):
    MOCAP = "mocap"  # to Motive's command port
    RADIO = "radio"  # to the drone


@dataclass(frozen=True, slots=True)
class Datagram:
    dest: Dest
    data: bytes
    lane: Lane = Lane.ORDERED


@dataclass(slots=True)
class Output:
    """What a Station call asks of its driver: datagrams to send, records to record."""

    datagrams: list[Datagram] = field(default_factory=list)
    records: list[Record] = field(default_factory=list)
    reply: dict[str, Any] | None = None  # command(): the operator's answer

    def radio(self, datagrams: list[bytes], lane: Lane) -> None:
        self.datagrams += [Datagram(Dest.RADIO, d, lane) for d in datagrams]

    def mocap(self, datagrams: list[bytes]) -> None:
        self.datagrams += [Datagram(Dest.MOCAP, d) for d in datagrams]

    def extend(self, other: Output) -> None:
        self.datagrams += other.datagrams
        self.records += other.records


def check_tick_rate(cfg: Config) -> float:
    """The one planner period: `planner.dt_s`, which `daemon.tick_hz` must agree with."""
    period = cfg.planner.dt_s
    if abs(cfg.daemon.tick_hz * period - 1.0) > 1e-6:
        raise ConfigError(
            [
                f"daemon.tick_hz {cfg.daemon.tick_hz:g} disagrees with planner.dt_s {period:g} "
                f"(the planner tick is 1/dt = {1.0 / period:g} Hz): set them together"
            ]
        )
    return period


class Station:
    """NatNet client + Core + gate + radio protocol on the caller's clock (module docstring)."""

    def __init__(self, cfg: Config, row: BackendRow, protocol: RadioProtocol | None = None) -> None:
        self.cfg = cfg
        self.row = row
        self.tick_period_s = check_tick_rate(cfg)
        self.protocol = protocol or row.protocol_class().from_settings(cfg.radio)
        self.core = Core(cfg, position_gain_per_s=self.protocol.position_gain_per_s)
        self.gate = Gate(cfg, self.core.pilot.safety)
        self.natnet = NatNetClient(cfg.mocap)
        self.setpoint_period_s = 1.0 / cfg.planner.setpoint_rate_hz
        self._frame_trigger = cfg.daemon.setpoint_trigger == "frame"
        self._frame_setpoints = Decimator(cfg.planner.setpoint_rate_hz, FRAME_EARLY_FRACTION)
        self.tick: Schedule | None = None
        self.stream: Schedule | None = None
        self._last_setpoint_s = -math.inf
        self._model_generation = -1
        self.stopping: str | None = None
        self.radio_accepted: int | None = None  # what the protocol said of the last datagram
        self._frame: MocapFrame | None = None  # the newest frame, not yet ingested
        self.setpoint_gaps = StreamMonitor(self.setpoint_period_s)  # the stream's own timing

    # ------------------------------------------------------------------ driver API

    def start(self, now: float) -> Output:
        """Begin: the NatNet handshake, the tick and the setpoint stream from `now`."""
        out = Output()
        out.mocap(self.natnet.start(now))
        self.tick = Schedule(self.tick_period_s, now)
        self.stream = Schedule(self.setpoint_period_s, now)
        return out

    def restart_mocap(self, now: float) -> Output:
        """The mocap sockets were reopened: handshake again."""
        out = Output()
        out.mocap(self.natnet.start(now))
        return out

    def datagram_received(self, source: Source, data: bytes, now: float) -> Output:
        """One datagram from Motive or from the drone."""
        out = Output()
        if source is Source.RADIO:
            self.radio_accepted = self.protocol.receive(data, now)
            return out
        replies, frame = self.natnet.receive(data, now)
        out.mocap(replies)
        if self.natnet.model_generation != self._model_generation:
            self._model_generation = self.natnet.model_generation
            self.core.set_body_names(self.natnet.body_ids)
        if frame is not None:
            # Newest frame wins: it waits for handle_deadline (due at once); a frame that
            # arrives before that supersedes it, so a slow tracker never builds a queue.
            if self._frame is not None:
                self.natnet.counters["superseded"] += 1
            self._frame = frame
        return out

    def _ingest(self, out: Output, now: float) -> None:
        frame, self._frame = self._frame, None
        if frame is None:
            return
        co = self.core.on_frame(frame)
        out.records += co.records
        if co.pose is not None:
            p, q, t = co.pose
            if co.pose_velocity is not None:
                # A late pose: both vehicles' estimators fuse it on arrival as current (CRTP
                # extpos has no time stamp; PX4 maps time_usec only once its own TIMESYNC
                # exchanges converged, which we do not answer), so it goes where the tracked
                # velocity has taken the drone since its capture, stamped now.
                p, t = p + co.pose_velocity * (now - t), now
            self._radio(out, "pose", lambda: self.protocol.pose(p, q, t, now), Lane.POSE, now)
        if self._frame_trigger and self._frame_setpoints.due(now):
            self._setpoint(out, now)

    def next_deadline(self) -> float:
        """When `handle_deadline` must next run (inf before `start`)."""
        if self.tick is None or self.stream is None:
            return math.inf
        if self._frame is not None:
            return self._frame.received_s  # a frame waits: at once
        return min(
            self.tick.deadline(),
            self.stream.deadline(),
            self.natnet.next_deadline(),
            self.protocol.next_deadline(),
        )

    def handle_deadline(self, now: float) -> Output:
        """Everything due by `now`: the newest frame, mocap timers, radio poll, the tick, then
        the setpoint."""
        out = Output()
        if self.tick is None or self.stream is None:
            return out
        self._ingest(out, now)
        if now >= self.natnet.next_deadline():
            out.mocap(self.natnet.poll(now))
        if now >= self.protocol.next_deadline():
            self._radio(out, "poll", lambda: self.protocol.poll(now), Lane.ORDERED, now)
        self._vehicle_refusals(out, now)
        tick = self.tick.due(now)
        if tick is not None:
            late = classify_tick(tick.lateness_s, self.tick_period_s)
            if late is not None:
                self._timing(late, now)
            self.core.mocap_fault = self.natnet.fault(now)  # "mocap stream corrupt", ranked
            co = self.core.on_tick(now, self.protocol.telemetry())
            self._emit(out, co, now)
        if self.stream.due(now) is not None:
            stale = now - self._last_setpoint_s >= FRAME_FALLBACK_PERIODS * self.setpoint_period_s
            if not self._frame_trigger or stale:  # frames drive the stream while they come
                self._setpoint(out, now)
        return out

    def command(self, request: str, now: float) -> Output:
        """An operator command; `reply` answers it: ok, command, state, prev (and error)."""
        out = Output()
        if request == "estop":
            # Motors off first, whatever the state machine thinks; then latch ESTOP.
            self._radio(out, "estop", lambda: self.protocol.emergency_stop(now), Lane.URGENT, now)
            rec = self.core.command("estop", now)
            out.reply = {**rec.reply(), "ok": True, "sent": bool(out.datagrams)}
        elif request == "start" and self.stopping is not None:
            rec = self._refused(request, f"the daemon is stopping ({self.stopping})", now)
        elif request in OPERATOR_REQUESTS:
            rec = self.core.command(request, now)
        else:
            rec = self._refused(request, f"unknown command {request!r}", now)
        out.records.append(rec)
        out.records += self.core.drain()
        if out.reply is None:
            out.reply = rec.reply()
        return out

    def set_user(
        self, now: float, arm_length_m: float | None = None, height_m: float | None = None
    ) -> Output:
        """`falconryd user set` (idle only); `reply` is {"ok", "user"} or {"ok": False, "error"}."""
        out = Output()
        rec = self.core.set_user(now, arm_length_m, height_m)
        if isinstance(rec, str):
            out.reply = {"ok": False, "error": rec}
            return out
        self.cfg = self.core.cfg
        self.gate.monitor = self.core.pilot.safety  # the new Pilot's monitor filters now
        out.records.append(rec)
        out.reply = {"ok": True, "user": rec.user}
        return out

    def timing_fault(self, fault: TimingFault, now: float) -> Output:
        """The driver saw its own timing fail (an event-loop stall): a fault for the monitor."""
        out = Output()
        self._timing(fault, now)
        out.records += self.core.drain()
        return out

    def shutdown(self, reason: str, now: float) -> Output:
        """SIGTERM or a failed task: land if anything flies (disarm on the palm), then rest."""
        out = Output(records=[ShutdownBegun(now, reason)])
        if self.stopping is None:
            self.stopping = reason
        rec, co = self.core.shutdown(now)
        if rec is not None:
            out.records.append(rec)
        self._emit(out, co, now)
        return out

    def final_land(self, now: float) -> Output:
        """A forced exit: one on-board land in place if anything may still fly."""
        out = Output()
        if self.flying:
            land = RadioAction(
                ActionKind.LAND,
                height_m=self.cfg.safety.fence.min_m[2],
                duration_s=self.cfg.flight.landing_duration_s,
            )
            self._action(out, land, now)
        return out

    # ------------------------------------------------------------------ views

    @property
    def state(self) -> FlightState:
        return self.core.pilot.state

    @property
    def flying(self) -> bool:
        return ROWS[self.state].airborne

    @property
    def mocap_ready(self) -> bool:
        return self.natnet.streaming

    def status(self, now: float) -> dict[str, Any]:
        st = self.core.status(now)
        st["mocap"] = self.natnet.stats(now)
        st["gate"] = {
            "actions": self.gate.actions_seen,
            "actions_changed": self.gate.actions_changed,
        }
        return st

    # ------------------------------------------------------------------ the pipe

    def _emit(self, out: Output, co: CoreOutput, now: float) -> None:
        out.records += co.records
        for a in co.actions:
            self._action(out, a, now)

    def _action(self, out: Output, action: RadioAction, now: float) -> None:
        a, notes = self.gate.action(action, now)
        out.records += notes
        lane = Lane.URGENT if a.kind is ActionKind.EMERGENCY_STOP else Lane.ACTION
        if self._radio(out, a.kind.value, lambda: self.protocol.action(a, now), lane, now):
            out.records.append(ActionSent(now, a))
            if a.kind is not ActionKind.EMERGENCY_STOP and not self.protocol.telemetry().connected:
                # Sent into a dead link: no success to wait for. The Pilot decides (LAND again).
                self.core.action_failed(a, "the link to the drone is down", now)
        else:
            self.core.action_failed(a, "the radio protocol refused it", now)

    def _vehicle_refusals(self, out: Output, now: float) -> None:
        """What the vehicle refused or never acknowledged (the protocol's records): each is
        recorded; one that carried a flight action is that action's failure, for the Pilot."""
        for refusal in self.protocol.take_refusals():
            out.records.append(refusal)
            if refusal.action is not None:
                self.core.action_failed(RadioAction(refusal.action), refusal.reason, now)

    def _timing(self, fault: TimingFault, now: float) -> None:
        self.core.timing_fault(fault.kind, fault.action, fault.reason, fault.value, now)

    def _setpoint(self, out: Output, now: float) -> None:
        self._last_setpoint_s = now
        co = self.core.setpoint(now)
        out.records += co.records
        sp = self.gate.setpoint(co.setpoint, self.core.scene(now), now)
        out.records += self.core.drain()  # the gate's interventions
        if sp is None:
            self.setpoint_gaps.reset()  # the on-board commander flies: no stream to judge
            return
        gap = self.setpoint_gaps.sent(now)
        if gap is not None and self.flying:
            self._timing(TimingFault("setpoint_gap", Action.BRAKE,
                                     f"no setpoint for {gap * 1000:.0f} ms (stream below its rate)",
                                     gap), now)  # fmt: skip
        encode = lambda: self.protocol.setpoint(sp, now)  # noqa: E731
        if self._radio(out, "setpoint", encode, Lane.SETPOINT, now):
            out.records.append(SetpointSample(now, sp))

    def _radio(
        self, out: Output, what: str, encode: Callable[[], list[bytes]], lane: Lane, now: float
    ) -> bool:
        """Encode through the protocol; a refusal is recorded and nothing is sent."""
        try:
            datagrams = encode()
        except BackendError as exc:
            out.records.append(RadioError(now, what, str(exc)))
            return False
        out.radio(datagrams, lane)
        return True

    def _refused(self, request: str, why: str, now: float) -> CommandHandled:
        st = self.state.value
        return CommandHandled(now, request, False, st, st, f"refusing {request!r}: {why}")
