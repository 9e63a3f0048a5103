"""Shared test fixtures and paths."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from _data import DATA
from hypothesis import settings

# Property tests stay randomised on a developer's machine (a new counterexample is pinned
# with @example where it was found); CI runs them derandomised, without an example
# database, so a red build is never luck (`.ci/run` sets HYPOTHESIS_PROFILE=ci).
settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("dev", print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci" if os.environ.get("CI") else "dev"))


@pytest.fixture
def test_data() -> Path:
    """The real recordings bundled in tests/data (read-only)."""
    return DATA


REALTIME_PRIORITY = 10  # the unit's CPUSchedulingPriority (systemd/falconryd.service)
_saved_policy: list[tuple[int, os.sched_param]] = []


def _wall_clock(item: pytest.Item) -> bool:
    return any(item.get_closest_marker(m) for m in ("realtime", "wallclock"))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Under pytest-xdist (`--dist loadgroup`, the README's command) the wall-clock tests form
    one group, so they fly one at a time on one worker while the other runs the lockstep and
    unit tests: two real-time flights side by side on 2 cores starved each other's daemons.
    Every other test is grouped by its file, as `--dist loadfile` would (module fixtures)."""
    for item in items:
        group = "wall-clock" if _wall_clock(item) else item.nodeid.split("::", 1)[0]
        item.add_marker(pytest.mark.xdist_group(group))


# Tests that run on the wall clock (markers `realtime`, `wallclock`) run at SCHED_FIFO, as the
# unit runs the daemon, where the OS allows it (root, or CAP_SYS_NICE): a machine loaded by
# other jobs then cannot starve the world, the daemon or the test's loop for tens of ms, which
# is what made them flake. Set before the test's fixtures (a module-scoped world process is
# started by the first test's setup) and kept until after their teardown; the processes and
# threads they start inherit it; the kernel's RT throttling still leaves 5 % of each second to
# everything else. Where it is not allowed they run as ordinary processes, as before.
@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    if not _wall_clock(item) or not hasattr(os, "sched_setscheduler") or _saved_policy:
        return
    before = (os.sched_getscheduler(0), os.sched_getparam(0))
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(REALTIME_PRIORITY))
    except OSError:  # not permitted here: an ordinary process
        return
    _saved_policy.append(before)


@pytest.hookimpl(trylast=True)
def pytest_runtest_teardown(item: pytest.Item, nextitem: pytest.Item | None) -> None:
    if _saved_policy and (nextitem is None or not _wall_clock(nextitem)):
        os.sched_setscheduler(0, *_saved_policy.pop())
