"""Synthetic flight logs with known answers, for the flightlog tests."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from falconryd.flightlog.recorder import Recorder

Fn = Callable[[float], Sequence[float]]


def _l(x: Any) -> Any:
    return None if x is None else [float(c) for c in x]


def write_log(
    path: Path,
    *,
    duration: float,
    drone: Fn,
    drone_vel: Fn | None = None,
    drone_q: Fn | None = None,
    chest: Fn = lambda t: (0.0, 0.0, 1.3),
    palm: Fn = lambda t: (0.65, 0.0, 1.0),
    states: Sequence[tuple[float, str]] = ((0.0, "approach"),),
    reference: Fn | None = None,
    reference_v: Fn | None = None,
    ref_hz: float = 50.0,
    planner: str = "smooth",
    d: Callable[[float], float] | None = None,
    rate_hz: float = 100.0,
    truth: bool = True,
    config: dict | None = None,
) -> Path:
    """A log: /truth (or /scene) at `rate_hz`, /gesture at 10 Hz, /flight/state, /reference."""
    run: dict[str, Any] = {
        "scenario": "synthetic",
        "seed": 0,
        "planner": planner,
        "backend": "none",
    }
    if config is not None:
        run["config"] = config
    dd = d or (lambda t: float(np.linalg.norm(np.subtract(palm(t), chest(t)))))
    with Recorder(path) as rec:
        rec.write("/run", 0.0, run)
        events: list[tuple[float, int, str, dict]] = []
        prev = None
        for t, s in states:
            events.append((t, 0, "/flight/state", {"state": s, "prev": prev, "event": "test"}))
            prev = s
        n = round(duration * rate_hz) + 1
        for i in range(n):
            t = i / rate_hz
            body = {"drone": _l(drone(t)), "chest": _l(chest(t)), "palm": _l(palm(t))}
            if drone_vel is not None:
                body["drone_vel"] = _l(drone_vel(t))
            if drone_q is not None:
                body["drone_q"] = _l(drone_q(t))
            events.append((t, 1, "/truth" if truth else "/scene", body))
        for i in range(round(duration * 10) + 1):
            t = i / 10
            events.append((t, 2, "/gesture", {"gesture": "x", "d": dd(t), "d_rate": 0.0}))
        if reference is not None:
            for i in range(round(duration * ref_hz) + 1):
                t = i / ref_hz
                msg = {"p": _l(reference(t)), "kind": planner}
                if reference_v is not None:
                    msg["v"] = _l(reference_v(t))
                events.append((t, 3, "/planner/reference", msg))
        events.sort(key=lambda e: (e[0], e[1]))
        for t, _, ch, msg in events:
            rec.write(ch, t, msg)
    return path
