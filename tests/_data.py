"""Where the bundled real recordings live (tests/data, provenance in tests/data/README.md)."""

from __future__ import annotations

from pathlib import Path

DATA = Path(__file__).resolve().parent / "data"
NATNET = DATA / "natnet"
FLIGHTS = DATA / "flapper-flights"


def flight_csv(name: str) -> str:
    """The path of a bundled recorded flight's poses CSV (what `load_flight` accepts)."""
    return str(FLIGHTS / f"{name}.poses.csv")
