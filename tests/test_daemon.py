"""`falconryd run` as a real process against the simulated world's real UDP endpoints.

The world process (fake Motive over NatNet, a Crazyflie over CRTP/UDP) is the
peer; the daemon gets a temp control socket and a test NOTIFY_SOCKET, and we
check what systemd would see: READY / STATUS / WATCHDOG / STOPPING, pings
that stop while the tick is stalled, SIGTERM landing then exit 0 in time.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from _world import spawn_world

from falconryd.control import request
from falconryd.sim.runner import free_udp_port as free_pair

pytestmark = pytest.mark.wallclock  # at SCHED_FIFO where allowed (conftest.py)

ROOT = Path(__file__).resolve().parents[1]
SHUTDOWN_TIMEOUT_S = 8.0


def free_udp_port() -> int:
    """A UDP port (and the one above it, NatNet's data port) that are free right now."""
    return free_pair(pair=True)


@pytest.fixture
def world(tmp_path):
    # One world per test: a flight's emergency-stop watchdog locks the simulated drone once its
    # daemon has gone (as the firmware does), and only a power cycle (a new world) clears it.
    proc, _, ports = spawn_world(log_path=tmp_path / "world.log")
    yield {"natnet": ports[0], "crtp": ports[1]}
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()


class Notify:
    """A test NOTIFY_SOCKET: collects (monotonic time, message) pairs.

    A thread drains the socket as messages come: a unix datagram queue holds only ~10
    messages, so a test busy elsewhere (a slow CLI call on a loaded host) would otherwise
    lose pings and see a gap the daemon never made."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.1)
        self.messages: list[tuple[float, str]] = []
        self._lock = threading.Lock()
        self._open = True
        self._thread = threading.Thread(target=self._drain, daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        while self._open:
            try:
                data = self.sock.recv(4096)
            except (TimeoutError, OSError):
                continue
            with self._lock:
                self.messages.append((time.monotonic(), data.decode()))

    def poll(self) -> list[tuple[float, str]]:
        with self._lock:
            return list(self.messages)

    def wait_for(self, text: str, timeout: float) -> float:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for t, m in self.poll():
                if text in m.split("\n"):
                    return t
            time.sleep(0.02)
        raise AssertionError(f"no {text!r} within {timeout} s; got {self.messages}")

    def times(self, text: str) -> list[float]:
        return [t for t, m in self.poll() if text in m.split("\n")]

    def close(self) -> None:
        self._open = False
        self._thread.join(1.0)
        self.sock.close()


class DaemonProc:
    def __init__(
        self, tmp: Path, world: dict | None, *, connect_timeout_s: float = 5.0, journal=False
    ) -> None:
        self.tmp = tmp
        self.socket = tmp / "run" / "control.sock"
        natnet = world["natnet"] if world else free_udp_port()
        crtp = world["crtp"] if world else free_udp_port()
        cfg = tmp / "falconryd.yaml"
        cfg.write_text(
            f"""
mocap:
  server_address: 127.0.0.1
  command_port: {natnet}
  multicast: false
  up_axis: y
radio:
  uri: udp://127.0.0.1:{crtp}
  connect_timeout_s: {connect_timeout_s}
daemon:
  control_socket: {self.socket}
  flightlog_dir: {tmp / "flights"}
  shutdown_timeout_s: {SHUTDOWN_TIMEOUT_S}
"""
        )
        self.notify = Notify(tmp / "notify.sock")
        env = {
            **os.environ,
            "NOTIFY_SOCKET": str(self.notify.path),
            "WATCHDOG_USEC": "400000",  # pings every 0.2 s
            "FALCONRYD_TEST_HOOKS": "1",
            "HOME": str(tmp),
        }
        env.pop("JOURNAL_STREAM", None)
        if journal:
            env["JOURNAL_STREAM"] = "8:12345"  # what systemd sets when stderr is the journal
        self.stderr = open(tmp / "daemon.err", "w+")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "falconryd", "run", "--config", str(cfg)],
            stdout=self.stderr,
            stderr=self.stderr,
            env=env,
            cwd=ROOT,
        )

    def log(self) -> str:
        self.stderr.flush()
        return (self.tmp / "daemon.err").read_text()

    def call(self, cmd: str, **kw):
        return request(self.socket, cmd, **kw)

    def wait_ready(self, timeout: float = 60.0) -> dict:
        """READY=1, then `status` ready (every pre-flight check passes)."""
        self.notify.wait_for("READY=1", timeout)
        end = time.monotonic() + timeout
        st: dict = {}
        while time.monotonic() < end:
            st = self.call("status")["result"]
            if st["daemon"]["ready"]:
                return st
            time.sleep(0.1)
        raise AssertionError(f"not ready: {st.get('preflight')}\n{self.log()[-3000:]}")

    def start_flight(self, timeout: float = 10.0) -> dict:
        """`start`, asked again while it is refused for a pre-flight check: on a starved host a
        check can fail for a moment just after `ready` (the drone's estimate drifts while the
        poses it is sent run late) — an honest refusal, not what these tests are about. Any
        other refusal, or one that lasts, fails the test with the daemon's reason."""
        end = time.monotonic() + timeout
        while True:
            r = self.call("start")
            if r["ok"]:
                return r
            if not r.get("error", "").startswith("not ready to fly") or time.monotonic() > end:
                raise AssertionError(f"start refused: {r.get('error')}")
            time.sleep(0.3)

    def wait_state(self, states: set[str], timeout: float) -> dict:
        end = time.monotonic() + timeout
        st: dict = {}
        while time.monotonic() < end:
            st = self.call("status")["result"]
            if st["state"] in states:
                return st
            time.sleep(0.1)
        raise AssertionError(f"state {st.get('state')} not in {states}\n{self.log()[-3000:]}")

    def terminate_and_wait(self, timeout: float) -> tuple[int, float]:
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        rc = self.proc.wait(timeout)
        return rc, time.monotonic() - t0

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        self.notify.close()
        self.stderr.close()


@pytest.fixture
def daemon_factory(tmp_path):
    made = []

    def make(world, **kw) -> DaemonProc:
        sub = tmp_path / f"d{len(made)}"
        sub.mkdir()
        d = DaemonProc(sub, world, **kw)
        made.append(d)
        return d

    yield make
    for d in made:
        d.close()


def test_ready_status_watchdog_stall_and_sigterm(world, daemon_factory):
    d = daemon_factory(world)
    t_ready = d.notify.wait_for("READY=1", 20)
    msgs = [m for _, m in d.notify.poll()]
    assert any(m.startswith("STATUS=starting") for m in msgs)
    ready_msg = next(m for m in msgs if "READY=1" in m)
    assert "mocap streaming" in ready_msg and "radio connected" in ready_msg

    # `falconryd status` answers, through the real CLI, as JSON and as a table
    cli = [sys.executable, "-m", "falconryd", "status", "--socket", str(d.socket)]
    out = subprocess.run([*cli, "--json"], capture_output=True, text=True, timeout=20)
    assert out.returncode == 0, out.stderr
    st = json.loads(out.stdout)
    assert st["state"] == "idle"  # comes up disarmed
    st = d.wait_ready()  # ready once every pre-flight check passes (estimator converged)
    assert st["daemon"]["ready"] is True and st["mocap"]["state"] == "streaming"
    assert st["link"]["connected"] is True
    assert st["bodies"]["drone"]["id"] == 1 and st["bodies"]["chest"]["trusted"]
    table = subprocess.run(cli, capture_output=True, text=True, timeout=20)
    assert table.returncode == 0 and "idle" in table.stdout and "chest" in table.stdout

    # the socket carries the configured mode (0660)
    assert (d.socket.stat().st_mode & 0o777) == 0o660

    # watchdog pings at about WATCHDOG_USEC / 2 while healthy. Not a rate test: on a loaded
    # host a ping may come late; what is asserted is the pinging itself and that no gap
    # reached twice the interval (systemd would have restarted us long before).
    time.sleep(0.8)
    pings = [t for t in d.notify.times("WATCHDOG=1") if t > t_ready]
    assert len(pings) >= 2
    assert max(b - a for a, b in itertools.pairwise(pings)) < 0.8

    # a stalled tick stops the pings; they resume when it recovers
    assert d.call("_stall", seconds=1.6)["ok"]
    t_stall = time.monotonic()
    time.sleep(2.0)
    during = [t for t in d.notify.times("WATCHDOG=1") if t_stall + 0.7 < t < t_stall + 1.5]
    assert during == [], "WATCHDOG=1 sent while the tick loop was stalled"
    time.sleep(1.0)  # resumed: the next ping comes at most half an interval after recovery
    after = [t for t in d.notify.times("WATCHDOG=1") if t > t_stall + 1.7]
    assert after, "pings did not resume after the stall"
    st = d.call("status")["result"]
    assert st["daemon"]["tick"]["overruns"] >= 1  # the stall is counted, ticks skipped

    # SIGTERM on the ground: STOPPING=1, exit 0 well within the bound
    rc, took = d.terminate_and_wait(SHUTDOWN_TIMEOUT_S + 5)
    assert rc == 0, d.log()[-3000:]
    assert took < SHUTDOWN_TIMEOUT_S
    d.notify.wait_for("STOPPING=1", 1)
    assert not d.socket.exists()
    assert "<" not in d.log().split("\n")[0][:3]  # not under journald: no priority prefix


def test_estop_latches_and_the_locked_drone_blocks_start_until_power_cycled(world, daemon_factory):
    d = daemon_factory(world)
    d.wait_ready()
    reply = d.start_flight()
    assert reply["result"]["state"] == "takeoff"
    again = d.call("start")  # illegal now: an error response in the operator's words
    assert again["ok"] is False and again["error"].startswith("cannot start now: ")
    assert "\n" not in again["error"] and "event" not in again["error"]
    # estop cuts the motors at once and latches until reset
    e = d.call("estop")
    assert e["ok"] and e["result"]["state"] == "estop" and e["result"]["sent"] is True
    assert d.call("start")["ok"] is False
    r = d.call("reset")
    assert r["ok"] and r["result"]["state"] == "idle"
    time.sleep(1.0)  # the simulated drone falls and settles
    # the vehicle itself is locked (its supervisor says so): start stays refused
    refused = d.call("start")
    assert refused["ok"] is False and "locked" in refused["error"], refused
    assert "power-cycle" in refused["error"]
    st = d.call("status")["result"]
    assert st["daemon"]["ready"] is False and "vehicle_unlocked" in st["preflight"]["failed"]
    rc, _ = d.terminate_and_wait(SHUTDOWN_TIMEOUT_S + 5)
    log = d.log()
    assert rc == 0, log[-3000:]
    assert "EMERGENCY STOP" in log


def test_sigterm_in_flight_lands_and_exits_0(world, daemon_factory):
    d = daemon_factory(world)
    d.wait_ready()
    d.start_flight()
    d.wait_state({"stay", "approach", "final"}, 15)
    rc, took = d.terminate_and_wait(SHUTDOWN_TIMEOUT_S + 5)
    log = d.log()
    assert rc == 0, log[-3000:]
    assert took <= SHUTDOWN_TIMEOUT_S + 1.0
    assert "→ landing (land)" in log and "landing → idle" in log, log[-3000:]
    assert "radio: land" in log and "radio: disarm" in log


def test_second_signal_forces_exit_after_a_last_safe_command(world, daemon_factory):
    d = daemon_factory(world)
    d.wait_ready()
    d.start_flight()
    d.wait_state({"stay", "approach", "final"}, 15)
    t0 = time.monotonic()
    d.proc.send_signal(signal.SIGTERM)
    time.sleep(0.3)
    d.proc.send_signal(signal.SIGINT)
    rc = d.proc.wait(10)
    took = time.monotonic() - t0
    log = d.log()
    assert rc == 0, log[-3000:]
    assert took < 5.0
    assert "forcing exit" in log and "last safe command: on-board land in place sent" in log
    assert "landing → idle" not in log  # it did not wait for the landing


def test_a_failing_task_is_logged_and_lands_the_drone_then_exit_1(world, daemon_factory):
    d = daemon_factory(world)
    d.wait_ready()
    d.start_flight()
    d.wait_state({"stay", "approach", "final"}, 15)
    assert d.call("_crash", task="status")["ok"]
    rc = d.proc.wait(SHUTDOWN_TIMEOUT_S + 5)
    log = d.log()
    assert rc == 1, log[-3000:]
    assert "ERROR task 'status' failed" in log
    assert "ERROR Traceback (most recent call last):" in log  # with its traceback
    assert "RuntimeError: test hook: task 'status' crashed on purpose" in log
    assert "→ landing (land)" in log and "landing → idle" in log  # safe state first
    assert "radio: disarm" in log


def test_no_radio_peer_not_ready_then_exit_1_with_one_clear_line(daemon_factory):
    # 4 s to give up: wide enough that a busy machine still asks for status before the radio
    # task fails (with 1 s the daemon could be gone by the time its socket was polled)
    d = daemon_factory(None, connect_timeout_s=4.0, journal=True)
    end = time.monotonic() + 10
    while not d.socket.exists() and time.monotonic() < end:
        time.sleep(0.05)
    st = d.call("status")["result"]
    assert st["daemon"]["ready"] is False
    assert set(st["daemon"]["waiting_for"]) == {"mocap", "radio"}
    refused = d.call("start")
    assert refused["ok"] is False and "not ready" in refused["error"]
    assert d.call("start")["error"] == refused["error"]  # asked again: the same refusal
    rc = d.proc.wait(60)
    log = d.log()
    assert rc == 1
    # ... in the journal too, once (a client that keeps asking does not flood it)
    assert log.count("operator: start refused: refusing 'start': not ready (waiting for") == 1
    assert "task 'radio' failed: radio.uri 'udp://127.0.0.1:" in log
    assert "Traceback" not in log.split("task 'radio' failed")[1].split("\n")[1]
    assert d.notify.times("READY=1") == []
    assert d.notify.times("WATCHDOG=1"), "no proof of life while connecting"
    # under journald: every line starts with its syslog priority, no timestamp of ours
    lines = [ln for ln in log.splitlines() if ln]
    assert all(ln[:3] in {"<3>", "<4>", "<6>", "<7>"} for ln in lines), lines[:5]
    assert any(ln.startswith("<3>falconryd.daemon: ERROR task 'radio' failed") for ln in lines)
    assert not any(ln[3:5] == "20" for ln in lines)  # no "2026-..." stamp


def test_user_set_over_the_socket_changes_r_p_without_a_restart_refused_in_flight(
    world, daemon_factory
):
    d = daemon_factory(world)
    d.notify.wait_for("READY=1", 20)
    cli = [sys.executable, "-m", "falconryd", "user", "set", "--socket", str(d.socket)]
    out = subprocess.run(
        [*cli, "--arm-length", "0.68", "--height", "1.75"], capture_output=True, text=True,
        timeout=20,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "arm 0.680 m" in out.stdout and "height 1.75 m" in out.stdout
    st = d.call("status")["result"]
    assert st["user"]["arm_length_m"] == 0.68 and st["user"]["source"] == "user set"
    assert st["user"]["eye_height_m"] == pytest.approx(0.936 * 1.75)
    bad = subprocess.run([*cli, "--arm-length", "1.5"], capture_output=True, text=True, timeout=20)
    assert bad.returncode == 1 and "Traceback" not in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and "arm_length_m" in bad.stderr
    d.start_flight()
    refused = d.call("user_set", arm_length_m=0.6)
    assert refused["ok"] is False and "only while idle" in refused["error"], refused
    d.wait_state({"stay", "approach"}, 15)
    flying = subprocess.run([*cli, "--arm-length", "0.6"], capture_output=True, text=True)
    assert flying.returncode == 1 and "only while idle" in flying.stderr, d.log()[-2000:]
    assert d.call("status")["result"]["user"]["arm_length_m"] == 0.68  # unchanged in flight
    rc, _ = d.terminate_and_wait(SHUTDOWN_TIMEOUT_S + 5)
    assert rc == 0, d.log()[-3000:]
