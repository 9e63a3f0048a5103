"""Stale and bunched mocap poses (issue 10): the world's faults, the daemon's answer, in lockstep.

Before the fix the daemon forwarded a late drone pose to the vehicle as if it were current,
and both vehicles' estimators fuse it on arrival (the Crazyflie's extpos has no time stamp;
PX4 falls back to the arrival time without a converged timesync): 100–250 ms of mocap
latency from the middle of the flight on made the on-board loops unstable — true speeds of
2–16 m/s, climbs to 2.5–22 m against a 1.0 m target (`bench/stale_poses.py`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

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
