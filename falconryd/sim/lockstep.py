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

import numpy as np

from falconryd.config import Config, replace
from falconryd.events import FlightEvent
from falconryd.flightlog.foxglove import FoxgloveTap
from falconryd.flightlog.messages import run_msg
from falconryd.flightlog.metrics import compute_metrics
from falconryd.flightlog.recorder import Recorder
from falconryd.flightlog.records import RecordWriter
from falconryd.fsm.flight import GROUND_STATES, FlightState
from falconryd.radio.base import BACKENDS_BY_NAME, BackendName
from falconryd.sim.crtp_vehicle import CrtpVehicle
from falconryd.sim.mavlink_vehicle import MavlinkVehicle
from falconryd.sim.motive import MotiveServer, MotiveSettings
from falconryd.sim.scenarios import Scenario, load_scenario
from falconryd.sim.world import BODY_IDS, BODY_NAMES, World
from falconryd.station import Dest, Lane, Output, Source, Station

MOTIVE_ADDR = ("127.0.0.1", 1510)
CLIENT_ADDR = ("127.0.0.1", 50000)
TRUTH_RATE_HZ = 100.0
VEHICLE_POLL_HZ = 100.0
SETTLE_AFTER_LANDING_S = 2.0  # keep simulating this long after a touchdown, then stop
Progress = Callable[[float, dict[str, Any]], None]
FLIGHT_EVENTS = typing.get_args(FlightEvent)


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


@dataclass
class Observed:
    """What the battery's pass criteria need, sampled on every 10 Hz tick (true world state)."""

    states: list[str] = field(default_factory=list)  # flight states entered, in order
    gesture_changes: int = 0  # changes of the daemon's gesture reading
    approach_while_bent_s: float = 0.0  # longest APPROACH with the user's arm truly bent
    behind_s: float = 0.0  # time closing in from behind the user inside r_v (> 100° off facing)
    left_fence: bool = False
    fault_position: tuple[float, float] | None = None  # drone (x, y) when a failsafe began
    _gesture: str | None = None
    _bent_since: float | None = None
    _last_t: float | None = None
    _last_rel: tuple[float, float] | None = None


BEHIND_DEG = 100.0  # "from the front or the side" (paper §IV-C), with 10° of slack
CLOSING_MPS = 0.1  # shrinking distance to the chest that counts as closing in
BEHIND_GRACE_S = 0.3  # a re-plan after the user turns or walks past may take this long
BENT_GRACE_S = 0.6  # gesture debounce + a tick + the human's own bend time


