"""Key → daemon e-stop latency of `falconryd console` (python3 bench/console_estop.py).

Starts the simulated room (`falconryd world`, palm-landing) and `falconryd run`
against it, runs `falconryd console` in a private tmux server, and N times:
presses space (tmux send-keys), waits for the daemon's ESTOP, then `reset`
through the control socket. The latency is from just before `tmux send-keys`
to the daemon's own time stamp of the ESTOP state event (the daemon's clock
is CLOCK_MONOTONIC, as this process's), so it includes tmux delivering the
key (a `tmux send-keys` process: tens of ms on a loaded machine), curses
reading it, the control-socket round trip and the daemon's handling. It also
reads, from the screen, the console's own figure for each press: key read →
the daemon's reply to the e-stop request (the e-stop is done before the reply).
The drone is on the ground (IDLE → ESTOP): the path of the key is the same in
flight.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np
import yaml

from falconryd.control import request
from falconryd.sim.runner import free_udp_port


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=20)
    args = ap.parse_args()
    if shutil.which("tmux") is None:
        raise SystemExit("tmux is needed (apt-get install tmux)")
    work = Path(tempfile.mkdtemp(prefix="falconryd-estop-"))
    natnet, crtp, mav = free_udp_port(pair=True), free_udp_port(), free_udp_port()
    world = subprocess.Popen(
        [sys.executable, "-m", "falconryd", "world", "--scenario", "palm-landing",
         "--natnet-port", str(natnet), "--crtp-port", str(crtp), "--mavlink-port", str(mav),
         "--duration", "600"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    ready = json.loads(world.stdout.readline())
    sock = work / "control.sock"
    cfg = {
        "mocap": {"server_address": "127.0.0.1", "command_port": natnet, "multicast": False,
                  "up_axis": "y", "local_interface": "127.0.0.1",
                  "data_port": natnet + 1},
        "radio": {"uri": f"udp://127.0.0.1:{ready['crtp'][1]}"},
        "daemon": {"control_socket": str(sock), "flightlog_dir": str(work / "flights")},
    }  # fmt: skip
    (work / "cfg.yaml").write_text(yaml.safe_dump(cfg))
    daemon = subprocess.Popen(
        [sys.executable, "-m", "falconryd", "run", "--config", str(work / "cfg.yaml")],
        stdout=subprocess.DEVNULL, stderr=open(work / "daemon.log", "w"),  # noqa: SIM115
    )  # fmt: skip
    name = f"falconryd-bench-{uuid.uuid4().hex[:8]}"

    def tmux(*a: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(["tmux", "-L", name, *a], capture_output=True, text=True)

    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if request(sock, "status")["result"]["daemon"]["ready"]:
                    break
            except Exception:
                pass
            time.sleep(0.2)
        else:
            raise SystemExit(f"daemon not ready; see {work / 'daemon.log'}")
        console = f"{sys.executable} -m falconryd console --socket {sock}"
        tmux("new-session", "-d", "-x", "120", "-y", "40", console)
        while "STATE  IDLE" not in tmux("capture-pane", "-p").stdout:
            time.sleep(0.1)
        lat: list[float] = []
        rtt: list[float] = []
        for _ in range(args.trials):
            t0 = time.monotonic()
            tmux("send-keys", "Space")
            ev = None
            while ev is None and time.monotonic() - t0 < 5.0:
                st = request(sock, "status")["result"]
                ev = next(
                    (e for e in st["recent_events"] if e.get("kind") == "state"
                     and e.get("state") == "estop" and e["t"] >= t0), None,
                )  # fmt: skip
                time.sleep(0.005)
            if ev is None:
                raise SystemExit("no e-stop within 5 s")
            lat.append(ev["t"] - t0)
            for _ in range(50):  # the console's own figure: key read → the daemon's reply
                m = re.search(r"daemon answered in ([0-9.]+) ms", tmux("capture-pane", "-p").stdout)
                if m and float(m.group(1)) not in rtt[-1:]:
                    rtt.append(float(m.group(1)))
                    break
                time.sleep(0.02)
            request(sock, "reset")
            time.sleep(0.3)
        ms = np.array(lat) * 1e3
        print(
            f"key → daemon ESTOP over {len(ms)} presses: p50 {np.median(ms):.1f} ms, "
            f"p90 {np.percentile(ms, 90):.1f} ms, max {ms.max():.1f} ms, min {ms.min():.1f} ms"
        )
        t = time.perf_counter()
        subprocess.run(["tmux", "-L", name, "display-message", "-p", "x"], capture_output=True)
        one_ms = (time.perf_counter() - t) * 1e3
        print(f"(one `tmux` client call, part of each figure: {one_ms:.1f} ms)")
        r = np.array(rtt)
        print(
            f"console: key read → daemon's e-stop reply over {len(r)} presses: "
            f"p50 {np.median(r):.1f} ms, p90 {np.percentile(r, 90):.1f} ms, max {r.max():.1f} ms"
        )
    finally:
        tmux("kill-server")
        daemon.terminate()
        daemon.wait(20)
        world.terminate()
        world.wait(10)


if __name__ == "__main__":
    main()
