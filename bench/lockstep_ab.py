"""Interleaved A/B of lockstep CPU time: a baseline tree against this one, flight by flight.

    python3 bench/lockstep_ab.py --baseline DIR [--rounds 5] [--seed 0]
                                 [--flights crazyradio/memory,mavlink/none,...]

On a machine others load, CPU time itself swings by tens of percent from one
minute to the next, so "before" and "after" measured minutes apart are not
comparable. Here every round flies each flight once on the baseline tree and
once on this one, alternating, each in a fresh process (imports not counted:
only `Lockstep.run`), so both sides see the same load. Prints, per flight, the
median CPU seconds of each side, after / before, and the speed-up in simulated
seconds per CPU second; `--json` for the raw figures.

DIR is another source tree (e.g. `git archive REV | tar -x -C DIR`), put first
on the path of its processes.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

_CHILD = r"""
import json, sys, time
from falconryd.sim.lockstep import Lockstep
scenario, seed, backend, log = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
kw = {"log_detail": "memory"} if log == "memory" else {}
if log in ("full", "battery"):
    import tempfile, pathlib
    kw["log_path"] = pathlib.Path(tempfile.mkdtemp()) / "f.mcap"
    if log == "battery":
        kw["log_detail"] = "battery"
run = Lockstep(scenario, seed=seed, backend=backend, **kw)
c0 = time.process_time()
r = run.run()
cpu = time.process_time() - c0
print(json.dumps({"cpu": cpu, "sim": r.sim_time_s, "passed": r.passed}))
"""

DEFAULT_FLIGHTS = ",".join(
    f"{b}/{log}" for b in ("crazyradio", "mavlink") for log in ("full", "memory", "none")
)


def fly(tree: Path, scenario: str, seed: int, backend: str, log: str) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree.resolve())}
    p = subprocess.run(
        [sys.executable, "-c", _CHILD, scenario, str(seed), backend, log],
        env=env, capture_output=True, text=True, check=True, cwd=tree,
    )  # fmt: skip
    return json.loads(p.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--baseline", required=True, metavar="DIR")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--scenario", default="palm-landing")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--flights", default=DEFAULT_FLIGHTS, help="backend/log,... (full, battery, memory, none)"
    )
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    here = Path(__file__).resolve().parent.parent
    trees = {"before": Path(args.baseline), "after": here}
    flights = [tuple(f.split("/")) for f in args.flights.split(",")]
    keys = args.flights.split(",")
    cpu: dict[str, dict[str, list[float]]] = {f: {"before": [], "after": []} for f in keys}
    sim: dict[str, float] = {}
    for k in range(args.rounds):
        # Alternate which side goes first, so neither always flies on the warmer machine.
        order = ("before", "after") if k % 2 == 0 else ("after", "before")
        for backend, log in flights:
            key = f"{backend}/{log}"
            for side in order:
                r = fly(trees[side], args.scenario, args.seed, backend, log)
                cpu[key][side].append(r["cpu"])
                sim[key] = r["sim"]
                if not args.json:  # as it goes: a long run under load is read before its end
                    print(f"round {k + 1} {key:<18} {side:<6} {r['cpu']:7.3f} CPU s", flush=True)
    if args.json:
        print(json.dumps({"cpu": cpu, "sim": sim}))
        return
    print(f"{args.scenario} seed {args.seed}, {args.rounds} rounds, median CPU s per flight")
    print(
        f"{'flight':<18} {'sim s':>6} {'before':>8} {'after':>8} {'after/before':>13} "
        f"{'× real before':>14} {'× real after':>13}"
    )
    for key, sides in cpu.items():
        b, a = statistics.median(sides["before"]), statistics.median(sides["after"])
        print(
            f"{key:<18} {sim[key]:6.1f} {b:8.3f} {a:8.3f} {a / b:13.3f} "
            f"{sim[key] / b:13.1f}× {sim[key] / a:12.1f}×"
        )


if __name__ == "__main__":
    main()
