"""The mocap against the drone's own estimate, in flight (safety/estimate_check.py)."""

from __future__ import annotations

import numpy as np

from falconryd.safety.estimate_check import FAULT, HOLD_S, EstimateCheck
from falconryd.scene import BodyState
from falconryd.setpoint import Telemetry

P = np.array([1.0, 0.5, 1.2])


def drone(p=P, v=(0.0, 0.0, 0.0), trusted=True) -> BodyState:
    return BodyState(np.asarray(p, float), np.asarray(v, float), np.array([0, 0, 0, 1.0]), 0.01,
                     trusted)  # fmt: skip


def tel(now: float, est, age: float = 0.02) -> Telemetry:
    return Telemetry(connected=True, last_rx_s=now - age, position=np.asarray(est, float))


def run(check: EstimateCheck, est, seconds: float, **kw) -> list[str | None]:
    out = []
    for k in range(int(seconds * 10)):
        now = 10.0 + k * 0.1
        out.append(check.update(drone(**kw), tel(now, est), now, airborne=True))
    return out


def test_agreement_within_a_few_centimetres_is_silent() -> None:
    assert set(run(EstimateCheck(), P + np.array([0.05, -0.04, 0.02]), 5.0)) == {None}


def test_a_sustained_disagreement_is_the_named_fault_after_the_hold() -> None:
    got = run(EstimateCheck(), P + np.array([0.5, 0.0, 0.0]), 2.0)
    first = next(i for i, r in enumerate(got) if r is not None)
    assert abs(first * 0.1 - HOLD_S) < 0.11  # not sooner than the hold, nor much later
    assert got[first].startswith(FAULT) and "0.50 m" in got[first]


def test_a_short_disagreement_is_not_a_fault() -> None:
    c = EstimateCheck()
    off = P + np.array([0.6, 0, 0])
    for k in range(3):  # 0.3 s off, as an estimator re-converging after a dropout
        now = 10 + k * 0.1
        assert c.update(drone(), tel(now, off), now, True) is None
    assert c.update(drone(), tel(10.3, P), 10.3, True) is None
    for k in range(4):  # the hold starts afresh
        now = 10.4 + k * 0.1
        assert c.update(drone(), tel(now, off), now, True) is None


def test_speed_times_telemetry_age_is_allowed() -> None:
    # 1 m/s with telemetry 0.25 s old: 0.35 m behind is what the age explains, not a fault.
    c = EstimateCheck()
    for k in range(20):
        now = 10.0 + k * 0.1
        behind = P - np.array([0.35, 0, 0])
        got = c.update(drone(v=(1.0, 0, 0)), tel(now, behind, age=0.25), now, True)
        assert got is None


def test_nothing_is_judged_on_the_ground_stale_or_untracked() -> None:
    c = EstimateCheck()
    far = P + np.array([2.0, 0, 0])
    for k in range(20):
        now = 10.0 + k * 0.1
        assert c.update(drone(), tel(now, far), now, airborne=False) is None
        assert c.update(drone(), tel(now, far, age=0.5), now, airborne=True) is None
        assert c.update(drone(trusted=False), tel(now, far), now, airborne=True) is None
        assert c.update(None, tel(now, far), now, airborne=True) is None
        assert c.update(drone(), None, now, airborne=True) is None


def test_a_drone_whose_estimate_walks_off_lands_in_place_named(monkeypatch, tmp_path) -> None:
    # The simulated Crazyflie's estimator reports 0.6 m off from 9 s on (the mocap stays
    # right): the flight ends with the named fault and a landing in place, never the palm.
    from falconryd.sim.crtp_vehicle import CrtpVehicle
    from falconryd.sim.lockstep import run_scenario

    honest = CrtpVehicle._log_value

    def diverged(self: CrtpVehicle, full: str) -> float:
        v = honest(self, full)
        return v + 0.6 if full == "stateEstimate.x" and self.flapper.t > 9.0 else v

    monkeypatch.setattr(CrtpVehicle, "_log_value", diverged)
    r = run_scenario("palm-landing", seed=0, log_path=tmp_path / "f.mcap")
    named = [e for e in r.events if e.get("intervention") == "estimate_disagrees"]
    assert named and FAULT in named[0]["reason"], r.events[-8:]
    states = [e["state"] for e in r.events if e.get("kind") == "state"]
    assert "failsafe" in states and r.final_state != "landed_on_palm", states
    assert not r.metrics["violations"]
