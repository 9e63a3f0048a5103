"""Stress harness (issue 10 §4): loaded, stalled and degraded-radio flights, and a lockstep
radio battery. Long: run it once and paste the table.

    python3 bench/stress.py [--flights 3] [--backends crazyradio,mavlink] [--cases CASE,...]
                            [--out DIR [--resume]] [--keep failed|all]
    python3 bench/stress.py --table --out DIR
    python3 bench/stress.py --lockstep [--seeds 50]

Each flight's row is appended to DIR/flights.jsonl as soon as it is flown (with the commit
and the load average at its start), so a long table can be flown in parts: `--resume`
skips the (case, backend, seed) already there. A passed flight's directory is removed
(its row keeps the figures) unless `--keep all`.

Real-time cases (`falconryd sim`, world + daemon as processes, the palm-landing scenario):

    idle            nothing else running
    burn-N, burn-2N CPU burners (`while 1: pass`) as many as cores, and twice that
    stop-daemon-X   SIGSTOP of the daemon for X = 0.2, 0.5, 1.0 s, 1 s into the approach
    loss, delay,    a UDP proxy between daemon and drone: 30 % loss, +100 ms,
    reorder, radio  0–60 ms reordering, and all three together
    stop-world-2    SIGSTOP of the world (Motive + drone) for 2 s mid-approach
    delay-air,      `delay` and `radio` beginning 1 s into the approach: a link that goes
    radio-air       bad in flight (from the start, the daemon refuses the take-off)

Per flight, from the world's truth and closing report: true speed / keep-out / fence
violations, motors cut in the air, how it ended (palm, floor, air), the verdict (passed,
FAILED with the checks, INVALID when the world itself lagged > 50 ms); `lag ms` is the
world's worst lag behind the wall clock, `view ms` how far behind the truth the daemon's
drone pose ran (p95): a starved daemon shows there, a starved world in `lag ms`.

`--lockstep`: palm-landing with 30 % radio loss and +40 ms latency for 10 s from 9 s
(mid-approach), on simulated time, per backend: drones locked or with motors cut in the
air (a drop over CUT_DROP_M), lands judged not taken (`land_not_taken` events: a LAND sent
again, the daemon's own descent), and the other failed checks.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
CASES: dict[str, list[str]] = {
    "idle": [],
    "burn-N": [],
    "burn-2N": [],
    "stop-daemon-0.2": ["--stall-daemon", "0.2"],
    "stop-daemon-0.5": ["--stall-daemon", "0.5"],
    "stop-daemon-1.0": ["--stall-daemon", "1.0"],
    "loss": ["--radio-loss", "0.3"],
    "delay": ["--radio-delay", "0.1"],
    "reorder": ["--radio-reorder", "0.06"],
    "radio": ["--radio-loss", "0.3", "--radio-delay", "0.1", "--radio-reorder", "0.06"],
    "stop-world-2": ["--stall-world", "2.0"],
    # The link goes bad in flight (1 s into the approach) rather than before the take-off.
    "delay-air": ["--radio-delay", "0.1", "--radio-degrade-at", "approach"],
    "radio-air": ["--radio-loss", "0.3", "--radio-delay", "0.1", "--radio-reorder", "0.06",
                  "--radio-degrade-at", "approach"],
}  # fmt: skip


@contextlib.contextmanager
def burners(n: int) -> Iterator[list[int]]:
    """n busy-looping processes on the same cores; killed (by pid) on the way out."""
    procs = [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(max(n, 0))]
    try:
        yield [p.pid for p in procs]
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()


def n_burners(case: str) -> int:
    cores = os.cpu_count() or 1
    return {"burn-N": cores, "burn-2N": 2 * cores}.get(case, 0)


def fly(case: str, backend: str, seed: int, out: Path) -> dict[str, Any]:
    """One real-time flight; its JSON summary (or the failure, as a row)."""
    cmd = [
        sys.executable, "-m", "falconryd", "sim", "--scenario", "palm-landing",
        "--backend", backend, "--seed", str(seed), "--json", "--no-plots", "--quiet",
        "--out", str(out), *CASES[case],
    ]  # fmt: skip
    with burners(n_burners(case)):
        t0 = time.monotonic()
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             cwd=ROOT)  # fmt: skip
        try:
            stdout, stderr = p.communicate(timeout=400)
        except subprocess.TimeoutExpired:
            p.terminate()  # SIGTERM: the run stops its world and daemon first (SIGKILL would not)
            stdout, stderr = p.communicate(timeout=60)
        finally:
            if p.poll() is None:  # this harness itself stopped (SIGTERM, Ctrl-C): stop the run
                p.terminate()
                p.wait(60)
        wall = time.monotonic() - t0
    try:
        m = json.loads(stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        err = (stderr.strip().splitlines() or ["no output"])[-1]
        return {"case": case, "backend": backend, "seed": seed, "error": err[:160]}
    m["view_lag_p95_s"] = view_lag(out)
    m["true_peak_mps"] = true_peak(out)
    return {"case": case, "backend": backend, "seed": seed, "wall_s": round(wall, 1), **m}


def view_lag(out: Path) -> float | None:
    """How far behind the truth the daemon's drone pose ran (p95 over the flight, s): for
    each /scene sample in the air, the age of the true state it matches best (< 15 s back).
    Tells a starved daemon (a replayed mocap backlog) from a starved world."""
    import numpy as np

    from falconryd.flightlog.reader import load_log

    try:
        w = json.loads((out / "world.json").read_text())
        t0 = (w.get("report") or {}).get("t0_monotonic") or w["ready"]["t0_monotonic"]
        scene = load_log(out / "flight.mcap").channel("/scene")
        truth = load_log(out / "truth.mcap").channel("/truth")
    except (OSError, KeyError, TypeError, ValueError):
        return None
    tp = truth.vec("drone")
    lags = []
    for i in range(0, len(scene.t), 10):
        d = scene.messages[i].get("drone")
        t = float(scene.t[i]) - t0
        j1 = int(np.searchsorted(truth.t, t))
        j0 = int(np.searchsorted(truth.t, t - 15.0))
        if d is None or j1 <= j0 or j1 >= len(truth.t) or tp[j1 - 1][2] < 0.2:
            continue  # resting drones match any time: only the flight counts
        err = np.linalg.norm(tp[j0:j1] - np.asarray(d), axis=1)
        lags.append(t - float(truth.t[j0 + int(np.argmin(err))]))
    return round(float(np.percentile(lags, 95)), 3) if lags else None


def true_peak(out: Path) -> float | None:
    """The true drone's peak speed in the air (m/s), from the world's truth."""
    import numpy as np

    from falconryd.flightlog.reader import load_log

    try:
        truth = load_log(out / "truth.mcap").channel("/truth")
    except (OSError, ValueError):
        return None
    if not len(truth.t):
        return None
    v = np.linalg.norm(truth.vec("drone_vel"), axis=1)
    air = np.array([bool(m.get("motors_on")) and not m.get("on_palm") for m in truth.messages])
    return round(float(v[air].max()), 2) if air.any() else 0.0


CUT_DROP_M = 0.05  # a palm touchdown stops the motors 1–2 cm up, on purpose: not a fall
PALM_REST_TOL_M = 0.02  # --lockstep: this far below the palm marker, a drone still rests on it


def falls(m: dict[str, Any]) -> list[list[float]]:
    """The motor cuts that dropped the drone more than CUT_DROP_M ([t, height, drop])."""
    return [c for c in m.get("motor_cuts_in_air") or [] if len(c) < 3 or c[2] > CUT_DROP_M]


def ending(m: dict[str, Any]) -> str:
    if m.get("landed"):
        return "palm"
    if falls(m):
        return "cut"
    if m.get("start_refused"):
        return "refused"  # never took off: the daemon named why (`start_refused`)
    down = ("idle", "landed", "failsafe", "estop", "halted")
    return "down" if m.get("final_state") in down else "?"


def row(ms: list[dict[str, Any]]) -> dict[str, Any]:
    def count(kind: str) -> int:
        return sum(any(v["kind"] == kind for v in m.get("violations") or []) for m in ms)

    ends: dict[str, int] = {}
    verdicts = {"passed": 0, "FAILED": 0, "INVALID": 0, "error": 0}
    failed: dict[str, int] = {}
    for m in ms:
        if "error" in m:
            verdicts["error"] += 1
            continue
        e = ending(m)
        ends[e] = ends.get(e, 0) + 1
        v = str(m.get("verdict", "?")).split(":")[0]
        verdicts[v] = verdicts.get(v, 0) + 1
        for k in m.get("failed") or []:
            failed[k] = failed.get(k, 0) + 1
    ok = [m for m in ms if "error" not in m]
    return {
        "n": len(ms),
        "speed": count("speed"),
        "keep_out": count("keep_out"),
        "fence": count("fence"),
        "cuts_in_air": sum(bool(falls(m)) for m in ok),
        "peak_speed": max((m.get("true_peak_mps") or 0 for m in ok), default=None),
        "ends": ends,
        "verdicts": {k: v for k, v in verdicts.items() if v},
        "failed": failed,
        "lag_max_ms": max((1000 * (m.get("world_lag_max_s") or 0) for m in ok), default=None),
        "view_lag_ms": max((1000 * (m.get("view_lag_p95_s") or 0) for m in ok), default=None),
    }


def commit() -> str:
    r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                       cwd=ROOT)  # fmt: skip
    return r.stdout.strip() or "?"


def read_rows(path: Path) -> list[dict[str, Any]]:
    """The flights already flown (one JSON object a line; a torn last line is dropped)."""
    rows = []
    with contextlib.suppress(FileNotFoundError):
        for line in path.read_text().splitlines():
            with contextlib.suppress(json.JSONDecodeError):
                rows.append(json.loads(line))
    return rows


def print_table(rows: list[dict[str, Any]]) -> None:
    results = []
    for case in CASES:
        for backend in dict.fromkeys(r["backend"] for r in rows):
            ms = [r for r in rows if r["case"] == case and r["backend"] == backend]
            if ms:
                results.append({"case": case, "backend": backend, **row(ms)})
    cols = "case            backend    n speed keep-out fence cuts peak m/s lag ms view ms"
    print(cols + " ends verdicts")
    for r in results:
        print(
            f"{r['case']:<16} {r['backend']:<10} {r['n']:>2} {r['speed']:>6} {r['keep_out']:>8} "
            f"{r['fence']:>5} {r['cuts_in_air']:>4} {r['peak_speed'] or 0:>8.2f} "
            f"{r['lag_max_ms'] or 0:>6.0f} {r['view_lag_ms'] or 0:>7.0f} "
            f"{r['ends']} {r['verdicts']} {r['failed'] or ''}"
        )
    commits = sorted({str(r.get("commit", "?")) for r in rows})
    loads = [r["load_1min"] for r in rows if r.get("load_1min") is not None]
    print(f"\n{len(rows)} flights, commit(s) {', '.join(commits)}"
          + (f", load average (1 min) at their start {min(loads):.1f}–{max(loads):.1f}"
             if loads else ""))  # fmt: skip


def realtime(args: argparse.Namespace) -> None:
    cases = list(CASES) if args.cases == "all" else args.cases.split(",")
    backends = args.backends.split(",")
    if args.resume and not args.out:
        raise SystemExit("stress.py: --resume needs --out (the directory of the earlier run)")
    base = Path(args.out or tempfile.mkdtemp(prefix="falconryd-stress-"))
    base.mkdir(parents=True, exist_ok=True)
    store = base / "flights.jsonl"
    if store.exists() and not args.resume:
        raise SystemExit(f"stress.py: {store} exists: --resume to go on with it, or a new --out")
    rows = read_rows(store)
    done = {(r["case"], r["backend"], r["seed"]) for r in rows}
    # Seed by seed across every case and backend: a run cut short leaves a balanced table.
    todo = [(c, b, args.first_seed + k) for k in range(args.flights) for c in cases
            for b in backends if (c, b, args.first_seed + k) not in done]  # fmt: skip
    print(f"stress: {len(todo)} flights to fly ({len(done)} already in {store}), commit {commit()}",
          flush=True)  # fmt: skip
    here = commit()
    with store.open("a") as f:
        for i, (case, backend, seed) in enumerate(todo, 1):
            flight_dir = base / f"{case}-{backend}-s{seed}"
            load = os.getloadavg()[0]
            m = fly(case, backend, seed, flight_dir)
            m.update(commit=here, load_1min=round(load, 2))
            # Every flight on disk as soon as it is flown: an interrupted run loses nothing.
            f.write(json.dumps(m) + "\n")
            f.flush()
            rows.append(m)
            if args.keep == "failed" and "error" not in m and m.get("verdict") == "passed":
                shutil.rmtree(flight_dir, ignore_errors=True)  # the row keeps its figures
            print(f"[{i}/{len(todo)}] " + json.dumps({k: m.get(k) for k in (
                "case", "backend", "seed", "verdict", "error", "true_peak_mps",
                "world_lag_max_s", "view_lag_p95_s", "motor_cuts_in_air", "final_state",
                "start_refused",
            )}), flush=True)  # fmt: skip
    print()
    print_table([r for r in rows if r["case"] in cases and r["backend"] in backends])
    (base / "stress.json").write_text(json.dumps(rows, indent=1))
    print(f"\nflights kept in {base}")


def degraded_scenario() -> Any:
    """palm-landing + 30 % radio loss and +40 ms radio latency for 10 s from 9 s."""
    import copy

    from falconryd.sim.scenarios import build_scenario, load_scenario

    raw = copy.deepcopy(load_scenario("palm-landing").raw)
    raw["name"] = "palm-landing-degraded-radio"
    raw["faults"] = [
        {"kind": "packet_loss", "link": "radio", "rate": 0.3, "t": 9.0, "duration_s": 10.0},
        {"kind": "link_latency", "link": "radio", "extra_s": 0.04, "t": 9.0, "duration_s": 10.0},
    ]
    raw["expect"] = {"no_violations": True, "no_lock": True, "stays_in_fence": True}
    return build_scenario(raw, "bench/stress.py")


def lockstep(args: argparse.Namespace) -> None:
    import numpy as np

    from falconryd.flightlog.reader import load_log
    from falconryd.sim.lockstep import Lockstep

    sc = degraded_scenario()
    log = Path(tempfile.mkdtemp(prefix="falconryd-stress-")) / "f.mcap"
    for backend in args.backends.split(","):
        locked, cut, bad, floor_approach, not_taken = [], [], {}, [], []
        t0 = time.monotonic()
        for seed in range(args.seeds):
            run = Lockstep(sc, seed=seed, backend=backend, log_path=log)  # type: ignore[arg-type]
            r = run.run()
            f = run.world.flapper
            tr = load_log(log).channel("/truth")
            on = np.array([bool(m["motors_on"]) for m in tr.messages])
            p, hand = tr.vec("drone"), tr.vec("palm")
            z = p[:, 2]
            # what it falls onto: the palm when over it (a touchdown stops the motors 1–2 cm
            # above it, on purpose), else the floor
            # (resting on a palm that moves, the drone's origin can sit a few mm below the
            # palm marker's height: still on it, no fall)
            over = np.hypot(*(p[:, :2] - hand[:, :2]).T) <= 0.1
            on_or_over = over & (z >= hand[:, 2] - PALM_REST_TOL_M)
            drop = np.where(on_or_over, np.maximum(z - hand[:, 2], 0.0), z)
            stops = np.nonzero(on[:-1] & ~on[1:])[0] + 1
            in_air = [(round(float(tr.t[i]), 2), round(float(z[i]), 2), round(float(drop[i]), 3))
                      for i in stops if drop[i] > CUT_DROP_M]  # fmt: skip
            if f.locked:
                locked.append((seed, round(float(f.pz), 2), f.events[-1:] or None))
            if in_air:
                cut.append((seed, in_air))
            if r.final_state == "approach" and not f.flying:
                floor_approach.append(seed)
            judged = [e for e in run.events if e.get("intervention") == "land_not_taken"]
            if judged:  # a land judged not taken: sent again, or the daemon's own descent
                not_taken.append((seed, len(judged)))
            for k, ok in r.checks.items():
                if not ok:
                    bad.setdefault(k, []).append(seed)
        wall = time.monotonic() - t0
        print(
            f"{backend}: {args.seeds} seeds, 30 % loss + 40 ms for 10 s mid-approach "
            f"({wall:.0f} s wall)\n  locked: {len(locked)} {locked}\n"
            f"  motors cut in the air: {len(cut)} {cut}\n"
            f"  daemon in approach with the drone down: {floor_approach}\n"
            f"  lands judged not taken (seed, events): {not_taken}\n"
            f"  failed checks: {bad or 'none'}",
            flush=True,
        )


def main() -> None:
    # SIGTERM unwinds (the flight under way is stopped cleanly, its world and daemon with it)
    signal.signal(signal.SIGTERM, lambda signum, _frame: sys.exit(128 + signum))
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--flights", type=int, default=3, help="flights per case and backend")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--backends", default="crazyradio,mavlink")
    ap.add_argument("--cases", default="all", help=f"comma-separated, of: {', '.join(CASES)}")
    ap.add_argument("--out", help="where to keep the flights (flights.jsonl: one row a flight)")
    ap.add_argument("--resume", action="store_true", help="go on with --out's flights.jsonl")
    ap.add_argument(
        "--keep",
        choices=("failed", "all"),
        default="failed",
        help="flight directories to keep: those not passed (default), or all",
    )
    ap.add_argument("--table", action="store_true", help="print --out's table; fly nothing")
    ap.add_argument("--lockstep", action="store_true", help="the lockstep radio battery instead")
    ap.add_argument("--seeds", type=int, default=50, help="--lockstep: seeds per backend")
    args = ap.parse_args()
    if args.lockstep:
        lockstep(args)
    elif args.table:
        if not args.out:
            ap.error("--table needs --out")
        print_table(read_rows(Path(args.out) / "flights.jsonl"))
    else:
        unknown = [c for c in args.cases.split(",") if c not in CASES and args.cases != "all"]
        if unknown:
            ap.error(f"unknown case(s) {', '.join(unknown)}; known: {', '.join(CASES)}")
        realtime(args)


if __name__ == "__main__":
    main()