class _Link:
    """One direction of a lossy, delaying link, seeded: bytes in, (delivery time, bytes) out."""

    def __init__(self, world: World, name: str, rng: random.Random):
        self.world = world
        self.name = name
        self.rng = rng
        self.dropped = 0

    def carry(self, data: bytes, now: float) -> list[tuple[float, bytes]]:
        w = self.world
        if self.name == "radio" and w.radio_silent(now):
            self.dropped += 1
            return []
        loss = w.link_loss_rate(self.name, now)
        if loss > 0 and self.rng.random() < loss:
            self.dropped += 1
            return []
        t = now + w.link_delay(self.name, now, self.rng)  # base latency + faults + jitter
        out = [(t, data)]
        dup = w.link_duplicate_rate(self.name, now)
        if dup > 0 and self.rng.random() < dup:
            out.append((t + 0.0005, data))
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
    ) -> None:
        sc = load_scenario(scenario) if isinstance(scenario, str) else scenario
        self.world = World(sc, seed, randomize=randomize)
        self.scenario = self.world.scenario
        self.seed = seed
        cfg = cfg or Config()
        # The simulated user: the config describes the person in the room.
        human = self.world.human
        changes: dict[str, Any] = {"mocap.up_axis": up_axis}
        arm = getattr(human, "arm_length_m", None)
        if arm is not None:
            changes["user.arm_length_m"] = float(arm)
        if planner is not None:
            changes["planner.kind"] = planner
        self.cfg = replace(cfg, **changes)
        self.backend = backend
        self.log_path = Path(log_path) if log_path is not None else None
        # keep=True: the metrics at the end read the flight from memory, not back from the file.
        # Simulated t = 0 is now (Unix epoch) in the log times; the tap adds the Foxglove channels.
        self.recorder: FoxgloveTap | None = None
        if self.log_path is not None:
            rec = Recorder(self.log_path, keep=True, epoch_offset_ns=time.time_ns())
            self.recorder = FoxgloveTap(rec, self.cfg)
        self.log = RecordWriter(self.recorder)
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
        self._station_due = math.inf
        self._ticks_observed = 0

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
                for t, data in self._up.carry(d.data, now):
                    self._at(t, lambda t, data=data: self._vehicle_rx(data, t))
            else:
                for t, data in self._mocap_link.carry(d.data, now):
                    self._at(t, lambda t, data=data: self._motive_rx(data, t))
        self.log.write(out.records)
        for r in out.records:
            if isinstance(r, FLIGHT_EVENTS):
                self.events.append(r.as_dict())
        self._arm(now)

    def _arm(self, now: float) -> None:
        t = max(self.station.next_deadline(), now)
        if t < self._station_due:
            self._station_due = t
            self._at(t, self._station_timer)

    def _station_timer(self, now: float) -> None:
        if now != self._station_due:
            return  # superseded by an earlier deadline that already ran
        self._station_due = math.inf
        self.world.step_to(now)
        self._apply(self.station.handle_deadline(now), now)
        self._after_station(now)
        if self.station.next_deadline() <= now:  # a protocol that would spin: never seen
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
        data = self.motive.frame(w.mocap_samples(now), now)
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
        ob, w = self.observed, self.world
        dt = 0.0 if ob._last_t is None else now - ob._last_t
        ob._last_t = now
        if not ob.states or ob.states[-1] != state.value:
            ob.states.append(state.value)
            if state is FlightState.FAILSAFE:
                ob.fault_position = (float(w.flapper.px), float(w.flapper.py))
        gesture = self.core.pilot.status().get("gesture")
        if ob._gesture is not None and gesture != ob._gesture:
            ob.gesture_changes += 1
        ob._gesture = gesture
        if state is FlightState.APPROACH and w.human.gesture == "bent":
            ob._bent_since = now if ob._bent_since is None else ob._bent_since
            ob.approach_while_bent_s = max(ob.approach_while_bent_s, now - ob._bent_since)
        else:
            ob._bent_since = None
        f, h = w.flapper, w.human
        rel = np.array([f.px - h.chest_position[0], f.py - h.chest_position[1]])
        r = float(np.hypot(rel[0], rel[1]))
        if (
            state in (FlightState.APPROACH, FlightState.FINAL)
            and 1e-6 < r <= self.cfg.planner.r_v_m
        ):
            face = np.asarray(h.facing, dtype=float)[:2]
            cos = float(np.dot(rel, face)) / (r * max(float(np.hypot(face[0], face[1])), 1e-9))
            # Behind the user is allowed on the way round or while following a walking user
            # at a steady distance: what the paper forbids is closing in on a person who
            # cannot see the drone. Closing speed is relative: d/dt of the distance.
            closing = 0.0
            if ob._last_rel is not None and dt > 0:
                closing = (math.hypot(*ob._last_rel) - r) / dt
            if cos < math.cos(math.radians(BEHIND_DEG)) and closing > CLOSING_MPS:
                ob.behind_s += dt
        ob._last_rel = (float(rel[0]), float(rel[1]))
        lo, hi = self.cfg.safety.fence.min_m, self.cfg.safety.fence.max_m
        pos = (f.px, f.py, f.pz)
        if any(p < a or p > b for p, a, b in zip(pos, lo, hi, strict=True)):
            ob.left_fence = True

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
        toc = self.vehicle.log_ids() if isinstance(self.vehicle, CrtpVehicle) else {}
        out.radio(self.protocol.start_telemetry(toc, 0.0), Lane.ORDERED)
        self._apply(out, 0.0)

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
        if not self._heap:
            return False
        t, _, fn = heapq.heappop(self._heap)
        if t > self._stop_at:
            return False
        self.now = t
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


