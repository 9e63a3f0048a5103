"""The daemon believes the vehicle, and the radio comes back by itself: real processes, real
cflib over udp:// to the simulated Crazyflie.

* The world killed mid-flight: LAND cannot reach the drone, so the daemon never says
  `landed`/`idle`, is not `ready`, and refuses `start` (the issue's case ended
  `landed → idle` and accepted `start`).
* The world (the drone) killed and started again on the same ports: the Crazyradio
  backend reconnects with backoff (status shows it), and the flight that lost its link does
  not resume: the drone lands in place and the daemon waits in `halted` for `reset`.
"""

from __future__ import annotations

import signal
import subprocess
import time

import pytest
from _world import spawn_world
from test_daemon import DaemonProc


class World:
    """The simulated room as a process, restartable on the same ports (a power cycle)."""

    def __init__(self) -> None:
        self.ports: tuple[int, int, int] | None = None
        self.proc: subprocess.Popen[str] | None = None
        self.start()

    def start(self) -> None:
        # The first start picks free ports; a power cycle comes back on the same ones.
        self.proc, _, self.ports = spawn_world(ports=self.ports)

    def kill(self) -> None:
        assert self.proc is not None
        self.proc.kill()
        self.proc.wait(10)

    @property
    def endpoints(self) -> dict:
        return {"natnet": self.ports[0], "crtp": self.ports[1]}

    def close(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()


@pytest.fixture
def room(tmp_path):
    w = World()
    d = DaemonProc(tmp_path, w.endpoints)
    yield w, d
    d.close()
    w.close()


def status(d: DaemonProc) -> dict:
    return d.call("status")["result"]


def test_world_killed_in_flight_never_ends_landed_or_ready(room):
    world, d = room
    d.wait_ready()
    d.start_flight()
    d.wait_state({"stay", "approach", "final"}, 20)
    world.kill()
    seen = set()
    end = time.monotonic() + 6.0
    while time.monotonic() < end:
        st = status(d)
        seen.add(st["state"])
        time.sleep(0.2)
    assert seen <= {"stay", "approach", "final", "failsafe"}, seen
    st = status(d)
    # link lost (hold), then the mocap too (land in place): a LAND that cannot be sent
    assert st["state"] == "failsafe" and st["last_fault"] in ("link_lost", "command_failed")
    assert st["daemon"]["ready"] is False and st["needs_reset"] == "the radio link was lost"
    assert st["link"]["healthy"] is False
    start = d.call("start")
    assert start["ok"] is False and "cannot start now" in start["error"]
    # the operator asks for a landing: it cannot reach the drone, and it is no success
    assert d.call("land")["ok"]
    time.sleep(4.0)
    st = status(d)
    assert st["state"] == "landing", st["state"]
    assert st["daemon"]["ready"] is False
    log = d.log()
    assert "radio: land failed" in log, log[-3000:]
    assert "→ idle" not in log and "→ halted" not in log
    refused = d.call("start")
    assert refused["ok"] is False


def test_radio_reconnects_after_the_drone_comes_back_and_the_daemon_waits_for_reset(room):
    world, d = room
    d.wait_ready()
    d.start_flight()
    d.wait_state({"stay", "approach", "final"}, 20)
    world.kill()
    d.wait_state({"failsafe"}, 5)
    time.sleep(1.5)
    st = status(d)
    assert st["link"]["healthy"] is False
    world.start()  # the drone is power-cycled: a fresh vehicle on the same port
    end = time.monotonic() + 30
    while time.monotonic() < end:
        st = status(d)
        if st["link"]["healthy"] and st["link"]["counters"].get("reconnects", 0) >= 1:
            break
        time.sleep(0.2)
    else:
        radio = [ln for ln in d.log().splitlines() if "crazyradio" in ln or "link" in ln]
        raise AssertionError(f"no reconnect: {st['link']}\n" + "\n".join(radio[-40:]))
    assert st["link"]["counters"]["reconnect_attempts"] >= 1
    assert "crazyradio: link to" in d.log() and "back after" in d.log()
    # the flight does not resume: down in place, then halted until the operator's reset
    st = d.wait_state({"halted"}, 20)
    assert st["daemon"]["ready"] is False and st["needs_reset"] == "the radio link was lost"
    assert any("reset" in w for w in st["daemon"]["waiting_for"])
    for _ in range(10):
        assert status(d)["state"] == "halted"
        time.sleep(0.2)
    refused = d.call("start")
    assert refused["ok"] is False and "reset" in refused["error"]
    assert d.call("reset")["ok"]
    st = d.wait_ready()
    assert st["state"] == "idle"
