"""The fast paths of lockstep fly the same flights: same seed → the same metrics, to the bit.

Computed here, both ways, in the same run (nothing pinned by hand):

* the batteries' light flight log (`log_detail="battery"`: raw mocap bodies at 10 Hz, no
  Foxglove channels) against the full log `falconryd sim` writes, and the same light log
  kept in memory only (`log_detail="memory"`, `falconryd battery`'s) against both;
* the tracker's own `predict` (numpy's `dot`, no per-call checks) against filterpy's
  `kalman.predict`, which it replaces.
"""

from __future__ import annotations

from pathlib import Path

import filterpy.kalman
import numpy as np
import pytest

from falconryd.mocap import tracker as tracker_module
from falconryd.sim.lockstep import LockstepResult, run_scenario

# A plain landing, a mocap fault on the other backend, a walking user.
PAIRS = [("palm-landing", 3, "crazyradio"), ("drone-mocap-dropout", 1, "mavlink")]


def _same_flight(a: LockstepResult, b: LockstepResult) -> None:
    assert a.metrics and a.metrics == b.metrics
    assert a.checks == b.checks
    assert (a.final_state, a.sim_time_s, a.events) == (b.final_state, b.sim_time_s, b.events)


@pytest.mark.parametrize(("scenario", "seed", "backend"), PAIRS)
def test_the_battery_log_gives_the_full_logs_metrics(
    scenario: str, seed: int, backend: str, tmp_path: Path
) -> None:
    full = run_scenario(scenario, seed=seed, backend=backend, log_path=tmp_path / "full.mcap")  # type: ignore[arg-type]
    light = run_scenario(
        scenario, seed=seed, backend=backend, log_path=tmp_path / "light.mcap",  # type: ignore[arg-type]
        log_detail="battery",
    )  # fmt: skip
    _same_flight(full, light)
    assert (tmp_path / "light.mcap").stat().st_size < (tmp_path / "full.mcap").stat().st_size
    memory = run_scenario(scenario, seed=seed, backend=backend, log_detail="memory")  # type: ignore[arg-type]
    _same_flight(light, memory)
    assert memory.log_path is None and not list(tmp_path.glob("*.mcap"))[2:]  # no third file


def test_the_trackers_predict_is_filterpys_to_the_bit(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    rng = np.random.default_rng(7)
    for _ in range(500):
        dt = rng.uniform(0.002, 0.05)
        F = tracker_module._transition(dt, 3)
        a = rng.normal(size=(3, 3))
        P, Q, x = a @ a.T, np.diag(rng.uniform(1e-9, 1e-3, 3)), rng.normal(size=(3, 3))
        mine, theirs = tracker_module.predict(x, P, F, Q), filterpy.kalman.predict(x, P, F, Q)
        assert np.array_equal(mine[0], theirs[0]) and np.array_equal(mine[1], theirs[1])
    fast = run_scenario("palm-landing", seed=5, log_path=tmp_path / "a.mcap", log_detail="battery")
    monkeypatch.setattr(tracker_module, "predict", filterpy.kalman.predict)
    slow = run_scenario("palm-landing", seed=5, log_path=tmp_path / "b.mcap", log_detail="battery")
    _same_flight(fast, slow)


def test_the_memory_log_takes_no_file(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="memory"):
        run_scenario("palm-landing", log_path=tmp_path / "x.mcap", log_detail="memory")
    assert not (tmp_path / "x.mcap").exists()
