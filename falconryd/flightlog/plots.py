"""Figures of one flight for a paper (matplotlib, the `plot` extra).

Every figure covers the whole flight on one time axis: seconds from take-off
(from the `start` command when there was no take-off, else from the first
sample). Every line has its own colour *and* dash pattern (no two legend
entries alike, readable in grey print); every reference line is in the legend;
STAY and FAILSAFE spans are shaded; land, e-stop, touchdown, approach start,
deceleration start and the k' switch are marked where they happened.

* `trajectory` — top view: drone path, planned targets, heading, chest, palm,
  r_s / r_p / r_v circles (paper Figs. 8, 12, 13);
* `altitude` — drone, reference and palm height, take-off height;
* `speed` — XY and 3-D speed with the intended v(d) of the speed law and v_max (Fig. 9);
* `distances` — chest–drone, drone–hand and chest–hand distance with d_th
  and the keep-out radius (Fig. 10);
* `flight` — the four views as one figure.

Each is written as SVG and as PNG at print resolution (`DPI`).
"""

from __future__ import annotations

from dataclasses import dataclass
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

FIGURES = ("trajectory", "altitude", "speed", "distances", "flight")
FORMATS = ("png", "svg")
DPI = 300  # print resolution of the PNGs
COLUMN_IN = 3.5  # one column of a two-column paper
PAGE_IN = 7.16  # both columns

# Colour-blind-safe (Okabe–Ito) and black; each line name has one (colour, dashes) pair.
_BLUE, _ORANGE, _GREEN, _RED = "tab:blue", "#E69F00", "tab:green", "red"
_PURPLE, _GREY, _SKY, _VERMILION = "purple", "0.45", "#56B4E9", "#D55E00"
_PINK = "#CC79A7"
STYLES: dict[str, tuple[str, Any]] = {
    # measured
    "drone": (_RED, "-"),
    "drone z": (_RED, "-"),
    "XY speed": (_PURPLE, "-"),
    "3-D speed": (_GREY, (0, (4, 1.5))),
    "chest–drone (XY)": ("black", "-"),
    "drone–hand": (_VERMILION, (0, (6, 2))),
    "chest–hand d": (_GREEN, "-"),
    "chest": ("0.25", "-"),
    "palm": (_GREEN, (0, (1, 1))),
    "palm z": (_GREEN, (0, (1, 1))),
    # planned
    "reference z": (_BLUE, (0, (5, 2))),
    "planned speed limit (law)": (_ORANGE, (0, (5, 2))),
    # reference lines
    "v_max": (_RED, (0, (1, 2))),
    "d_th": (_GREEN, (0, (3, 2, 1, 2))),
    "keep-out radius": (_RED, (0, (3, 1, 1, 1, 1, 1))),
    "take-off height": (_GREY, (0, (1, 2))),
    "r_s": (_GREY, (0, (1, 1.5))),
    "r_p": (_GREY, (0, (4, 2))),
    "r_v": (_GREY, (0, (6, 2, 1, 2))),
    # events
    "approach start": (_PINK, "-"),
    "deceleration start (r ≤ r_v)": ("black", (0, (5, 1))),
    "k' switch": (_BLUE, (0, (3, 1, 1, 1))),
    "touchdown": (_GREEN, (0, (8, 1.5))),
    "land": (_SKY, (0, (6, 2, 1, 2, 1, 2))),
    "e-stop": ("black", (0, (2, 0.8))),
    "motors off": (_GREY, (0, (8, 2))),
    "floor touchdown": (_VERMILION, "-"),
}
_EVENT_WIDTH = {"e-stop": 2.0, "touchdown": 1.6}
SHADES = {"stay": ("gold", 0.15, "STAY"), "failsafe": ("tab:red", 0.12, "FAILSAFE")}


def _pyplot() -> Any:
    try:
        import matplotlib
    except ImportError:
        raise FalconrydError("plots need matplotlib: pip install 'falconryd[plot]'") from None
    matplotlib.use("Agg")  # files only: never needs a display
    import matplotlib.pyplot as plt

    plt.rcParams.update(
        {
            "font.size": 8,
            "axes.titlesize": 8,
            "legend.fontsize": 6.5,
            "svg.fonttype": "none",  # text stays text in the SVG
        }
    )
    return plt


