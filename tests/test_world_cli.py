"""`falconryd world` as a user runs it: what it says about ports in use and when it quits."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.wallclock  # at SCHED_FIFO where allowed (conftest.py)

ROOT = Path(__file__).resolve().parents[1]
WORLD = [sys.executable, "-m", "falconryd", "world"]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(*args: str) -> tuple[subprocess.Popen[str], dict]:
    p = subprocess.Popen(
        [*WORLD, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT
    )
    assert p.stdout is not None
    line = p.stdout.readline()  # blocks until ready (or the process ends)
    if not line:
        p.kill()
        raise AssertionError(f"world did not start: {p.communicate(timeout=10)[1][-2000:]}")
    return p, json.loads(line)


def _one_line(stderr: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in stderr, stderr[-2000:]
    return lines[0]


def test_a_second_world_on_the_same_port_is_one_clear_line_and_the_first_says_why_it_quit():
    port = _free_port()
    first, ready = _start("--natnet-port", str(port), "--crtp-port", "0", "--mavlink-port", "0")
    try:
        # the default: the scenario's 45 s + 30 s, announced
        assert ready["scenario_duration_s"] == 45.0 and ready["duration_s"] == 75.0
        r = subprocess.run(
            [*WORLD, "--natnet-port", str(port), "--crtp-port", "0", "--mavlink-port", "0"],
            capture_output=True, text=True, timeout=120, cwd=ROOT,
        )  # fmt: skip
        assert r.returncode == 2 and r.stdout == ""
        line = _one_line(r.stderr)
        assert line.startswith(f"falconryd: cannot listen for NatNet on 127.0.0.1:{port}")
        assert "already in use" in line and "--natnet-port" in line
    finally:
        first.send_signal(signal.SIGTERM)
        _, err = first.communicate(timeout=60)
    assert first.returncode == 0
    assert "will quit at 75 s (the scenario's end + 30 s; --duration 0 runs until stopped" in err
    assert err.strip().splitlines()[-1].endswith(": SIGTERM")


def test_a_crtp_port_in_use_is_named_too() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        busy = taken.getsockname()[1]
        r = subprocess.run(
            [*WORLD, "--natnet-port", "0", "--crtp-port", str(busy), "--mavlink-port", "0"],
            capture_output=True, text=True, timeout=120, cwd=ROOT,
        )  # fmt: skip
    assert r.returncode == 2
    line = _one_line(r.stderr)
    assert f"cannot listen for CRTP on 127.0.0.1:{busy}" in line and "--crtp-port" in line


def test_duration_is_honoured_and_said() -> None:
    p, ready = _start("--duration", "2", "--natnet-port", "0", "--crtp-port", "0",
                      "--mavlink-port", "0")  # fmt: skip
    _, err = p.communicate(timeout=120)  # quits by itself
    assert p.returncode == 0
    assert ready["duration_s"] == 2.0 and ready["scenario_duration_s"] == 45.0
    assert "will quit at 2 s (--duration 2;" in err
    last = err.strip().splitlines()[-1]
    assert last.startswith("world: quit at ") and last.endswith(": --duration 2")
    assert 2.0 <= float(last.split("quit at ")[1].split(" s")[0]) < 60.0


def test_duration_zero_runs_until_stopped_and_negative_is_refused() -> None:
    p, ready = _start("--duration", "0", "--natnet-port", "0", "--crtp-port", "0",
                      "--mavlink-port", "0")  # fmt: skip
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert ready["duration_s"] is None and "running until stopped" in err
    assert p.returncode == 0 and err.strip().endswith(": SIGINT")
    r = subprocess.run([*WORLD, "--duration", "-1"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "duration -1 must be ≥ 0" in r.stderr
    assert "Traceback" not in r.stderr
