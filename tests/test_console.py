"""`falconryd console`: keys and screen without a terminal, then the real thing under tmux
(send-keys, capture-pane) against the simulated room: start a flight with `s` `y`,
e-stop it with the space key."""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
import uuid
from pathlib import Path
from typing import Any

import pytest
from test_daemon import DaemonProc, world  # noqa: F401 (the world fixture)

from falconryd.console import Console, Motion, UiState, render
from falconryd.control import ControlError

ROOT = Path(__file__).resolve().parents[1]


class _Daemon:
    """A stand-in for the control socket's client: records commands, answers like the daemon."""

    def __init__(self) -> None:
        self.calls: list[str] = []
        self.fail: str | None = None

    def __call__(self, path: str, cmd: str, **kw: Any) -> dict[str, Any]:
        self.calls.append(cmd)
        if self.fail:
            raise ControlError(self.fail)
        if cmd == "estop":
            return {"ok": True, "result": {"state": "estop", "prev": "approach", "sent": True}}
        return {"ok": True, "result": {"state": "takeoff", "prev": "idle"}}


def _console() -> tuple[Console, _Daemon]:
    d = _Daemon()
    now = [0.0]
    c = Console("/run/x.sock", send=d, clock=lambda: now[0])
    c.now = now  # type: ignore[attr-defined]
    return c, d


def test_space_is_an_estop_at_once_even_while_a_start_waits_for_its_confirmation() -> None:
    c, d = _console()
    assert c.on_key("s") and d.calls == []  # asks first
    assert c.on_key(" ") and d.calls == ["estop"]
    assert c.ui.confirm_until is None and "E-STOP: motors cut" in c.ui.message
    assert c.on_key("y") and d.calls == ["estop"]  # the start prompt is gone


def test_start_needs_y_land_is_one_key_q_quits_only_the_console() -> None:
    c, d = _console()
    c.on_key("s")
    c.on_key("n")
    assert d.calls == [] and "cancelled" in c.ui.message
    c.on_key("s")
    c.now[0] = 10.0  # too late: the prompt expired
    c.tick()
    c.on_key("y")
    assert d.calls == []
    c.on_key("s")
    c.on_key("y")
    c.on_key("l")
    assert d.calls == ["start", "land"]
    assert c.on_key("q") is False and d.calls == ["start", "land"]


def test_a_failed_estop_is_shown_as_an_alert() -> None:
    c, d = _console()
    d.fail = "falconryd is not running (no daemon at /run/x.sock: No such file)"
    c.on_key(" ")
    assert c.ui.alert and c.ui.message.startswith("estop FAILED: falconryd is not running")


def test_the_screen_shows_every_section_and_speeds_from_positions() -> None:
    st = {
        "state": "approach",
        "gesture": "stretched",
        "domain": "weber",
        "planner": "smooth",
        "failsafe": "none",
        "last_fault": "drone pose stale 0.12 s",
        "interventions": {"clamp_speed": 3},
        "distances": {"d_hand_m": 0.62, "r_drone_chest_m": 1.1, "drone_palm_m": 0.8},
        "link": {"connected": True, "healthy": True, "quality": 97, "age_s": 0.02,
                 "battery_v": 3.9},
        "bodies": {"drone": {"trusted": True, "rate_hz": 120, "position": [1.0, 0.0, 1.0]}},
        "daemon": {"ready": True, "uptime_s": 10.0},
        "preflight": [{"name": "battery", "ok": True},
                      {"name": "mocap", "ok": False, "detail": "palm lost"}],
        "recent_events": [{"kind": "state", "state": "approach", "prev": "stay"}],
    }  # fmt: skip
    m = Motion()
    m.update(st)
    st2 = {**st, "daemon": {"ready": True, "uptime_s": 10.5}}
    st2["bodies"] = {"drone": {"trusted": True, "position": [1.0, 0.25, 1.0]}}
    st2["distances"] = {"r_drone_chest_m": 0.9}
    m.update(st2)
    text = "\n".join(render(st2, UiState(), m, socket="/s"))
    assert "STATE  APPROACH" in text and "gesture stretched" in text
    assert "drone 0.50 m/s" in text and "closing on the chest 0.40 m/s" in text
    assert "battery 3.90 V" in text and "quality 97" in text
    assert "[NO ] mocap — palm lost" in text and "LAST FAULT drone pose stale" in text
    assert "clamp_speed 3" in text and "[space] E-STOP" in text
    down = "\n".join(render(None, UiState(), Motion(), socket="/s", error="no daemon"))
    assert "DAEMON NOT REACHABLE: no daemon" in down


