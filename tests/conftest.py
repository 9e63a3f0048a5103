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
