"""A fingerprint of a few lockstep flights, to show a refactor leaves flights bit-identical.

    python3 bench/flight_fingerprint.py > before.txt   # on the old tree
    python3 bench/flight_fingerprint.py > after.txt    # on the new one
    diff before.txt after.txt

One line per flight: scenario, seed, backend, final state, passed, and a hash
of its metrics, final state and events (the typed `vehicle_refused` records
are left out of the hash and counted apart: they only add to the log). Same
seed, same code path → same line; ~40 s for the default six flights.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import tempfile
from pathlib import Path

from falconryd.radio.base import BackendName
from falconryd.sim.lockstep import run_scenario

RUNS: tuple[tuple[str, int, BackendName], ...] = (
    ("palm-landing", 3, "crazyradio"),
    ("stay-approach", 5, "crazyradio"),
    ("moving-user", 0, "crazyradio"),
    ("sigterm-in-flight", 2, "mavlink"),
    ("radio-loss", 1, "mavlink"),
    ("palm-landing", 4, "mavlink"),
)


def fingerprint(name: str, seed: int, backend: BackendName, log_dir: Path) -> str:
    # With a flight log: the metrics (and so the verdict) are computed from it.
    r = run_scenario(name, seed=seed, backend=backend, log_path=log_dir / f"{name}-{seed}.mcap")
    events = [e for e in r.events if e.get("kind") != "vehicle_refused"]
    refused = len(r.events) - len(events)
    blob = json.dumps([r.metrics, r.final_state, events], sort_keys=True, default=str)
    digest = hashlib.sha256(blob.encode()).hexdigest()[:16]
    return f"{name} {seed} {backend} {r.final_state} {r.passed} {digest} refusals={refused}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for name, seed, backend in RUNS:
            print(fingerprint(name, seed, backend, Path(tmp)), flush=True)


if __name__ == "__main__":
    main()
