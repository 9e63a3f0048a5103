"""Lockstep: the daemon's core and the simulated world in one process, on simulated time.

The same code the real daemon runs — NatNet codec, tracker, gesture, flight
state machine, planner, safety monitor (all inside `Core`) and the backend's
sans-IO protocol — is driven here by a discrete-event clock instead of
sockets and the wall clock. Bytes still pass through every codec:

    World ─samples─▶ MotiveServer.frame ─NatNet bytes─▶ natnet.decode ─▶ to_mocap_frame ─▶ Core
    Core ─Setpoint / RadioAction─▶ CrtpProtocol | MavlinkProtocol ─bytes─▶ link model ─▶ vehicle
    vehicle ─telemetry bytes─▶ link model ─▶ protocol.receive

The NatNet handshake (CONNECT, REQUEST_MODELDEF) is done with real bytes too,
so body names resolve to ids the way they do against Motive. Link faults of
the scenario (loss, duplication, latency, silence) are applied by a seeded
link model; the run is deterministic for a seed.
"""

from __future__ import annotations

import heapq
import itertools
import random
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from falconryd.config import Config, replace
from falconryd.core import Core
from falconryd.flightlog.messages import run_msg
from falconryd.flightlog.metrics import compute_metrics
from falconryd.flightlog.recorder import Recorder
from falconryd.mocap import natnet
from falconryd.mocap.frames import to_mocap_frame
from falconryd.radio.base import Telemetry
from falconryd.radio.crtp import CrtpProtocol, crazyflie_params
from falconryd.radio.mavlink_protocol import MavlinkProtocol
from falconryd.setpoint import RadioAction
from falconryd.sim import verdict
from falconryd.sim.crtp_vehicle import CrtpVehicle
from falconryd.sim.mavlink_vehicle import MavlinkVehicle
from falconryd.sim.motive import MotiveServer, MotiveSettings
from falconryd.sim.scenarios import Scenario, load_scenario
from falconryd.sim.verdict import Observed, Observer, WorldEnd
from falconryd.sim.world import BODY_IDS, BODY_NAMES, World

