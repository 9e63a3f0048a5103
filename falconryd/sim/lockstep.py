"""Lockstep: the daemon's Station and the simulated world in one process, on simulated time.

The object the real daemon drives — `station.Station`: NatNet client, tracker,
gesture, flight state machine, planner, safety monitor and gate, the backend's
sans-IO radio protocol — is driven here by a discrete-event clock instead of
sockets and the wall clock. This driver only supplies that clock and the
transports (a seeded link model); bytes pass through every codec:

    World ─samples─▶ MotiveServer ─NatNet bytes─▶ link ─▶ Station ─radio bytes─▶ link ─▶ vehicle
    vehicle ─telemetry bytes─▶ link ─▶ Station;  Station ─NatNet requests─▶ link ─▶ MotiveServer

Link faults of the scenario (loss, duplication, latency, silence) are
applied by the seeded link model; the run is deterministic for a seed.

`log_detail="battery"` (the batteries: `falconryd battery`, `falconryd compare`)
writes the flight log the metrics and the verdict read, lighter: `/mocap/bodies`
(55 % of the messages, read by no metric) at `BATTERY_MOCAP_LOG_HZ` and none of
the derived Foxglove channels. Every other channel is the full log's, so the
metrics are the same (`tests/test_lockstep_identical.py`). `falconryd sim` keeps
the full log. `log_detail="memory"` (`falconryd battery`, whose flights' files nobody
keeps): the battery log's messages kept in memory for the metrics, no file written.
"""

from __future__ import annotations

import heapq
import itertools
import math
import random
import time
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from falconryd.config import Config, replace
from falconryd.events import FlightEvent, FrameSample
from falconryd.flightlog.foxglove import FoxgloveTap
from falconryd.flightlog.messages import run_msg
from falconryd.flightlog.metrics import compute_metrics
from falconryd.flightlog.recorder import MemoryRecorder, Recorder
from falconryd.flightlog.records import RecordWriter
from falconryd.fsm.flight import GROUND_STATES, FlightState
from falconryd.radio.base import BACKENDS_BY_NAME, BackendName
from falconryd.sim import verdict
from falconryd.sim.crtp_vehicle import CrtpVehicle
from falconryd.sim.mavlink_vehicle import MavlinkVehicle
from falconryd.sim.motive import MotiveServer, MotiveSettings
from falconryd.sim.scenarios import Scenario, load_scenario
from falconryd.sim.verdict import Observed, Observer, WorldEnd
from falconryd.sim.world import BODY_IDS, BODY_NAMES, World
from falconryd.station import Datagram, Dest, Lane, Output, Source, Station
from falconryd.ticker import Decimator

MOTIVE_ADDR = ("127.0.0.1", 1510)
CLIENT_ADDR = ("127.0.0.1", 50000)
TRUTH_RATE_HZ = 100.0
VEHICLE_POLL_HZ = 100.0
SETTLE_AFTER_LANDING_S = 2.0  # keep simulating this long after a touchdown, then stop
BATTERY_MOCAP_LOG_HZ = 10.0  # log_detail="battery": raw mocap bodies logged at this rate
LogDetail = Literal["full", "battery", "memory"]
Progress = Callable[[float, dict[str, Any]], None]
FLIGHT_EVENTS = typing.get_args(FlightEvent)
# A test's radio fault: the uplink datagram, its deliveries as the link model made them
# [(time, bytes)] and now → the deliveries to make instead (reordering, replay, ...).
RadioFault = Callable[[Datagram, list[tuple[float, bytes]], float], list[tuple[float, bytes]]]


@dataclass
class LockstepResult:
    """What one lockstep run produced."""

    scenario: str
    seed: int
    planner: str
    backend: str
    metrics: dict[str, Any]
    final_state: str
    sim_time_s: float
    log_path: Path | None
    events: list[dict[str, Any]] = field(default_factory=list)
    sigterm_s: float | None = None
    checks: dict[str, bool] = field(default_factory=dict)
    observed: Observed = field(default_factory=lambda: Observed())

    @property
    def passed(self) -> bool:
        """True when every expectation of the scenario held."""
        return all(self.checks.values())


