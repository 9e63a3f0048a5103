"""How much faster than real time the lockstep simulation runs (issue 7 goal: ≥ 50×).

    python3 bench/lockstep_speed.py [--scenario palm-landing] [--seeds 3] [--no-breakdown]

Prints, for each backend, with and without the flight log: simulated seconds,
wall seconds, CPU seconds and the speed-up in CPU time (wall time is noisy on
a shared machine) and in wall time, side by side. Then one more (instrumented)
run per backend with the log, its CPU time split by component: every function
of a component is wrapped and charged its exclusive time (time in a nested call
of another component is charged there), so the columns add up to the total.
The wrappers themselves cost a little, which lands in "loop".
"""

from __future__ import annotations

import argparse
import importlib
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from falconryd.sim.lockstep import Lockstep

# component → (module, attribute path) of what it is charged for
COMPONENTS: dict[str, list[tuple[str, str]]] = {
    "tracker": [
        ("falconryd.mocap.tracker", "Tracker.ingest"),
        ("falconryd.mocap.tracker", "Tracker.scene"),
        ("falconryd.mocap.tracker", "Tracker.body"),
        ("falconryd.mocap.tracker", "Tracker.chest_forward"),
    ],
    "natnet": [
        ("falconryd.mocap.natnet", "decode"),
        ("falconryd.mocap.natnet", "encode"),
        ("falconryd.sim.motive", "MotiveServer.frame"),
        ("falconryd.sim.lockstep", "to_mocap_frame"),
    ],
    "radio": [
        ("falconryd.radio.crtp", "CrtpProtocol.pose"),
        ("falconryd.radio.crtp", "CrtpProtocol.setpoint"),
        ("falconryd.radio.crtp", "CrtpProtocol.action"),
        ("falconryd.radio.crtp", "CrtpProtocol.receive"),
        ("falconryd.radio.crtp", "CrtpProtocol.poll"),
        ("falconryd.radio.mavlink_protocol", "MavlinkProtocol.pose"),
        ("falconryd.radio.mavlink_protocol", "MavlinkProtocol.setpoint"),
        ("falconryd.radio.mavlink_protocol", "MavlinkProtocol.action"),
        ("falconryd.radio.mavlink_protocol", "MavlinkProtocol.receive"),
        ("falconryd.radio.mavlink_protocol", "MavlinkProtocol.poll"),
        ("falconryd.sim.crtp_vehicle", "CrtpVehicle.receive"),
        ("falconryd.sim.crtp_vehicle", "CrtpVehicle.poll"),
        ("falconryd.sim.mavlink_vehicle", "MavlinkVehicle.receive"),
        ("falconryd.sim.mavlink_vehicle", "MavlinkVehicle.poll"),
    ],
    "world": [
        ("falconryd.sim.world", "World.step_to"),
        ("falconryd.sim.world", "World.mocap_samples"),
        ("falconryd.sim.world", "World.truth"),
        ("falconryd.sim.world", "World.mocap_frame_lost"),
        ("falconryd.sim.lockstep", "_Link.carry"),
    ],
    "core": [
        ("falconryd.station", "Station.datagram_received"),
        ("falconryd.station", "Station.handle_deadline"),
        ("falconryd.core", "Core.on_frame"),
        ("falconryd.core", "Core.on_tick"),
        ("falconryd.core", "Core.setpoint"),
        ("falconryd.core", "Core.command"),
    ],
    "pilot": [  # planner, gesture, FSM, safety: not this bench's files, shown for the record
        ("falconryd.pilot", "Pilot.tick"),
        ("falconryd.pilot", "Pilot.setpoint"),
        ("falconryd.pilot", "Pilot.reference"),
    ],
    "recorder": [
        ("falconryd.flightlog.recorder", "Recorder.write"),
        ("falconryd.flightlog.recorder", "Recorder.close"),
        ("falconryd.flightlog.records", "mocap_msgs"),
        ("falconryd.flightlog.records", "scene_msg"),
        ("falconryd.flightlog.records", "setpoint_msg"),
        ("falconryd.flightlog.records", "reference_msg"),
        ("falconryd.flightlog.records", "telemetry_msg"),
    ],
    "metrics": [("falconryd.sim.lockstep", "compute_metrics")],
}


class Breakdown:
    """Exclusive CPU time per component, by wrapping the components' functions."""

    def __init__(self) -> None:
        self.cpu: dict[str, float] = dict.fromkeys(COMPONENTS, 0.0)
        self._stack: list[list[Any]] = []  # [component, start, child time]
        self._undo: list[Callable[[], None]] = []

    def _wrap(self, comp: str, fn: Callable) -> Callable:
        clock, stack, cpu = time.process_time, self._stack, self.cpu

        def timed(*a: Any, **kw: Any) -> Any:
            frame = [comp, clock(), 0.0]
            stack.append(frame)
            try:
                return fn(*a, **kw)
            finally:
                stack.pop()
                spent = clock() - frame[1]
                cpu[comp] += spent - frame[2]
                if stack:
                    stack[-1][2] += spent

        return timed

    def __enter__(self) -> Breakdown:
        for comp, targets in COMPONENTS.items():
            for mod_name, path in targets:
                owner: Any = importlib.import_module(mod_name)
                *outer, name = path.split(".")
                for part in outer:
                    owner = getattr(owner, part)
                original = owner.__dict__[name]
                setattr(owner, name, self._wrap(comp, original))
                self._undo.append(lambda o=owner, n=name, f=original: setattr(o, n, f))
        return self

    def __exit__(self, *exc: object) -> None:
        for undo in reversed(self._undo):
            undo()


def one(scenario: str, seed: int, backend: str, log: bool) -> tuple[float, float, float]:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "f.mcap" if log else None
        run = Lockstep(scenario, seed=seed, backend=backend, log_path=path)  # type: ignore[arg-type]
        w0, c0 = time.perf_counter(), time.process_time()
        r = run.run()
        return r.sim_time_s, time.perf_counter() - w0, time.process_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenario", default="palm-landing")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--no-breakdown", action="store_true")
    args = ap.parse_args()
    print(
        f"{'backend':<11} {'log':<4} {'sim s':>7} {'wall s':>7} {'cpu s':>7} "
        f"{'× real (cpu)':>13} {'× real (wall)':>14}"
    )
    for backend in ("crazyradio", "mavlink"):
        for log in (True, False):
            sim = wall = cpu = 0.0
            for seed in range(args.seeds):
                s, w, c = one(args.scenario, seed, backend, log)
                sim, wall, cpu = sim + s, wall + w, cpu + c
            print(
                f"{backend:<11} {'yes' if log else 'no':<4} {sim:7.1f} {wall:7.2f} {cpu:7.2f} "
                f"{sim / cpu:12.1f}× {sim / wall:13.1f}×"
            )
    if args.no_breakdown:
        return
    print("\nCPU seconds by component (one instrumented run with the log, seed 0):")
    names = [*COMPONENTS, "loop"]
    print(f"{'backend':<11} " + " ".join(f"{n:>8}" for n in names) + f" {'total':>8}")
    for backend in ("crazyradio", "mavlink"):
        with Breakdown() as b:
            _sim, _wall, total = one(args.scenario, 0, backend, True)
        parts = [b.cpu[n] for n in COMPONENTS]
        parts.append(total - sum(parts))
        print(f"{backend:<11} " + " ".join(f"{x:8.3f}" for x in parts) + f" {total:8.3f}")


if __name__ == "__main__":
    main()
