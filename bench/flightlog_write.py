"""Cost of flight-log writes on the caller's thread (python3 bench/flightlog_write.py).

The default workload is 60 s of a run: 3 mocap bodies at 120 Hz, /scene and
/setpoint at 50 Hz, /planner/reference at 10 Hz. `--replay LOG` writes the
messages of a recorded flight log instead (a daemon's: /mocap/bodies ≈ 330 Hz,
/scene ≈ 110 Hz, ...), at their own times (gaps over 1 s shortened).

For the synchronous recorder (lockstep's) and the background one (the
daemon's writer thread) it prints µs per `write()` call on the caller's thread:
wall time p50/p99/p99.9/max and how many calls took over 0.5 ms / 1 ms (in
synchronous mode those are the periodic chunk flushes), the caller's own CPU
time per call (max: excludes preemption by other processes), and the CPU share.

`--paced` writes in real time (the caller sleeps until each message is due, as
the event loop idles between frames), so the writer thread runs while the
caller waits, as in the daemon; it also prints how late the caller wakes from
its sleeps (the OS, and the GIL taken back from the writer thread). Without it
log time runs as fast as the caller can write (the thread then only gets the
GIL when the interpreter forces a switch, so the background queue overflows:
see `dropped`). Run under `chrt -f 10` to keep other processes' noise out.
"""

from __future__ import annotations

import argparse
import gc
import tempfile
import time
from pathlib import Path

import numpy as np

from falconryd.flightlog.reader import load_log
from falconryd.flightlog.recorder import Recorder

BODY = {
    "body": "drone",
    "x": 1.0,
    "y": 2.0,
    "z": 3.0,
    "qx": 0.0,
    "qy": 0.0,
    "qz": 0.0,
    "qw": 1.0,
    "valid": True,
}
SCENE = {
    "chest": [0.0, 0.0, 1.3],
    "palm": [0.5, 0.0, 1.0],
    "drone": np.array([1.0, 2.0, 3.0]),
    "drone_vel": np.array([0.1, 0.2, 0.0]),
    "d": 0.5,
    "r": 1.0,
    "ages": {"chest": 0.01, "palm": 0.01, "drone": 0.01},
}
SETPOINT = {
    "kind": "position",
    "position": [1.0, 2.0, 3.0],
    "velocity": [0.0, 0.0, 0.0],
    "yaw": 0.1,
}
REF = {"p": [1.0, 2.0, 3.0], "v": [0.1, 0.0, 0.0], "a": [0.0, 0.0, 0.0], "kind": "smooth"}


def synthetic(seconds: float) -> list[tuple[str, float, dict]]:
    events = []
    for k in range(int(seconds * 600)):  # 600 Hz base clock
        t = k / 600
        if k % 5 == 0:
            events += [("/mocap/bodies", t, BODY)] * 3
        if k % 12 == 0:
            events += [("/scene", t, SCENE), ("/setpoint", t, SETPOINT)]
        if k % 60 == 0:
            events.append(("/planner/reference", t, REF))
    return events


def replay(path: Path) -> list[tuple[str, float, dict]]:
    log = load_log(path)
    events = sorted(
        (
            (ch.name, float(t), m)
            for ch in log.channels.values()
            for t, m in zip(ch.t, ch.messages, strict=True)
        ),
        key=lambda e: e[1],
    )
    out, shift, prev = [], 0.0, None
    for topic, t, m in events:  # loop time: start at 0, shorten long gaps (before takeoff)
        if prev is None:
            shift = t
        elif t - prev > 1.0:
            shift += t - prev - 0.01
        prev = t
        out.append((topic, t - shift, m))
    return out


def run(events: list[tuple[str, float, dict]], background: bool, paced: bool) -> None:
    wall: list[int] = []
    cpu: list[int] = []
    late: list[float] = []
    seconds = events[-1][1] - events[0][1]
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "bench.mcap"
        rec = Recorder(path, background=background)
        write = rec.write
        clock = time.perf_counter_ns
        cpu_clock = time.thread_time_ns
        start = time.perf_counter()
        for ch, t, msg in events:
            if paced:
                delay = start + t - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                    late.append(time.perf_counter() - start - t)
            c0 = cpu_clock()
            t0 = clock()
            write(ch, t, msg)
            t1 = clock()
            cpu.append(cpu_clock() - c0)
            wall.append(t1 - t0)
        t0 = time.perf_counter()
        rec.close()
        close_s = time.perf_counter() - t0
        size = path.stat().st_size
        n_log = sum(len(c) for c in load_log(path).channels.values())
    us = np.array(wall) / 1e3
    cus = np.array(cpu) / 1e3
    p50, p99, p999 = np.percentile(us, [50, 99, 99.9])
    mode = "background" if background else "synchronous"
    print(
        f"{mode:11s} {'paced' if paced else 'fast '}: {len(us)} writes, {seconds:.0f} s of log; "
        f"wall p50 {p50:.1f} µs, p99 {p99:.1f} µs, p99.9 {p999:.1f} µs, max {us.max():.0f} µs; "
        f"> 0.5 ms: {np.sum(us > 500)}, > 1 ms: {np.sum(us > 1000)}"
    )
    if late:  # waking from the sleep includes taking the GIL back from the writer thread
        lt = np.array(late) * 1e6
        print(
            f"{'':19s}wake-up lateness: p50 {np.percentile(lt, 50):.0f} µs, "
            f"p99 {np.percentile(lt, 99):.0f} µs, p99.9 {np.percentile(lt, 99.9):.0f} µs, "
            f"max {lt.max():.0f} µs"
        )
    print(
        f"{'':19s}caller CPU per write: p50 {np.percentile(cus, 50):.1f} µs, "
        f"p99 {np.percentile(cus, 99):.1f} µs, max {cus.max():.0f} µs; "
        f"CPU share {cus.sum() / 1e6 / max(seconds, 1e-9) * 100:.2f} %; dropped {rec.dropped}; "
        f"close {close_s * 1e3:.0f} ms; file {size / 1024:.0f} KiB, {n_log} messages"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="synthetic log time [s]")
    ap.add_argument("--replay", type=Path, metavar="LOG", help="write this flight log's messages")
    ap.add_argument("--paced", action="store_true", help="write in real time")
    ap.add_argument(
        "--mode", choices=["both", "sync", "background"], default="both", help="recorder mode"
    )
    args = ap.parse_args()
    events = replay(args.replay) if args.replay else synthetic(args.seconds)
    gc.freeze()  # the event list is the bench's, not the loop's: keep it out of GC passes
    for background in {"both": (False, True), "sync": (False,), "background": (True,)}[args.mode]:
        run(events, background, args.paced)


if __name__ == "__main__":
    main()
