"""End-to-end latency in the running daemon: NatNet datagram in → setpoint / pose datagram out.

    python3 bench/e2e_latency.py [--backend crazyradio|mavlink|both] [--runs 1] [--seed 0]

Each run is `falconryd sim` (the real world process — fake Motive over
NatNet/UDP, the drone over CRTP or MAVLink/UDP — and the real daemon
`falconryd run --config ...`, as separate processes on loopback) flying the
palm-landing scenario, with `FALCONRYD_LATENCY_TRACE` set so the daemon
writes a record per traced output (see falconryd/latency_trace.py).

What is measured, per record, on CLOCK_MONOTONIC in the daemon:

* arrival: the NatNet datagram reached the receiver (`datagram_received`);
* sent: the datagram left the backend — CRTP: cflib's `Crazyflie.send_packet`
  returned in our sender thread (for `udp://`, cflib's `socket.send`);
  MAVLink: `transport.sendto` returned.

pose      latency = sent − arrival of the frame the pose came from (every
          forwarded pose: CRTP 100 Hz, MAVLink 50 Hz, decimated from 120 Hz).
setpoint  "the setpoint that used a frame" is the first setpoint sent after the
          frame was ingested; latency = sent − arrival of the newest frame
          ingested before that setpoint was computed. The stream is periodic
          (50 Hz) and mocap is 120 Hz, so this includes the wait from the
          frame's arrival to the next stream tick (0 … one frame period, 8.3 ms).

Stages (to see where the time goes):  wait = start − arrival (setpoint:
until the stream tick fired; pose: until the frame consumer took the frame),
compute = call − start (Core.setpoint / Core.on_frame: tracker, pilot, planner,
flight log), send = sent − call (encode, hand-over to the sender thread, the
socket). `daemon` = sent − start is what the daemon adds once it starts.
Goal (issue 6): setpoint p99 ≤ 2 ms. The machine's load average is printed:
other processes on the same cores show up in the tails.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from falconryd.latency_trace import ENV, load

STAGES = ("total", "wait", "compute", "send", "daemon")


def fly(backend: str, seed: int, work: Path) -> tuple[dict[str, np.ndarray], dict]:
    """One real-time palm landing with the trace on; (trace rows, sim result)."""
    trace = work / f"trace-{backend}-s{seed}.csv"
    out = work / f"run-{backend}-s{seed}"
    trace.unlink(missing_ok=True)  # the trace appends
    r = subprocess.run(
        [
            sys.executable, "-m", "falconryd", "sim", "--backend", backend, "--seed", str(seed),
            "--out", str(out), "--json", "--no-plots",
        ],
        capture_output=True, text=True, timeout=300, env={**os.environ, ENV: str(trace)},
    )  # fmt: skip
    try:  # a flight that did not land still measured the daemon: keep it, say so
        result = json.loads(r.stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        tail = (out / "daemon.log").read_text()[-2000:] if (out / "daemon.log").exists() else ""
        raise SystemExit(f"falconryd sim ({backend}) failed:\n{r.stderr[-2000:]}\n{tail}") from None
    return load(trace), result


def stages_us(rows: np.ndarray) -> dict[str, np.ndarray]:
    arrival, sent, start, call = rows.T.astype(np.float64)
    return {
        "total": (sent - arrival) / 1e3,
        "wait": (start - arrival) / 1e3,
        "compute": (call - start) / 1e3,
        "send": (sent - call) / 1e3,
        "daemon": (sent - start) / 1e3,
    }


def summary(v: np.ndarray) -> tuple[float, float, float]:
    return float(np.percentile(v, 50)), float(np.percentile(v, 99)), float(v.max())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backend", choices=("crazyradio", "mavlink", "both"), default="both")
    ap.add_argument("--runs", type=int, default=1, help="flights per backend (seeds seed…)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", metavar="DIR", help="keep traces and flight logs here")
    args = ap.parse_args()
    backends = ("crazyradio", "mavlink") if args.backend == "both" else (args.backend,)
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="falconryd-e2e-"))
    work.mkdir(parents=True, exist_ok=True)
    load0 = os.getloadavg()[0]
    table: list[tuple[str, str, str, int, tuple[float, float, float]]] = []
    for backend in backends:
        rows: dict[str, list[np.ndarray]] = {"setpoint": [], "pose": []}
        landed = []
        for k in range(args.runs):
            trace, result = fly(backend, args.seed + k, work)
            landed.append(bool(result.get("landed")))
            for kind in rows:
                rows[kind].append(trace[kind])
        for kind in ("setpoint", "pose"):
            data = np.concatenate(rows[kind])
            st = stages_us(data)
            for stage in STAGES:
                table.append((backend, kind, stage, len(data), summary(st[stage])))
        print(f"{backend}: {args.runs} flight(s), landed {sum(landed)}/{len(landed)}", flush=True)
    load1 = os.getloadavg()[0]
    print(f"\nload average (1 min) before {load0:.2f}, after {load1:.2f}; {os.cpu_count()} CPUs")
    print(f"traces: {work}\n")
    print(f"{'backend':<11} {'path':<9} {'stage':<8} {'n':>6} {'p50 µs':>9} {'p99 µs':>9} "
          f"{'max µs':>9}")  # fmt: skip
    for backend, kind, stage, n, (p50, p99, mx) in table:
        print(f"{backend:<11} {kind:<9} {stage:<8} {n:>6} {p50:>9.0f} {p99:>9.0f} {mx:>9.0f}")
    for backend in backends:
        p99 = next(s[1] for b, k, st, _, s in table if (b, k, st) == (backend, "setpoint", "total"))
        verdict = "met" if p99 <= 2000 else "MISSED"
        print(f"goal setpoint p99 ≤ 2 ms, {backend}: {verdict} ({p99 / 1e3:.2f} ms)")


if __name__ == "__main__":
    main()
