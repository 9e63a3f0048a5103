"""Stale and bunched mocap poses (issue 10): the world's faults, the daemon's answer, in lockstep.

Before the fix the daemon forwarded a late drone pose to the vehicle as if it were current,
and both vehicles' estimators fuse it on arrival (the Crazyflie's extpos has no time stamp;
PX4 falls back to the arrival time without a converged timesync): 100–250 ms of mocap
latency from the middle of the flight on made the on-board loops unstable — true speeds of
2–16 m/s, climbs to 2.5–22 m against a 1.0 m target (`bench/stale_poses.py`).
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
import pytest

from falconryd.config import Config
from falconryd.mocap.staleness import LateFilter
from falconryd.safety.pose_gate import LATE_FAULT, GateLimits, PoseGate
from falconryd.sim.lockstep import Lockstep
from falconryd.sim.scenarios import Scenario, ScenarioError, build_scenario, load_scenario
from falconryd.sim.world import World


def _scenario(faults: list[dict[str, Any]]) -> Scenario:
    base = load_scenario("palm-landing")
    return build_scenario({**base.raw, "faults": faults}, "palm-landing+faults", None)


def test_bunched_mocap_releases_frames_together_every_period() -> None:
    w = World(_scenario([{"kind": "mocap_bunched", "t": 1.0, "duration_s": 1.0, "period_s": 0.2}]),
              seed=0)  # fmt: skip
    base = w.scenario.mocap.latency_s
    assert w.link_delay("mocap", 0.5) == pytest.approx(base, abs=0.004)  # before: as usual
    # frames sent over one period all arrive at the period's end, together
    arrivals = [t + w.link_delay("mocap", t) for t in np.arange(1.01, 1.19, 1 / 120)]
    assert arrivals == pytest.approx([1.2] * len(arrivals), abs=1e-9)
    later = [t + w.link_delay("mocap", t) for t in np.arange(1.21, 1.39, 1 / 120)]
    assert later == pytest.approx([1.4] * len(later), abs=1e-9)
    assert w.link_delay("radio", 1.1) < 0.01  # the radio is not the mocap's receiver
    assert w.link_delay("mocap", 2.5) == pytest.approx(base, abs=0.004)  # after: as usual


def test_bunched_needs_a_period() -> None:
    with pytest.raises(ScenarioError, match=r"faults\[0\]\.period_s"):
        _scenario([{"kind": "mocap_bunched", "t": 1.0}])


def test_a_stream_late_as_a_whole_stays_late_and_its_wait_is_measured() -> None:
    f = LateFilter()
    for k in range(120):  # 1 s at the link's own 4 ms
        assert not f.late(k / 120, 100.0 + k / 120 + 0.004)
    assert f.wait_s == pytest.approx(0.0, abs=1e-9)
    # 80 ms later than usual: passed, with its wait (its age when read) measured
    assert not f.late(1.0, 100.0 + 1.0 + 0.084)
    assert f.wait_s == pytest.approx(0.08, abs=1e-3)  # less the reference's drift allowance
    # 250 ms late for 2 s: old frames, never taken for a restarted clock (it was, after 0.3 s)
    late = [f.late(1 + k / 120, 101.0 + k / 120 + 0.254) for k in range(1, 240)]
    assert all(late)


def test_the_burst_after_a_stall_is_not_a_late_stream_a_late_or_bunched_one_is() -> None:
    g = PoseGate(GateLimits.from_config(Config()))
    dt, p = 1 / 120, (2.0, 0.0, 1.0)
    for k in range(60):
        assert g.check(p, t=k * dt, latency_s=0.004).accepted
    # a stall: the frames that queued are read within a millisecond; old, but one burst
    burst = [g.check(p, t=0.6 + i * 1e-4, latency_s=0.14 - i * dt) for i in range(8)]
    assert all(v.accepted for v in burst) and g.late_fault(0.61) is None
    assert not g.check(p, t=0.602, latency_s=0.2).accepted  # older than the receiver's limit
    # 100 ms (± 20) late from t = 1.2 s: accepted (the Station moves them on), and the fault
    for k in range(60):
        assert g.check(p, t=1.2 + k * dt, latency_s=0.1 + 0.02 * math.sin(k)).accepted
    fault = g.late_fault(1.7)
    assert fault is not None and fault.startswith(LATE_FAULT), fault
    assert g.late_for(1.7) == pytest.approx(0.5, abs=0.05)
    # fresh again: the fault holds late_hold_s more, then clears
    t = 1.2 + 60 * dt
    for k in range(90):
        g.check(p, t=t + k * dt, latency_s=0.004)
    assert g.late_fault(t + 0.3) is not None and g.late_fault(t + 0.75) is None
    # bunched: fresh poses, but 0.2 s apart — the holes make the stream late
    t0 = t + 1.0
    for k in range(4):
        assert g.check(p, t=t0 + 0.2 * k, latency_s=0.004).accepted
    assert g.late_fault(t0 + 0.6) is not None


def _fly(backend: str, faults: list[dict[str, Any]], seed: int = 0) -> dict[str, Any]:
    """One lockstep palm-landing with `faults`; the truth's worst figures while airborne."""
    ls = Lockstep(_scenario(faults), seed=seed, backend=backend, log_detail="memory")  # type: ignore[arg-type]
    w, v_peak, z_peak = ls.world, 0.0, 0.0
    ls.begin()
    while ls.step():
        f = w.flapper
        if f.pz > 0.05:
            v_peak = max(v_peak, float(np.linalg.norm(f.velocity)))
            z_peak = max(z_peak, f.pz)
    r = ls.finish()
    fired = {e["intervention"] for e in r.events if e.get("kind") == "safety"}
    cuts = [e for e in w.flapper.events if "locked" in e[1]]
    gate = ls.station.core.pose_gate
    return {"v": v_peak, "z": z_peak, "state": r.final_state, "fired": fired, "cuts": cuts,
            "fence": r.checks.get("stays_in_fence", True),
            "late_poses": getattr(gate, "late_poses", 0),
            "forwarded": ls.station.core.counters["poses"]}  # fmt: skip


# 150 ms (± 30) of mocap latency from t = 1 s (the host turns busy before the start at 2 s,
# once the receiver has learnt the link's own latency). Before the fix the daemon forwarded
# those poses as current and the drone took off on estimates 150 ms behind: (CRTP, MAVLink)
# true peak speed 1.3–2.3 / 2.0–2.2 m/s, climbs to 2.4–2.7 m against the 1.0 m target.
LATE_STREAM = [{"kind": "mocap_latency", "t": 1.0, "extra_s": 0.15, "jitter_s": 0.03}]


@pytest.mark.parametrize("backend", ["crazyradio", "mavlink"])
def test_a_late_mocap_stream_brakes_and_lands_in_place_not_flown_as_current(
    backend: str, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.ERROR)
    out = _fly(backend, LATE_STREAM)
    assert out["v"] <= 1.0 + 0.3, out  # v_max + the overspeed margin
    assert out["z"] <= 1.5, out  # the target is 1.0 m
    assert out["fence"], out
    assert not out["cuts"], out  # no lock, no motor cut in the air
    assert out["late_poses"] > 100, out
    assert "mocap_late" in out["fired"], out  # braked on the late stream, named and logged
    assert out["state"] in ("halted", "idle"), out["state"]  # down, waiting for the operator
