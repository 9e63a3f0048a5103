"""Tick jitter of falconryd's Ticker: p50 / p99 / max of |actual − scheduled| at 10, 50, 100 Hz.

    python3 bench/tick.py                 # 60 s per rate (the issue's benchmark), ~3 min
    python3 bench/tick.py --seconds 10    # quicker
    python3 bench/tick.py --spin 0        # event-loop timers only (no sub-ms final wait)
    python3 bench/tick.py --load          # with the daemon's other periodic work alongside

Goal (issue 2): p99 ≤ 1 ms. Each rate runs alone on a fresh event loop,
through `Ticker.run` exactly as the daemon drives it.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from falconryd.daemon import TICK_SPIN_S
from falconryd.ticker import Tick, Ticker


def percentile(sorted_xs: list[float], q: float) -> float:
    if not sorted_xs:
        return float("nan")
    k = min(len(sorted_xs) - 1, max(0, round(q * (len(sorted_xs) - 1))))
    return sorted_xs[k]


async def measure(hz: float, seconds: float, spin_s: float, load: bool) -> dict:
    ticker = Ticker(1.0 / hz, spin_s=spin_s)
    late: list[float] = []

    def on_tick(tick: Tick) -> None:
        late.append(abs(tick.fired_s - tick.scheduled_s))

    async def busy() -> None:
        # ~ what else the daemon's loop does: a 120 Hz mocap-like callback, 50 Hz setpoints
        n = 0
        while True:
            await asyncio.sleep(1 / 120)
            n += sum(i * i for i in range(200))

    extra = asyncio.create_task(busy()) if load else None
    await ticker.run(on_tick, count=round(seconds * hz))
    if extra is not None:
        extra.cancel()
    xs = sorted(late)
    s = ticker.schedule
    return {
        "hz": hz,
        "ticks": len(xs),
        "p50_ms": round(percentile(xs, 0.50) * 1e3, 4),
        "p99_ms": round(percentile(xs, 0.99) * 1e3, 4),
        "max_ms": round(xs[-1] * 1e3, 4),
        "mean_ms": round(statistics.fmean(xs) * 1e3, 4),
        "overruns": s.overruns if s else None,
        "skipped": s.skipped if s else None,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="duration per rate (60)")
    ap.add_argument("--rates", type=float, nargs="+", default=[10.0, 50.0, 100.0])
    ap.add_argument("--spin", type=float, default=TICK_SPIN_S, help="Ticker spin_s (s)")
    ap.add_argument("--load", action="store_true", help="run a busy 120 Hz task alongside")
    ap.add_argument("--json", action="store_true", help="one JSON object per rate")
    args = ap.parse_args()
    print(f"# spin_s={args.spin} load={args.load} seconds={args.seconds}", file=sys.stderr)
    for hz in args.rates:
        r = asyncio.run(measure(hz, args.seconds, args.spin, args.load))
        if args.json:
            print(json.dumps(r), flush=True)
        else:
            print(
                f"{hz:6.1f} Hz  ticks {r['ticks']:6d}  p50 {r['p50_ms']:.3f} ms  "
                f"p99 {r['p99_ms']:.3f} ms  max {r['max_ms']:.3f} ms  "
                f"overruns {r['overruns']}",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
