"""How much faster than real time the lockstep simulation runs (issue 16 goal: ≥ 50× with the
flight log, ≥ 100× without, in CPU time, on both backends).

    python3 bench/lockstep_speed.py [--scenario palm-landing] [--seeds 3] [--no-breakdown]
                                    [--baseline DIR] [--json]

Prints, for each backend and log mode, simulated seconds, wall seconds, CPU
seconds and the speed-up in CPU time (wall time is noisy on a shared machine)
and in wall time. Log modes: `full` (what `falconryd sim --lockstep` writes),
`battery` (the light log: every channel the metrics and the verdict read,
`/mocap/bodies` at 10 Hz and no derived Foxglove channels), `memory` (that log
kept in memory for the metrics, no file: `falconryd battery`'s) and `none`.
A tree without a mode (an older baseline) skips it.

Then one cProfile run per backend with the full log, its CPU time split by
component: each function's own time goes to the component of its file;
library and helper code (numpy, the stdlib, geometry) is charged to the
components that called it, in proportion to the time spent through each
caller, so the columns add up to the profiled total.

`--baseline DIR`: the same measurements of another source tree (e.g. the
commit before, `git archive REV | tar -x -C DIR`), run in a subprocess with
that tree first on the path, printed beside these: before → after in one run.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import subprocess
import sys
import tempfile
import time
import typing
from pathlib import Path
from typing import Any

# component → path fragments of its files (first match wins; order matters)
COMPONENTS: list[tuple[str, tuple[str, ...]]] = [
    ("tracker", ("falconryd/mocap/tracker.py", "/filterpy/")),
    ("natnet", ("falconryd/mocap/", "falconryd/sim/motive.py")),
    (
        "radio",
        (
            "falconryd/radio/",
            "falconryd/sim/crtp_vehicle.py",
            "falconryd/sim/mavlink_vehicle.py",
            "/pymavlink/",
            "/cflib/",
        ),
    ),
    (
        "world",
        (
            "falconryd/sim/world.py",
            "falconryd/sim/flapper.py",
            "falconryd/sim/firmware.py",
            "falconryd/sim/human.py",
            "falconryd/sim/lipo.py",
        ),
    ),
    (
        "pilot",
        (
            "falconryd/pilot.py",
            "falconryd/fsm/",
            "falconryd/planner/",
            "falconryd/safety/",
            "falconryd/user.py",
            "ruckig",
        ),
    ),
    (
        "core",
        (
            "falconryd/station.py",
            "falconryd/core.py",
            "falconryd/ticker.py",
            "falconryd/loop_watchdog.py",
            "falconryd/scene.py",
            "falconryd/setpoint.py",
            "falconryd/events.py",
        ),
    ),
    (
        "recorder",
        (
            "falconryd/flightlog/recorder.py",
            "falconryd/flightlog/records.py",
            "falconryd/flightlog/messages.py",
            "falconryd/flightlog/foxglove.py",
            "/mcap/",
            "orjson",
            "zstandard",
        ),
    ),
    (
        "metrics",
        (
            "falconryd/flightlog/metrics.py",
            "falconryd/flightlog/reader.py",
            "falconryd/sim/verdict.py",
        ),
    ),
    ("loop", ("falconryd/sim/lockstep.py",)),
]
NAMES = [c for c, _ in COMPONENTS]
LOG_MODES = ("full", "battery", "memory", "none")


def component(filename: str) -> str | None:
    f = filename.replace(os.sep, "/")
    for name, parts in COMPONENTS:
        if any(p in f for p in parts):
            return name
    return None  # a library or helper: charged to its callers


def breakdown(stats: pstats.Stats) -> dict[str, float]:
    """CPU seconds per component (see the module docstring)."""
    raw: dict[Any, Any] = stats.stats  # type: ignore[attr-defined]
    shares: dict[Any, dict[str, float]] = {}  # function → how its time splits over components
    busy: set[Any] = set()  # on the current path: a recursive edge is left out

    def share(func: Any) -> dict[str, float]:
        if func in shares:
            return shares[func]
        comp = component(func[0])
        if comp is not None:
            shares[func] = {comp: 1.0}
            return shares[func]
        busy.add(func)
        callers = {
            c: e[3]
            for c, e in (raw[func][4] if func in raw else {}).items()
            if c not in busy and e[3] > 0
        }
        total = sum(callers.values())
        out: dict[str, float] = {} if total > 0 else {"other": 1.0}
        for c, w in callers.items():
            for k, v in share(c).items():
                out[k] = out.get(k, 0.0) + v * w / total
        busy.discard(func)
        shares[func] = out
        return out

    parts = dict.fromkeys([*NAMES, "other"], 0.0)
    for func, (_cc, _nc, tt, _ct, _callers) in raw.items():
        if tt > 0:
            for k, v in share(func).items():
                parts[k] += tt * v
    return parts


def one(scenario: str, seed: int, backend: str, log: str, profile: bool = False) -> dict:
    from falconryd.sim.lockstep import Lockstep

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "f.mcap" if log in ("full", "battery") else None
        kw = {"log_detail": log} if log in ("battery", "memory") else {}
        run = Lockstep(scenario, seed=seed, backend=backend, log_path=path, **kw)  # type: ignore[arg-type]
        prof = cProfile.Profile(time.process_time) if profile else None
        w0, c0 = time.perf_counter(), time.process_time()
        if prof is not None:
            prof.enable()
        r = run.run()
        if prof is not None:
            prof.disable()
        out = {
            "sim": r.sim_time_s,
            "wall": time.perf_counter() - w0,
            "cpu": time.process_time() - c0,
            "metrics": r.metrics,
        }
        if prof is not None:
            out["parts"] = breakdown(pstats.Stats(prof))
        return out


def measure(scenario: str, seeds: int, breakdown_too: bool) -> dict:
    """Speed per backend and log mode, and the breakdown; JSON-able."""
    import falconryd.sim.lockstep as ls

    details = typing.get_args(getattr(ls, "LogDetail", None)) or ("full",)
    modes = [m for m in LOG_MODES if m in ("full", "none") or m in details]
    speed = {}
    for backend in ("crazyradio", "mavlink"):
        for log in modes:
            sim = wall = cpu = 0.0
            for seed in range(seeds):
                r = one(scenario, seed, backend, log)
                sim, wall, cpu = sim + r["sim"], wall + r["wall"], cpu + r["cpu"]
            speed[f"{backend}/{log}"] = {"sim": sim, "wall": wall, "cpu": cpu}
    parts = {}
    if breakdown_too:
        for backend in ("crazyradio", "mavlink"):
            r = one(scenario, 0, backend, "full", profile=True)
            parts[backend] = {"parts": r["parts"], "cpu": r["cpu"]}
    return {"speed": speed, "breakdown": parts}


def _baseline(src: str, args: argparse.Namespace) -> dict:
    env = {**os.environ, "PYTHONPATH": os.path.abspath(src)}
    cmd = [
        sys.executable,
        __file__,
        "--json",
        "--scenario",
        args.scenario,
        "--seeds",
        str(args.seeds),
    ] + (["--no-breakdown"] if args.no_breakdown else [])
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True, cwd=src)
    return json.loads(p.stdout)


def _print(title: str, res: dict, before: dict | None) -> None:
    print(f"\n{title}")
    print(
        f"{'backend':<11} {'log':<8} {'sim s':>7} {'wall s':>7} {'cpu s':>7} "
        f"{'× real (cpu)':>13} {'× real (wall)':>14}" + ("   before (cpu)" if before else "")
    )
    for key, s in res["speed"].items():
        backend, log = key.split("/")
        line = (
            f"{backend:<11} {log:<8} {s['sim']:7.1f} {s['wall']:7.2f} {s['cpu']:7.2f} "
            f"{s['sim'] / s['cpu']:12.1f}× {s['sim'] / s['wall']:13.1f}×"
        )
        b = (before or {}).get("speed", {}).get(key)
        if b:
            line += f"   {b['sim'] / b['cpu']:12.1f}×"
        print(line)
    if res["breakdown"]:
        print("\nCPU seconds by component (cProfile, full log, seed 0; profiling slows it):")
        cols = [*NAMES, "other"]
        print(f"{'backend':<11} " + " ".join(f"{n:>8}" for n in cols) + f" {'total':>8}")
        for side, r in (("after", res), ("before", before)):
            if r is None:
                continue
            for backend, b in r["breakdown"].items():
                parts = b["parts"]
                label = backend if side == "after" else f"{backend[:4]} (bef)"
                print(
                    f"{label:<11} "
                    + " ".join(f"{parts.get(n, 0.0):8.3f}" for n in cols)
                    + f" {sum(parts.values()):8.3f}"
                )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenario", default="palm-landing")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--no-breakdown", action="store_true")
    ap.add_argument("--baseline", metavar="DIR", help="also measure this source tree (before)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    before = _baseline(args.baseline, args) if args.baseline else None
    res = measure(args.scenario, args.seeds, not args.no_breakdown)
    if args.json:
        print(json.dumps(res, default=str))
        return
    if before is not None:
        _print(f"before ({args.baseline}):", before, None)
    _print("after (this tree):" if before else "this tree:", res, before)


if __name__ == "__main__":
    main()
