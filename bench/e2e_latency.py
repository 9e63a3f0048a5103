"""End-to-end latency in the running daemon: NatNet datagram in → setpoint / pose datagram out.

    python3 bench/e2e_latency.py [--backend crazyradio|mavlink|both] [--trigger timer|frame]
                                 [--runs 1] [--seed 0] [--keep DIR]

Each run starts the real world process (`python -m falconryd world`: fake
Motive over NatNet/UDP, the drone over CRTP and MAVLink/UDP) and the real
daemon (`python -m falconryd run --config ...`) as separate processes on
loopback, with the configuration `falconryd sim` would write (plus
`daemon.setpoint_trigger`) and `FALCONRYD_LATENCY_TRACE` set, and flies the
palm-landing scenario as `falconryd sim` does (start at the scenario's time,
until two seconds on the palm). The daemon writes one record per traced
output (falconryd/latency_trace.py).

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
          (50 Hz) and mocap is 120 Hz, so with `--trigger timer` this includes
          the wait from the frame's arrival to the next stream tick (0 … one
          frame period, 8.3 ms); with `--trigger frame` the setpoint is computed
          right after the frame that makes it due.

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
import contextlib
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from falconryd.latency_trace import ENV, load

STAGES = ("total", "wait", "compute", "send", "daemon")


def fly(
    backend: str, seed: int, work: Path, trigger: str, fifo: int = 0
) -> tuple[dict[str, np.ndarray], bool]:
    """One real-time palm landing with the trace on: world and daemon processes, driven as
    `falconryd sim` drives them (start at the scenario's time, watch status); (trace, landed)."""
    from falconryd.control import request
    from falconryd.errors import FalconrydError
    from falconryd.sim.runner import (
        daemon_config,
        daemon_status,
        free_udp_port,
        read_ready,
        status_body,
        stop_process,
    )
    from falconryd.sim.scenarios import load_scenario

    sc = load_scenario("palm-landing").resolve(seed)
    tag = f"{backend}-{trigger}-s{seed}" + (f"-fifo{fifo}" if fifo else "")
    trace = work / f"trace-{tag}.csv"
    trace.unlink(missing_ok=True)  # the trace appends
    run = work / tag
    run.mkdir(parents=True, exist_ok=True)
    world = subprocess.Popen(
        [
            sys.executable, "-m", "falconryd", "world", "--scenario", "palm-landing",
            "--seed", str(seed), "--natnet-port", str(free_udp_port(pair=True)),
            "--crtp-port", str(free_udp_port()), "--mavlink-port", str(free_udp_port()),
        ],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    daemon = None
    landed = False
    try:
        ready = read_ready(world, 30.0)
        cfg = daemon_config(sc, ready, backend, "smooth", run)
        cfg["daemon"]["setpoint_trigger"] = trigger
        (run / "falconryd.yaml").write_text(yaml.safe_dump(cfg))
        with (run / "daemon.log").open("w") as log:
            rt = ["chrt", "-f", str(fifo)] if fifo else []  # SCHED_FIFO: needs CAP_SYS_NICE
            cfg_path = str(run / "falconryd.yaml")
            cmd = [sys.executable, "-m", "falconryd", "run", "--config", cfg_path]
            daemon = subprocess.Popen(
                [*rt, *cmd],
                stdout=log, stderr=subprocess.STDOUT, env={**os.environ, ENV: str(trace)},
            )  # fmt: skip
        sock = run / "control.sock"
        t0 = float(ready["t0_monotonic"])
        started, landed_since = False, None
        while (t := time.monotonic() - t0) < sc.duration_s and daemon.poll() is None:
            if not started and t >= sc.operator.start_s:
                with contextlib.suppress(FalconrydError):
                    started = bool(request(sock, "start", timeout_s=5.0).get("ok"))
            if status_body(daemon_status(sock)).get("state") == "landed_on_palm":
                landed_since = t if landed_since is None else landed_since
                if t - landed_since >= 2.0:
                    landed = True
                    break
            time.sleep(0.1)
    finally:
        if daemon is not None:
            stop_process(daemon, 30.0)
        stop_process(world, 10.0)
    if not trace.exists():
        raise SystemExit(f"no latency trace from the daemon; see {run / 'daemon.log'}")
    return load(trace), landed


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
    ap.add_argument(
        "--trigger", choices=("timer", "frame"), default="timer", help="daemon.setpoint_trigger"
    )
    ap.add_argument(
        "--fifo",
        type=int,
        default=0,
        metavar="PRIO",
        help="run the daemon under SCHED_FIFO at PRIO (chrt; systemd: CPUSchedulingPolicy=fifo)",
    )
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
            trace, ok = fly(backend, args.seed + k, work, args.trigger, args.fifo)
            landed.append(ok)
            for kind in rows:
                rows[kind].append(trace[kind])
        for kind in ("setpoint", "pose"):
            data = np.concatenate(rows[kind])
            st = stages_us(data)
            for stage in STAGES:
                table.append((backend, kind, stage, len(data), summary(st[stage])))
        print(
            f"{backend} ({args.trigger}{', fifo' if args.fifo else ''}): {args.runs} flight(s), "
            f"on the palm {sum(landed)}/{len(landed)}",
            flush=True,
        )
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