def _line(ax: Any, x: Any, y: Any, name: str, width: float = 1.0, **kw: Any) -> None:
    color, dashes = STYLES[name]
    ax.plot(x, y, color=color, linestyle=dashes, linewidth=width, label=name, **kw)


def _hline(ax: Any, y: float, name: str) -> None:
    color, dashes = STYLES[name]
    ax.axhline(y, color=color, linestyle=dashes, linewidth=0.9, label=name)


@dataclass
class _Flight:
    """One flight's series on the figure clock (s from take-off)."""

    log: FlightLog
    view: _View
    s: Settings
    cfg: Any
    t0: float
    zero: str
    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
    chest: np.ndarray
    palm: np.ndarray
    events: list[tuple[float, str]]
    spans: list[tuple[float, float, str]]
    kt: dict[str, float | None]

    @property
    def xlabel(self) -> str:
        return f"time from {self.zero} [s]"


def _zero(log: FlightLog, view: _View) -> tuple[float, str]:
    for ts, st in zip(view.st_t, view.states, strict=True):
        if st == "takeoff":
            return float(ts), "take-off"
    ev = log.channel("/events")
    for ts, m in zip(ev.t, ev.messages, strict=True):
        if m.get("kind") == "command" and m.get("command") == "start":
            return float(ts), "start"
    return float(view.drone.t[0]), "first sample"


def _timeline(view: _View, t_end: float) -> tuple[list, list]:
    """Events (t, name) and shaded spans (t0, t1, state) from the flight states."""
    events, spans = [], []
    st = list(zip(view.st_t, view.states, strict=True))
    for i, (ts, state) in enumerate(st):
        te = float(st[i + 1][0]) if i + 1 < len(st) else t_end
        if state in SHADES:
            spans.append((float(ts), te, state))
        prev = st[i - 1][1] if i else None
        if state == "landing" and prev != "landing":
            events.append((float(ts), "land"))
        elif state == "estop" and prev != "estop":
            events.append((float(ts), "e-stop"))
        elif state == "idle" and prev not in (None, "idle"):
            events.append((float(ts), "motors off"))  # back on the ground, disarmed
    return events, spans


FLOOR_M = 0.05  # this close to the ground level of before take-off counts as down


def _floor_touchdown(t: np.ndarray, p: np.ndarray, t0: float) -> float | None:
    """When the drone came down to the floor after having flown (None: it did not)."""
    before = p[t < t0, 2]
    ground = float(np.nanmedian(before)) if np.isfinite(before).any() else 0.0
    up = np.flatnonzero((t >= t0) & (p[:, 2] > ground + 3 * FLOOR_M))
    if not len(up):
        return None
    down = np.flatnonzero((t > t[up[0]]) & (p[:, 2] <= ground + FLOOR_M))
    return float(t[down[0]]) if len(down) else None


def _flight(log: FlightLog) -> _Flight:
    cfg, _ = config_of(log)
    view = _View(log, cfg, ("approach",), ("stay",), ("landed_on_palm",), ())
    if len(view.drone.t) < 2:
        raise FalconrydError(f"{log.path}: no drone trajectory to plot (/truth or /scene drone)")
    t, p, v = view.drone.t, view.drone.p, view.drone.v
    kt = key_times(log, cfg)
    events, spans = _timeline(view, float(t[-1]))
    marks = (
        ("approach_onset_s", "approach start"),
        ("decel_start_s", "deceleration start (r ≤ r_v)"),
        ("k_switch_s", "k' switch"),
        ("touchdown_s", "touchdown"),
    )
    events += [(kt[k], name) for k, name in marks if kt.get(k) is not None]
    t0, zero = _zero(log, view)
    floor = _floor_touchdown(t, p, t0)
    if floor is not None and kt.get("touchdown_s") is None:
        events.append((floor, "floor touchdown"))
        events.sort()
    return _Flight(
        log, view, Settings.from_config(cfg), cfg, t0, zero, t, p, v,
        view.at(view.chest, t), view.at(view.palm, t), sorted(events), spans, kt,
    )  # fmt: skip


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


