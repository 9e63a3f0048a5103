"""A fingerprint of a few lockstep flights, to show a refactor leaves flights bit-identical.

    python3 bench/flight_fingerprint.py > before.txt   # on the old tree
    python3 bench/flight_fingerprint.py > after.txt    # on the new one
    diff before.txt after.txt

One line per flight: scenario, seed, backend, final state, passed, and a hash
of its metrics, final state and events (the typed `vehicle_refused` records
are left out of the hash and counted apart: they only add to the log). Same
seed, same code path → same line; ~40 s for the default six flights.

`--messages`: a stronger print, also a hash of every message the flight logged
(kept in memory, every mocap frame as the full log has it; the derived Foxglove
channels aside, since they carry wall-clock stamps), the simulated end time and the
world's end state, and the message count: one bit changed anywhere in the flight
changes the line.

`--files`: the hash of each flight's full-log MCAP file itself (Foxglove channels
and all, the wall clock pinned so the log's epoch offset is fixed): a change to
the recorder or the Foxglove tap must leave these lines the same too.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import tempfile
import time
from pathlib import Path

from falconryd.radio.base import BackendName
from falconryd.sim.lockstep import Lockstep, run_scenario, world_end

PINNED_EPOCH_NS = 1_765_900_800 * 10**9  # --files: t = 0 of every log, 2025-12-16 16:00 UTC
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


def message_print(name: str, seed: int, backend: BackendName) -> str:
    """Every logged message of the flight (time and bytes, channel by channel), hashed."""
    run = Lockstep(name, seed=seed, backend=backend, log_detail="memory")
    run._mocap_log = None  # every mocap frame, as the full log
    r = run.run()
    h = hashlib.sha256()
    kept = run.recorder._kept  # type: ignore[union-attr]
    n = 0
    for channel in sorted(kept):
        for t_ns, data in kept[channel]:
            h.update(f"{channel} {t_ns} ".encode() + data)
            n += 1
    end = world_end(run.world)
    blob = json.dumps(
        [r.metrics, r.final_state, r.events, r.sim_time_s, repr(end)], sort_keys=True, default=str
    )
    h.update(blob.encode())
    return f"{name} {seed} {backend} {r.final_state} {r.passed} {h.hexdigest()[:16]} messages={n}"


def file_print(name: str, seed: int, backend: BackendName, log_dir: Path) -> str:
    """The full-log MCAP file of the flight, hashed (call with the wall clock pinned)."""
    path = log_dir / f"{name}-{seed}-{backend}.mcap"
    r = Lockstep(name, seed=seed, backend=backend, log_path=path).run()
    data = path.read_bytes()
    digest = hashlib.sha256(data).hexdigest()[:16]
    return f"{name} {seed} {backend} {r.final_state} {r.passed} file {digest} {len(data)} B"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", action="store_true", help="hash every logged message too")
    ap.add_argument("--files", action="store_true", help="hash each full-log MCAP file")
    args = ap.parse_args()
    if args.files:
        time.time_ns = lambda: PINNED_EPOCH_NS  # the log's epoch offset: the only wall clock in it
    with tempfile.TemporaryDirectory() as tmp:
        for name, seed, backend in RUNS:
            if args.files:
                print(file_print(name, seed, backend, Path(tmp)), flush=True)
            elif args.messages:
                print(message_print(name, seed, backend), flush=True)
            else:
                print(fingerprint(name, seed, backend, Path(tmp)), flush=True)


if __name__ == "__main__":
    main()
