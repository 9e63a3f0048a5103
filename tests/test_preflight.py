"""The pre-flight checklist (pure): each check passes on a good scene and names itself when not."""

from __future__ import annotations

import math

import numpy as np
import pytest

from falconryd.config import Config
from falconryd.geometry import quat_from_euler
from falconryd.preflight import render, run_checks
from falconryd.scene import BodyState, Scene
from falconryd.setpoint import Telemetry

NOW = 100.0


def body(p, *, age=0.01, trusted=True, tilt_deg=0.0) -> BodyState:
    q = quat_from_euler(math.radians(tilt_deg), 0.0, 0.0)
    return BodyState(np.array(p, dtype=float), np.zeros(3), q, age, trusted)


def good_scene(**over) -> Scene:
    parts = {
        "drone": body((2.5, 0.0, 0.02)),
        "palm": body((0.3, 0.2, 1.1)),
        "chest": body((0.0, 0.0, 1.3)),
    }
    parts.update(over)
    return Scene(NOW, parts["chest"], parts["palm"], parts["drone"])


def good_tel(**over) -> Telemetry:
    t = Telemetry(connected=True, last_rx_s=NOW - 0.05, battery_v=8.0, state="disarmed",
                  position=np.array([2.51, 0.0, 0.02]))  # fmt: skip
    for k, v in over.items():
        setattr(t, k, v)
    return t


def failed(checklist) -> set[str]:
    return {c.key for c in checklist.failed}


def test_all_pass_on_a_good_scene() -> None:
    cl = run_checks(Config(), good_scene(), good_tel(), NOW)
    assert cl.passed, cl.refusal()
    text = render(cl.as_dict())
    assert text.endswith("ready to fly") and "✗" not in text


@pytest.mark.parametrize(
    ("scene_over", "tel_over", "key", "words"),
    [
        ({}, {"last_rx_s": NOW - 3.0}, "link", "radio link is down"),
        ({}, {"connected": False, "last_rx_s": None}, "link", "nothing heard"),
        ({}, {"state": "locked"}, "vehicle_unlocked", "power-cycle"),
        ({}, {"rtt_s": 0.21}, "link_fast", "radio link is slow (round trip 210 ms"),
        ({}, {"ack_quality": 0.22}, "link_clean", "loses too much (22 % of our requests "
         "answered, at least 30 %)"),
        ({"drone": None}, {}, "drone_tracked", "drone is not seen"),
        ({"drone": body((2.5, 0, 0.02), age=0.5)}, {}, "drone_tracked", "stale"),
        ({"palm": body((0.3, 0.2, 1.1), trusted=False)}, {}, "palm_tracked", "palm"),
        ({"chest": None}, {}, "chest_tracked", "chest"),
        ({"drone": body((2.5, 0, 0.6))}, {"position": np.array([2.5, 0, 0.6])},
         "drone_on_floor", "not on the floor"),
        ({"drone": body((2.5, 0, 0.02), tilt_deg=14)}, {}, "drone_level", "tilted 14°"),
        ({"drone": body((3.4, 0, 0.02))}, {"position": np.array([3.4, 0, 0.02])},
         "drone_in_fence", "outside the fence"),
        ({}, {"position": np.array([2.6, 0.0, 0.02])}, "estimate_agrees", "10 cm off"),
        ({}, {"position": None}, "estimate_agrees", "no position estimate"),
        ({}, {"battery_v": 7.0}, "battery", "battery is low (7.00 V)"),
        ({"chest": body((3.5, 0, 1.3))}, {}, "user_in_room", "outside the room"),
    ],
)  # fmt: skip
def test_each_failure_is_named_in_operator_words(scene_over, tel_over, key, words) -> None:
    cl = run_checks(Config(), good_scene(**scene_over), good_tel(**tel_over), NOW)
    line = cl.refusal()
    assert key in failed(cl) and words in line and "\n" not in line, line
    if key != "drone_tracked":
        assert cl.as_dict()["failed"] == [key], line
    else:  # what depends on the drone's pose fails too, without repeating the cause
        assert line.count(";") == 0 and "the drone" in line, line


def test_a_link_at_30_percent_loss_each_way_may_fly() -> None:
    # bench/stress.py's `loss` case answers about half of the probes: flown (the commands are
    # resent within their budget), not refused; a link at half that is refused.
    assert run_checks(Config(), good_scene(), good_tel(ack_quality=0.49), NOW).passed
    assert "link_clean" in failed(run_checks(Config(), good_scene(), good_tel(ack_quality=0.25),
                                             NOW))  # fmt: skip


def test_several_failures_all_named_in_one_line() -> None:
    cl = run_checks(Config(), good_scene(drone=None), None, NOW,
                    flightlog_error="the flight log failed (disk full)")  # fmt: skip
    assert {"link", "drone_tracked", "battery", "flightlog"} <= failed(cl)
    line = cl.refusal()
    assert "radio is not connected" in line and "drone is not seen" in line
    assert "the flight log failed (disk full)" in line


def test_relaunch_from_the_palm_skips_the_floor_check() -> None:
    up = body((0.3, 0.2, 1.15))
    tel = good_tel(position=np.array([0.3, 0.2, 1.15]))
    assert "drone_on_floor" in failed(run_checks(Config(), good_scene(drone=up), tel, NOW))
    assert run_checks(Config(), good_scene(drone=up), tel, NOW, from_palm=True).passed


def test_a_timing_fault_still_held_refuses_start_then_clears() -> None:
    """Seen: a 0.74 s loop stall right after connecting, `start` 0.25 s later accepted, and
    the flight went straight to its failsafe. The stall is named instead, and once the
    monitor no longer holds it, `start` is allowed."""
    from falconryd.loop_watchdog import FAULT_HOLD_S, classify_stall
    from falconryd.safety.monitor import Fault, SafetyMonitor

    monitor = SafetyMonitor(Config())
    stall = classify_stall(0.74)
    monitor.report(Fault(stall.kind, stall.action, stall.reason, stall.value), NOW - 0.25,
                   FAULT_HOLD_S)  # fmt: skip
    cl = run_checks(Config(), good_scene(), good_tel(), NOW, held_faults=monitor.held_faults(NOW))
    assert failed(cl) == {"daemon_on_time"}
    assert cl.refusal() == ("not ready to fly: the daemon stalled for 0.74 s just now "
                            "(a busy computer?): try again in a moment")  # fmt: skip
    later = NOW - 0.25 + FAULT_HOLD_S + 0.01
    assert monitor.held_faults(later) == ()
    assert run_checks(Config(), good_scene(), good_tel(), later,
                      held_faults=monitor.held_faults(later)).passed  # fmt: skip


def test_a_pack_latched_low_in_flight_is_refused_though_it_reads_high_at_rest() -> None:
    """A sagging pack went low in flight and recovers to ≥ 7.4 V at rest: its latched level
    refuses `start` (it clears only on a swap, `safety.battery`), the voltage alone would not."""
    from falconryd.safety.battery import CRITICAL, LOW

    assert run_checks(Config(), good_scene(), good_tel(battery_v=7.6), NOW).passed
    for level in (LOW, CRITICAL):
        cl = run_checks(Config(), good_scene(), good_tel(battery_v=7.6), NOW,
                        battery_level=level)  # fmt: skip
        assert failed(cl) == {"battery"}
        why = f"the battery went {level} in flight: swap the pack"
        assert cl.refusal() == f"not ready to fly: {why}"
