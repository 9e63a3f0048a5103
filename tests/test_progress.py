"""Progress of long batches: the flight count and an ETA on stderr."""

from __future__ import annotations

import re

import pytest

from falconryd.progress import flight_progress


def test_without_a_terminal_a_line_at_every_tenth_with_count_and_eta(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with flight_progress(20, "lockstep flights") as advance:
        for _ in range(20):
            advance()
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 10
    assert re.fullmatch(r"lockstep flights: 2/20 flights, \d+ s elapsed, ETA \d+ s", lines[0])
    assert lines[-1].startswith("lockstep flights: 20/20 flights") and lines[-1].endswith("ETA 0 s")


def test_disabled_says_nothing(capsys: pytest.CaptureFixture[str]) -> None:
    with flight_progress(5, "x", enabled=False) as advance:
        advance()
    assert capsys.readouterr().err == ""
