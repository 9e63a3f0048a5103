"""`falconryd preflight` against `falconryd world` and a daemon with the rehearsal config
(docs/operator.md), all real processes on loopback.

Passes on the standard room; names each failed check when the world is stopped (SIGSTOP:
no mocap, no radio) or when the drone stands outside the fence; `start` is refused with
the same reasons in one line; exit 2 without a daemon.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from _world import spawn_world

from falconryd.control import request

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "falconryd" / "sim" / "scenarios"


def cli(*args: str, timeout: float = 20.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "falconryd", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )


class Room:
    """`falconryd world` + `falconryd run` with the rehearsal config (own ports and paths)."""

    def __init__(self, tmp: Path, scenario_file: Path) -> None:
        self.world, _, (natnet, crtp, _mav) = spawn_world(
            "--scenario-file", str(scenario_file), duration_s=120.0
        )
        self.socket = tmp / "control.sock"
        cfg = {
            "mocap": {"server_address": "127.0.0.1", "local_interface": "127.0.0.1",
                      "multicast": False, "up_axis": "y", "command_port": natnet},
            "radio": {"uri": f"udp://127.0.0.1:{crtp}"},
            "daemon": {"control_socket": str(self.socket), "flightlog_dir": str(tmp / "flights")},
        }  # fmt: skip
        path = tmp / "rehearsal.yaml"
        path.write_text(yaml.safe_dump(cfg))
        self.err = open(tmp / "daemon.log", "w")  # noqa: SIM115
        env = {**os.environ, "HOME": str(tmp)}
        self.daemon = subprocess.Popen(
            [sys.executable, "-m", "falconryd", "run", "--config", str(path)],
            stdout=self.err, stderr=self.err, env=env, cwd=ROOT,
        )  # fmt: skip

    def preflight(self, *extra: str) -> subprocess.CompletedProcess[str]:
        return cli("preflight", "--socket", str(self.socket), *extra)

    def wait_checklist(self, want_pass: bool, timeout: float = 60.0) -> dict:
        # generous: on a loaded host the daemon takes long to start and the estimator to settle
        end = time.monotonic() + timeout
        last: dict = {}
        while time.monotonic() < end:
            if self.socket.exists():
                try:
                    last = request(self.socket, "preflight", timeout_s=5.0).get("result") or {}
                except Exception:  # not listening yet
                    last = {}
                if last and bool(last.get("passed")) is want_pass:
                    return last
            time.sleep(0.2)
        raise AssertionError(f"checklist never {'passed' if want_pass else 'failed'}: {last}")

    def close(self) -> None:
        for p in (self.daemon, self.world):
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.terminate()
                try:
                    p.wait(15)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)
        self.err.close()


@pytest.fixture
def room_factory(tmp_path):
    rooms: list[Room] = []

    def make(scenario_file: Path) -> Room:
        sub = tmp_path / f"r{len(rooms)}"
        sub.mkdir()
        rooms.append(Room(sub, scenario_file))
        return rooms[-1]

    yield make
    for r in rooms:
        r.close()


def test_passes_with_the_rehearsal_config_then_names_what_a_stopped_world_breaks(room_factory):
    room = room_factory(SCENARIOS / "palm-landing.yaml")
    room.wait_checklist(True)
    # A frame held up on a busy machine can age a body past its limit for a moment (the
    # checklist is live): ask again for a few seconds before calling it a failure.
    end = time.monotonic() + 10
    ok = room.preflight()
    while ok.returncode != 0 and time.monotonic() < end:
        time.sleep(0.2)
        ok = room.preflight()
    assert ok.returncode == 0, ok.stdout + ok.stderr
    lines = ok.stdout.splitlines()
    assert lines[-1] == "ready to fly" and all(ln.startswith("✓") for ln in lines[:-1])
    assert len(lines) >= 12 and "limit" in lines[0]
    as_json = json.loads(room.preflight("--json").stdout)
    assert as_json["passed"] is True and as_json["failed"] == []
    assert request(room.socket, "status")["result"]["daemon"]["ready"] is True
    # The world freezes: no mocap, no radio.
    room.world.send_signal(signal.SIGSTOP)
    try:
        time.sleep(1.5)
        bad = room.preflight()
        assert bad.returncode == 1, bad.stdout + bad.stderr
        failed = json.loads(room.preflight("--json").stdout)["failed"]
        assert {"link", "drone_tracked", "palm_tracked", "chest_tracked"} <= set(failed)
        assert "✗ radio link up" in bad.stdout
        assert "radio link is down" in bad.stdout.splitlines()[-1]
        start = cli("start", "--socket", str(room.socket))
        assert start.returncode == 1 and start.stdout == ""
        err = start.stderr
        assert err.count("\n") == 1 and err.startswith(
            "falconryd: start refused: not ready to fly: "
        )
        assert "radio link is down" in err and "the drone is not tracked reliably" in err, err
        st = request(room.socket, "status")["result"]
        assert st["daemon"]["ready"] is False and st["state"] == "idle"
    finally:
        room.world.send_signal(signal.SIGCONT)
    room.wait_checklist(True)


def test_a_drone_outside_the_fence_is_named(room_factory, tmp_path):
    sc = yaml.safe_load((SCENARIOS / "palm-landing.yaml").read_text())
    sc["drone"]["position"] = [3.4, 0.0, 0.0]  # the default fence ends at x = 3.0
    path = tmp_path / "outside.yaml"
    path.write_text(yaml.safe_dump(sc))
    room = room_factory(path)
    checklist = room.wait_checklist(False)
    end = time.monotonic() + 15
    while set(checklist["failed"]) != {"drone_in_fence"} and time.monotonic() < end:
        time.sleep(0.3)  # the mocap and the estimator settle; only the fence stays failed
        checklist = request(room.socket, "preflight")["result"]
    assert checklist["failed"] == ["drone_in_fence"], checklist
    # The printed checklist is read again a few times: on a loaded host one late mocap frame
    # can leave the drone untracked for an instant, and the fence row then shows no position.
    for _ in range(10):
        out = room.preflight()
        assert out.returncode == 1
        row = next(ln for ln in out.stdout.splitlines() if "drone inside the fence" in ln)
        assert row.startswith("✗"), row
        if "(3.4" in row:
            break
        time.sleep(0.5)
    assert "(3.4" in row, row
    start = cli("start", "--socket", str(room.socket))
    assert start.returncode == 1 and "the drone is outside the fence" in start.stderr


def test_no_daemon_exit_2(tmp_path):
    r = cli("preflight", "--socket", str(tmp_path / "none.sock"))
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.count("\n") == 1 and "not running" in r.stderr
