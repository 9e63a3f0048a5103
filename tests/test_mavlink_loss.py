"""The MAVLink drone takes off through a lossy radio (lockstep: 30 % loss each way from t = 0).

Seeds that did not take off before the retry budget (bench/stress.py's `loss` case in real
time showed the same: "ARM: no acknowledgement after 4 tries"): 0 (ARM), 15 (NAV_TAKEOFF),
22 (five ARMs reached PX4, every ACK lost: confirmed by its HEARTBEAT now).
"""

from __future__ import annotations

import copy

import pytest

from falconryd.sim.lockstep import Lockstep
from falconryd.sim.scenarios import build_scenario, load_scenario


def takeoff_under_loss() -> object:
    raw = copy.deepcopy(load_scenario("palm-landing").raw)
    raw.update(name="takeoff-under-loss", duration_s=9.0, expect={})
    raw["faults"] = [
        {"kind": "packet_loss", "link": "radio", "rate": 0.3, "t": 0.0, "duration_s": 60.0}
    ]
    return build_scenario(raw, "tests/test_mavlink_loss.py")


@pytest.mark.parametrize("seed", [0, 15, 22])
def test_a_lossy_link_still_takes_off(seed: int) -> None:
    ls = Lockstep(takeoff_under_loss(), seed=seed, backend="mavlink")
    ls.run()
    states = [e["state"] for e in ls.events if e.get("kind") == "state"]
    failed = [e["reason"] for e in ls.events if e.get("intervention") == "command_failed"]
    assert "stay" in states and not failed, (states, failed)
    assert ls.world.flapper.pz > 0.5  # up in the air
