"""One log per flight: idle-log size, the cost of a rotation on the loop, `log list` speed.

    nice -n 10 python bench/flightlogs.py [--flights 10] [--flight-s 30] [--idle-s 120]

The workload is the daemon's: the Station's typed records (3 mocap bodies and the
scene at 120 Hz) through `FlightLogs` — the daemon's writer, background mode (writer
thread), the Foxglove tap — on the real clock's order of events but as fast as it can
write (simulated time: a fake clock). It prints

* idle-log size per hour at `daemon.idle_log_hz` (2 Hz) against an undecimated log;
* the caller's time of a `write()` that rotates (closes one file, opens the next:
  the new Recorder's header on the loop, the old file's summary on a thread) against
  an ordinary `write()`;
* `falconryd log list`'s time per flight log of `--flight-s` seconds.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from falconryd import events as ev
from falconryd.config import Config, replace
from falconryd.flightlog.catalog import list_logs
from falconryd.flightlog.flights import FlightLogs, Kind
from falconryd.flightlog.messages import run_msg
from falconryd.scene import BodyState, MocapFrame, RigidBodySample, Scene

RATE_HZ = 120.0
NAMES = {1: "drone", 2: "palm", 3: "chest"}


class Clock:
    t = 1000.0

    def __call__(self) -> float:
        return self.t


def _records(t: float, k: int) -> list[Any]:
    q = np.array([0.0, 0.0, 0.0, 1.0])
    pos = {1: (1.0 + 0.1 * np.sin(t), 0.0, 1.0), 2: (0.4, 0.0, 1.1), 3: (0.0, 0.0, 1.3)}
    frame = MocapFrame(k, t, t, tuple(RigidBodySample(i, np.array(p), q) for i, p in pos.items()))
    bodies = {i: BodyState(np.array(p), np.zeros(3), q, 0.0, True) for i, p in pos.items()}
    scene = Scene(t, bodies[3], bodies[2], bodies[1])
    return [ev.FrameSample(t, frame, NAMES), ev.SceneSample(t, scene)]


def make(d: Path, idle_hz: float, clock: Clock, background: bool = True) -> FlightLogs:
    cfg = replace(Config(), **{"daemon.flightlog_dir": str(d), "daemon.idle_log_hz": idle_hz,
                               "daemon.idle_log_max_s": 604800.0})  # fmt: skip

    def run(kind: Kind, stamp: str, tags: Any) -> dict[str, Any]:
        return run_msg(cfg, mode="bench", log_kind=kind.value, log_started_utc=stamp)

    return FlightLogs(cfg, run_msg=run, clock=clock, background=background)


def feed(logs: FlightLogs, clock: Clock, seconds: float, k0: int = 0) -> int:
    n = int(seconds * RATE_HZ)
    for k in range(n):
        clock.t += 1.0 / RATE_HZ
        logs.write(_records(clock.t, k0 + k))
        if k % 256 == 0:
            logs.recorder and logs.recorder.drain(5.0)  # keep the writer's queue short
    return k0 + n


def idle_size(idle_s: float) -> None:
    for hz, what in ((2.0, "idle log, 2 Hz (default)"), (1000.0, "undecimated (as before)")):
        with tempfile.TemporaryDirectory() as tmp:
            clock = Clock()
            logs = make(Path(tmp), hz, clock, background=False)
            feed(logs, clock, idle_s)
            logs.close()
            size = sum(p.stat().st_size for p in Path(tmp).glob("*.mcap"))
            print(f"  {what:<28} {size / idle_s * 3600 / 1e6:8.2f} MB/h")


def rotations(flights: int, flight_s: float, out: Path) -> None:
    clock = Clock()
    logs = make(out, 2.0, clock)
    ordinary: list[float] = []
    rotating: list[float] = []
    rotating_cpu: list[float] = []  # the caller's own CPU: without the waits of a busy host
    k = 0
    for _ in range(flights):
        k = feed(logs, clock, 1.0, k)
        recs = [ev.StateChanged(clock.t, "takeoff", "idle", "start"), *_records(clock.t, k)]
        t0, c0 = time.perf_counter(), time.thread_time()
        logs.write(recs)
        rotating.append(time.perf_counter() - t0)
        rotating_cpu.append(time.thread_time() - c0)
        for _ in range(int(flight_s * RATE_HZ)):
            clock.t += 1.0 / RATE_HZ
            k += 1
            recs = _records(clock.t, k)
            t0 = time.perf_counter()
            logs.write(recs)
            ordinary.append(time.perf_counter() - t0)
            if k % 256 == 0 and logs.recorder is not None:
                logs.recorder.drain(5.0)
        clock.t += 0.01
        logs.write([ev.StateChanged(clock.t, "idle", "landing", "landed")])
        k = feed(logs, clock, 4.0, k)  # the tail, then idle: a second rotation
    logs.close()
    o, r, rc = (np.array(x) * 1e6 for x in (ordinary, rotating, rotating_cpu))
    print(f"  ordinary write(): p50 {np.median(o):6.0f} µs  p99 {np.percentile(o, 99):6.0f} µs"
          f"  max {o.max():6.0f} µs  ({len(o)} calls)")  # fmt: skip
    print(f"  rotating write(): p50 {np.median(r):6.0f} µs  max {r.max():6.0f} µs"
          f"  ({len(r)} flights begun); its own CPU p50 {np.median(rc):.0f} µs, "
          f"max {rc.max():.0f} µs (the rest: waiting for the writer thread to run)")  # fmt: skip


def listing(d: Path, flight_s: float) -> None:
    t0 = time.perf_counter()
    entries = list_logs(d, idle=True)
    took = time.perf_counter() - t0
    flights = [e for e in entries if e.kind == "flight"]
    mb = sum(e.size for e in flights) / max(1, len(flights)) / 1e6
    print(
        f"  log list: {len(entries)} logs ({len(flights)} flights of {flight_s:g} s, "
        f"{mb:.2f} MB each) in {took:.2f} s: {took / len(entries) * 1e3:.0f} ms per log"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", type=int, default=10)
    ap.add_argument("--flight-s", type=float, default=30.0)
    ap.add_argument("--idle-s", type=float, default=120.0)
    args = ap.parse_args()
    print("idle-log size:")
    idle_size(args.idle_s)
    with tempfile.TemporaryDirectory() as tmp:
        print("rotation on the caller's thread (background writer):")
        rotations(args.flights, args.flight_s, Path(tmp))
        listing(Path(tmp), args.flight_s)


if __name__ == "__main__":
    main()
