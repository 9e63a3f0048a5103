"""Profile the safety monitor's interventions in one lockstep flight of the smooth planner.

Run: python bench/planner_interventions.py SCENARIO SEED [NAME=VALUE ...]
e.g. python bench/planner_interventions.py moving-user 3 WALK_SEPARATION_S=1.3

One line per gated setpoint the monitor changed: the flight time, the kinds it named, the
flight state and the planner's decision (mode, domain, walking user, stand-off, unseen),
the chest distance against the monitor's separation radius, and the velocities (the
planner's command in, the gate's out, the reference in the room, the drone's measured, the
chest's). Then the flight's summary. NAME=VALUE overrides a constant of
`falconryd.planner.smooth`. Tuning seeds only (not 1000–1049). Lockstep, simulated time.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from falconryd.planner import smooth
from falconryd.safety import monitor
from falconryd.sim.compare import is_evaluation_seed
from falconryd.sim.lockstep import Lockstep


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print(__doc__)
        return 2
    scenario, seed = argv[0], int(argv[1])
    if is_evaluation_seed(seed):
        raise SystemExit(f"seed {seed} is an evaluation seed: profile on others")
    for item in argv[2:]:
        name, _, value = item.partition("=")
        setattr(smooth, name, float(value))
    rows: list[dict[str, Any]] = []
    flight: list[Lockstep] = []
    gate = monitor.SafetyMonitor._filter_velocity

    def profiled(self: monitor.SafetyMonitor, sp: Any, scene: Any, p: Any, now: float) -> Any:
        n = len(self._events)
        out = gate(self, sp, scene, p, now)
        new = self._events[n:]
        if new and flight:
            pilot = flight[0].core.pilot
            pl = pilot.planner
            c = scene.chest
            r3 = lambda v: np.round(np.asarray(v, dtype=float), 3).tolist()  # noqa: E731
            ref = pl.reference()
            rows.append({
                "t": round(now, 3), "kinds": [e.intervention for e in new],
                "state": pilot.state.value, "mode": pl.mode and pl.mode.value,
                "domain": pl.domain and pl.domain.name,
                "walk": round(getattr(pl, "_walk", 0.0), 2),
                "standoff": getattr(pl, "_standoff", None), "unseen": getattr(pl, "_unseen", None),
                "chest_dist": round(float(np.linalg.norm(p - c.position)), 3) if c else None,
                "sep_radius": round(self.separation_radius(scene, p), 3),
                "v_in": r3(sp.velocity), "v_out": r3(out.velocity),
                "v_ref": r3(ref[1]) if ref else None, "v_drone": r3(scene.drone.velocity),
                "v_chest": r3(c.velocity) if c else None,
            })  # fmt: skip
        return out

    monitor.SafetyMonitor._filter_velocity = profiled  # type: ignore[method-assign]
    with tempfile.TemporaryDirectory() as tmp:
        ls = Lockstep(scenario, seed=seed, planner="smooth", log_path=Path(tmp) / "f.mcap",
                      log_detail="battery")  # fmt: skip
        flight.append(ls)
        r = ls.run()
    for row in rows:
        print(json.dumps(row))
    keys = ("interventions", "interventions_by_kind", "chest_margin_m", "path_error_m",
            "time_to_land_s", "landing_error_m")  # fmt: skip
    summary = {k: r.metrics.get(k) for k in keys}
    summary["behind_s"] = round(r.observed.behind_s, 2)
    summary["failed"] = sorted(k for k, ok in r.checks.items() if not ok)
    print(scenario, seed, json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
