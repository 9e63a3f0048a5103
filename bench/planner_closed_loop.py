"""Closed-loop comparison of the two planners on the simulated Flapper (lockstep, no sockets).

Run: python3 bench/planner_closed_loop.py [SEED ...]
Flies the paper's scenario — a static user, the palm stretched forward, the
drone 2.5 m away — with the Pilot's planner and safety gate directly on
`falconryd.sim.flapper.Flapper`, perfect mocap at 100 Hz, and prints the
metrics (docs/metrics.md) for each planner: lag, RMSE to reference, speed ripple,
STAY overshoot, landing error.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from falconryd.config import Config, replace
from falconryd.geometry import quat_from_yaw, wrap_angle
from falconryd.pilot import Pilot
from falconryd.safety.gate import Gate
from falconryd.scene import BodyState, Scene
from falconryd.setpoint import ActionKind, SetpointKind, Telemetry
from falconryd.sim.flapper import Flapper

CHEST = np.array([0.0, 0.0, 1.3])
Q0 = np.array([0.0, 0.0, 0.0, 1.0])


def body(p, v=(0.0, 0.0, 0.0), q=Q0):
    return BodyState(np.asarray(p, float), np.asarray(v, float), np.asarray(q, float), 0.0, True)


def fly(kind: str, palm_fn, start=(2.5, 0.3, 0.0), t_end=40.0, seed=1, log_every=0.01):
    """Lockstep flight; palm_fn(t) -> palm position. Returns a list of samples."""
    cfg = replace(Config(), **{"planner.kind": kind})
    pilot = Pilot(cfg)
    gate = Gate(cfg, pilot.safety)  # what the Station puts between the plan and the radio
    fl = Flapper(seed=seed, position=start, yaw=math.pi)
    fl.set_param("posCtlPid.xKp", cfg.radio.crazyflie.pos_kp_xy)
    fl.set_param("posCtlPid.yKp", cfg.radio.crazyflie.pos_kp_xy)
    fl.set_param("posCtlPid.xKd", cfg.radio.crazyflie.pos_kd_xy)
    fl.set_param("posCtlPid.yKd", cfg.radio.crazyflie.pos_kd_xy)
    palm0 = palm_fn(0.0)
    state = {"palm": palm0}

    def support(x, y):
        p = state["palm"]
        if math.hypot(x - p[0], y - p[1]) < 0.08:
            return float(p[2])
        return 0.0

    fl.set_support(support)
    tel = Telemetry(connected=True, last_rx_s=0.0)
    dt = 0.002
    sp_every, tick_every, pose_every = 10, 50, 5  # 50 Hz, 10 Hz, 100 Hz
    rows = []
    started = False
    prev_palm = palm0
    for k in range(int(t_end / dt)):
        t = k * dt
        fl.step_to(t)
        palm = palm_fn(t)
        state["palm"] = palm
        pv = (palm - prev_palm) / dt
        prev_palm = palm
        scene = Scene(
            t,
            body(CHEST, q=quat_from_yaw(0.0)),
            body(palm, pv),
            body(fl.position, fl.velocity, fl.quaternion),
        )
        tel.last_rx_s = t
        tel.state = "flying" if fl.flying else "disarmed"  # the vehicle's own word (supervisor)
        if k % pose_every == 0:
            fl.external_pose(fl.position, fl.quaternion)
        if not started and t >= 0.2:
            pilot.command("start", t)
            started = True
        if k % tick_every == 0:
            for a in pilot.tick(scene, tel, t):
                if a.kind is ActionKind.ARM:
                    fl.arm(True)
                elif a.kind is ActionKind.TAKEOFF:
                    fl.hl_takeoff(a.height_m, a.duration_s)
                elif a.kind is ActionKind.LAND:
                    fl.notify_setpoint_stop(0)
                    fl.hl_land(a.height_m, a.duration_s)
                elif a.kind is ActionKind.STOP_MOTORS:
                    fl.setpoint_stop()
        if k % sp_every == 0:
            sp = gate.setpoint(pilot.setpoint(scene, t), scene, t)
            if sp is not None:
                if sp.kind is SetpointKind.VELOCITY:
                    v = sp.velocity
                    # as the CRTP backend does: feed-forward plus a yaw hold on yaw_rad
                    rate = sp.yaw_rate_rps + 2.0 * wrap_angle(sp.yaw_rad - fl.estimate_yaw)
                    fl.setpoint_velocity_world(v[0], v[1], v[2], math.degrees(rate))
                elif sp.kind is SetpointKind.POSITION:
                    p = sp.position
                    fl.setpoint_position(p[0], p[1], p[2], math.degrees(sp.yaw_rad))
                elif sp.kind is SetpointKind.HOVER:
                    e = fl.estimate_position
                    fl.setpoint_position(e[0], e[1], e[2], math.degrees(fl.estimate_yaw))
        if k % int(log_every / dt) == 0:
            ref = pilot.reference()
            rows.append(
                {
                    "t": t,
                    "state": pilot.state.value,
                    "p": fl.position.copy(),
                    "v": fl.velocity.copy(),
                    "ref": None if ref is None else ref[0],
                    "palm": palm.copy(),
                }
            )
    return rows, pilot


def lag_and_rmse(rows):
    app = [r for r in rows if r["state"] == "approach" and r["ref"] is not None]
    if len(app) < 20:
        return None, None
    t = np.array([r["t"] for r in app])
    p = np.array([r["p"] for r in app])
    ref = np.array([r["ref"] for r in app])
    rmse = float(np.sqrt(np.mean(np.sum((p - ref) ** 2, axis=1))))
    best, best_tau = math.inf, 0.0
    for tau in np.arange(0.0, 2.0001, 0.01):
        rs = np.array([np.interp(t - tau, t, ref[:, i]) for i in range(3)]).T
        m = t - tau >= t[0]
        if m.sum() < 10:
            break
        e = float(np.mean(np.sum((p[m] - rs[m]) ** 2, axis=1)))
        if e < best:
            best, best_tau = e, float(tau)
    return best_tau, rmse


def ripple(rows):
    app = [r for r in rows if r["state"] == "approach"]
    s = np.array([np.linalg.norm(r["v"]) for r in app])
    if len(s) < 60:
        return None
    w = 50
    avg = np.convolve(s, np.ones(w) / w, mode="same")
    m = (s > 0.1) & (np.arange(len(s)) > w) & (np.arange(len(s)) < len(s) - w)
    return float(np.sqrt(np.mean((s[m] - avg[m]) ** 2))) if m.any() else None


def stay_overshoot(rows):
    """After each APPROACH → STAY switch: max advance along the heading, minus the final value."""
    worst = 0.0
    for i in range(1, len(rows)):
        if rows[i - 1]["state"] == "approach" and rows[i]["state"] == "stay":
            p0, v0 = rows[i]["p"], rows[i]["v"]
            if np.linalg.norm(v0) < 0.05:
                continue
            u = v0 / np.linalg.norm(v0)
            seg = [r for r in rows[i:] if r["t"] < rows[i]["t"] + 4.0 and r["state"] == "stay"]
            x = np.array([np.dot(r["p"] - p0, u) for r in seg])
            worst = max(worst, float(x.max() - x[-1]))
    return worst


def landing(rows):
    for r in rows:
        if r["state"] == "landed_on_palm":
            return float(np.linalg.norm((r["p"] - r["palm"])[:2])), r["t"]
    return None, None


def main() -> None:
    out = {}
    static = lambda t: np.array([0.6, 0.0, 1.05])  # noqa: E731

    def bend_once(t):  # the arm bends over 0.5 s from 7.0 s (mid-approach), stays bent
        s = min(max((t - 7.0) / 0.5, 0.0), 1.0)
        return np.array([0.6 - 0.45 * s, 0.0, 1.05 + 0.15 * s])

    seeds = [int(a) for a in sys.argv[1:]] or [1]
    for kind in ("paper", "smooth"):
        for seed in seeds:
            rows, pilot = fly(kind, static, seed=seed)
            lag, rmse = lag_and_rmse(rows)
            err, t_land = landing(rows)
            rows2, _ = fly(kind, bend_once, t_end=20.0, seed=seed)
            out[f"{kind}/seed{seed}"] = {
                "lag_s": lag,
                "rmse_m": rmse,
                "ripple_mps": ripple(rows),
                "stay_overshoot_m": stay_overshoot(rows2),
                "landing_error_m": err,
                "t_touchdown_s": t_land,
                "interventions": pilot.safety.interventions,
            }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