BackendName = Literal["crazyradio", "mavlink"]
MOTIVE_ADDR = ("127.0.0.1", 1510)
CLIENT_ADDR = ("127.0.0.1", 50000)
TRUTH_RATE_HZ = 100.0
VEHICLE_POLL_HZ = 100.0
PROTOCOL_POLL_HZ = 20.0
SETTLE_AFTER_LANDING_S = 2.0  # keep simulating this long after a touchdown, then stop
Progress = Callable[[float, dict[str, Any]], None]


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
        self.recorder = Recorder(self.log_path, keep=True) if self.log_path is not None else None
        self.core = Core(self.cfg, recorder=self.recorder)

        self.motive = MotiveServer(
            MotiveSettings(version=natnet_version, up_axis=up_axis, rate_hz=sc.mocap.rate_hz)
        )
        self.natnet_version = natnet_version
        rng = random.Random(seed * 104729 + 17)
        self._up = _Link(self.world, "radio", rng)
        self._down = _Link(self.world, "radio", rng)
        self._mocap_link = _Link(self.world, "mocap", rng)
        self.protocol: CrtpProtocol | MavlinkProtocol
        self.vehicle: CrtpVehicle | MavlinkVehicle
        if backend == "crazyradio":
            self.protocol = CrtpProtocol(
                pose_rate_hz=self.cfg.radio.pose_rate_hz,
                link_timeout_s=self.cfg.radio.link_timeout_s,
            )
            self.vehicle = CrtpVehicle(self.world.flapper)
        elif backend == "mavlink":
            self.protocol = MavlinkProtocol(
                pose_rate_hz=self.cfg.radio.mavlink_pose_rate_hz,
                link_timeout_s=self.cfg.radio.link_timeout_s,
            )
            self.vehicle = MavlinkVehicle(self.world.flapper)
        else:
            raise ValueError(f"backend {backend!r}: 'crazyradio' or 'mavlink'")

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

    # ------------------------------------------------------------------ radio

    def _telemetry(self) -> Telemetry:
        tel = self.protocol.telemetry
        return tel() if callable(tel) else tel

    def _to_vehicle(self, datagrams: list[bytes], now: float) -> None:
        for d in datagrams:
            for t, data in self._up.carry(d, now):
                self._at(t, lambda t, data=data: self._vehicle_rx(data, t))

    def _vehicle_rx(self, data: bytes, now: float) -> None:
        self.world.step_to(now)
        self._to_ground(self.vehicle.receive(data, now), now)

    def _to_ground(self, datagrams: list[bytes], now: float) -> None:
        for d in datagrams:
            for t, data in self._down.carry(d, now):
                self._at(t, lambda t, data=data: self.protocol.receive(data, t))

    def _perform(self, action: RadioAction, now: float) -> None:
        self.events.append({"t": now, "kind": "action", "action": action.kind.value})
        self._to_vehicle(self.protocol.action(action, now), now)

    # ------------------------------------------------------------------ periodic work

    def _mocap(self, now: float) -> None:
        w = self.world
        w.step_to(now)
        if w.mocap_frame_lost(now):
            return
        data = self.motive.frame(w.mocap_samples(now), now)
        for t, d in self._mocap_link.carry(data, now):
            self._at(t, lambda t, d=d: self._mocap_rx(d, t))

    def _mocap_rx(self, data: bytes, now: float) -> None:
        msg = natnet.decode(data, self.natnet_version)
        frame = to_mocap_frame(msg, self.cfg.mocap.up_axis, received_s=now)
        pose = self.core.on_frame(frame)
        if pose is not None:
            p, q, ts = pose
            self._to_vehicle(self.protocol.pose(p, q, ts, now), now)

    def _tick(self, now: float) -> None:
        self.world.step_to(now)
        for action in self.core.on_tick(now, self._telemetry()):
            self._perform(action, now)
        state = self.core.pilot.state.value
        self._observe(now, state)
        if state == "landed_on_palm" and self._landed_at is None:
            self._landed_at = now
            self._stop_at = min(self._stop_at, now + SETTLE_AFTER_LANDING_S)
        if self._shutting_down and state in ("idle", "landed", "landed_on_palm", "estop"):
            self._stop_at = min(self._stop_at, now + 0.5)

    def _observe(self, now: float, state: str) -> None:
        w = self.world
        st = self.core.pilot.status()
        self._observer.sample(
            now, state, st.get("gesture"), w.flapper.position, w.human.chest_position,
            w.human.facing, w.human.gesture, (st.get("battery") or {}).get("level"),
        )  # fmt: skip

    def _setpoint(self, now: float) -> None:
        sp = self.core.setpoint(now)
        if sp is not None:
            self._to_vehicle(self.protocol.setpoint(sp, now), now)

    def _truth(self, now: float) -> None:
        self.world.step_to(now)
        if self.recorder is not None:
            self.recorder.write("/truth", now, self.world.truth(now))

    def _vehicle_poll(self, now: float) -> None:
        self.world.step_to(now)
        self._to_ground(self.vehicle.poll(now), now)

    def _protocol_poll(self, now: float) -> None:
        self._to_vehicle(self.protocol.poll(now), now)

    def _command(self, name: str, now: float) -> None:
        reply = self.core.command(name, now)
        self.events.append({"t": now, "kind": "command", "command": name, "reply": reply})

    def _sigterm(self, now: float) -> None:
        # What the daemon does on SIGTERM: land if flying, then exit.
        self._sigterm_s = now
        self._shutting_down = True
        for action in self.core.shutdown(now):
            self._perform(action, now)
        self.events.append({"t": now, "kind": "sigterm"})

    # ------------------------------------------------------------------ handshake

    def _handshake(self) -> None:
        """CONNECT and REQUEST_MODELDEF in real NatNet bytes; map body names to ids."""
        replies = self.motive.handle(natnet.encode(natnet.Connect()), CLIENT_ADDR, 0.0)
        replies += self.motive.handle(natnet.encode(natnet.RequestModelDef()), CLIENT_ADDR, 0.0)
        names: dict[str, int] = {}
        for data, _addr in replies:
            msg = natnet.decode(data, self.natnet_version)
            if isinstance(msg, natnet.ModelDef):
                for desc in msg.descriptions:
                    if isinstance(desc, natnet.RigidBodyDescription):
                        names[desc.name] = desc.id
        self.core.set_body_names(names)

    def _configure(self) -> None:
        if isinstance(self.protocol, CrtpProtocol):
            assert isinstance(self.vehicle, CrtpVehicle)
            self._to_vehicle(self.protocol.configure(crazyflie_params(self.cfg.radio.crazyflie)), 0)
            # As cflib does: each log command after the previous one's reply, so a jittered
            # link cannot deliver START before CREATE (the block would never run).
            block = self.protocol.telemetry_block(self.vehicle.log_ids())
            for i, d in enumerate(block):
                self._at(0.02 * i, lambda t, d=d: self._to_vehicle([d], t))

    # ------------------------------------------------------------------ run

    def run(
        self, progress: Callable[[float, dict[str, Any]], None] | None = None
    ) -> LockstepResult:
        """Fly the scenario to its end (or shortly after the landing); metrics of the flight."""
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
        self._every(self.cfg.planner.dt_s, self._tick, start=0.05)
        self._every(1.0 / self.cfg.planner.setpoint_rate_hz, self._setpoint, start=0.051)
        self._every(1.0 / TRUTH_RATE_HZ, self._truth)
        self._every(1.0 / VEHICLE_POLL_HZ, self._vehicle_poll, start=0.003)
        self._every(1.0 / PROTOCOL_POLL_HZ, self._protocol_poll, start=0.007)
        self._at(sc.operator.start_s, lambda t: self._command("start", t))
        for t_cmd, name in sc.operator.commands:
            self._at(t_cmd, lambda t, name=name: self._command(name, t))
        t_term = self.world.sigterm_time()
        if t_term is not None:
            self._at(t_term, self._sigterm)
        if progress is not None:
            self._every(0.5, lambda t: progress(t, self.core.status(t)), start=0.25)

        while self._heap:
            t, _, fn = heapq.heappop(self._heap)
            if t > self._stop_at:
                break
            self.now = t
            fn(t)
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
            final_state=self.core.pilot.state.value,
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
) -> LockstepResult:
    """Run one scenario in lockstep; the log (if a path is given) holds the whole flight."""
    return Lockstep(
        scenario, seed=seed, cfg=cfg, planner=planner, backend=backend, log_path=log_path,
        randomize=randomize,
    ).run()  # fmt: skip


__all__ = [
    "BODY_IDS", "BODY_NAMES", "Lockstep", "LockstepResult", "Observed", "evaluate", "run_scenario",
    "world_end",
]  # fmt: skip
