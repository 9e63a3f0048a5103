"""Cost of flight-log writes at a run's rates (python3 bench/flightlog_write.py).

60 s of a run: 3 mocap bodies at 120 Hz, /scene and /setpoint at 50 Hz,
/planner/reference at 10 Hz; prints µs per write on the caller's thread
(p50, p99, p99.9, max — in synchronous mode the max is the periodic chunk flush)
and the CPU share of the loop's process, for the synchronous recorder and the
background one (writer thread).

`--paced` writes in real time (the caller sleeps between the 600 Hz ticks, as
the event loop idles), so the writer thread runs while the caller waits, as in
the daemon; it also prints how late the ticks wake (GIL hand-over included).
Without it the log time runs as fast as the caller can write (the thread then
only gets the GIL when the interpreter forces a switch).
"""

from __future__ import annotations

import argparse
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


def run(seconds: float, background: bool, paced: bool) -> None:
    lat: list[float] = []
    late: list[float] = []
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "bench.mcap"
        rec = Recorder(path, background=background)

        def w(ch: str, t: float, msg: dict) -> None:
            t0 = time.perf_counter()
            rec.write(ch, t, msg)
            lat.append(time.perf_counter() - t0)

        start = time.perf_counter()
        for k in range(int(seconds * 600)):  # 600 Hz base clock
            t = k / 600
            if paced:
                delay = start + t - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                late.append(time.perf_counter() - (start + t))
            if k % 5 == 0:
                for _ in range(3):
                    w("/mocap/bodies", t, BODY)
            if k % 12 == 0:
                w("/scene", t, SCENE)
                w("/setpoint", t, SETPOINT)
            if k % 60 == 0:
                w("/planner/reference", t, REF)
        t0 = time.perf_counter()
        rec.close()
        close_s = time.perf_counter() - t0
        size = path.stat().st_size
        t0 = time.perf_counter()
        log = load_log(path)
        load_s = time.perf_counter() - t0
    us = np.array(lat) * 1e6
    p50, p99, p999 = np.percentile(us, [50, 99, 99.9])
    mode = "background" if background else "synchronous"
    print(
        f"{mode:11s} {'paced' if paced else 'fast '}: {len(us)} writes over {seconds:.0f} s "
        f"of log: p50 {p50:.1f} µs, p99 {p99:.1f} µs, p99.9 {p999:.1f} µs, "
        f"max {us.max():.0f} µs, mean {us.mean():.1f} µs"
    )
    if late:
        lt = np.array(late) * 1e6
        print(
            f"{'':19s}tick wake-up lateness: p50 {np.percentile(lt, 50):.0f} µs, "
            f"p99 {np.percentile(lt, 99):.0f} µs, max {lt.max():.0f} µs"
        )
    print(
        f"{'':19s}CPU share at these rates: {us.sum() / 1e6 / seconds * 100:.2f} %; "
        f"dropped {rec.dropped}; close {close_s * 1e3:.0f} ms; file {size / 1024:.0f} KiB; "
        f"load_log {load_s:.2f} s ({sum(len(c) for c in log.channels.values())} messages)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="log time per run [s]")
    ap.add_argument("--paced", action="store_true", help="write in real time")
    ap.add_argument(
        "--mode", choices=["both", "sync", "background"], default="both", help="recorder mode"
    )
    args = ap.parse_args()
    for background in {"both": (False, True), "sync": (False,), "background": (True,)}[args.mode]:
        run(args.seconds, background, args.paced)


if __name__ == "__main__":
    main()
