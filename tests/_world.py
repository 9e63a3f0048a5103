"""Start `falconryd world` as a real process on free loopback ports, for the wall-clock tests.

A free port picked here can be taken by another process (the other xdist worker, a daemon's
ephemeral socket) before the world binds it; the world then exits with one sentence saying
so. That race is the test machine's, not the world's: pick new ports and try again. Any
other early exit is a failure, with the world's own words in the message.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from falconryd.sim.runner import free_udp_port

ROOT = Path(__file__).resolve().parents[1]
ATTEMPTS = 4


def world_ports() -> tuple[int, int, int]:
    """NatNet command port (its data port is the next one), CRTP port, MAVLink port: all
    distinct and free right now."""
    while True:
        natnet = free_udp_port(pair=True)
        crtp, mav = free_udp_port(), free_udp_port()
        if len({natnet, natnet + 1, crtp, mav}) == 4:
            return natnet, crtp, mav


def spawn_world(
    *extra: str,
    ports: tuple[int, int, int] | None = None,
    duration_s: float = 300.0,
    log_path: Path | None = None,
) -> tuple[subprocess.Popen[str], dict, tuple[int, int, int]]:
    """`falconryd world` with `extra` arguments (a scenario by default): the process, its
    ready line and its ports. With `ports` given (a power cycle on the same ports), a port
    in use is not retried elsewhere. The world's log (stderr) goes to `log_path`, appended
    (a temporary file by default): what the simulated drone did is there after a failure."""
    if not any(a.startswith("--scenario") for a in extra):
        extra = ("--scenario", "palm-landing", *extra)
    for attempt in range(ATTEMPTS):
        natnet, crtp, mav = ports or world_ports()
        err_file = open(log_path, "a+") if log_path else tempfile.TemporaryFile(mode="w+")  # noqa: SIM115
        with err_file as err:  # the child keeps its own descriptor
            proc = subprocess.Popen(
                [sys.executable, "-m", "falconryd", "world", *extra,
                 "--natnet-port", str(natnet), "--crtp-port", str(crtp),
                 "--mavlink-port", str(mav), "--duration", f"{duration_s:g}"],
                stdout=subprocess.PIPE, stderr=err, text=True, cwd=ROOT,
            )  # fmt: skip
            assert proc.stdout is not None
            line = proc.stdout.readline()  # blocks until ready, or until the process ends
            if line:
                return proc, json.loads(line), (natnet, crtp, mav)
            proc.wait(10)
            err.seek(0)
            said = err.read()[-4000:]
        if "already in use" in said and ports is None and attempt + 1 < ATTEMPTS:
            continue
        pytest.fail(f"the world process did not start (exit {proc.returncode}): {said[-2000:]}")
    raise AssertionError("unreachable")
