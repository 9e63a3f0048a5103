"""The lockstep scenario battery: every built-in scenario against its own pass criteria.

Each scenario file carries `expect:` (landed on the palm, safely held, landed
in place, no keep-out / speed / fence violation, the failsafe taken …);
`falconryd.sim.lockstep.evaluate` turns those into named checks. A scenario
passes when every check holds.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from falconryd.sim.lockstep import run_scenario
from falconryd.sim.scenarios import list_scenarios

pytestmark = pytest.mark.battery  # long: -m 'not battery' for a quick run


@pytest.mark.parametrize("name", list_scenarios())
def test_scenario_meets_its_expectations(name: str, tmp_path: Path) -> None:
    r = run_scenario(name, seed=0, log_path=tmp_path / "f.mcap")
    failed = {k: v for k, v in r.checks.items() if not v}
    assert r.checks, f"{name} declares no expectations"
    assert not failed, (failed, r.final_state, r.metrics.get("violations"), r.events[-6:])
    assert not r.metrics["violations"], r.metrics["violations"]


@pytest.mark.parametrize("name", ["stay-approach", "radio-loss", "drone-mocap-dropout"])
def test_scenario_on_mavlink(name: str, tmp_path: Path) -> None:
    r = run_scenario(name, seed=1, backend="mavlink", log_path=tmp_path / "f.mcap")
    assert r.passed, ({k: v for k, v in r.checks.items() if not v}, r.final_state)


@pytest.mark.parametrize("seed", [4, 5])
def test_paper_planner_also_lands_safely(seed: int, tmp_path: Path) -> None:
    r = run_scenario("palm-landing", seed=seed, planner="paper", log_path=tmp_path / "f.mcap")
    assert r.metrics["landed"] and not r.metrics["violations"]


def test_each_expectation_can_fail() -> None:
    """The checks are real: a run that breaks each expectation fails it."""
    from falconryd.sim.lockstep import LockstepResult, Observed, evaluate
    from falconryd.sim.scenarios import load_scenario
    from falconryd.sim.world import World

    sc = load_scenario("palm-landing")
    sc.expect = {
        "landed": True, "max_landing_error_m": 0.05, "no_violations": True,
        "never_from_behind": True, "no_approach_while_bent": True, "max_gesture_changes": 3,
        "stays_in_fence": True, "failsafe_taken": True, "final_states": ["landed_on_palm"],
        "lands_in_place": True, "max_rmse_m": 0.1, "max_lag_s": 0.2,
    }  # fmt: skip
    bad = Observed(
        states=["idle", "takeoff", "approach"], gesture_changes=9, approach_while_bent_s=2.0,
        behind_s=1.5, left_fence=True,
    )  # fmt: skip
    metrics = {
        "landed": False, "landing_error_m": 0.2, "violations": [{"kind": "keep_out"}],
        "rmse_m": 0.3, "lag_s": 1.0,
    }  # fmt: skip
    r = LockstepResult("palm-landing", 0, "smooth", "crazyradio", metrics, "approach", 10.0, None)
    r.observed = bad
    checks = evaluate(sc, r, World(sc, 0))
    assert checks and not any(checks.values()), checks
