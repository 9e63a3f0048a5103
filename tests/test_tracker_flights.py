"""The tracker on the authors' real Flapper flights (Motive Z-up, ~100 Hz, ROS-bag stamps)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from falconryd.config import MocapSettings, TrackerSettings
from falconryd.mocap.tracker import ROLES, Tracker
from falconryd.scene import MocapFrame, RigidBodySample

IDS = {"flapper": 1, "hand": 2, "chest": 3}
ROLE_IDS = {"drone": 1, "palm": 2, "chest": 3}


def _replay(path: Path) -> tuple[Tracker, dict[int, dict[str, list]]]:
    """Feed a poses.csv through the tracker; per body: times, raw and filtered positions."""
    frames: dict[float, list[dict]] = {}
    with path.open() as f:
        for row in csv.DictReader(f):
            frames.setdefault(float(row["t_stamp"]), []).append(row)
    trk = Tracker(MocapSettings(), TrackerSettings())
    trk.set_body_ids(ROLE_IDS)
    role_of = {i: r for r, i in ROLE_IDS.items()}
    out: dict[int, dict[str, list]] = {
        i: {"t": [], "raw": [], "p": [], "v": [], "trusted": []} for i in IDS.values()
    }
    for k, (t, rows) in enumerate(sorted(frames.items())):
        samples = tuple(
            RigidBodySample(
                IDS[r["body"]],
                np.array([float(r["x"]), float(r["y"]), float(r["z"])]),
                np.array([float(r["qx"]), float(r["qy"]), float(r["qz"]), float(r["qw"])]),
            )
            for r in rows
        )
        received = max(float(r["t_recv"]) for r in rows)
        trk.ingest(MocapFrame(k, t, received, samples))
        for s in samples:
            b = trk.body(role_of[s.body_id], received)
            rec = out[s.body_id]
            rec["t"].append(t)
            rec["raw"].append(s.position)
            rec["p"].append(b.position)
            rec["v"].append(b.velocity)
            rec["trusted"].append(b.trusted)
    return trk, out


def test_three_bodies_tracked_cleanly(test_data: Path) -> None:
    """2025-02-28-15-12-05: drone, hand and chest; stamps jitter ±3 ms around 10 ms."""
    trk, out = _replay(test_data / "flapper-flights" / "2025-02-28-15-12-05.poses.csv")
    st = trk.stats(0.0)
    for role in ROLES:
        assert st[role]["updates"] > 1000, role
        assert st[role]["resets"] == 0 and st[role]["rejects"] <= 2, (role, st[role])
    for body_id, rec in out.items():
        if len(rec["t"]) < 100:
            continue
        t = np.array(rec["t"])
        raw, p, v = (np.array(rec[k]) for k in ("raw", "p", "v"))
        assert math.sqrt(np.mean(np.sum((p - raw) ** 2, axis=1))) < 0.001  # within 1 mm of Motive
        h = 5  # reference velocity: central difference over ±50 ms
        vref = (raw[2 * h :] - raw[: -2 * h]) / (t[2 * h :] - t[: -2 * h])[:, None]
        assert math.sqrt(np.mean(np.sum((v[h:-h] - vref) ** 2, axis=1))) < 0.06, body_id
        assert np.mean(rec["trusted"][10:]) > 0.99


def test_bunched_bag_stamps_are_survived(test_data: Path) -> None:
    """2025-02-28-13-49-18: 15 % of the stamps come in bursts < 1 ms apart (ROS, not Motive).

    The motion model then sees impossible speeds during takeoff; the gate rejects a few and
    the filter restarts on the real track, but it never diverges.
    """
    trk, out = _replay(test_data / "flapper-flights" / "2025-02-28-13-49-18.poses.csv")
    st = trk.stats(0.0)["drone"]
    # the slice 70–98 s: 2795 poses, the takeoff among them (tests/data/flapper-flights)
    assert st["updates"] > 2700 and st["resets"] <= 3 and st["rejects"] < 50
    raw, p = np.array(out[1]["raw"]), np.array(out[1]["p"])
    assert np.all(np.isfinite(p))
    assert math.sqrt(np.mean(np.sum((p - raw) ** 2, axis=1))) < 0.003
    assert np.max(np.linalg.norm(p - raw, axis=1)) < 0.05
