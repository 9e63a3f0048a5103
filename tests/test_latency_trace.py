"""The daemon's latency trace (FALCONRYD_LATENCY_TRACE): off by default; when on, a real run of
world + daemon processes writes well-formed (arrival_ns, kind, sent_ns, start_ns, call_ns) records
for the poses it forwards and the setpoints it streams, on both backends."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from falconryd.control import request
from falconryd.errors import FalconrydError
from falconryd.latency_trace import ENV, HEADER, LatencyTrace, from_env, load
from falconryd.sim.runner import daemon_config, free_udp_port, read_ready
from falconryd.sim.scenarios import load_scenario

pytestmark = pytest.mark.wallclock  # at SCHED_FIFO where allowed (conftest.py)

ROOT = Path(__file__).resolve().parents[1]


def test_off_by_default(monkeypatch):
    monkeypatch.delenv(ENV, raising=False)
    assert from_env() is None
    monkeypatch.setenv(ENV, "  ")
    assert from_env() is None


def test_unusable_path_disables_the_trace(monkeypatch, tmp_path, caplog):
    (tmp_path / "file").write_text("")
    monkeypatch.setenv(ENV, str(tmp_path / "file" / "trace.csv"))  # a file as a directory
    assert from_env() is None
    assert ENV in caplog.text


def test_offer_take_sent_flush_and_load(tmp_path):
    path = tmp_path / "t.csv"
    tr = LatencyTrace(path)
    assert tr.take("setpoint") is None  # nothing offered: not traced
    tr.offer("setpoint", 100, 200)
    tag = tr.take("setpoint")
    assert tag is not None and tag[:2] == (100, 200) and tag[2] > 0
    assert tr.take("setpoint") is None  # an offer is taken once
    tr.sent("setpoint", tag, sent_ns=tag[2] + 5)
    tr.offer("pose", 7, 8)
    tr.withdraw("pose")
    assert tr.take("pose") is None
    assert tr.flush() == 1
    tr.close()
    assert path.read_text().startswith(HEADER)
    d = load(path)
    assert d["pose"].shape == (0, 4)
    assert d["setpoint"].tolist() == [[100, tag[2] + 5, 200, tag[2]]]
    # appending to an existing trace does not repeat the header
    LatencyTrace(path).close()
    assert path.read_text().count(HEADER) == 1


@pytest.mark.parametrize(
    "line", ["1,pose,2,3\n", "1,gesture,2,3,4\n", "1,pose,x,3,4\n", "garbage\n"]
)
def test_load_names_a_malformed_line(tmp_path, line):
    path = tmp_path / "t.csv"
    path.write_text(HEADER + "1,pose,2,3,4\n" + line)
    with pytest.raises(ValueError, match=r"t\.csv:3"):
        load(path)


def _wait_setpoints(trace: Path, n: int, timeout_s: float, daemon: subprocess.Popen) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        assert daemon.poll() is None, "the daemon exited"
        if trace.exists() and trace.read_text().count(",setpoint,") >= n:
            return
        time.sleep(0.2)
    raise AssertionError(f"fewer than {n} setpoint records in {trace} after {timeout_s} s")


@pytest.mark.realtime
@pytest.mark.parametrize(("backend", "trigger"), [("crazyradio", "timer"), ("mavlink", "frame")])
def test_real_run_writes_well_formed_records(backend, trigger, tmp_path):
    sc = load_scenario("palm-landing")
    world_cmd = [
        sys.executable, "-m", "falconryd", "world", "--scenario", sc.name,
        "--natnet-port", str(free_udp_port(pair=True)),
        "--crtp-port", str(free_udp_port()), "--mavlink-port", str(free_udp_port()),
        "--duration", "120",
    ]  # fmt: skip
    world = subprocess.Popen(
        world_cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
    )
    daemon = None
    trace = tmp_path / "trace.csv"
    try:
        ready = read_ready(world, 30.0)
        cfg = tmp_path / "falconryd.yaml"
        settings = daemon_config(sc, ready, backend, "smooth", tmp_path)
        settings["daemon"]["setpoint_trigger"] = trigger
        cfg.write_text(yaml.safe_dump(settings))
        log = (tmp_path / "daemon.log").open("w")
        t_before = time.monotonic_ns()
        daemon = subprocess.Popen(
            [sys.executable, "-m", "falconryd", "run", "--config", str(cfg)],
            stdout=log, stderr=subprocess.STDOUT, cwd=ROOT,
            env={**os.environ, ENV: str(trace)},
        )  # fmt: skip
        sock = tmp_path / "control.sock"
        end = time.monotonic() + 30
        while True:
            try:
                if request(sock, "start", timeout_s=2.0).get("ok"):
                    break
            except FalconrydError:
                pass  # not up yet
            assert time.monotonic() < end, (tmp_path / "daemon.log").read_text()[-2000:]
            time.sleep(0.2)
        _wait_setpoints(trace, 40, 25.0, daemon)
        daemon.send_signal(signal.SIGTERM)
        assert daemon.wait(30) == 0
        t_after = time.monotonic_ns()
    finally:
        for p in (daemon, world):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(5)
    d = load(trace)  # raises on any malformed line
    for kind in ("pose", "setpoint"):
        r = d[kind]
        assert len(r) >= 40, kind
        arrival, sent, start, call = r.T
        # causal order, all inside the run, on the shared monotonic clock
        assert (t_before < arrival).all() and (sent < t_after).all(), kind
        assert (arrival <= start).all() and (start <= call).all() and (call <= sent).all(), kind
        assert np.median(sent - arrival) < 50e6, kind  # sane: tens of ms at the very worst
    # each frame is traced with the first setpoint that used it: arrivals strictly increase
    sp = d["setpoint"]
    assert (np.diff(sp[:, 0]) > 0).all()
    # the setpoint stream runs at planner.setpoint_rate_hz (50 Hz), whichever the trigger:
    # never faster. How close to 50 Hz a loaded machine keeps it is a figure, not a test
    # (bench/e2e_latency.py); the schedule itself is tested on simulated time (test_ticker,
    # test_lockstep). Here only: it streamed.
    sp_rate = 1e9 * (len(sp) - 1) / (sp[-1, 1] - sp[0, 1])
    assert 1.0 < sp_rate < 52.0
    # timer: a setpoint waits for the next 50 Hz tick (0 … 8.3 ms after the 120 Hz frame,
    # ~4 ms median); frame: it is computed right after the frame that made it due (~0.1 ms).
    # 3 ms between them (the Station takes the newest frame one loop turn after it arrived):
    # a loaded machine only lengthens the timer's wait.
    wait_ms = np.median(sp[:, 2] - sp[:, 0]) / 1e6
    assert (wait_ms > 3.0) if trigger == "timer" else (wait_ms < 3.0), wait_ms
    # poses go out at the backend's forwarding rate, never above it
    rate = 1e9 * (len(d["pose"]) - 1) / (d["pose"][-1, 1] - d["pose"][0, 1])
    assert 1.0 < rate <= 101.0  # the decimation itself: test_core, on simulated time
