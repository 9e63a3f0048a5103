"""estop/land latency on the real daemon's control socket while clients flood it.

    python bench/control_flood.py [--flooders 2] [--probes 40]

Starts `falconryd world` and `falconryd run` as processes (as `falconryd sim`
does), takes off, then starts the issue's attack in separate processes: each
flooder pipelines 42,000 `status` lines and never reads. While they run, a
probe times `land` in flight once, then — on the ground — `estop` and `reset`
pairs, and `status`. Prints one JSON object (latencies in ms, daemon RSS before
and after, the control counters). The figure the issue asks for: `estop` and
`land` answered within 50 ms under any flood.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from falconryd.control import request  # noqa: E402
from falconryd.sim.runner import (  # noqa: E402
    daemon_config,
    daemon_status,
    free_udp_port,
    read_ready,
    status_body,
    stop_process,
)
from falconryd.sim.scenarios import load_scenario  # noqa: E402


def flood(path: str, lines: int, until: float) -> None:
    """Until `until` (monotonic): connect, pipeline `lines` statuses, never read; when the
    daemon drops us, again (a sustained attack, not one burst)."""
    while time.monotonic() < until:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            s.connect(path)
            s.settimeout(max(0.1, until - time.monotonic()))
            s.sendall(b'{"cmd": "status"}\n' * lines)
            while time.monotonic() < until:
                time.sleep(0.1)
        except OSError:
            pass  # dropped by the daemon: come back
        finally:
            s.close()


def timed(path: Path, cmd: str) -> tuple[float, bool]:
    t0 = time.perf_counter()
    resp = request(path, cmd, timeout_s=30)
    return (time.perf_counter() - t0) * 1e3, bool(resp.get("ok"))


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return -1


def summary(xs: list[float]) -> dict:
    xs = sorted(xs)
    if not xs:
        return {}
    return {
        "n": len(xs),
        "p50": round(xs[len(xs) // 2], 2),
        "p95": round(xs[int(len(xs) * 0.95)], 2),
        "max": round(xs[-1], 2),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flooders", type=int, default=2)
    ap.add_argument("--lines", type=int, default=42_000)
    ap.add_argument("--probes", type=int, default=40)
    a = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="falconryd-flood-"))
    sc = load_scenario("palm-landing").resolve(0)
    natnet = free_udp_port(pair=True)
    world = subprocess.Popen(
        [sys.executable, "-m", "falconryd", "world", "--natnet-port", str(natnet),
         "--crtp-port", str(free_udp_port()), "--mavlink-port", str(free_udp_port()),
         "--duration", "600"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    daemon = None
    try:
        ready = read_ready(world, 30)
        cfg = work / "falconryd.yaml"
        cfg.write_text(yaml.safe_dump(daemon_config(sc, ready, "crazyradio", "smooth", work)))
        sock = work / "control.sock"
        log = (work / "daemon.log").open("w")
        daemon = subprocess.Popen(
            [sys.executable, "-m", "falconryd", "run", "--config", str(cfg)],
            stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        while not status_body(daemon_status(sock)).get("daemon", {}).get("ready"):
            time.sleep(0.2)
        # Baseline, nothing flooding: `status` now; `estop` only after the flight (the
        # simulated drone, as the firmware, stays locked after an emergency stop until
        # it is power-cycled, and `start` is then refused).
        base_status = []
        for _ in range(20):
            base_status.append(timed(sock, "status")[0])
            time.sleep(0.05)
        while True:  # the pre-flight checklist passes once the estimator has converged
            started = request(sock, "start")
            if started["ok"]:
                break
            time.sleep(0.5)
        while status_body(daemon_status(sock)).get("state") not in ("stay", "approach"):
            time.sleep(0.2)
        rss0 = rss_kb(daemon.pid)

        def attack(seconds: float) -> list[mp.Process]:
            until = time.monotonic() + seconds
            procs = [
                mp.Process(target=flood, args=(str(sock), a.lines, until))
                for _ in range(a.flooders)
            ]
            for p in procs:
                p.start()
            time.sleep(0.5)  # the floods are in
            return procs

        procs = attack(6.0)
        status_ms = [timed(sock, "status")[0] for _ in range(10)]
        land_ms, land_ok = timed(sock, "land")
        for p in procs:
            p.join(15)
        while status_body(daemon_status(sock)).get("state") != "idle":
            time.sleep(0.2)
        flying_state = "landed in place"
        base_estop = []
        for _ in range(20):
            base_estop.append(timed(sock, "estop")[0])
            timed(sock, "reset")
            time.sleep(0.05)
        procs = attack(a.probes * 0.15 + 2.0)  # sustained for the whole probe
        estop_ms, reset_ms = [], []
        for _ in range(a.probes):
            estop_ms.append(timed(sock, "estop")[0])
            reset_ms.append(timed(sock, "reset")[0])
            time.sleep(0.05)
        st = status_body(daemon_status(sock))
        rss1 = rss_kb(daemon.pid)
        for p in procs:
            p.join(15)
        out = {
            "flooders": a.flooders,
            "lines_each": a.lines,
            "land_in_flight_ms": round(land_ms, 2),
            "land_ok": land_ok,
            "after_land": flying_state,
            "baseline_no_flood": {
                "estop_ms": summary(base_estop),
                "status_ms": summary(base_status),
            },
            "estop_ms": summary(estop_ms),
            "reset_ms": summary(reset_ms),
            "status_ms": summary(status_ms),
            "rss_kb": {"before": rss0, "after": rss1},
            "control": st.get("daemon", {}).get("control"),
            "tick": {k: st.get("daemon", {}).get("tick", {}).get(k) for k in ("ticks", "overruns")},
        }
        print(json.dumps(out, indent=2))
    finally:
        if daemon is not None:
            stop_process(daemon, 30)
        stop_process(world, 10)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