def _decorate_time(ax: Any, f: _Flight, names: tuple[str, ...] | None = None) -> None:
    """Shaded STAY / FAILSAFE spans and the event markers (those in `names`, or all)."""
    seen: set[str] = set()
    for a, b, state in f.spans:
        color, alpha, label = SHADES[state]
        ax.axvspan(
            a - f.t0, b - f.t0, color=color, alpha=alpha, lw=0,
            label=None if label in seen else label,
        )  # fmt: skip
        seen.add(label)
    for ts, name in f.events:
        if names is not None and name not in names:
            continue
        color, dashes = STYLES[name]
        ax.axvline(
            ts - f.t0, color=color, linestyle=dashes, linewidth=_EVENT_WIDTH.get(name, 1.0),
            label=None if name in seen else name,
        )  # fmt: skip
        seen.add(name)
    ax.set_xlim(f.t[0] - f.t0, f.t[-1] - f.t0)
    ax.set_xlabel(f.xlabel)
    ax.grid(True, alpha=0.3, linewidth=0.5)


def _legend(ax: Any, **kw: Any) -> None:
    """Beside the axes (time plots: never over a curve), or where it hides least."""
    if kw.pop("outside", True):
        kw.update(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    ax.legend(framealpha=0.85, handlelength=3.2, **kw)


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


def _trajectory(ax: Any, f: _Flight, plt: Any) -> None:
    view, t, p = f.view, f.t, f.p
    step = max(1, round(0.1 / max(float(np.median(np.diff(t))), 1e-3)))  # ~10 Hz points
    color, dashes = STYLES["drone"]
    ax.plot(p[:, 0], p[:, 1], color=color, linestyle=dashes, linewidth=0.6, alpha=0.6)
    ax.scatter(p[::step, 0], p[::step, 1], s=4, color=color, label="drone (10 Hz)", zorder=3)
    if len(view.ref_t):
        rstep = max(1, round(0.1 / max(float(np.median(np.diff(view.ref_t))), 1e-3)))
        rp = view.ref_p[::rstep]
        ax.scatter(
            rp[:, 0], rp[:, 1], s=5, marker="x", linewidths=0.6, color=_BLUE,
            label="planned targets (10 Hz)", zorder=2,
        )  # fmt: skip
    yaw = _yaw_series(f.log)
    if yaw is not None and len(yaw[0]):
        ta = np.arange(t[0], t[-1], 1.0)
        ya = np.interp(ta, yaw[0], np.unwrap(yaw[1]))
        pa = _interp_vec(ta, t, p)
        ax.quiver(
            pa[:, 0], pa[:, 1], np.cos(ya), np.sin(ya), color="darkred", scale=25,
            width=0.004, label="drone heading (1 Hz)",
        )  # fmt: skip
    ok = np.all(np.isfinite(f.chest), axis=1)
    if ok.any():
        _line(ax, f.chest[ok, 0], f.chest[ok, 1], "chest", 0.8)
        onset = f.kt.get("approach_onset_s")
        c_ref = f.chest[ok][min(int(np.searchsorted(t[ok], onset or t[0])), ok.sum() - 1)]
        ax.scatter(*c_ref[:2], marker="s", s=25, color="black", label="chest at approach start")
        for name, radius in (("r_s", f.s.r_s), ("r_p", f.s.r_p), ("r_v", f.s.r_v)):
            color, dashes = STYLES[name]
            ax.add_patch(
                plt.Circle(
                    c_ref[:2], radius, fill=False, linestyle=dashes, color=color, linewidth=0.9,
                    label=f"{name} = {radius:.2f} m",
                )
            )  # fmt: skip
    okp = np.all(np.isfinite(f.palm), axis=1)
    if okp.any():
        _line(ax, f.palm[okp, 0], f.palm[okp, 1], "palm", 0.8)
        ax.scatter(*f.palm[okp][-1, :2], marker="*", s=60, color=_GREEN, label="palm at end")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.3, linewidth=0.5)
    _legend(ax, loc="best", outside=False)