class _Link:
    """One direction of a lossy, delaying link, seeded: bytes in, (delivery time, bytes) out.

    The radio keeps the order it was given (the Crazyradio sends one acknowledged packet at
    a time, MAVLink one stream): its jitter delays a datagram, never lets it overtake the
    one before. Reordered, the setpoint streamed just before a LAND would arrive after it,
    and the firmware obeys the newest streamed setpoint: it drops the on-board land (the
    stream then stops and its watchdog locks the drone in the air). The mocap link is UDP.
    """

    def __init__(self, world: World, name: str, rng: random.Random):
        self.world = world
        self.name = name
        self.rng = rng
        self.dropped = 0
        # Without faults the link's figures are the scenario's constants: the world's queries
        # (which scan the fault list) answer the same, and the RNG draws are the same.
        sc = world.scenario
        self._steady = not sc.faults
        radio = name == "radio"
        link = sc.radio if radio else sc.mocap
        self._loss = sc.radio.loss_rate if radio else 0.0
        self._dup = sc.radio.duplicate_rate if radio else 0.0
        self._latency, self._jitter = link.latency_s, link.jitter_s
        self._in_order = radio
        self._last_t = -math.inf  # delivery time of the last datagram (in order: none before it)

    def carry(self, data: bytes, now: float) -> list[tuple[float, bytes]]:
        if self._steady:
            return self._carry_steady(data, now)
        w = self.world
        if self.name == "radio" and w.radio_silent(now):
            self.dropped += 1
            return []
        loss = w.link_loss_rate(self.name, now)
        if loss > 0 and self.rng.random() < loss:
            self.dropped += 1
            return []
        t = now + w.link_delay(self.name, now, self.rng)  # base latency + faults + jitter
        out = [(self._ordered(t), data)]
        dup = w.link_duplicate_rate(self.name, now)
        if dup > 0 and self.rng.random() < dup:
            out.append((self._ordered(out[0][0] + 0.0005), data))
        return out

    def _ordered(self, t: float) -> float:
        """Delivery time `t`, no earlier than the datagram before it on an in-order link."""
        if self._in_order:
            t = self._last_t = max(t, self._last_t)
        return t

    def _carry_steady(self, data: bytes, now: float) -> list[tuple[float, bytes]]:
        """`carry` of a scenario without faults (World.link_* with nothing active)."""
        rng = self.rng
        loss = self._loss
        if loss > 0 and rng.random() < loss:
            self.dropped += 1
            return []
        jit = self._jitter
        t = self._ordered(now + max(0.0, self._latency + (rng.gauss(0.0, jit) if jit > 0 else 0.0)))
        out = [(t, data)]
        dup = self._dup
        if dup > 0 and rng.random() < dup:
            out.append((self._ordered(t + 0.0005), data))
        return out


