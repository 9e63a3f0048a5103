"""How much faster than real time the lockstep simulation runs (issue 7 goal: ≥ 50×).

    python3 bench/lockstep_speed.py [--scenario palm-landing] [--seeds 3]

Prints, for each backend, with and without the flight log: simulated seconds,
wall seconds, CPU seconds and the speed-up, side by side.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from falconryd.sim.lockstep import Lockstep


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
    args = ap.parse_args()
    print(f"{'backend':<11} {'log':<4} {'sim s':>7} {'wall s':>7} {'cpu s':>7} {'× real time':>12}")
    for backend in ("crazyradio", "mavlink"):
        for log in (True, False):
            sim = wall = cpu = 0.0
            for seed in range(args.seeds):
                s, w, c = one(args.scenario, seed, backend, log)
                sim, wall, cpu = sim + s, wall + w, cpu + c
            print(
                f"{backend:<11} {'yes' if log else 'no':<4} {sim:7.1f} {wall:7.2f} {cpu:7.2f} "
                f"{sim / wall:11.1f}×"
            )


if __name__ == "__main__":
    main()
