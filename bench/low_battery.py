"""How close the `low-battery` scenario comes to a dead pack in the air, per seed (issue 10 §8).

    python3 bench/low_battery.py [--seeds 50] [--first-seed 1000] [--backends crazyradio,mavlink]
                                 [--scenario low-battery]

Flies each seed in lockstep (no flight log: only the world is watched) and prints one
line per flight: when the filtered voltage went below `safety.battery_low_v` and when it
counted as low, the daemon's state then, where the drone came down (palm or floor), the
lowest raw voltage and state of charge while the motors ran, and how long the pack
would still have held a hover at touchdown (charge left / hover current there). Then the
worst margin and the flights whose checks failed (pass/fail from the scenario's own
expectations, as `falconryd battery` judges them, minus the metrics that need a log).
"""

from __future__ import annotations

import argparse
import time

from falconryd.sim.flapper import Flapper
from falconryd.sim.lockstep import Lockstep

NEEDS_LOG = ("min_chest_distance", "no_violations")  # metrics read from the flight log


def hover_current(f: Flapper) -> float:
    """The current a hover would draw from the pack as it is now (the sag and the PWM that
    holds the weight at that voltage settle together: a few fixed-point steps)."""
    lipo, ref = f.lipo, f.params.battery_ref_v
    i = lipo.flapping_current(1.0)
    for _ in range(20):
        i = lipo.flapping_current(ref / max(lipo.voltage(i), 1.0))
    return i


def fly(scenario: str, seed: int, backend: str) -> dict[str, object]:
    ls = Lockstep(scenario, seed=seed, backend=backend, log_path=None)
    ls.begin()
    f = ls.world.flapper
    watch = ls.core.pilot.safety.battery
    out: dict[str, object] = {"seed": seed, "backend": backend}
    min_v, min_soc = float("inf"), float("inf")
    below_t = low_t = None
    while ls.step():
        if f.motors_on:
            min_v, min_soc = min(min_v, f.battery_v), min(min_soc, f.lipo.soc)
        if below_t is None and watch.below_low:
            below_t = ls.now
        if low_t is None and watch.level != "ok":
            low_t = ls.now
            out["state_at_low"] = ls.core.pilot.state.value
    r = ls.finish()
    p = f.params.battery
    hover_a = hover_current(f)
    down = ls.world.touchdowns[-1] if ls.world.touchdowns else None
    out.update(
        below_low_s=below_t, low_s=low_t, touchdown=down, min_v_air=min_v, min_soc_air=min_soc,
        hover_left_s=f.lipo.soc * p.capacity_mah * 3.6 / hover_a, final=r.final_state,
        failed=[k for k, ok in r.checks.items() if not ok and k not in NEEDS_LOG],
    )  # fmt: skip
    return out


def _t(x: object) -> str:
    return "-" if x is None else f"{x:.1f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--first-seed", type=int, default=1000)
    ap.add_argument("--backends", default="crazyradio,mavlink")
    ap.add_argument("--scenario", default="low-battery")
    args = ap.parse_args()
    t0 = time.monotonic()
    rows = []
    print(f"{'seed':>5} {'backend':<10} {'below':>6} {'low':>6} {'state@low':<10} "
          f"{'down':<12} {'minV':>5} {'minSoC':>6} {'hover left':>10}  failed")  # fmt: skip
    for backend in args.backends.split(","):
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            r = fly(args.scenario, seed, backend)
            rows.append(r)
            down = r["touchdown"]
            where = "-" if down is None else f"{down[1]}@{down[0]:.1f}"
            print(f"{seed:>5} {backend:<10} {_t(r['below_low_s']):>6} {_t(r['low_s']):>6} "
                  f"{r.get('state_at_low', '-'):<10} {where:<12} {r['min_v_air']:>5.2f} "
                  f"{r['min_soc_air']:>6.3f} {r['hover_left_s']:>9.0f}s  {r['failed'] or ''}",
                  flush=True)  # fmt: skip
    worst = min(rows, key=lambda r: r["hover_left_s"])  # type: ignore[arg-type, return-value]
    print(f"{len(rows)} flights in {time.monotonic() - t0:.0f} s; least hover left at touchdown "
          f"{worst['hover_left_s']:.0f} s (seed {worst['seed']}, {worst['backend']}); lowest "
          f"voltage in the air {min(r['min_v_air'] for r in rows):.2f} V; failed: "  # type: ignore[type-var]
          f"{[(r['seed'], r['backend'], r['failed']) for r in rows if r['failed']]}")  # fmt: skip


if __name__ == "__main__":
    main()
