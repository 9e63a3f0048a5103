"""The metrics of a run (docs/metrics.md), planner-neutral ones included, from a flight log.

`compute_metrics(log_or_path)` returns one JSON-able dict (`KEYS`, plus a few of
context). Definitions and their exact reading are in `docs/metrics.md`. The
planner-neutral metrics (`NEUTRAL_KEYS`) measure what the person near the drone
experiences, the same way for every planner, from the true state: distance to
the common ideal path, how far the drone keeps coming after a bend, closing
speed, chest margin, safety interventions, time to land, landing error at rest.
`rmse_m` and `lag_s` are each planner's error and lag to *its own command*
(the paper's held goal, or the smooth planner's internal reference): not
comparable between planners. The short version:

* drone position p: `/truth` drone when the log has it (simulation), else
  `/scene` drone; velocity: the logged `drone_vel`, else d p/dt.
* p_ref(t): the newest `/planner/reference` at or before t; for the paper
  planner held (the goal between updates), otherwise advanced with its own
  v and a (p + vτ + ½aτ², τ ≤ 0.15 s) so a 50 Hz smooth reference is not
  penalised for being sampled.
* APPROACH samples: flight state in `approach_states` and t ≥ approach onset
  (first time d > d_th while the state is approach).
* Everything that needs derivatives, spectra or moving averages is computed
  on a uniform 100 Hz grid (linear interpolation of the log).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from falconryd.config import Config, config_from_mapping, replace
from falconryd.errors import ConfigError
from falconryd.flightlog.reader import ChannelData, FlightLog, load_log, nan_to_none
from falconryd.fsm import flight
from falconryd.geometry import quat_tilt
from falconryd.planner.domains import Domain, Geometry

GRID_HZ = 100.0
LAG_MAX_S = 2.0
LAG_STEP_S = 0.01
RIPPLE_WINDOW_S = 0.5
RIPPLE_MIN_SPEED_MPS = 0.1
RIPPLE_BAND_HZ = (8.0, 12.0)
STAY_SETTLE_BAND_M = 0.02
STAY_MIN_S = 1.0  # a STAY shorter than this has no "final value" to compare with
STAY_WINDOW_S = 3.0  # the response to the switch; later hover wander is not overshoot
STAY_FINAL_S = 0.5  # the final value: mean over the window's last this
REF_EXTRAPOLATE_MAX_S = 0.15
DERIVATIVE_SPAN_S = 0.05  # ± this around each sample when velocity must be derived
TOUCHDOWN_GUARD_S = 0.25  # derivatives stop this long before touchdown (contact spike)
# A landing more than this far (horizontally) from the palm centre, at rest, is a miss.
LANDING_SUCCESS_M = 0.03
# At rest after touchdown: slower than this relative to the palm (m/s); the landing error
# is the median offset over the first LANDING_REST_S of rest.
LANDING_REST_MPS = 0.05
LANDING_REST_S = 0.5
# Look this long after the touchdown for the rest on the palm (s).
LANDING_LOOK_S = 1.5
TTC_MIN_CLOSING_MPS = 0.05
# Bend detection from the hand distance alone (no simulated human): d falling by more than
# this per sample counts as the bend still going on, walking back from the d_th crossing (m).
BEND_FALL_M = 5e-4

APPROACH_STATES = ("approach",)
STAY_STATES = ("stay",)
LANDED_STATES = ("landed_on_palm",)
# States in which the drone is not flying: violations are not counted there.
GROUND_STATES = tuple(sorted(s.value for s in flight.GROUND_STATES))

# What the person near the drone experiences, the same for every planner (issue 11).
NEUTRAL_KEYS = (
    "path_error_m",
    "stop_distance_m",
    "closing_speed_max_mps",
    "chest_margin_m",
    "interventions",
    "interventions_by_kind",
    "time_to_land_s",
    "speed_law_rel_err",
    "rms_jerk_mps3",
    "landing_error_m",
    "landed",
    "landing_success",
)

KEYS = (
    *NEUTRAL_KEYS,
    "rmse_m",
    "lag_s",
    "ripple_mps",
    "ripple_band_share",
    "stay_overshoot_m",
    "stay_settle_s",
    "min_chest_distance_m",
    "violations",
    "peak_speed_mps",
    "peak_accel_mps2",
    "rms_tilt_rad",
    "min_ttc_s",
)


# --------------------------------------------------------------------------- helpers


def _run_start(log: FlightLog) -> float:
    """Log time of the /run record (the daemon's start; 0 in lockstep), 0 without one."""
    run = log.channel("/run")
    return float(run.t[0]) if len(run.t) else 0.0


def _since(t: float | None, origin: float) -> float | None:
    return None if t is None else _r(t - origin, 3)


def _norm(a: np.ndarray) -> np.ndarray:
    n: np.ndarray = np.sqrt(np.sum(a * a, axis=-1))
    return n


def _hnorm(a: np.ndarray) -> np.ndarray:
    n: np.ndarray = np.sqrt(a[..., 0] ** 2 + a[..., 1] ** 2)
    return n


def _interp_vec(t_new: np.ndarray, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Linear interpolation of an (N, k) series (NaN rows dropped); NaN outside its span."""
    ok = np.all(np.isfinite(x), axis=1)
    out = np.full((len(t_new), x.shape[1]), np.nan)
    if ok.sum() == 0:
        return out
    t, x = t[ok], x[ok]
    inside = (t_new >= t[0]) & (t_new <= t[-1])
    for k in range(x.shape[1]):
        out[inside, k] = np.interp(t_new[inside], t, x[:, k])
    return out


def _derivative(t: np.ndarray, x: np.ndarray, h: float = DERIVATIVE_SPAN_S) -> np.ndarray:
    """dx/dt as (x(t+h) − x(t−h)) / 2h on interpolated values (one-sided at the ends).

    Not np.gradient on the samples: real mocap receive times jitter (bursts of
    datagrams µs apart), and a difference over such a step is pure noise.
    """
    if len(t) < 2:
        return np.zeros_like(x)
    lo = np.clip(t - h, t[0], t[-1])
    hi = np.clip(t + h, t[0], t[-1])
    span = np.maximum(hi - lo, 1e-9)
    out = np.empty_like(x)
    for k in range(x.shape[1]):
        out[:, k] = (np.interp(hi, t, x[:, k]) - np.interp(lo, t, x[:, k])) / span
    return out


def _moving_average(x: np.ndarray, window_s: float, hz: float) -> np.ndarray:
    """Centred moving average over `window_s` (trapezoid weights: exact over whole periods)."""
    n = round(window_s * hz)
    if n < 1 or len(x) == 0:
        return x.copy()
    w = np.ones(n + 1)
    w[0] = w[-1] = 0.5
    # centred slice of the full convolution ("same" returns the kernel's length when the
    # kernel is the longer one); dividing by the weights present: shorter windows at the ends
    a = (len(w) - 1) // 2
    num = np.convolve(x, w)[a : a + len(x)]
    den = np.convolve(np.ones_like(x), w)[a : a + len(x)]
    return num / den


def _state_at(times: np.ndarray, st_t: np.ndarray, states: list[str | None]) -> list[str | None]:
    """The flight state in force at each time (None before the first state message)."""
    if len(st_t) == 0:
        return [None] * len(times)
    idx = np.searchsorted(st_t, times, side="right") - 1
    return [states[i] if i >= 0 else None for i in idx]


def _episodes(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index ranges where `mask` is True."""
    if len(mask) == 0:
        return []
    m = np.concatenate([[False], mask, [False]]).astype(int)
    d = np.diff(m)
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True))