def evaluate(sc: Scenario, result: LockstepResult, world: World) -> dict[str, bool]:
    """Each expectation of the scenario, checked against the run."""
    m, x = result.metrics, sc.expect
    checks: dict[str, bool] = {}
    if "landed" in x:
        checks["landed"] = bool(m.get("landed")) == bool(x["landed"])
    if "max_landing_error_m" in x and x.get("landed", True):
        err = m.get("landing_error_m")
        checks["landing_error"] = err is not None and err <= x["max_landing_error_m"]
    if x.get("no_violations"):
        checks["no_violations"] = not m.get("violations")
    if "min_chest_distance_m" in x:
        d = m.get("min_chest_distance_m")
        checks["min_chest_distance"] = d is not None and d >= x["min_chest_distance_m"]
    if "max_time_to_land_s" in x and m.get("landed"):
        t = m.get("time_to_land_s")
        checks["time_to_land"] = t is not None and t <= x["max_time_to_land_s"]
    if "final_states" in x:
        checks["final_state"] = result.final_state in x["final_states"]
    if x.get("lands_after_sigterm"):
        checks["lands_after_sigterm"] = (
            result.sigterm_s is not None
            and not world.flapper.motors_on
            and not world.flapper.locked
        )
    if x.get("no_lock"):
        checks["no_lock"] = not world.flapper.locked
    ob = result.observed
    if x.get("no_approach_while_bent"):
        checks["no_approach_while_bent"] = ob.approach_while_bent_s <= BENT_GRACE_S
    if x.get("never_from_behind"):
        checks["never_from_behind"] = ob.behind_s <= BEHIND_GRACE_S
    if "max_gesture_changes" in x:
        checks["gesture_changes"] = ob.gesture_changes <= int(x["max_gesture_changes"])
    if x.get("stays_in_fence"):
        checks["stays_in_fence"] = not ob.left_fence
    if x.get("failsafe_taken"):
        checks["failsafe_taken"] = "failsafe" in ob.states
    if x.get("lands_in_place"):
        # Down on the floor, motors off, not far from where the failsafe began.
        f = world.flapper
        floor = [t for t, where in world.touchdowns if where == "floor"]
        near = ob.fault_position is not None and (
            math.hypot(f.px - ob.fault_position[0], f.py - ob.fault_position[1]) < 0.5
        )
        checks["lands_in_place"] = bool(floor) and not f.motors_on and near
    if "max_lag_s" in x:
        lag = m.get("lag_s")
        checks["lag"] = lag is not None and lag <= x["max_lag_s"]
    if "max_rmse_m" in x:
        rmse = m.get("rmse_m")
        checks["rmse"] = rmse is not None and rmse <= x["max_rmse_m"]
    return checks


def run_scenario(
    scenario: Scenario | str,
    *,
    seed: int = 0,
    planner: str | None = None,
    backend: BackendName = "crazyradio",
    log_path: str | Path | None = None,
    cfg: Config | None = None,
    randomize: bool = True,
) -> LockstepResult:
    """Run one scenario in lockstep; the log (if a path is given) holds the whole flight."""
    return Lockstep(
        scenario, seed=seed, cfg=cfg, planner=planner, backend=backend, log_path=log_path,
        randomize=randomize,
    ).run()  # fmt: skip


__all__ = ["BODY_IDS", "BODY_NAMES", "Lockstep", "LockstepResult", "evaluate", "run_scenario"]
