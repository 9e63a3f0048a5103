"""`falconryd sim` end to end, in real time: world and daemon as real processes on loopback.

The world process stands in for Motive (real NatNet over UDP) and for the drone
(real CRTP for cflib's udp:// driver, real MAVLink 2); the daemon is the one
systemd would run. The driver sends `start` over the control socket and the
flight must end on the palm.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.wallclock  # at SCHED_FIFO where allowed (conftest.py)


@pytest.mark.realtime
@pytest.mark.parametrize("backend", ["crazyradio", "mavlink", "mavlink-signed"])
def test_sim_lands_on_the_palm(backend: str, tmp_path: Path) -> None:
    out = tmp_path / "run"
    extra = []
    # Signed: the world's vehicle drops unsigned packets and the daemon's link accepts only
    # signed ones (no unsigned exceptions), so a landing means both sides signed every packet.
    if backend == "mavlink-signed":
        key = tmp_path / "mavlink.key"
        key.write_text(bytes(range(32)).hex())
        backend, extra = "mavlink", ["--mavlink-signing-key", str(key)]
    # Its own short TMPDIR (the daemon's control socket lives there: AF_UNIX paths are short),
    # to see the run's scratch directory removed at the end.
    scratch = Path(tempfile.mkdtemp(prefix="e2e-"))
    try:
        r = subprocess.run(
            [
                sys.executable, "-m", "falconryd", "sim", "--backend", backend, "--seed", "2",
                "--out", str(out), "--json", "--no-plots", *extra,
            ],
            capture_output=True, text=True, timeout=150, env={**os.environ, "TMPDIR": str(scratch)},
        )  # fmt: skip
        left = sorted(p.name for p in scratch.iterdir())
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    # The verdict first (stdout: which checks failed, whether the world lagged), then the logs.
    why = r.stdout[-2000:] + r.stderr[-3000:] + (out / "daemon.log").read_text()[-3000:]
    assert r.returncode == 0, why
    assert left == [], left  # nothing left behind in the temporary directory
    m = json.loads(r.stdout.strip().splitlines()[-1])
    assert m["not_ready_at_start"] is None and m["start_refused"] is None, why
    assert m["landed"] is True
    assert m["landing_error_m"] < 0.05
    assert m["daemon_exit"] == 0
    assert not [v for v in m["violations"] if v["kind"] == "keep_out"]
    assert Path(m["log"]).is_file()
    assert (out / "truth.mcap").is_file()
    # what the user reads: the run's scenario and seed; times from the world's zero (the
    # scenario's clock, as the live progress counts it), not the machine's monotonic clock
    assert (m["scenario"], m["seed"]) == ("palm-landing", 2)
    assert 2.0 < m["approach_onset_s"] < m["touchdown_s"] < 45.0, m
    assert all(0.0 <= v["t"] <= 60.0 for v in m["violations"]), m["violations"]
    from falconryd.flightlog.reader import load_log

    run = load_log(m["log"]).run
    assert run["backend"] == backend  # a backend name; the URI in its own field
    assert run["uri"].startswith("udp://" if backend == "crazyradio" else "mavlink+udp://")


def test_sim_without_cflib_says_what_to_install(tmp_path: Path) -> None:
    # A shadow package on PYTHONPATH makes `import cflib` fail in every child process.
    shadow = tmp_path / "shadow" / "cflib"
    shadow.mkdir(parents=True)
    (shadow / "__init__.py").write_text(
        "raise ModuleNotFoundError(\"No module named 'cflib'\", name='cflib')\n"
    )
    env = {**os.environ, "PYTHONPATH": str(shadow.parent)}
    r = subprocess.run(
        [sys.executable, "-m", "falconryd", "sim", "--out", str(tmp_path / "run"), "--quiet"],
        capture_output=True, text=True, timeout=90, env=env,
    )  # fmt: skip
    assert r.returncode != 0
    assert "needs cflib" in r.stderr and "falconryd[crazyradio]" in r.stderr, r.stderr[-2000:]
    assert "Traceback" not in r.stderr


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(c) for c in text.split()]


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_sigterm_stops_the_world_and_the_daemon(tmp_path: Path) -> None:
    """A harness (bench/stress.py, a CI timeout) that stops `falconryd sim` must not leave its
    world and daemon running: SIGTERM unwinds the run as Ctrl-C does (Linux: reads /proc,
    as the systemd unit this project ships needs Linux anyway)."""
    import signal
    import time

    proc = subprocess.Popen(
        [sys.executable, "-m", "falconryd", "sim", "--out", str(tmp_path / "run"), "--no-plots"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 90  # generous: a loaded host starts both slowly
        kids: list[int] = []
        while len(kids) < 2 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
            kids = _children(proc.pid)
        assert len(kids) >= 2, (kids, proc.poll())  # the world and the daemon
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode != 0
    alive = [k for k in kids if _alive(k)]
    for k in alive:  # never leave them behind, even when the test fails
        os.kill(k, signal.SIGKILL)
    assert alive == []
