"""Shared test fixtures and paths."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
DATA = SHARED / "data"


@pytest.fixture
def shared_data() -> Path:
    """The real recordings in ../shared/data (read-only)."""
    if not DATA.is_dir():
        pytest.fail(f"shared data missing at {DATA}: tests need ../shared/data beside the repo")
    return DATA
