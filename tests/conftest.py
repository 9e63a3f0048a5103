"""Shared test fixtures and paths."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

# Property tests stay randomised on a developer's machine (a new counterexample is pinned
# with @example where it was found); CI runs them derandomised, without an example
# database, so a red build is never luck (`.ci/run` sets HYPOTHESIS_PROFILE=ci).
settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("dev", print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci" if os.environ.get("CI") else "dev"))

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
DATA = SHARED / "data"


@pytest.fixture
def shared_data() -> Path:
    """The real recordings in ../shared/data (read-only)."""
    if not DATA.is_dir():
        pytest.fail(f"shared data missing at {DATA}: tests need ../shared/data beside the repo")
    return DATA