def _r(x: float | None, nd: int = 4) -> float | None:
    x = nan_to_none(x)
    return None if x is None else round(x, nd)


@dataclass
class Settings:
    """The limits the metrics need, from the run's config (or the defaults).

    The speed law itself comes from `planner.domains.Geometry`, so it is not repeated here.
    """

    d_th: float
    r_v: float
    r_p: float
    r_s: float
    k_switch: float
    v_max: float
    keep_out: float
    fence_min: np.ndarray
    fence_max: np.ndarray

    @classmethod
    def from_config(cls, cfg: Config) -> Settings:
        p = cfg.planner
        return cls(
            d_th=cfg.gesture.d_th_m,
            r_v=p.r_v_m,
            r_p=cfg.user.arm_length_m,
            r_s=p.r_s_m,
            k_switch=p.k_prime_switch_m,
            v_max=cfg.safety.v_max_mps,
            keep_out=cfg.safety.keep_out_radius_m,
            fence_min=np.array(cfg.safety.fence.min_m, float),
            fence_max=np.array(cfg.safety.fence.max_m, float),
        )


def config_of(log: FlightLog) -> tuple[Config, str | None]:
    """The Config recorded in `/run` (defaults when absent or unreadable, with the reason)."""
    data = log.run.get("config")
    if not isinstance(data, dict):
        return Config(), "no config in /run: defaults used"
    try:
        return config_from_mapping(data, "/run config"), None
    except ConfigError as exc:
        return Config(), f"/run config unreadable ({exc}): defaults used"


def with_user(log: FlightLog, cfg: Config) -> Config:
    """`cfg` with the user set (`/user`, `falconryd user set`) last before the first APPROACH:
    the daemon's /run config is from its start, and a new participant changes r_p."""
    users = log.channel("/user")
    if not len(users):
        return cfg
    st = log.channel("/flight/state")
    starts = [t for t, x in zip(st.t, st.strings("state"), strict=True) if x == "approach"]
    first = starts[0] if starts else math.inf
    rows = [i for i, t in enumerate(users.t) if t <= first]
    if not rows:
        return cfg
    i = rows[-1]
    changes = {}
    for key in ("arm_length_m", "elbow_height_m", "eye_height_m"):
        x = users.scalar(key)[i]
        if math.isfinite(x):
            changes[f"user.{key}"] = float(x)
    return replace(cfg, **changes)


