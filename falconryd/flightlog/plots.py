"""The paper's figures from a flight log (matplotlib, the `plot` extra).

* `trajectory.png` — top-down path of the drone (red) and its planned
  targets (blue), yaw arrows, chest and palm, the r_s / r_p / r_v circles
  (paper Figs. 9, 12, 13);
* `speed.png` — XY and 3-D speed over time with the approach start (red
  dotted), the deceleration start (black) and the k' switch (blue) marked,
  and the intended v(d) of the speed law (Fig. 10);
* `distances.png` — chest–drone, drone–hand and chest–hand distances over
  time, with d_th (Fig. 11).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from falconryd.errors import FalconrydError
from falconryd.flightlog.metrics import (
    Settings,
    _interp_vec,
    _View,
    config_of,
    drone_attitude,
    key_times,
)
from falconryd.flightlog.reader import FlightLog, load_log
from falconryd.geometry import quat_yaw

FIGURES = ("trajectory", "speed", "distances")


def _pyplot() -> Any:
    try:
        import matplotlib
    except ImportError:
        raise FalconrydError("plots need matplotlib: pip install 'falconryd[plot]'") from None
    matplotlib.use("Agg")  # files only: never needs a display
    import matplotlib.pyplot as plt

    return plt


def _yaw_series(log: FlightLog) -> tuple[np.ndarray, np.ndarray] | None:
    """(t, yaw) of the drone: its attitude when logged, else the commanded yaw."""
    att = drone_attitude(log)
    if att is not None and len(att[0]):
        return att[0], np.array([quat_yaw(x) for x in att[1]])
    sp = log.channel("/setpoint")
    if sp.has("yaw"):
        y = sp.scalar("yaw")
        ok = np.isfinite(y)
        return sp.t[ok], y[ok]
    return None


def _vlines(ax: Any, kt: dict[str, float | None]) -> None:
    marks = (
        ("approach_onset_s", "red", ":", "approach start"),
        ("decel_start_s", "black", "-", "deceleration start (r ≤ r_v)"),
        ("k_switch_s", "tab:blue", "-", "k' switch"),
        ("touchdown_s", "tab:green", "--", "touchdown"),
    )
    for key, color, style, label in marks:
        if kt.get(key) is not None:
            ax.axvline(kt[key], color=color, linestyle=style, linewidth=1.2, label=label)


def _phases(view: _View) -> list[tuple[float, str]]:
    """(start time, state) of every APPROACH and STAY phase."""
    out = []
    prev = None
    for ts, st in zip(view.st_t, view.states, strict=True):
        if st != prev and st in ("approach", "stay"):
            out.append((float(ts), st))
        prev = st
    return out


def _shade_stays(ax: Any, view: _View, t_end: float) -> None:
    starts = [(float(ts), st) for ts, st in zip(view.st_t, view.states, strict=True)]
    labelled = False
    for i, (ts, st) in enumerate(starts):
        if st == "stay":
            te = starts[i + 1][0] if i + 1 < len(starts) else t_end
            ax.axvspan(ts, te, color="gold", alpha=0.15, label=None if labelled else "STAY")
            labelled = True


def _title(log: FlightLog, what: str) -> str:
    run = log.run
    bits = [what]
    if run.get("scenario"):
        bits.append(str(run["scenario"]))
    if run.get("planner"):
        bits.append(f"planner {run['planner']}")
    if run.get("seed") is not None:
        bits.append(f"seed {run['seed']}")
    return " — ".join(bits)


def plot_log(log: FlightLog | str | Path, out_dir: str | Path) -> list[Path]:
    """Render the three figures of `log` into `out_dir`; returns the PNG paths."""
    plt = _pyplot()
    if not isinstance(log, FlightLog):
        log = load_log(log)
    cfg, _ = config_of(log)
    s = Settings.from_config(cfg)
    view = _View(log, cfg, ("approach",), ("stay",), ("landed_on_palm",), ())
    if len(view.drone.t) < 2:
        raise FalconrydError(f"{log.path}: no drone trajectory to plot (/truth or /scene drone)")
    kt = key_times(log, cfg)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t, p, v = view.drone.t, view.drone.p, view.drone.v
    chest = view.at(view.chest, t)
    palm = view.at(view.palm, t)
    onset = kt["approach_onset_s"]
    t0 = t[0] if onset is None else max(t[0], onset - 2.0)
    paths = []

    # -- 1. top-down trajectory
    fig, ax = plt.subplots(figsize=(7, 7))
    w = t >= t0
    step = max(1, round(0.1 / max(np.median(np.diff(t)), 1e-3)))  # ~10 Hz points
    ax.plot(p[w, 0], p[w, 1], color="red", linewidth=0.8, alpha=0.5)
    ax.scatter(p[w, 0][::step], p[w, 1][::step], s=9, color="red", label="drone", zorder=3)
    if len(view.ref_t):
        rw = view.ref_t >= t0
        rstep = max(1, round(0.1 / max(np.median(np.diff(view.ref_t)), 1e-3)))
        rp = view.ref_p[rw][::rstep]
        ax.scatter(rp[:, 0], rp[:, 1], s=9, color="tab:blue", label="target points")
        if onset is not None:
            i = int(np.searchsorted(view.ref_t, onset))
            if i < len(view.ref_t):
                ax.scatter(
                    *view.ref_p[i, :2],
                    s=60,
                    facecolor="none",
                    edgecolor="tab:blue",
                    linewidth=1.5,
                    label="target at APPROACH",
                )
    yaw = _yaw_series(log)
    if yaw is not None and len(yaw[0]):
        ta = np.arange(t0, t[-1], 1.0)
        ya = np.interp(ta, yaw[0], np.unwrap(yaw[1]))
        pa = _interp_vec(ta, t, p)
        ax.quiver(
            pa[:, 0],
            pa[:, 1],
            np.cos(ya),
            np.sin(ya),
            color="darkred",
            scale=25,
            width=0.004,
            label="drone heading",
        )
    ok = np.all(np.isfinite(chest), axis=1)
    if ok.any():
        ax.plot(chest[ok & w, 0], chest[ok & w, 1], color="black", linewidth=1)
        c_ref = chest[ok][min(int(np.searchsorted(t[ok], onset or t[0])), ok.sum() - 1)]
        ax.scatter(*c_ref[:2], marker="s", s=60, color="black", label="chest")
        for radius, name, style in (
            (s.r_s, "r_s", ":"),
            (s.r_p, "r_p", "--"),
            (s.r_v, "r_v", "-."),
        ):
            circ = plt.Circle(c_ref[:2], radius, fill=False, linestyle=style, color="gray")
            ax.add_patch(circ)
            ax.annotate(
                name, (c_ref[0] + radius * 0.71, c_ref[1] + radius * 0.71), color="gray", fontsize=8
            )
    okp = np.all(np.isfinite(palm), axis=1)
    if okp.any():
        ax.plot(palm[okp & w, 0], palm[okp & w, 1], color="tab:green", linewidth=1)
        ax.scatter(*palm[okp][-1, :2], marker="*", s=120, color="tab:green", label="palm")
    # label where each APPROACH / STAY began, numbered in order (paper Fig. 13)
    counts: dict[str, int] = {}
    for ts, state in _phases(view):
        if ts < t0:
            continue
        counts[state] = counts.get(state, 0) + 1
        at = _interp_vec(np.array([ts]), t, p)[0]
        if np.all(np.isfinite(at)):
            ax.annotate(
                f"{state.upper()} {counts[state]}",
                at[:2],
                textcoords="offset points",
                xytext=(6, 6) if state == "approach" else (6, -12),
                fontsize=7,
                color="dimgray",
            )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(_title(log, "Trajectory (top view)"), fontsize=10)
    paths.append(out / "trajectory.png")
    fig.savefig(paths[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)

    # -- 2. speed
    fig, ax = plt.subplots(figsize=(9, 4.5))
    ax.plot(t[w], np.hypot(v[w, 0], v[w, 1]), color="purple", linewidth=1.2, label="XY speed")
    ax.plot(
        t[w],
        np.linalg.norm(v[w], axis=1),
        color="gray",
        linewidth=0.8,
        alpha=0.7,
        label="3-D speed",
    )
    if okp.any() and ok.any():
        m = view.approach_mask(t)
        want = np.full(len(t), np.nan)
        if m.any():
            want[m] = view.law(t[m], p[m])[0]
        ax.plot(
            t[w],
            want[w],
            color="orange",
            linestyle="--",
            linewidth=1,
            label="planned speed limit (law)",
        )
    _shade_stays(ax, view, t[-1])
    _vlines(ax, kt)
    ax.axhline(s.v_max, color="red", linewidth=0.6, alpha=0.5)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("speed [m/s]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(_title(log, "Speed"), fontsize=10)
    paths.append(out / "speed.png")
    fig.savefig(paths[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)

    # -- 3. distances
    fig, ax = plt.subplots(figsize=(9, 4.5))
    if ok.any():
        ax.plot(t[w], np.hypot(*(p - chest)[w, :2].T), color="black", label="chest–drone (XY)")
    if okp.any():
        ax.plot(t[w], np.linalg.norm(p - palm, axis=1)[w], color="tab:red", label="drone–hand")
    td, dd = view.hand_distance()
    if len(td):
        ax.plot(td[td >= t0], dd[td >= t0], color="tab:green", label="chest–hand d")
    ax.axhline(s.d_th, color="tab:green", linestyle=":", linewidth=1, label="d_th")
    ax.axhline(s.keep_out, color="red", linestyle=":", linewidth=1, label="keep-out radius")
    _vlines(ax, {"approach_onset_s": onset, "touchdown_s": kt["touchdown_s"]})
    ax.set_xlabel("t [s]")
    ax.set_ylabel("distance [m]")
    ax.set_ylim(bottom=0)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(_title(log, "Distances"), fontsize=10)
    paths.append(out / "distances.png")
    fig.savefig(paths[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)
    return paths
