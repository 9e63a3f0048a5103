"""The log messages of the core's types, with the field names of the flight-log channels.

Drivers (daemon, lockstep) call these and hand the dicts to `Recorder.write`,
so every run logs the same fields whichever driver flew it.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Mapping
from typing import Any

import numpy as np

from falconryd.config import Config, to_mapping
from falconryd.scene import BodyState, MocapFrame, Scene


def _v(x: Any) -> list[float] | None:
    # tolist() of a float64 array gives the same Python floats as float() of each element
    if type(x) is np.ndarray and x.ndim == 1 and x.dtype == np.float64:
        out: list[float] = x.tolist()  # the hot case (every body of every /scene), no conversions
        return out
    return None if x is None else np.asarray(x, dtype=float).ravel().tolist()


def _body(
    b: BodyState | None,
) -> tuple[list[float] | None, list[float] | None, list[float] | None, float | None]:
    if b is None:
        return None, None, None, None
    return _v(b.position), _v(b.velocity), _v(b.quaternion), float(b.age_s)


def scene_msg(scene: Scene) -> dict[str, Any]:
    """`/scene`: chest, palm, drone (+ velocities, drone attitude), d, r, ages, trust."""
    chest, chest_v, _, chest_age = _body(scene.chest)
    palm, palm_v, _, palm_age = _body(scene.palm)
    drone, drone_v, drone_q, drone_age = _body(scene.drone)
    return {
        "chest": chest,
        "palm": palm,
        "drone": drone,
        "drone_vel": drone_v,
        "drone_q": drone_q,
        "chest_vel": chest_v,
        "palm_vel": palm_v,
        "d": scene.hand_distance,
        "d_rate": scene.hand_distance_rate,
        "r": scene.drone_chest_distance,
        "ages": {"chest": chest_age, "palm": palm_age, "drone": drone_age},
        "trusted": {
            k: (b is not None and b.trusted)
            for k, b in (("chest", scene.chest), ("palm", scene.palm), ("drone", scene.drone))
        },
    }


def mocap_msgs(frame: MocapFrame, names: Mapping[int, str] | None = None) -> list[dict[str, Any]]:
    """`/mocap/bodies`: one message per rigid body of the frame (`body` = role or id)."""
    out = []
    for b in frame.bodies:
        p, q = b.position, b.quaternion
        out.append(
            {
                "body": (names or {}).get(b.body_id, b.body_id),
                "id": b.body_id,
                "x": float(p[0]),
                "y": float(p[1]),
                "z": float(p[2]),
                "qx": float(q[0]),
                "qy": float(q[1]),
                "qz": float(q[2]),
                "qw": float(q[3]),
                "valid": bool(b.tracking_valid),
                "err": float(b.mean_error_m),
                "frame": frame.frame_number,
            }
        )
    return out


def reference_msg(ref: tuple[Any, Any, Any] | None, kind: str) -> dict[str, Any] | None:
    """`/planner/reference` from `Pilot.reference()` (None while nothing is planned)."""
    if ref is None:
        return None
    p, v, a = ref
    return {"p": _v(p), "v": _v(v), "a": _v(a), "kind": kind}


def _plain(x: Any) -> Any:
    if isinstance(x, enum.Enum):
        return x.value
    if isinstance(x, np.ndarray):
        return x.tolist()
    return x


def setpoint_msg(sp: Any) -> dict[str, Any]:
    """`/setpoint` from a `Setpoint`."""
    return {
        "kind": _plain(sp.kind),
        "position": _v(sp.position),
        "velocity": _v(sp.velocity),
        "acceleration": _v(sp.acceleration),
        "yaw": float(sp.yaw_rad),
        "yaw_rate": float(sp.yaw_rate_rps),
    }


def telemetry_msg(tel: Any) -> dict[str, Any]:
    """`/radio/telemetry` from a backend's `Telemetry` dataclass."""
    if dataclasses.is_dataclass(tel):
        return {f.name: _plain(getattr(tel, f.name)) for f in dataclasses.fields(tel)}
    return dict(tel)


def run_msg(
    cfg: Config,
    *,
    scenario: str | None = None,
    seed: int | None = None,
    backend: str | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """`/run`: what ran, with the whole config (the metrics read their limits from it)."""
    return {
        "scenario": scenario,
        "seed": seed,
        "planner": cfg.planner.kind,
        "backend": backend,
        "config": to_mapping(cfg),
        **extra,
    }
