"""Real Flapper flights recorded by the paper's authors, as exported to CSV.

Source: kazukinumazato/flapper ROS1 bags (February 2025), exported to CSV
(provenance in `falconryd/data/flapper-flights/PROVENANCE.md`): `*.poses.csv`
(`t_recv,t_stamp,body,x,y,z,qx,qy,qz,qw`, Motive Z-up, ~100 Hz),
`*.events.csv` (`t,kind,value`) and `*.stabilizer.csv`
(`t,roll_deg,pitch_deg,yaw_deg,thrust`). Used to calibrate the simulator and to
replay a real person's chest motion.

The package ships the one recording a built-in scenario needs (the chest walk of
`recorded-walk`); `$FALCONRYD_DATA/flapper-flights/` is searched first for others.
The test suite's slices live in `tests/data/flapper-flights/` and are passed by path.
"""

from __future__ import annotations

import csv
import functools
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from falconryd.errors import FalconrydError


class RecordingError(FalconrydError):
    """A recorded flight cannot be found or read."""


PACKAGE_DATA = Path(__file__).resolve().parents[1] / "data"


def data_dirs() -> list[Path]:
    """Where recordings are looked for, in order: $FALCONRYD_DATA (if set), the package's data."""
    env = os.environ.get("FALCONRYD_DATA")
    return ([Path(env)] if env else []) + [PACKAGE_DATA]


def flight_path(name: str) -> Path:
    """The poses CSV of flight `name` (e.g. '2025-02-28-15-28-16'), or a path given directly."""
    p = Path(name)
    if p.suffix == ".csv":
        if not p.is_file():
            raise RecordingError(f"recorded flight {name!r}: no such file")
        return p
    cands = [d / "flapper-flights" / f"{name}.poses.csv" for d in data_dirs()]
    for cand in cands:
        if cand.is_file():
            return cand
    looked = ", ".join(str(c.parent) for c in cands)
    raise RecordingError(
        f"recorded flight {name!r} not found (looked in {looked}); "
        "set FALCONRYD_DATA to a directory holding flapper-flights/"
    )


@dataclass
class RecordedTrack:
    """One body's recorded poses: times (s), positions (N×3), quaternions xyzw (N×4)."""

    body: str
    t: np.ndarray
    position: np.ndarray
    quaternion: np.ndarray

    def position_at(self, t: float) -> np.ndarray:
        """Linearly interpolated position at t (held at the ends)."""
        return np.array([np.interp(t, self.t, self.position[:, i]) for i in range(3)])

    def window(self, t0: float, t1: float) -> RecordedTrack:
        m = (self.t >= t0) & (self.t <= t1)
        return RecordedTrack(self.body, self.t[m], self.position[m], self.quaternion[m])

    def shifted(self, dt: float) -> RecordedTrack:
        return RecordedTrack(self.body, self.t + dt, self.position, self.quaternion)


@dataclass
class RecordedFlight:
    """A whole recorded flight: tracks per body, the operator/state events."""

    name: str
    tracks: dict[str, RecordedTrack]
    events: list[tuple[float, str, str]] = field(default_factory=list)

    def event_time(self, kind: str, value: str, after: float = -np.inf) -> float | None:
        """Time of the first event (kind, value) after `after`."""
        for t, k, v in self.events:
            if k == kind and v == value and t > after:
                return t
        return None


def load_flight(name: str) -> RecordedFlight:
    """Read `<name>.poses.csv` and `<name>.events.csv`; RecordingError names what is wrong.

    Cached per file (seed batteries resolve a replay scenario many times): treat the result
    as read-only.
    """
    return _load(flight_path(name))


@functools.lru_cache(maxsize=8)
def _load(path: Path) -> RecordedFlight:
    cols: dict[str, list[list[float]]] = {}
    try:
        with path.open(newline="") as fh:
            for i, row in enumerate(csv.DictReader(fh)):
                try:
                    vals = [
                        float(row[k]) for k in ("t_recv", "x", "y", "z", "qx", "qy", "qz", "qw")
                    ]
                except (KeyError, TypeError, ValueError) as exc:
                    raise RecordingError(f"{path}: row {i + 2}: bad pose row ({exc})") from None
                cols.setdefault(row["body"], []).append(vals)
    except OSError as exc:
        raise RecordingError(f"cannot read {path}: {exc}") from None
    tracks = {}
    for body, rows in cols.items():
        a = np.array(rows)
        tracks[body] = RecordedTrack(body, a[:, 0], a[:, 1:4], a[:, 4:8])
    events: list[tuple[float, str, str]] = []
    ev = path.with_name(path.name.replace(".poses.csv", ".events.csv"))
    if ev.is_file():
        with ev.open(newline="") as fh:
            for row in csv.DictReader(fh):
                try:
                    events.append((float(row["t"]), row["kind"], row["value"]))
                except (KeyError, ValueError):
                    continue
    stem = path.name.removesuffix(".poses.csv")
    return RecordedFlight(stem, tracks, events)
