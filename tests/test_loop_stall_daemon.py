"""The daemon watches itself, as a real process: SIGSTOP/SIGCONT of `falconryd run` in flight
(the world keeps running). A short stop brakes and hovers, then the flight goes on; a long
one lands in place. Both are counted in `status`, logged, and in the flight log. Bounds are
generous (a busy host): only the kind of reaction is asserted, never a rate.
"""

from __future__ import annotations

import signal
import time

from test_daemon import DaemonProc
from test_daemon import daemon_factory as daemon_factory  # the fixture
from test_daemon import world as world  # the fixture

from falconryd.flightlog.reader import load_log


def stop_for(d: DaemonProc, seconds: float) -> None:
    d.proc.send_signal(signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        d.proc.send_signal(signal.SIGCONT)


def events(d: DaemonProc) -> list[dict]:
    path = next((d.tmp / "flights").glob("flight-*.mcap"))  # the flight's own log
    return list(load_log(path).channel("/events").messages)


def test_sigstop_short_brakes_then_goes_on_long_lands_in_place(world, daemon_factory):
    d = daemon_factory(world)
    d.wait_ready()
    d.start_flight()
    d.wait_state({"stay", "approach", "final"}, 20)
    time.sleep(0.5)
    stop_for(d, 0.3)
    st = d.call("status")["result"]
    assert st["daemon"]["loop"]["stalls"] >= 1 and st["daemon"]["loop"]["max_stall_s"] >= 0.25
    assert st["timing"].get("loop_stall", 0) >= 1, st["timing"]
    assert st["last_fault"] in ("loop_stall", "tick_late", "drone_stale"), st["last_fault"]
    # brake and hover, then the flight goes on (no landing for a short stall)
    d.wait_state({"stay", "approach", "final"}, 10)
    time.sleep(1.0)
    # 0.55 s: past the long-stall threshold (0.5 s) with 0.45 s to spare before the drone's
    # own 1 s keep-alive watchdog cuts the motors (a busy machine resumes the process late)
    stop_for(d, 0.55)
    st = d.wait_state({"failsafe", "landing", "idle", "halted"}, 5)
    assert st["timing"].get("loop_stall_long", 0) >= 1, st["timing"]
    # landed in place, confirmed by the vehicle; nothing was heard from the drone for the
    # length of the stop (over radio.link_timeout_s), so the daemon also counts the link as
    # lost and waits for `reset` (halted) — never resuming by itself
    st = d.wait_state({"idle", "halted"}, 20)
    log = d.log()
    assert "timing: the daemon stalled for" in log
    assert "radio: land" in log
    d.terminate_and_wait(15)
    # the monitor records each timing fault as one of its interventions
    kinds = [e.get("intervention") for e in events(d) if e.get("kind") == "safety"]
    assert "loop_stall" in kinds and "loop_stall_long" in kinds, kinds
