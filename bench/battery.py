"""The landing-success battery of issue 7 §5: 50 seeds per scenario, user and start randomised.

    python3 bench/battery.py [--seeds 50] [--scenarios palm-landing,stay-approach,moving-user]
                             [--planner smooth] [--backend crazyradio]

Each seed draws the user's height, arm length (0.55–0.75 m), facing, the drone's
start and the mocap noise from the scenario's ranges. Prints, per scenario, the
success rate (landed, landing error < 5 cm, no violation), the violations, the
worst landing error and the seeds that failed, so any failure can be replayed
with `falconryd sim --lockstep --scenario NAME --seed N`.
"""

from __future__ import annotations

import argparse
import time

from falconryd.sim.compare import run_compare


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--scenarios", default="palm-landing,stay-approach,moving-user")
    ap.add_argument("--planner", default="smooth", choices=("smooth", "paper"))
    ap.add_argument("--backend", default="crazyradio", choices=("crazyradio", "mavlink"))
    args = ap.parse_args()
    scenarios = [s for s in args.scenarios.split(",") if s]
    t0 = time.monotonic()
    rows = run_compare(scenarios, args.seeds, args.backend, planners=(args.planner,))
    print(f"{len(rows)} flights in {time.monotonic() - t0:.0f} s ({args.planner}, {args.backend})")
    print(f"{'scenario':<16} {'success':>8} {'violations':>10} {'worst err [m]':>14}  failed seeds")
    for sc in scenarios:
        sel = [r for r in rows if r["scenario"] == sc]
        ok = sum(r["success"] for r in sel)
        errs = [r["metrics"].get("landing_error_m") for r in sel]
        worst = max((e for e in errs if e is not None), default=float("nan"))
        failed = [r["seed"] for r in sel if not r["success"]]
        viol = sum(r["violations"] for r in sel)
        print(f"{sc:<16} {ok:>4}/{len(sel):<3} {viol:>10} {worst:>14.4f}  {failed}")


if __name__ == "__main__":
    main()