# --------------------------------------------------------------------------- under tmux


class Tmux:
    """A private tmux server (its own socket name) with one window running `cmd`."""

    def __init__(self, cmd: list[str], width: int = 130, height: int = 45) -> None:
        self.name = f"falconryd-test-{uuid.uuid4().hex[:8]}"
        line = " ".join(cmd)
        self._tmux("new-session", "-d", "-x", str(width), "-y", str(height), line)

    def _tmux(self, *args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            ["tmux", "-L", self.name, *args], capture_output=True, text=True, timeout=10
        )

    def keys(self, *keys: str) -> None:
        self._tmux("send-keys", *keys)

    def screen(self) -> str:
        return self._tmux("capture-pane", "-p").stdout

    def wait_for(self, text: str, timeout_s: float) -> str:
        end = time.monotonic() + timeout_s
        screen = ""
        while time.monotonic() < end:
            screen = self.screen()
            if text in screen:
                return screen
            time.sleep(0.1)
        raise AssertionError(f"{text!r} not on the screen within {timeout_s} s:\n{screen}")

    def alive(self) -> bool:
        return self._tmux("has-session").returncode == 0

    def close(self) -> None:
        self._tmux("kill-server")


@pytest.mark.realtime
def test_the_console_under_tmux_starts_a_flight_and_estops_it_with_space(
    world: dict,  # noqa: F811
    tmp_path: Path,
) -> None:
    if shutil.which("tmux") is None:
        pytest.fail("tmux missing: .ci/run installs it (apt-get install tmux)")
    d = DaemonProc(tmp_path, world)
    tmux = None
    try:
        tmux = Tmux([sys.executable, "-m", "falconryd", "console", "--socket", str(d.socket)])
        try:
            tmux.wait_for("DAEMON ready", 60.0)
        except AssertionError:
            raise AssertionError(d.log()[-3000:]) from None
        tmux.wait_for("STATE  IDLE", 5.0)
        assert "[space] E-STOP" in tmux.wait_for("MOCAP      drone ok", 10.0)
        tmux.keys("s")
        tmux.wait_for("press y to confirm", 5.0)
        tmux.keys("y")
        d.wait_state({"stay", "approach"}, 20.0)  # airborne
        t_key = time.monotonic()
        tmux.keys("Space")
        st = d.wait_state({"estop"}, 5.0)
        ev = next(
            e for e in reversed(st["recent_events"])
            if e.get("kind") == "state" and e.get("state") == "estop"
        )  # fmt: skip
        # The daemon's clock is CLOCK_MONOTONIC, as ours: key sent → e-stop in the daemon.
        # A generous bound (a loaded 2-core machine; tmux's own process start is in it):
        # the < 50 ms figure is bench/console_estop.py's.
        assert 0.0 < ev["t"] - t_key < 2.0
        tmux.wait_for("E-STOP: motors cut", 5.0)
        assert "STATE  ESTOP" in tmux.wait_for("STATE  ESTOP", 5.0)
        tmux.keys("q")
        end = time.monotonic() + 5.0
        while tmux.alive() and time.monotonic() < end:
            time.sleep(0.1)
        assert not tmux.alive()  # the console quit; the daemon goes on
        assert d.call("status")["result"]["state"] == "estop"
    finally:
        if tmux is not None:
            tmux.close()
        d.close()
