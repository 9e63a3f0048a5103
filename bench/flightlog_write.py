"""Cost of flight-log writes at a run's rates (python3 bench/flightlog_write.py).

60 s of a run: 3 mocap bodies at 120 Hz, /scene and /setpoint at 50 Hz,
/planner/reference at 10 Hz; prints µs per write (mean, p99, max — the max is
the periodic chunk flush) and the CPU share of the loop's process.
"""

from __future__ import annotations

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


def main(seconds: float = 60.0) -> None:
    lat: list[float] = []
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "bench.mcap"
        with Recorder(path) as rec:

            def w(ch: str, t: float, msg: dict) -> None:
                t0 = time.perf_counter()
                rec.write(ch, t, msg)
                lat.append(time.perf_counter() - t0)

            for k in range(int(seconds * 600)):  # 600 Hz base clock
                t = k / 600
                if k % 5 == 0:
                    for _ in range(3):
                        w("/mocap/bodies", t, BODY)
                if k % 12 == 0:
                    w("/scene", t, SCENE)
                    w("/setpoint", t, SETPOINT)
                if k % 60 == 0:
                    w("/planner/reference", t, REF)
        size = path.stat().st_size
        t0 = time.perf_counter()
        log = load_log(path)
        load_s = time.perf_counter() - t0
    us = np.array(lat) * 1e6
    print(
        f"{len(us)} writes over {seconds:.0f} s of log: mean {us.mean():.1f} µs, "
        f"p99 {np.percentile(us, 99):.1f} µs, max {us.max():.0f} µs"
    )
    print(
        f"CPU share at these rates: {us.sum() / 1e6 / seconds * 100:.2f} %; "
        f"file {size / 1024:.0f} KiB; load_log {load_s:.2f} s "
        f"({sum(len(c) for c in log.channels.values())} messages)"
    )


if __name__ == "__main__":
    main()
