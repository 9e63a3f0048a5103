"""How `falconryd battery` scales with Dask workers on this machine (issue 16 §3).

    python3 bench/battery_scale.py [--scenarios palm-landing,stay-approach,radio-loss]
                                   [--seeds 4] [--kill]

One run, three batteries of the same jobs, each on a fresh LocalCluster:
1 worker, 2 workers and 4 workers (on a 2-core machine the 4 share the cores:
the point is the rows, not the speed). Prints flights per second (wall clock,
after the cluster is up) for each and the 2-to-1 ratio, and checks that the
three CSVs hold identical rows for identical jobs (every cell, floats to the
last digit). `--kill`: in the 2-worker run, one worker is SIGKILLed while it
flies; its flight runs again elsewhere and the rows must still be identical.
"""

from __future__ import annotations

import argparse
import os
import signal
import tempfile
import threading
import time
from pathlib import Path

from falconryd.sim import battery


def _killer(client: object, stop: threading.Event, killed: list[int]) -> None:
    pids = client.run(os.getpid)  # type: ignore[attr-defined]
    while not stop.is_set() and not killed:
        busy = [w for w, t in client.processing().items() if t]  # type: ignore[attr-defined]
        if busy:
            time.sleep(0.3)  # well into its flight
            killed.append(pids[busy[0]])
            os.kill(killed[0], signal.SIGKILL)
        time.sleep(0.05)


def run(jobs: list[battery.Job], workers: int, out: Path, kill: bool) -> dict:
    with battery.dask_client(workers, None) as client:
        client.submit(sum, [1]).result()  # the cluster is up before the clock starts
        stop, killed = threading.Event(), []
        th = threading.Thread(target=_killer, args=(client, stop, killed), daemon=True)
        if kill:
            th.start()
        rows = battery.RowFile(out, resume=False)
        t0 = time.perf_counter()
        n = 0
        for row in battery._on_dask(client, jobs):
            rows.write(row)
            n += 1
        wall = time.perf_counter() - t0
        rows.close()
        stop.set()
    return {"workers": workers, "flights": n, "wall_s": wall, "rate": n / wall,
            "killed": killed}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenarios", default="palm-landing,stay-approach,radio-loss")
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--kill", action="store_true")
    args = ap.parse_args()
    jobs = battery.jobs_of(args.scenarios.split(","), range(args.seeds), ["smooth"],
                           ["crazyradio"])  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        results, tables = [], []
        for w in (1, 2, 4):
            path = Path(tmp) / f"w{w}.csv"
            r = run(jobs, w, path, kill=args.kill and w == 2)
            results.append(r)
            tables.append({battery.job_key(x): x for x in battery.read_rows(path)})
            note = f" (worker pid {r['killed'][0]} killed mid-flight)" if r["killed"] else ""
            print(f"{w} worker(s): {r['flights']} flights in {r['wall_s']:.1f} s wall, "
                  f"{r['rate']:.2f} flights/s{note}", flush=True)  # fmt: skip
        print(f"2 workers / 1 worker: {results[1]['rate'] / results[0]['rate']:.2f}×")
        same = all(t == tables[0] for t in tables[1:])
        print(f"identical rows for identical jobs (1, 2, 4 workers): {'yes' if same else 'NO'}")
        s = battery.summarise(tables[0].values())
        print(f"{s.n} flights, {s.passed} passed, {s.violations} with violations")
        if not same:
            raise SystemExit(1)


if __name__ == "__main__":
    main()