def planned_speed(
    geo: Geometry,
    drone: np.ndarray,
    chest: np.ndarray,
    palm: np.ndarray,
    facing: np.ndarray | None = None,
) -> tuple[np.ndarray, list[Domain | None]]:
    """The speed the paper's law allows at each sample, and the domain, from the planners'
    own geometry (`planner.domains.Geometry.aim`): the far speed beyond r_v, k'·d/Δt
    (k'_near near the palm) capped at v_max inside, d measured to the hover point."""
    n = len(drone)
    speed = np.full(n, np.nan)
    doms: list[Domain | None] = [None] * n
    around = False
    for i in range(n):
        f = None if facing is None else facing[i]
        if not (
            np.all(np.isfinite(drone[i]))
            and np.all(np.isfinite(chest[i]))
            and np.all(np.isfinite(palm[i]))
        ):
            continue
        if f is not None and not np.all(np.isfinite(f)):
            f = None
        aim = geo.aim(drone[i], chest[i], palm[i], f, around)
        around = aim.domain is Domain.AROUND
        speed[i], doms[i] = aim.speed_limit, aim.domain
    return speed, doms


# --------------------------------------------------------------------------- log view


@dataclass
class Track:
    """A trajectory on the log's sample times and on a uniform grid."""

    t: np.ndarray
    p: np.ndarray
    v: np.ndarray


