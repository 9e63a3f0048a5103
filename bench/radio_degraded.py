"""Lockstep flights through a degraded radio: is the drone ever locked or cut in the air?

    python3 bench/radio_degraded.py [--seeds 50] [--backend crazyradio] [--loss 0.3]
                                    [--latency 0.04] [--jitter 0.0]

palm-landing with the radio link losing `--loss` of its datagrams (both ways), `--latency`
extra delay and `--jitter` (reordering) from t = 9 s for 10 s, through the approach. Counts
the seeds whose vehicle was locked while airborne (a firmware watchdog, or any lock), with
the height it happened at, and the final states.
"""

from __future__ import annotations

import argparse
import collections
import tempfile
import time
from pathlib import Path

import yaml

from falconryd.sim.lockstep import Lockstep
from falconryd.sim.scenarios import _builtin_dir, load_scenario


def scenario_file(tmp: Path, loss: float, latency: float, jitter: float) -> Path:
    sc = yaml.safe_load((_builtin_dir() / "palm-landing.yaml").read_text())
    sc["name"] = "palm-landing-degraded-radio"
    faults = [{"kind": "packet_loss", "link": "radio", "t": 9.0, "duration_s": 10.0, "rate": loss}]
    if latency > 0 or jitter > 0:
        faults.append({"kind": "link_latency", "link": "radio", "t": 9.0, "duration_s": 10.0,
                       "extra_s": latency, "jitter_s": jitter})  # fmt: skip
    sc["faults"] = faults
    sc["expect"] = {"no_violations": True}
    path = tmp / "degraded.yaml"
    path.write_text(yaml.safe_dump(sc))
    return path


def fly(path: Path, seed: int, backend: str) -> dict:
    ls = Lockstep(load_scenario(path, seed=seed), seed=seed, backend=backend)  # type: ignore[arg-type]
    f = ls.world.flapper
    lock: dict = {}

    def watch(t: float, _st: dict) -> None:
        if f.locked and not lock:
            lock.update(t=t, z=float(f.pz), flying=bool(f.flying))

    r = ls.run(progress=watch)
    st = ls.core.pilot.status()
    why = f"last fault {st['last_fault']}, needs reset: {st['needs_reset']}"
    return {
        "seed": seed,
        "final": r.final_state,
        "lock": lock,
        "landed": r.final_state == "landed_on_palm",
        "why": why,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--backend", default="crazyradio", choices=("crazyradio", "mavlink"))
    ap.add_argument("--loss", type=float, default=0.3)
    ap.add_argument("--latency", type=float, default=0.04)
    ap.add_argument("--jitter", type=float, default=0.0)
    args = ap.parse_args()
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        path = scenario_file(Path(tmp), args.loss, args.latency, args.jitter)
        rows = [fly(path, s, args.backend) for s in range(args.seeds)]
    in_air = [r for r in rows if r["lock"] and r["lock"]["flying"]]
    finals = collections.Counter(r["final"] for r in rows)
    took = time.monotonic() - t0
    print(f"{len(rows)} flights in {took:.0f} s: {args.backend}, loss {args.loss}, "
          f"latency {args.latency} s, jitter {args.jitter} s")  # fmt: skip
    print(f"locked in the air: {len(in_air)}/{len(rows)}"
          + "".join(f"\n  seed {r['seed']}: t {r['lock']['t']:.2f} s at {r['lock']['z']:.2f} m"
                    for r in in_air))  # fmt: skip
    print(f"landed on the palm: {sum(r['landed'] for r in rows)}/{len(rows)}; final states: "
          f"{dict(finals)}")  # fmt: skip
    for r in rows:
        if not r["landed"]:
            print(f"  seed {r['seed']}: {r['final']}: {r['why']}")


if __name__ == "__main__":
    main()
