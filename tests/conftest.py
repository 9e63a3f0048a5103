"""Shared test fixtures and paths."""

from __future__ import annotations

from pathlib import Path

import pytest
from _data import DATA


@pytest.fixture
def test_data() -> Path:
    """The real recordings bundled in tests/data (read-only)."""
    return DATA
