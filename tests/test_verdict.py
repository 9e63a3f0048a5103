"""One verdict for both drivers (`sim/verdict.py`), and the world on its own fixed grid.

Lockstep judges from memory, the real-time runner from the logs; the same
flight judged both ways must give the same checks. A world that fell behind
the wall clock makes its run invalid, never passed.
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

from falconryd.flightlog.reader import load_log
from falconryd.sim.lockstep import Lockstep, world_end
from falconryd.sim.runner import free_udp_port, judge_realtime, read_ready, read_report
from falconryd.sim.scenarios import load_scenario
from falconryd.sim.verdict import WORLD_LAG_LIMIT_S, Verdict, WorldEnd, verdict
from falconryd.sim.world_process import PHYSICS_PERIOD_S, WorldOptions, WorldProcess


def test_log_judged_like_memory(tmp_path: Path) -> None:
    """The runner's path (flight log with /truth + the world's closing report) gives the
    checks lockstep computes from memory, on a passing and on a failing scenario."""
    for name, seed in (("palm-landing", 3), ("radio-loss", 1), ("low-battery", 1005)):
        log = tmp_path / f"{name}.mcap"
        run = Lockstep(name, seed=seed, log_path=log)
        r = run.run()
        end = world_end(run.world)
        report = {
            "done": True, "world_lag_max_s": 0.0, "motors_on": end.motors_on,
            "locked": end.locked, "position": list(end.position),
            "touchdowns": [list(x) for x in end.touchdowns],
        }  # fmt: skip
        sc = load_scenario(name).resolve(seed)
        _, v = judge_realtime(sc, load_log(log), report)
        assert v.checks == r.checks, (name, v.checks, r.checks)
        assert v.passed == r.passed


def test_lagging_world_makes_the_run_invalid() -> None:
    end = WorldEnd(False, False, (0.0, 0.0, 0.0), lag_max_s=WORLD_LAG_LIMIT_S + 0.01)
    v = verdict({"landed": True}, end)
    assert not v.passed and v.invalid and "lagged 60 ms" in v.summary
    v = verdict({"landed": True}, WorldEnd(False, False, (0, 0, 0), lag_max_s=0.01))
    assert v.passed and v.summary == "passed"
    v = Verdict({"landed": True, "no_violations": False})
    assert not v.passed and v.failed == ["no_violations"] and "no_violations" in v.summary
    # A world stopped on purpose (bench/stress.py stop-world-2) lags by the stop: judged, not
    # invalid; a starved host on top of it still is.
    stopped = WorldEnd(False, False, (0, 0, 0), lag_max_s=2.003)
    assert verdict({"landed": False}, stopped, stopped_s=2.0).summary == "FAILED: landed"
    late = WorldEnd(False, False, (0, 0, 0), lag_max_s=2.2)
    assert verdict({"landed": True}, late, stopped_s=2.0).invalid
    # ... and so is a second episode of lag beside the stop, however short the stop's limit
    # makes it look (stress, stop-world-2 seed 1: 2.0 s, then 526 ms while the host was busy)
    two = WorldEnd(False, False, (0, 0, 0), lag_max_s=2.001, lag_episodes_s=[2.001, 0.526])
    v = verdict({"landed": True}, two, stopped_s=2.0)
    assert v.invalid and "beside the 2 s stop" in v.summary and "526 ms" in v.summary
    one = WorldEnd(False, False, (0, 0, 0), lag_max_s=2.001, lag_episodes_s=[2.001, 0.04])
    assert verdict({"landed": True}, one, stopped_s=2.0).passed


def test_world_steps_on_its_grid_and_measures_its_lag(tmp_path: Path) -> None:
    """A late wake-up catches up in fixed steps, logging the truth every 10 ms on the way."""
    wp = WorldProcess(
        load_scenario("palm-landing"), 0, WorldOptions(truth_log=tmp_path / "truth.mcap")
    )
    wp.measuring = True
    wp.advance(0.0411)
    assert wp.world.t == pytest.approx(0.040) and wp.world.flapper.t == pytest.approx(0.040)
    assert wp.lag_max_s == pytest.approx(0.0411 - PHYSICS_PERIOD_S, abs=1e-9)
    wp.advance(0.0425)  # on time: less than one grid step late
    assert wp.lag_max_s < 0.04 and wp.world.t == pytest.approx(0.042)
    wp.advance(0.3)  # 256 ms late
    assert wp.lag_max_s == pytest.approx(0.3 - 0.044, abs=1e-9) and wp.lag_events == 1
    wp.advance(0.301)  # on time again: the episode ended
    wp.advance(0.4)  # 98 ms late: a second episode
    assert wp.lag_episodes == pytest.approx([0.256, 0.098], abs=1e-9)
    wp.recorder.close()
    truth = load_log(tmp_path / "truth.mcap").channel("/truth")
    assert truth.t.tolist()[:30] == pytest.approx([0.01 * k for k in range(1, 31)])
    rep = wp.report()
    assert rep["done"] and rep["world_lag_max_s"] == pytest.approx(0.256, abs=1e-3)
    assert rep["world_lag_episodes_s"] == pytest.approx([0.256, 0.098], abs=1e-3)


def test_a_world_catching_up_runs_the_vehicles_own_logic_on_its_grid() -> None:
    """After a stall the world steps 2 s at once; the drone's firmware would have acted
    during them (here the emergency-stop watchdog, 1 s after its last keep-alive), not at
    the first poll after the catch-up."""
    from falconryd.radio import crtp
    from falconryd.sim.crtp_vehicle import CrtpVehicle

    wp = WorldProcess(load_scenario("palm-landing"), 0, WorldOptions())
    vehicle = CrtpVehicle(wp.world.flapper)
    wp.supervisors = [vehicle.supervise]
    wp.advance(0.1)
    vehicle.receive(crtp.supervisor_watchdog(), 0.1)  # the keep-alive starts, then silence
    wp.advance(2.1)  # a 2 s stall, caught up in one call
    stops = [t for t, e in wp.world.flapper.events if e == "emergency_stop"]
    assert stops and stops[0] == pytest.approx(1.1 + 0.01, abs=0.011), stops


@pytest.mark.realtime
def test_stopped_world_reports_its_lag(tmp_path: Path) -> None:
    """SIGSTOP of the world process for 0.3 s: its closing report says it lagged ≥ 0.3 s."""
    cmd = [
        sys.executable, "-m", "falconryd", "world", "--natnet-port", str(free_udp_port(True)),
        "--crtp-port", str(free_udp_port()), "--mavlink-port", str(free_udp_port()),
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        read_ready(proc, 30.0)
        time.sleep(0.3)
        os.kill(proc.pid, signal.SIGSTOP)
        time.sleep(0.3)
        os.kill(proc.pid, signal.SIGCONT)
        time.sleep(0.3)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(10)
    report = read_report(proc)
    assert report is not None and report["done"]
    # A lower bound only: a busy host can only make the world later.
    assert report["world_lag_max_s"] >= 0.29, report
    assert report["world_lag_events"] >= 1
    assert "behind the wall clock" in proc.stderr.read()  # type: ignore[union-attr]
    assert json.dumps(report)


def test_held_world_starts_its_scenario_on_release(tmp_path: Path) -> None:
    """`--hold`: nothing moves until SIGUSR1; then scenario time starts at 0 from there."""
    import io

    wp = WorldProcess(load_scenario("palm-landing"), 0, WorldOptions(hold=True))
    wp._out = io.StringIO()
    wp.advance(5.0)
    assert wp.world.t == 0.0 and wp.world_t(5.0) == 0.0 and wp.lag_max_s == 0.0
    wp.t0 -= 7.0  # as if the endpoints had served for 7 s
    wp.release()
    started = json.loads(wp._out.getvalue())
    assert started["started"] and started["t0_monotonic"] == pytest.approx(wp.t0 + wp.offset)
    assert wp.offset == pytest.approx(7.0, abs=0.5)
    wp.advance(wp.offset + 0.1)
    assert wp.world.t == pytest.approx(0.1) and wp.world_t(wp.offset + 0.1) == pytest.approx(0.1)


def test_a_land_in_place_ends_on_the_palm_only_when_it_was_over_it() -> None:
    """`lands_in_place_or_on_palm` (issue 10 §8): straight down from where the failsafe
    began — the palm if the drone was over it then, else the floor."""
    from falconryd.config import Config
    from falconryd.sim.verdict import Observer, evaluate

    sc = load_scenario("low-battery")
    sc.expect = {"lands_in_place_or_on_palm": True}
    chest, facing, palm = (0.0, 0.0, 1.3), (1.0, 0.0, 0.0), (0.6, 0.0, 1.1)

    def judged(drone_at_fault, touchdown: str, end_xy, motors_on=False) -> bool:
        obs = Observer(Config())
        obs.sample(0.0, "approach", "approach", (1.5, 0.0, 1.2), chest, facing, "stretched",
                   palm=palm)  # fmt: skip
        obs.sample(0.1, "failsafe", "approach", drone_at_fault, chest, facing, "stretched",
                   "low", palm)  # fmt: skip
        end = WorldEnd(motors_on, False, (*end_xy, 1.1 if touchdown == "palm" else 0.0),
                       touchdowns=[(3.0, touchdown)])  # fmt: skip
        return evaluate(sc, {}, "idle", obs.observed, end)["lands_in_place_or_on_palm"]

    assert judged((0.62, 0.01, 1.28), "palm", (0.61, 0.0))  # over the palm: onto it
    assert judged((1.5, 0.3, 1.0), "floor", (1.5, 0.3))  # elsewhere: onto the floor
    assert judged((0.62, 0.01, 1.28), "floor", (0.62, 0.0))  # over it, the hand moved away
    assert not judged((0.85, 0.0, 1.28), "palm", (0.62, 0.0))  # not over it, yet on the palm
    assert not judged((0.62, 0.01, 0.9), "palm", (0.61, 0.0))  # under the palm: not over it
    assert not judged((1.5, 0.3, 1.0), "floor", (2.3, 0.3))  # flew off before landing
    assert not judged((1.5, 0.3, 1.0), "floor", (1.5, 0.3), motors_on=True)


def test_the_battery_rule_is_judged_by_where_the_low_found_the_drone() -> None:
    """`lands_by_the_battery_rule` (low-battery-approach): low in FINAL → the descent onto
    the palm finishes, no failsafe; low anywhere else in the air → a failsafe lands it in
    place; low only once on the ground → the scenario tested nothing, a failure."""
    from falconryd.config import Config
    from falconryd.sim.verdict import Observer, evaluate

    sc = load_scenario("low-battery-approach")
    sc.expect = {"lands_by_the_battery_rule": True}
    chest, facing, palm = (0.0, 0.0, 1.3), (1.0, 0.0, 0.0), (0.6, 0.0, 1.1)

    def judged(states: list[str], touchdown: str, final: str, end_xy=(0.61, 0.0),
               at=(0.62, 0.01)) -> bool:  # fmt: skip
        obs = Observer(Config())
        obs.sample(0.0, "approach", "approach", (1.5, 0.0, 1.2), chest, facing, "stretched",
                   palm=palm)  # fmt: skip
        for k, st in enumerate(states, 1):
            obs.sample(0.1 * k, st, "approach", (*at, 1.2), chest, facing, "stretched",
                       "low", palm)  # fmt: skip
        end = WorldEnd(False, False, (*end_xy, 1.1 if touchdown == "palm" else 0.0),
                       touchdowns=[(3.0, touchdown)])  # fmt: skip
        return evaluate(sc, {}, final, obs.observed, end)["lands_by_the_battery_rule"]

    assert judged(["final"], "palm", "landed_on_palm")  # the descent finished on the palm
    assert not judged(["final", "failsafe"], "palm", "idle")  # it should have finished
    assert not judged(["final"], "floor", "idle")
    assert judged(["failsafe"], "palm", "idle")  # over the palm when the failsafe began
    # 12 cm off the palm, drifting onto it braking (seeds 1013, 1026): still in place ...
    assert judged(["failsafe"], "palm", "idle", at=(0.72, 0.0), end_xy=(0.64, 0.0))
    # ... but a touchdown on the palm 30 cm from where the failsafe began is not
    assert not judged(["failsafe"], "palm", "idle", at=(0.9, 0.0), end_xy=(0.6, 0.0))
    assert judged(["failsafe"], "floor", "idle")  # the hand moved away: the floor
    assert not judged(["failsafe"], "floor", "idle", end_xy=(1.5, 0.5))  # not in place
    assert not judged(["landed_on_palm"], "palm", "landed_on_palm")  # low only after landing