class Lockstep:
    """One scenario run of Core + World on simulated time (see the module docstring)."""

    def __init__(
        self,
        scenario: Scenario | str,
        *,
        seed: int = 0,
        cfg: Config | None = None,
        planner: str | None = None,
        backend: BackendName = "crazyradio",
        log_path: str | Path | None = None,
        randomize: bool = True,
        natnet_version: tuple[int, int] = (4, 1),
        up_axis: Literal["y", "z"] = "y",
        log_detail: LogDetail = "full",
    ) -> None:
        if log_detail not in typing.get_args(LogDetail):
            raise ValueError(f"log_detail {log_detail!r}: one of {typing.get_args(LogDetail)}")
        sc = load_scenario(scenario) if isinstance(scenario, str) else scenario
        self.world = World(sc, seed, randomize=randomize)
        self.scenario = self.world.scenario
        self.seed = seed
        cfg = cfg or Config()
        # The simulated user: the config describes the person in the room.
        human = self.world.human
        changes: dict[str, Any] = {"mocap.up_axis": up_axis}
        changes["user.arm_length_m"] = float(human.arm_length)  # r_p is the user's arm
        if planner is not None:
            changes["planner.kind"] = planner
        self.cfg = replace(cfg, **changes)
        self.backend = backend
        if log_detail == "memory" and log_path is not None:
            raise ValueError('log_detail "memory" writes no file: give no log_path')
        self.log_path = Path(log_path) if log_path is not None else None
        # keep=True: the metrics at the end read the flight from memory, not back from the file.
        # Simulated t = 0 is now (Unix epoch) in the log times; the tap adds the Foxglove channels.
        self.recorder: FoxgloveTap | Recorder | MemoryRecorder | None = None
        if log_detail == "memory":
            self.recorder = MemoryRecorder(epoch_offset_ns=time.time_ns())
        elif self.log_path is not None:
            rec = Recorder(self.log_path, keep=True, epoch_offset_ns=time.time_ns())
            self.recorder = FoxgloveTap(rec, self.cfg) if log_detail == "full" else rec
        self.log = RecordWriter(self.recorder)
        self.log_detail = log_detail
        light = log_detail != "full"
        self._mocap_log = Decimator(BATTERY_MOCAP_LOG_HZ) if light else None
        self.motive = MotiveServer(
            MotiveSettings(version=natnet_version, up_axis=up_axis, rate_hz=sc.mocap.rate_hz)
        )
        self.natnet_version = natnet_version
        rng = random.Random(seed * 104729 + 17)
        self._up = _Link(self.world, "radio", rng)
        self._down = _Link(self.world, "radio", rng)
        self._mocap_link = _Link(self.world, "mocap", rng)
        row = BACKENDS_BY_NAME.get(backend)
        if row is None:
            raise ValueError(f"backend {backend!r}: one of {', '.join(BACKENDS_BY_NAME)}")
        self.row = row
        self.station = Station(self.cfg, row)
        self.core = self.station.core
        self.protocol = self.station.protocol
        self.vehicle: CrtpVehicle | MavlinkVehicle = row.vehicle_class()(self.world.flapper)

        self._heap: list[tuple[float, int, Callable[[float], None]]] = []
        self._seq = itertools.count()
        self.now = 0.0
        self._stop_at = sc.duration_s
        self._sigterm_s: float | None = None
        self._shutting_down = False
        self._landed_at: float | None = None
        self.events: list[dict[str, Any]] = []
        self.observed = Observed()
        self._observer = Observer(self.cfg, self.observed)
        # The Station's one timer is kept beside the heap, not in it (see `_arm`).
        self._station_due = math.inf
        self._station_key = 0  # its heap sequence number: the order among events at one time
        self._superseded: dict[float, int] = {}  # due time → sequence of a timer re-armed earlier
        self._running: tuple[float, int] = (0.0, -1)  # (time, sequence) of the event running
        self._ticks_observed = 0
        self.radio_fault: RadioFault | None = None  # a test's hook on the uplink, after the link

    # ------------------------------------------------------------------ scheduling

    def _at(self, t: float, fn: Callable[[float], None]) -> None:
        heapq.heappush(self._heap, (t, next(self._seq), fn))

    def _every(self, period: float, fn: Callable[[float], None], start: float = 0.0) -> None:
        # Absolute due times, as the daemon's ticker: k·period, never drifting.
        k = itertools.count()

        def run(t: float) -> None:
            fn(t)
            self._at(start + next(k) * period, run)

        next(k)
        self._at(start, run)

    # ------------------------------------------------------------------ transports

    def _apply(self, out: Output, now: float) -> None:
        """Carry the Station's datagrams, record its records, re-arm its timer."""
        for d in out.datagrams:
            if d.dest is Dest.RADIO:
                deliveries = self._up.carry(d.data, now)
                if self.radio_fault is not None:
                    deliveries = self.radio_fault(d, deliveries, now)
                for t, data in deliveries:
                    self._at(t, lambda t, data=data: self._vehicle_rx(data, t))
            else:
                for t, data in self._mocap_link.carry(d.data, now):
                    self._at(t, lambda t, data=data: self._motive_rx(data, t))
        records = out.records
        if records:
            if self._mocap_log is not None:
                keep = self._mocap_log
                records = [r for r in records if not isinstance(r, FrameSample) or keep.due(r.t)]
            self.log.write(records)
            for r in out.records:
                if isinstance(r, FLIGHT_EVENTS):
                    self.events.append(r.as_dict())
        self._arm(now)

    def _arm(self, now: float) -> None:
        """Re-arm the Station's timer if its deadline came earlier.

        The timer runs in the same place among the events as a heap entry pushed here would,
        and as one pushed when it was first armed for that time and later superseded (a frame
        made the Station due at once): the older entry at a time runs first. Those superseded
        entries are not kept as events (120 a second that would do nothing), only their
        sequence numbers, for the timer re-armed at their time, and their times, for the end
        time of the run (`_end`): the same order and the same `now` as firing them.
        """
        t = max(self.station.next_deadline(), now)
        due = self._station_due
        if t < due:
            if due != math.inf:
                self._superseded[due] = self._station_key
            key = next(self._seq)
            older = self._superseded.pop(t, None)
            if older is not None and (t, older) > self._running:  # not yet passed: it runs
                key = older
            self._station_due, self._station_key = t, key

    def _end(self) -> bool:
        """The run is over: `now` as if the superseded timers had fired (they set it)."""
        stop, now = self._stop_at, self.now
        late = [t for t in self._superseded if now < t <= stop]
        if late:
            self.now = max(late)
        return False

    def _station_timer(self, now: float) -> None:
        self._station_due = math.inf
        if len(self._superseded) > 64:  # the ones passed no longer matter
            self._superseded = {t: k for t, k in self._superseded.items() if t >= now}
        self.world.step_to(now)
        self._apply(self.station.handle_deadline(now), now)  # re-arms: due = max(deadline, now)
        self._after_station(now)
        if self._station_due <= now:  # a protocol that would spin: never seen
            raise RuntimeError(f"station deadline did not advance at t={now:.6f}")

    def _vehicle_rx(self, data: bytes, now: float) -> None:
        self.world.step_to(now)
        self._to_ground(self.vehicle.receive(data, now), now)

    def _to_ground(self, datagrams: list[bytes], now: float) -> None:
        for d in datagrams:
            for t, data in self._down.carry(d, now):
                self._at(t, lambda t, data=data: self._received(Source.RADIO, data, t))

    def _motive_rx(self, data: bytes, now: float) -> None:
        for reply, _addr in self.motive.handle(data, CLIENT_ADDR, now):
            for t, d in self._mocap_link.carry(reply, now):
                self._at(t, lambda t, d=d: self._received(Source.MOCAP, d, t))

    def _received(self, source: Source, data: bytes, now: float) -> None:
        self._apply(self.station.datagram_received(source, data, now), now)

    # ------------------------------------------------------------------ the world

    def _mocap(self, now: float) -> None:
        w = self.world
        w.step_to(now)
        if w.mocap_frame_lost(now):
            return
        data = self.motive.frame_of_rows(w.mocap_rows(now), now)
        for t, d in self._mocap_link.carry(data, now):
            self._at(t, lambda t, d=d: self._received(Source.MOCAP, d, t))

    def _after_station(self, now: float) -> None:
        """After each tick: what the battery observes, and when to stop."""
        tick = self.station.tick
        if tick is None or tick.ticks == self._ticks_observed:
            return
        self._ticks_observed = tick.ticks
        state = self.station.state
        self._observe(now, state)
        if state is FlightState.LANDED_ON_PALM and self._landed_at is None:
            self._landed_at = now
            self._stop_at = min(self._stop_at, now + SETTLE_AFTER_LANDING_S)
        if self._shutting_down and state in GROUND_STATES:
            self._stop_at = min(self._stop_at, now + 0.5)

    def _observe(self, now: float, state: FlightState) -> None:
        w = self.world
        st = self.core.pilot.status()
        self._observer.sample(
            now, state.value, st.get("gesture"), w.flapper.position, w.human.chest_position,
            w.human.facing, w.human.gesture, (st.get("battery") or {}).get("level"),
            w.human.palm_position,
        )  # fmt: skip

    def _truth(self, now: float) -> None:
        self.world.step_to(now)
        if self.recorder is not None:
            self.recorder.write("/truth", now, self.world.truth(now))

    def _vehicle_poll(self, now: float) -> None:
        self.world.step_to(now)
        self._to_ground(self.vehicle.poll(now), now)

    def _command(self, name: str, now: float) -> None:
        self._apply(self.station.command(name, now), now)

    def _sigterm(self, now: float) -> None:
        # What the daemon does on SIGTERM: the Station's one landing path.
        self._sigterm_s = now
        self._shutting_down = True
        self._apply(self.station.shutdown("SIGTERM", now), now)

    # ------------------------------------------------------------------ set-up

    def _handshake(self) -> None:
        """CONNECT, SERVERINFO, REQUEST_MODELDEF, MODELDEF in real NatNet bytes, at t = 0."""
        pending = [d.data for d in self.station.start(0.0).datagrams if d.dest is Dest.MOCAP]
        while pending:
            data = pending.pop(0)
            for reply, _addr in self.motive.handle(data, CLIENT_ADDR, 0.0):
                out = self.station.datagram_received(Source.MOCAP, reply, 0.0)
                pending += [d.data for d in out.datagrams if d.dest is Dest.MOCAP]
        if not self.station.mocap_ready:
            state = self.station.natnet.state
            raise RuntimeError(f"NatNet handshake with the simulated Motive failed: {state}")

    def _configure(self) -> None:
        """What the backend's transport does on connect: parameters, the telemetry stream."""
        out = Output()
        out.radio(self.protocol.configure(self.row.params(self.cfg.radio), 0.0), Lane.ORDERED)
        self._apply(out, 0.0)
        toc = self.vehicle.log_ids() if isinstance(self.vehicle, CrtpVehicle) else {}
        # As cflib does: each log command after the previous one's reply, so the jittered
        # link cannot deliver START before CREATE (the block would never run).
        for i, d in enumerate(self.protocol.start_telemetry(toc, 0.0)):
            one = Output()
            one.radio([d], Lane.ORDERED)
            self._at(0.02 * (i + 1), lambda t, one=one: self._apply(one, t))

    # ------------------------------------------------------------------ run

    def run(
        self, progress: Callable[[float, dict[str, Any]], None] | None = None
    ) -> LockstepResult:
        """Fly the scenario to its end (or shortly after the landing); metrics of the flight."""
        self.begin(progress)
        while self.step():
            pass
        return self.finish()

    def begin(self, progress: Progress | None = None) -> None:
        """The handshake, the connect-time configuration and the schedule of the world."""
        sc = self.scenario
        if self.recorder is not None:
            self.recorder.write(
                "/run", 0.0,
                run_msg(
                    self.cfg, scenario=sc.name, seed=self.seed, backend=self.backend,
                    mode="lockstep",
                ),
            )  # fmt: skip
        self._handshake()
        self._configure()
        self._every(1.0 / sc.mocap.rate_hz, self._mocap)
        self._every(1.0 / TRUTH_RATE_HZ, self._truth)
        self._every(1.0 / VEHICLE_POLL_HZ, self._vehicle_poll, start=0.003)
        self._at(sc.operator.start_s, lambda t: self._command("start", t))
        for t_cmd, name in sc.operator.commands:
            self._at(t_cmd, lambda t, name=name: self._command(name, t))
        t_term = self.world.sigterm_time()
        if t_term is not None:
            self._at(t_term, self._sigterm)
        if progress is not None:
            self._every(0.5, lambda t: progress(t, self.station.status(t)), start=0.25)

    def step(self) -> bool:
        """Run the next event; False when the run is over."""
        heap = self._heap
        due = self._station_due
        if heap:
            t, seq, fn = heap[0]
            if due < t or (due == t and self._station_key < seq):
                t, seq, fn = due, self._station_key, self._station_timer
            else:
                heapq.heappop(heap)
        elif due != math.inf:
            t, seq, fn = due, self._station_key, self._station_timer
        else:
            return self._end()
        if t > self._stop_at:
            return self._end()
        self.now = t
        self._running = (t, seq)
        fn(t)
        return True

    def finish(self) -> LockstepResult:
        """The metrics and checks of the run."""
        sc = self.scenario
        self.world.step_to(self.now)
        if self.recorder is not None:
            self.recorder.close()
        metrics = compute_metrics(self.recorder.flight_log()) if self.recorder is not None else {}
        result = LockstepResult(
            scenario=sc.name,
            seed=self.seed,
            planner=self.cfg.planner.kind,
            backend=self.backend,
            metrics=metrics,
            final_state=self.station.state.value,
            sim_time_s=self.now,
            log_path=self.log_path,
            events=self.events,
            sigterm_s=self._sigterm_s,
            observed=self.observed,
        )
        result.checks = evaluate(sc, result, self.world)
        return result


