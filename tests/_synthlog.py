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
    t_shift: float = 0.0,
) -> Path:
    """A log: /truth (or /scene) at `rate_hz`, /gesture at 10 Hz, /flight/state, /reference.

    `t_shift` moves every message (the /run record too) later, as a daemon's log on the
    monotonic clock is."""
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
        rec.write("/run", t_shift, run)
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
            rec.write(ch, t + t_shift, msg)
    return path


def palm_landing_flight(
    path: Path, planner: str = "paper", seed: int = 0, stay: tuple[float, float] | None = None
) -> Path:
    """A whole kinematic palm landing (takeoff, hover, approach with the paper's stepped
    goal, final descent, touchdown) logged like a simulated run: /truth, /scene,
    /gesture, /flight/state, /planner/reference, /setpoint, /mocap/bodies."""
    rng = np.random.default_rng(seed)
    chest = np.array([0.0, 0.0, 1.3])
    palm = np.array([0.65, 0.05, 1.05])
    p = np.array([2.4, 0.9, 0.0])
    v = np.zeros(3)
    goal = p.copy()
    dt, k_p, k_v = 0.002, 2.5, 8.0
    state, t, next_tick, next_log = "idle", 0.0, 0.0, 0.0
    run = {"scenario": "synthetic-palm-landing", "seed": seed, "planner": planner}
    with Recorder(path) as rec:
        rec.write("/run", 0.0, run)
        rec.write("/flight/state", 0.0, {"state": "idle", "prev": None, "event": None})

        def set_state(new: str) -> None:
            nonlocal state
            rec.write("/flight/state", t, {"state": new, "prev": state, "event": "synthetic"})
            state = new

        while t < 25.0:
            if t >= next_tick - 1e-9:  # the 10 Hz planner tick
                next_tick += 0.1
                if state == "idle" and t >= 0.5:
                    set_state("takeoff")
                elif state == "takeoff" and t >= 3.5:
                    set_state("hover")
                elif state == "hover" and t >= 5.0:
                    set_state("approach")
                elif stay and state == "approach" and stay[0] <= t < stay[1]:
                    set_state("stay")
                    goal = p.copy()
                elif stay and state == "stay" and t >= stay[1]:
                    set_state("approach")
                if state == "takeoff":
                    goal = np.array([2.4, 0.9, min(1.0, (t - 0.5) / 3.0)])
                elif state == "approach":
                    to = palm + np.array([0, 0, 0.25]) - p
                    d = float(np.linalg.norm(palm - p))
                    r = float(np.hypot(*(p - chest)[:2]))
                    if np.hypot(*(palm - p)[:2]) < 0.05:
                        goal = np.array([palm[0], palm[1], max(palm[2] - 0.02, p[2] - 0.06)])
                    elif r > 1.25:
                        goal = p + to / np.linalg.norm(to) * 0.2
                    else:
                        k = 0.5 if d < 0.3 else 0.2
                        goal = p + to * k
                    yaw = float(np.arctan2(*(chest - p)[1::-1]))
                    rec.write(
                        "/planner/reference",
                        t,
                        {"p": goal.tolist(), "v": [0, 0, 0], "a": [0, 0, 0], "kind": planner},
                    )
                    rec.write(
                        "/setpoint",
                        t,
                        {
                            "kind": "position",
                            "position": goal.tolist(),
                            "velocity": [0, 0, 0],
                            "yaw": yaw,
                        },
                    )
                    if p[2] - palm[2] < 0.02 and np.hypot(*(palm - p)[:2]) < 0.05:
                        set_state("landed_on_palm")
                d_hand = 0.2 if state == "stay" else float(np.linalg.norm(palm - chest))
                rec.write("/gesture", t, {"gesture": "approach", "d": d_hand, "d_rate": 0.0})
            if state in ("takeoff", "hover", "approach", "stay"):
                a = k_v * (k_p * (goal - p) - v)
                v = v + a * dt
                p = p + v * dt
            else:
                v = np.zeros(3)
            t += dt
            if t >= next_log - 1e-9:  # 100 Hz log
                next_log += 0.01
                yaw = float(np.arctan2(*(chest - p)[1::-1]))
                q = [0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2))]
                noisy = p + rng.normal(0, 0.002, 3)
                rec.write(
                    "/truth",
                    t,
                    {
                        "drone": p.tolist(),
                        "drone_vel": v.tolist(),
                        "drone_q": q,
                        "chest": chest.tolist(),
                        "palm": palm.tolist(),
                        "facing": [1, 0, 0],
                    },
                )
                rec.write(
                    "/scene",
                    t,
                    {
                        "chest": chest.tolist(),
                        "palm": palm.tolist(),
                        "drone": noisy.tolist(),
                        "drone_vel": v.tolist(),
                        "d": float(np.linalg.norm(palm - chest)),
                        "r": float(np.hypot(*(p - chest)[:2])),
                    },
                )
                rec.write(
                    "/mocap/bodies",
                    t,
                    {
                        "body": "flapper",
                        "x": noisy[0],
                        "y": noisy[1],
                        "z": noisy[2],
                        "qx": q[0],
                        "qy": q[1],
                        "qz": q[2],
                        "qw": q[3],
                        "valid": True,
                    },
                )
            if state == "landed_on_palm" and t > 1.0 + next_tick - 0.1:
                break
    return path