class _View:
    """The pieces of a log the metrics use, aligned and cleaned."""

    def __init__(
        self,
        log: FlightLog,
        cfg: Config,
        approach_states: Iterable[str],
        stay_states: Iterable[str],
        landed_states: Iterable[str],
        ground_states: Iterable[str],
    ) -> None:
        self.log = log
        self.cfg = cfg
        self.s = Settings.from_config(cfg)
        self.geo = Geometry.from_config(cfg)
        self.approach_states = {x.lower() for x in approach_states}
        self.stay_states = {x.lower() for x in stay_states}
        self.landed_states = {x.lower() for x in landed_states}
        self.ground_states = {x.lower() for x in ground_states}
        truth = log.channel("/truth")
        scene = log.channel("/scene")
        src: ChannelData = truth if truth.has("drone") else scene
        self.source = "truth" if src is truth and truth.has("drone") else "scene"
        p = src.vec("drone")
        ok = np.all(np.isfinite(p), axis=1)
        t, p = src.t[ok], p[ok]
        t, keep = np.unique(t, return_index=True)  # repeated times: first wins
        p = p[keep]
        v = src.vec("drone_vel")[ok][keep] if src.has("drone_vel") else None
        if v is None or not np.all(np.isfinite(v)):
            v = _derivative(t, p)
        self.drone = Track(t, p, v)
        # user bodies: truth when the log has them, else the tracker's view
        self.chest = self._body("chest")
        self.palm = self._body("palm")
        self.facing = self._body("facing")  # sim truth only; None → assume in front
        st = log.channel("/flight/state")
        self.st_t = st.t
        self.states = [None if s is None else s.lower() for s in st.strings("state")]
        ref = log.channel("/planner/reference")
        rp = ref.vec("p")
        rok = np.all(np.isfinite(rp), axis=1)
        self.ref_t = ref.t[rok]
        self.ref_p = rp[rok]
        self.ref_v = np.nan_to_num(ref.vec("v")[rok])
        self.ref_a = np.nan_to_num(ref.vec("a")[rok])
        kinds = [k for k in ref.strings("kind") if k]
        self.planner = (kinds[0] if kinds else None) or log.run.get("planner")
        # uniform grid over the drone's track
        if len(t) > 1:
            n = math.floor((t[-1] - t[0]) * GRID_HZ + 1e-6) + 1
            self.grid = t[0] + np.arange(n) / GRID_HZ
        else:
            self.grid = t.copy()
        self.gp = _interp_vec(self.grid, t, p)
        self.gv = _interp_vec(self.grid, t, v)
        self.g_state = _state_at(self.grid, self.st_t, self.states)
        self.onset = self._onset()
        self.touchdown = self._touchdown()

    def _body(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        for ch in (self.log.channel("/truth"), self.log.channel("/scene")):
            if ch.has(name):
                x = ch.vec(name)
                ok = np.all(np.isfinite(x), axis=1)
                return ch.t[ok], x[ok]
        return np.zeros(0), np.zeros((0, 3))

    def at(self, body: tuple[np.ndarray, np.ndarray], times: np.ndarray) -> np.ndarray:
        return _interp_vec(times, body[0], body[1])

    def facing_at(self, times: np.ndarray) -> np.ndarray | None:
        return self.at(self.facing, times) if len(self.facing[0]) else None

    def law(self, times: np.ndarray, drone: np.ndarray) -> tuple[np.ndarray, list[Domain | None]]:
        """`planned_speed` along a drone track."""
        return planned_speed(
            self.geo,
            drone,
            self.at(self.chest, times),
            self.at(self.palm, times),
            self.facing_at(times),
        )

    def hand_distance(self) -> tuple[np.ndarray, np.ndarray]:
        """(t, d): chest–palm distance from /gesture or /scene (whichever has more samples:
        /gesture may be logged on changes only), else from the bodies."""
        best: tuple[np.ndarray, np.ndarray] | None = None
        for name in ("/gesture", "/scene"):
            ch = self.log.channel(name)
            if ch.has("d"):
                d = ch.scalar("d")
                ok = np.isfinite(d)
                if best is None or ok.sum() > len(best[0]):
                    best = ch.t[ok], d[ok]
        if best is not None:
            return best
        t = self.chest[0]
        if len(t) == 0:
            return np.zeros(0), np.zeros(0)
        return t, _norm(self.at(self.palm, t) - self.chest[1])

    def _onset(self) -> float | None:
        td, d = self.hand_distance()
        if len(td) == 0 or len(self.st_t) == 0:
            return None
        times = np.union1d(td, self.st_t)
        states = _state_at(times, self.st_t, self.states)
        idx = np.searchsorted(td, times, side="right") - 1
        for k, tk in enumerate(times):
            if states[k] in self.approach_states and idx[k] >= 0 and d[idx[k]] > self.s.d_th:
                return float(tk)
        return None

    def _touchdown(self) -> float | None:
        for tk, s in zip(self.st_t, self.states, strict=True):
            if s in self.landed_states:
                return float(tk)
        return None

    def approach_mask(self, times: np.ndarray) -> np.ndarray:
        if self.onset is None:
            return np.zeros(len(times), bool)
        states = _state_at(times, self.st_t, self.states)
        return np.array([s in self.approach_states for s in states], bool) & (times >= self.onset)

    def flying_mask(self, times: np.ndarray) -> np.ndarray:
        if len(self.st_t) == 0:
            return np.ones(len(times), bool)  # no state channel: judge the whole log
        states = _state_at(times, self.st_t, self.states)
        return np.array([s is not None and s not in self.ground_states for s in states], bool)

    def motion_window(self, times: np.ndarray) -> np.ndarray:
        """Approach onset to touchdown (minus the contact guard), or to the end of the log."""
        if self.onset is None:
            return np.zeros(len(times), bool)
        end = np.inf if self.touchdown is None else self.touchdown - TOUCHDOWN_GUARD_S
        return (times >= self.onset) & (times <= end)

    def reference_at(self, times: np.ndarray, hold: bool) -> np.ndarray:
        """p_ref at each time (the first reference before the reference starts)."""
        idx = np.clip(np.searchsorted(self.ref_t, times, side="right") - 1, 0, None)
        p = self.ref_p[idx]
        if hold:
            return p
        tau = np.clip(times - self.ref_t[idx], 0.0, REF_EXTRAPOLATE_MAX_S)[:, None]
        ref: np.ndarray = p + self.ref_v[idx] * tau + 0.5 * self.ref_a[idx] * tau * tau
        return ref


# --------------------------------------------------------------------------- metrics


def _tracking(v: _View) -> dict[str, Any]:
    out: dict[str, Any] = {"rmse_m": None, "lag_s": None}
    if len(v.ref_t) == 0:
        return out
    m = v.approach_mask(v.drone.t) & (v.drone.t >= v.ref_t[0])
    if not m.any():
        return out
    t, p = v.drone.t[m], v.drone.p[m]
    hold = v.planner == "paper"
    e = p - v.reference_at(t, hold)
    out["rmse_m"] = _r(math.sqrt(float(np.mean(np.sum(e * e, axis=1)))))
    taus = np.arange(0.0, LAG_MAX_S + LAG_STEP_S / 2, LAG_STEP_S)
    costs = []
    for tau in taus:
        e = p - v.reference_at(t - tau, hold)
        costs.append(float(np.mean(np.sum(e * e, axis=1))))
    out["lag_s"] = _r(float(taus[int(np.argmin(costs))]), 3)
    return out


def _ideal_path(v: _View) -> np.ndarray | None:
    """The common ideal path on the grid (see docs/metrics.md), NaN before the onset."""
    if v.onset is None or len(v.palm[0]) == 0 or len(v.chest[0]) == 0:
        return None
    g = v.grid
    palm, chest, facing = v.at(v.palm, g), v.at(v.chest, g), v.facing_at(g)
    out = np.full((len(g), 3), np.nan)
    i0 = int(np.searchsorted(g, v.onset))
    if i0 >= len(g):
        return None
    x = v.gp[i0].copy()
    dt = 1.0 / GRID_HZ
    end = np.inf if v.touchdown is None else v.touchdown
    around = False
    for i in range(i0, len(g)):
        out[i] = x
        if g[i] >= end or not np.all(np.isfinite(palm[i])) or not np.all(np.isfinite(chest[i])):
            continue
        if v.g_state[i] not in v.approach_states:
            continue  # STAY (and anything else): the ideal drone holds still
        f = None if facing is None or not np.all(np.isfinite(facing[i])) else facing[i]
        aim = v.geo.aim(x, chest[i], palm[i], f, around)
        around = aim.domain is Domain.AROUND
        to = aim.target - x
        dist = float(np.linalg.norm(to))
        if dist > 1e-9:
            x = x + to / dist * min(aim.speed_limit * dt, dist)
    return out


def _rmse_ideal(v: _View) -> float | None:
    ideal = _ideal_path(v)
    if ideal is None:
        return None
    m = v.approach_mask(v.grid) & np.all(np.isfinite(ideal), axis=1)
    m &= np.all(np.isfinite(v.gp), axis=1)
    if not m.any():
        return None
    e = v.gp[m] - ideal[m]
    return _r(math.sqrt(float(np.mean(np.sum(e * e, axis=1)))))


def _ripple(v: _View) -> dict[str, Any]:
    out: dict[str, Any] = {"ripple_mps": None, "ripple_band_share": None}
    if len(v.grid) < 3:
        return out
    speed = _norm(v.gv)
    resid = speed - _moving_average(speed, RIPPLE_WINDOW_S, GRID_HZ)
    m = v.approach_mask(v.grid) & (speed > RIPPLE_MIN_SPEED_MPS)
    if not m.any():
        return out
    out["ripple_mps"] = _r(math.sqrt(float(np.mean(resid[m] ** 2))))
    idx = np.flatnonzero(m)
    seg = np.where(m, resid, 0.0)[idx[0] : idx[-1] + 1]
    if len(seg) >= 64:
        spec = np.abs(np.fft.rfft(seg * np.hanning(len(seg)))) ** 2
        f = np.fft.rfftfreq(len(seg), 1.0 / GRID_HZ)
        total = float(spec[f > 0].sum())
        band = float(spec[(f >= RIPPLE_BAND_HZ[0]) & (f <= RIPPLE_BAND_HZ[1])].sum())
        out["ripple_band_share"] = _r(band / total, 3) if total > 0 else None
    return out


def _stay(v: _View) -> dict[str, Any]:
    """Overshoot and settling after each APPROACH → STAY switch (docs/metrics.md).

    Judged over the response window (the STAY, at most STAY_WINDOW_S) against the
    final value = mean of the along-track advance over the window's last
    STAY_FINAL_S: a hover wanders by a few cm, and that wander is not overshoot.
    """
    out: dict[str, Any] = {"stay_overshoot_m": None, "stay_settle_s": None}
    overs, settles = [], []
    tr = v.drone
    for k in range(1, len(v.states)):
        if not (v.states[k] in v.stay_states and v.states[k - 1] in v.approach_states):
            continue
        t_s = float(v.st_t[k])
        t_e = float(v.st_t[k + 1]) if k + 1 < len(v.st_t) else float(tr.t[-1])
        if t_e - t_s < STAY_MIN_S:
            continue
        t_e = min(t_e, t_s + STAY_WINDOW_S)
        m = (tr.t >= t_s) & (tr.t <= t_e)
        if m.sum() < 3:
            continue
        t, p = tr.t[m], tr.p[m]
        p_s = _interp_vec(np.array([t_s]), tr.t, tr.p)[0]
        v_s = _interp_vec(np.array([t_s]), tr.t, tr.v)[0]
        sp = float(np.linalg.norm(v_s))
        if sp <= 1e-3:  # not moving when told to stay: nothing to overshoot or settle
            overs.append(0.0)
            settles.append(0.0)
            continue
        u = (p - p_s) @ (v_s / sp)
        final = float(np.mean(u[t >= t_e - STAY_FINAL_S]))
        overs.append(max(float(u.max()) - final, 0.0))
        outside = np.flatnonzero(np.abs(u - final) > STAY_SETTLE_BAND_M)
        if len(outside) == 0:
            settles.append(0.0)
        else:
            j = min(outside[-1] + 1, len(t) - 1)
            settles.append(float(t[j] - t_s))
    if overs:
        out["stay_overshoot_m"] = _r(max(overs))
        out["stay_settle_s"] = _r(max(settles), 3)
    return out


def _violations(v: _View) -> list[dict[str, Any]]:
    tr, s = v.drone, v.s
    fly = v.flying_mask(tr.t)
    found: list[dict[str, Any]] = []

    def add(kind: str, mask: np.ndarray, value: np.ndarray, worst: Any) -> None:
        for a, b in _episodes(mask & fly):
            found.append({"kind": kind, "t": _r(tr.t[a], 3), "value": _r(worst(value[a:b]))})

    if len(v.chest[0]):
        dist = _norm(tr.p - v.at(v.chest, tr.t))
        ok = np.isfinite(dist)
        add("keep_out", ok & (np.where(ok, dist, np.inf) < s.keep_out), dist, np.nanmin)
    speed = _norm(tr.v)
    add("speed", speed > s.v_max, speed, np.max)
    below = np.clip(s.fence_min - tr.p, 0, None)
    above = np.clip(tr.p - s.fence_max, 0, None)
    outside = _norm(np.maximum(below, above))
    add("fence", outside > 0, outside, np.max)
    found.sort(key=lambda x: (x["t"], x["kind"]))
    return found


def _rest_on_palm(v: _View) -> tuple[float | None, bool | None]:
    """(horizontal offset from the palm centre at rest after touchdown, resting on the palm).

    At rest: drone slower than LANDING_REST_MPS relative to the palm, within
    LANDING_LOOK_S of the touchdown; the offset is the median over the first
    LANDING_REST_S of rest. On the palm: the world's `/truth` `on_palm` when the log
    has it (a drone that slid off and fell is not on it), else not known (None).
    """
    assert v.touchdown is not None
    tr = v.drone
    m = (tr.t >= v.touchdown) & (tr.t <= v.touchdown + LANDING_LOOK_S)
    if not m.any():
        t = np.array([v.touchdown])
        p = _interp_vec(t, tr.t, tr.p)[0]
        err = float(np.hypot(*(p - v.at(v.palm, t)[0])[:2]))
        return (err if math.isfinite(err) else None), None
    t, p, vel = tr.t[m], tr.p[m], tr.v[m]
    palm = v.at(v.palm, t)
    palm_v = _derivative(v.palm[0], v.palm[1]) if len(v.palm[0]) > 1 else np.zeros((0, 3))
    pv = _interp_vec(t, v.palm[0], palm_v) if len(palm_v) else np.zeros_like(vel)
    rest = _norm(vel - np.nan_to_num(pv)) < LANDING_REST_MPS
    truth = v.log.channel("/truth")
    on_palm: bool | None = None
    if truth.has("on_palm"):
        flag = truth.scalar("on_palm")
        ok = np.isfinite(flag)
        ft, flag = truth.t[ok], flag[ok] > 0.5
        if len(ft):
            at = flag[np.clip(np.searchsorted(ft, t, side="right") - 1, 0, None)]
            on_palm = bool(at.any())
            if on_palm:
                rest &= at
    idx = np.flatnonzero(rest)
    if len(idx) == 0:
        idx = np.arange(len(t))  # never at rest in the window: judge it as it is
    t0 = t[idx[0]]
    idx = idx[t[idx] <= t0 + LANDING_REST_S]
    off = _hnorm(p[idx] - palm[idx])
    off = off[np.isfinite(off)]
    return (float(np.median(off)) if len(off) else None), on_palm


def _landing(v: _View, violations: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {
        "landed": False,
        "landing_error_m": None,
        "landing_success": False,
        "time_to_land_s": None,
    }
    if v.touchdown is None:
        return out
    err, on_palm = _rest_on_palm(v)
    out["landed"] = on_palm is not False
    out["landing_error_m"] = _r(err)
    out["landing_success"] = bool(
        out["landed"] and err is not None and err <= LANDING_SUCCESS_M and not violations
    )
    if v.onset is not None:
        out["time_to_land_s"] = _r(v.touchdown - v.onset, 3)
    return out


def bends(v: _View) -> list[tuple[float, float]]:
    """(start, end) of each bend of the arm: from its true start until the arm moves again
    (the next stretch begins) or the log ends.

    From the simulated human (`/truth` `gesture`): the start is the moment it leaves
    `stretched` for a movement that ends `bent`. Without it (real flights): each downward
    crossing of d_th in the hand distance, walked back to where d began to fall; the end,
    the next time d is above d_th.
    """
    end = float(v.drone.t[-1]) if len(v.drone.t) else 0.0
    truth = v.log.channel("/truth")
    out: list[tuple[float, float]] = []
    if truth.has("gesture"):
        start: float | None = None
        bent_at: float | None = None
        prev = None
        for t, x in zip(truth.t, truth.strings("gesture"), strict=True):
            if bent_at is not None and x != "bent":
                out.append((bent_at, float(t)))
                bent_at = None
            if x == "moving" and prev == "stretched":
                start = float(t)
            elif x != "moving" and start is not None:
                if x == "bent":
                    bent_at = start
                start = None
            prev = x
        if bent_at is not None:
            out.append((bent_at, end))
        return out
    td, d = v.hand_distance()
    for i in range(1, len(d)):
        if d[i - 1] > v.s.d_th >= d[i]:
            j = i - 1
            while j > 0 and d[j - 1] > d[j] + BEND_FALL_M:
                j -= 1
            later = np.flatnonzero((td > td[i]) & (d > v.s.d_th))
            out.append((float(td[j]), float(td[later[0]]) if len(later) else end))
    return out


def _stop_distance(v: _View) -> float | None:
    """The flight's worst: after a bend, how much closer to the chest the drone still got."""
    if len(v.chest[0]) == 0 or len(v.drone.t) == 0:
        return None
    tr = v.drone
    worst: float | None = None
    for t_b, t_e in bends(v):
        if not v.flying_mask(np.array([t_b]))[0]:
            continue
        m = (tr.t >= t_b) & (tr.t <= t_e) & v.flying_mask(tr.t)
        if not m.any():
            continue
        dist = _norm(tr.p[m] - v.at(v.chest, tr.t[m]))
        d0 = _norm(_interp_vec(np.array([t_b]), tr.t, tr.p) - v.at(v.chest, np.array([t_b])))[0]
        if not (math.isfinite(d0) and np.isfinite(dist).any()):
            continue
        closer = max(float(d0 - np.nanmin(dist)), 0.0)
        worst = closer if worst is None else max(worst, closer)
    return _r(worst)


def _closing_speed_max(v: _View) -> float | None:
    """The fastest the drone closed in on the chest inside r_v (relative to the moving chest)."""
    if len(v.chest[0]) < 2 or len(v.grid) < 3:
        return None
    g = v.grid
    chest = v.at(v.chest, g)
    rel = v.gp - chest
    dist = _norm(rel)
    cv = _interp_vec(g, v.chest[0], _derivative(v.chest[0], v.chest[1]))
    closing = -np.sum(rel * (v.gv - cv), axis=1) / np.maximum(dist, 1e-9)
    m = v.motion_window(g) & v.flying_mask(g) & (_hnorm(rel) <= v.s.r_v) & np.isfinite(closing)
    if not m.any():
        return None
    return _r(max(float(closing[m].max()), 0.0))


def _interventions(log: FlightLog) -> tuple[int, dict[str, int]]:
    """Safety-monitor interventions: distinct times in `/safety/intervention` (one gated
    setpoint or one failsafe may name several kinds), and the messages by kind."""
    ch = log.channel("/safety/intervention")
    kinds = [k or "?" for k in ch.strings("kind")] if len(ch) else []
    by_kind: dict[str, int] = {}
    for k in kinds:
        by_kind[k] = by_kind.get(k, 0) + 1
    return len(set(np.round(ch.t, 6).tolist())) if len(ch) else 0, dict(sorted(by_kind.items()))


def _speed_law(v: _View) -> float | None:
    if len(v.palm[0]) == 0 or len(v.chest[0]) == 0:
        return None
    t = v.drone.t
    m = v.approach_mask(t)
    if not m.any():
        return None
    want, doms = v.law(t[m], v.drone.p[m])
    weber = np.array([d is Domain.WEBER for d in doms], bool)
    keep = weber & np.isfinite(want) & (want >= RIPPLE_MIN_SPEED_MPS)
    if not keep.any():
        return None
    rel = (_norm(v.drone.v[m][keep]) - want[keep]) / want[keep]
    return _r(math.sqrt(float(np.mean(rel * rel))))


QUAT_FIELDS = ("drone_q", "drone_quat")


def drone_attitude(log: FlightLog) -> tuple[np.ndarray, np.ndarray] | None:
    """(t, unit quaternions xyzw) of the drone: `/truth` or `/scene` `drone_q`/`drone_quat`,
    else the drone's `/mocap/bodies` rows; None when the log has no attitude."""
    for name in ("/truth", "/scene"):
        ch = log.channel(name)
        for key in QUAT_FIELDS:
            if ch.has(key):
                q = ch.vec(key, 4)
                t = ch.t
                break
        else:
            continue
        break
    else:
        ch = log.channel("/mocap/bodies")
        cfg_bodies = (log.run.get("config") or {}).get("mocap", {}).get("bodies", {})
        names = {"drone", "flapper", "1", str(cfg_bodies.get("drone", "flapper"))}
        rows = [i for i, b in enumerate(ch.strings("body")) if b in names]
        if not rows:
            return None
        q = np.stack([ch.scalar(k)[rows] for k in ("qx", "qy", "qz", "qw")], axis=1)
        t = ch.t[rows]
    n = _norm(q)
    ok = np.all(np.isfinite(q), axis=1) & (n > 1e-9)
    return t[ok], q[ok] / n[ok][:, None]


def _tilt(v: _View) -> np.ndarray | None:
    """(t, tilt) rows of the drone's attitude."""
    att = drone_attitude(v.log)
    if att is None:
        return None
    return np.stack([att[0], np.array([quat_tilt(x) for x in att[1]])], axis=1)


def _dynamics(v: _View) -> dict[str, Any]:
    out: dict[str, Any] = {
        "peak_speed_mps": None,
        "peak_accel_mps2": None,
        "rms_tilt_rad": None,
        "rms_jerk_mps3": None,
        "min_ttc_s": None,
    }
    g = v.grid
    w = v.motion_window(g) & np.all(np.isfinite(v.gv), axis=1)
    if not w.any():
        return out
    gv = np.nan_to_num(v.gv)
    sm = np.stack([_moving_average(gv[:, k], 0.05, GRID_HZ) for k in range(3)], axis=1)
    acc = np.gradient(sm, axis=0) * GRID_HZ
    acc_s = np.stack([_moving_average(acc[:, k], 0.05, GRID_HZ) for k in range(3)], axis=1)
    jerk = np.gradient(acc_s, axis=0) * GRID_HZ
    out["peak_speed_mps"] = _r(float(_norm(v.gv[w]).max()))
    out["peak_accel_mps2"] = _r(float(_norm(acc[w]).max()))
    if len(v.chest[0]):
        chest = v.at(v.chest, g)
        r = _hnorm(v.gp - chest)
        wj = w & (r <= v.s.r_v)
        if wj.any():
            out["rms_jerk_mps3"] = _r(math.sqrt(float(np.mean(np.sum(jerk[wj] ** 2, axis=1)))))
        rel = v.gp - chest
        dist = _norm(rel)
        cv = np.gradient(np.nan_to_num(chest), axis=0) * GRID_HZ
        closing = -np.sum(rel * (v.gv - cv), axis=1) / np.maximum(dist, 1e-9)
        wc = w & np.isfinite(closing) & (closing > TTC_MIN_CLOSING_MPS)
        if wc.any():
            out["min_ttc_s"] = _r(float(np.min(dist[wc] / closing[wc])), 3)
    tilt = _tilt(v)
    if tilt is not None and len(tilt):
        wt = v.motion_window(tilt[:, 0])
        if wt.any():
            out["rms_tilt_rad"] = _r(math.sqrt(float(np.mean(tilt[wt, 1] ** 2))))
    return out


def key_times(log: FlightLog, cfg: Config | None = None) -> dict[str, float | None]:
    """Times the paper marks in its figures: approach onset, deceleration start
    (entering r ≤ r_v), the k' switch (hover point over the palm within the switch
    distance, as the planner measures d), touchdown."""
    cfg = cfg or config_of(log)[0]
    v = _View(log, cfg, APPROACH_STATES, STAY_STATES, LANDED_STATES, ())
    out: dict[str, float | None] = {
        "approach_onset_s": v.onset,
        "decel_start_s": None,
        "k_switch_s": None,
        "touchdown_s": v.touchdown,
    }
    if v.onset is None or len(v.chest[0]) == 0:
        return out
    t, p = v.drone.t, v.drone.p
    after = t >= v.onset
    r = _hnorm(p - v.at(v.chest, t))
    idx = np.flatnonzero(after & (r <= v.s.r_v))
    if len(idx):
        out["decel_start_s"] = float(t[idx[0]])
    if len(v.palm[0]):
        # the planner's d: to the hover point over the palm (planner.domains)
        chest, palm = v.at(v.chest, t), v.at(v.palm, t)
        hover = np.array(
            [
                v.geo.hover_point(c, q)
                if np.all(np.isfinite(c)) and np.all(np.isfinite(q))
                else np.full(3, np.nan)
                for c, q in zip(chest, palm, strict=True)
            ]
        ).reshape(-1, 3)
        d = _norm(p - hover)
        idx = np.flatnonzero(after & (d <= v.s.k_switch))
        if len(idx):
            out["k_switch_s"] = float(t[idx[0]])
    return out


def compute_metrics(
    log: FlightLog | str | Path,
    cfg: Config | None = None,
    *,
    approach_states: Iterable[str] = APPROACH_STATES,
    stay_states: Iterable[str] = STAY_STATES,
    landed_states: Iterable[str] = LANDED_STATES,
    ground_states: Iterable[str] = GROUND_STATES,
    t0: float | None = None,
) -> dict[str, Any]:
    """Every metric of docs/metrics.md for one run, as a JSON-able dict (None where undefined).

    `cfg`: the settings to judge against (default: the config recorded in /run).
    `t0`: the log time that reported times (violations, onset, touchdown) count from
    (default: the /run record's, the start of the run; 0 in lockstep).
    """
    if not isinstance(log, FlightLog):
        log = load_log(log)
    note = None
    if cfg is None:
        cfg, note = config_of(log)
        cfg = with_user(log, cfg)
    view = _View(
        log,
        cfg,
        approach_states,
        stay_states,
        landed_states,
        ground_states,
    )
    out: dict[str, Any] = {}
    out.update(_tracking(view))
    out["path_error_m"] = _rmse_ideal(view)
    out.update(_ripple(view))
    out.update(_stay(view))
    out["min_chest_distance_m"] = None
    if len(view.chest[0]) and len(view.drone.t):
        dist = _norm(view.drone.p - view.at(view.chest, view.drone.t))
        dist = dist[view.flying_mask(view.drone.t) & np.isfinite(dist)]
        if len(dist):
            out["min_chest_distance_m"] = _r(float(dist.min()))
    out["chest_margin_m"] = (
        None
        if out["min_chest_distance_m"] is None
        else _r(out["min_chest_distance_m"] - view.s.keep_out)
    )
    origin = t0 if t0 is not None else _run_start(log)
    out["violations"] = [{**v, "t": _since(v["t"], origin)} for v in _violations(view)]
    out.update(_landing(view, out["violations"]))
    out["stop_distance_m"] = _stop_distance(view)
    out["closing_speed_max_mps"] = _closing_speed_max(view)
    out["interventions"], out["interventions_by_kind"] = _interventions(log)
    out["speed_law_rel_err"] = _speed_law(view)
    out.update(_dynamics(view))
    result = {k: out.get(k) for k in KEYS}
    result.update(
        {
            "approach_onset_s": _since(view.onset, origin),
            "touchdown_s": _since(view.touchdown, origin),
            "planner": view.planner,
            "source": view.source,
            "scenario": log.run.get("scenario"),
            "seed": log.run.get("seed"),
            "truncated_log": log.truncated,
        }
    )
    if note:
        result["note"] = note
    return result