def _altitude(ax: Any, f: _Flight) -> None:
    view = f.view
    _line(ax, f.t - f.t0, f.p[:, 2], "drone z", 1.1)
    if len(view.ref_t):
        _line(ax, view.ref_t - f.t0, view.ref_p[:, 2], "reference z")
    okp = np.all(np.isfinite(f.palm), axis=1)
    if okp.any():
        _line(ax, f.t[okp] - f.t0, f.palm[okp, 2], "palm z")
    _hline(ax, f.cfg.flight.takeoff_height_m, "take-off height")
    _decorate_time(ax, f)
    ax.set_ylabel("height [m]")
    ax.set_ylim(bottom=min(0.0, float(np.nanmin(f.p[:, 2]))))
    _legend(ax)


def _speed(ax: Any, f: _Flight) -> None:
    t, p, v, view = f.t, f.p, f.v, f.view
    _line(ax, t - f.t0, np.hypot(v[:, 0], v[:, 1]), "XY speed", 1.1)
    _line(ax, t - f.t0, np.linalg.norm(v, axis=1), "3-D speed", 0.8)
    if np.isfinite(f.palm).any() and np.isfinite(f.chest).any():
        m = view.approach_mask(t)
        want = np.full(len(t), np.nan)
        if m.any():
            want[m] = view.law(t[m], p[m])[0]
        _line(ax, t - f.t0, want, "planned speed limit (law)")
    _hline(ax, f.s.v_max, "v_max")
    _decorate_time(ax, f)
    ax.set_ylabel("speed [m/s]")
    ax.set_ylim(bottom=0)
    _legend(ax)


def _distances(ax: Any, f: _Flight) -> None:
    t, p = f.t, f.p
    if np.isfinite(f.chest).any():
        _line(ax, t - f.t0, np.hypot(*(p - f.chest)[:, :2].T), "chest–drone (XY)")
    if np.isfinite(f.palm).any():
        _line(ax, t - f.t0, np.linalg.norm(p - f.palm, axis=1), "drone–hand")
    td, dd = f.view.hand_distance()
    if len(td):
        _line(ax, td - f.t0, dd, "chest–hand d", 1.1)
    _hline(ax, f.s.d_th, "d_th")
    _hline(ax, f.s.keep_out, "keep-out radius")
    _decorate_time(ax, f)
    ax.set_ylabel("distance [m]")
    ax.set_ylim(bottom=0)
    _legend(ax)


_VIEWS = {
    "trajectory": (_trajectory, (COLUMN_IN * 1.4, COLUMN_IN * 1.4), "Trajectory (top view)"),
    "altitude": (_altitude, (PAGE_IN * 0.75, 2.4), "Altitude"),
    "speed": (_speed, (PAGE_IN * 0.75, 2.4), "Speed"),
    "distances": (_distances, (PAGE_IN * 0.75, 2.4), "Distances"),
}


def _save(fig: Any, out: Path, name: str, plt: Any) -> list[Path]:
    paths = []
    for fmt in FORMATS:
        path = out / f"{name}.{fmt}"
        fig.savefig(path, dpi=DPI, bbox_inches="tight")
        paths.append(path)
    plt.close(fig)
    return paths


def plot_log(log: FlightLog | str | Path, out_dir: str | Path) -> list[Path]:
    """Render every figure of `log` (one flight) into `out_dir`: PNG and SVG of each.

    Returns the paths, PNGs first in FIGURES order, then the SVGs.
    """
    plt = _pyplot()
    if not isinstance(log, FlightLog):
        log = load_log(log)
    f = _flight(log)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for name, (draw, size, what) in _VIEWS.items():
        fig, ax = plt.subplots(figsize=size)
        if name == "trajectory":
            draw(ax, f, plt)
        else:
            draw(ax, f)
        ax.set_title(_title(log, what))
        written += _save(fig, out, name, plt)
    # The whole flight on one page: top view beside the three time plots.
    fig = plt.figure(figsize=(PAGE_IN * 1.6, 7.5), layout="constrained")
    grid = fig.add_gridspec(3, 2, width_ratios=(1, 1.5))
    _trajectory(fig.add_subplot(grid[:, 0]), f, plt)
    axes = [fig.add_subplot(grid[i, 1]) for i in range(3)]
    for ax, draw in zip(axes, (_altitude, _speed, _distances), strict=True):
        draw(ax, f)
    fig.suptitle(_title(log, "Flight"))
    written += _save(fig, out, "flight", plt)
    return sorted(written, key=lambda p: (FORMATS.index(p.suffix[1:]), FIGURES.index(p.stem)))