def world_end(world: World) -> WorldEnd:
    """How the world of a lockstep run ended (it never lags: it is the clock)."""
    f = world.flapper
    return WorldEnd(
        motors_on=f.motors_on, locked=f.locked, position=(f.px, f.py, f.pz),
        touchdowns=list(world.touchdowns),
    )  # fmt: skip


def evaluate(sc: Scenario, result: LockstepResult, world: World) -> dict[str, bool]:
    """Each expectation of the scenario, checked against the run (`verdict.evaluate`)."""
    return verdict.evaluate(
        sc, result.metrics, result.final_state, result.observed, world_end(world),
        sigterm_s=result.sigterm_s,
    )  # fmt: skip


def run_scenario(
    scenario: Scenario | str,
    *,
    seed: int = 0,
    planner: str | None = None,
    backend: BackendName = "crazyradio",
    log_path: str | Path | None = None,
    cfg: Config | None = None,
    randomize: bool = True,
    log_detail: LogDetail = "full",
) -> LockstepResult:
    """Run one scenario in lockstep; the log (if a path is given) holds the whole flight
    (`log_detail="battery"`: what the metrics read; `"memory"`: that, in memory only — see
    the module docstring)."""
    return Lockstep(
        scenario, seed=seed, cfg=cfg, planner=planner, backend=backend, log_path=log_path,
        randomize=randomize, log_detail=log_detail,
    ).run()  # fmt: skip


__all__ = [
    "BODY_IDS", "BODY_NAMES", "Lockstep", "LockstepResult", "Observed", "evaluate", "run_scenario",
    "world_end",
]  # fmt: skip
