"""Shared test fixtures and paths."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from _data import DATA


@pytest.fixture
def test_data() -> Path:
    """The real recordings bundled in tests/data (read-only)."""
    return DATA


REALTIME_PRIORITY = 10  # the unit's CPUSchedulingPriority (systemd/falconryd.service)


@pytest.fixture(autouse=True)
def _wall_clock_tests_run_as_the_service_does(request: pytest.FixtureRequest):
    """Tests that run on the wall clock (markers `realtime`, `wallclock`) run at SCHED_FIFO, as
    the unit runs the daemon, where the OS allows it (root, or CAP_SYS_NICE): a machine loaded
    by other jobs then cannot starve the world, the daemon or the test's loop for tens of ms,
    which is what made them flake. Processes and threads they start inherit the policy; the
    kernel's RT throttling still leaves 5 % of each second to everything else. Elsewhere they
    run as ordinary processes, as before."""
    wall = request.node.get_closest_marker("realtime") or request.node.get_closest_marker(
        "wallclock"
    )
    if wall is None or not hasattr(os, "sched_setscheduler"):
        yield
        return
    before = (os.sched_getscheduler(0), os.sched_getparam(0))
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(REALTIME_PRIORITY))
    except OSError:  # not permitted here: an ordinary process
        yield
        return
    try:
        yield
    finally:
        os.sched_setscheduler(0, *before)
