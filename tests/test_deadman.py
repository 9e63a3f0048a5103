"""The drone's dead-man when the PC or the radio goes silent (lockstep, both backends).

On the Crazyflie it is the commander's setpoint watchdog (level out at 0.5 s,
motors off at 2 s): falconryd never arms the 1 s emergency-stop watchdog and
streams the take-off (`radio/streamed_takeoff.py`). PX4 has its own offboard-
loss failsafe. A silence under 2 s is ridden out and the daemon lands in place;
a longer one stops the Crazyflie, and the daemon says so (never "landed").
"""

from __future__ import annotations

from importlib.resources import files

import pytest
import yaml

from falconryd.sim.lockstep import run_scenario
from falconryd.sim.scenarios import build_scenario


def _silence(t: float, duration_s: float, expect: dict) -> object:
    raw = yaml.safe_load((files("falconryd.sim") / "scenarios" / "radio-loss.yaml").read_text())
    raw["faults"] = [{"kind": "radio_silence", "t": t, "duration_s": duration_s}]
    raw["expect"] = expect
    return build_scenario(raw, f"radio-silence-{duration_s}")


@pytest.mark.parametrize("backend", ["crazyradio", "mavlink"])
def test_a_silence_of_1_5_s_mid_approach_is_ridden_out_then_landed_in_place(backend: str) -> None:
    sc = _silence(10.5, 1.5, {"no_violations": True, "no_lock": True, "final_states": ["halted"]})
    r = run_scenario(sc, seed=2, backend=backend)
    assert r.passed, ({k: v for k, v in r.checks.items() if not v}, r.final_state, r.events[-6:])


def test_a_silence_of_1_5_s_mid_climb_is_ridden_out_on_the_crazyflie() -> None:
    sc = _silence(3.0, 1.5, {"no_violations": True, "no_lock": True, "final_states": ["halted"]})
    r = run_scenario(sc, seed=2, backend="crazyradio")
    assert r.passed, ({k: v for k, v in r.checks.items() if not v}, r.final_state, r.events[-6:])


def test_a_silence_over_2_s_stops_the_crazyflie_and_the_daemon_says_so() -> None:
    """The dead-man still works: 2.5 s without a setpoint stops the motors; the daemon
    reports the lock (estop, `vehicle_locked`), it never claims a landing."""
    sc = _silence(10.5, 2.5, {"no_violations": True})
    r = run_scenario(sc, seed=2, backend="crazyradio")
    assert r.final_state == "estop", (r.final_state, r.events[-6:])
    said = [e.get("intervention") for e in r.events if e.get("kind") == "safety"]
    assert "vehicle_locked" in said, said
    assert not [e for e in r.events if e.get("kind") == "state" and e.get("state") == "landed"]
