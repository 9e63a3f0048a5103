"""Kalman tracking of the chest, palm (wrist) and drone bodies, with filterpy.

One filter per body: constant acceleration (`tracker.model: ca`, state
p, v, a; Q the discrete white-jerk noise `tracker.jerk_noise_mps3`) or
constant velocity (`cv`, state p, v; Q the white-acceleration noise
`tracker.accel_noise_mps2`). CA is the default: on a hand-like curved path
with 0.5 mm noise its velocity error is about half that of CV (the CV model
lags every centripetal acceleration). The time step comes from the frames'
own timestamps (so receive jitter does not enter the model); R is the larger
of `tracker.measurement_noise_m` and Motive's mean marker error, squared. A measurement
whose Mahalanobis distance exceeds `tracker.gate_sigma` is rejected; after
`tracker.reset_after_rejects` rejects in a row the filter restarts at the
measurement (the body really moved, e.g. a re-identified rigid body).
`tracking_valid = 0` and gaps only predict. A repeated or backwards frame
number is ignored, except a large backwards jump, which is a Motive restart.
While `airborne` is set (the Core sets it when the drone flies), the drone's
filter never re-initialises onto a run of rejected measurements: a pose that
jumps is not adopted; the track ages and the monitor's dropout failsafe acts.

The noise is isotropic (Q and R the same on every axis, H picks the
positions), so the 3·k-state filter is three k-state filters with one shared
covariance: the state is kept as a k×3 matrix (one column per axis) next to a
single k×k P. That is the same Kalman filter (filterpy's `predict`, the Joseph
form of filterpy's update, filterpy's `Q_discrete_white_noise`), a ninth of the work.

Sans-IO: `ingest(frame)` and `scene(now)` take time as values.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from filterpy.common import Q_discrete_white_noise
from numpy import dot

from falconryd.config import MocapSettings, TrackerSettings
from falconryd.geometry import Vec, quat_continuous, quat_rotate
from falconryd.scene import BodyState, MocapFrame, RigidBodySample, Scene

ROLES = ("chest", "palm", "drone")
RESTART_BACKWARDS_FRAMES = 60  # a backwards jump this large means Motive restarted
RESTART_CLOCK_BACK_S = 0.5  # ... or its frame clock going back this much
MAX_GAP_S = 1.0  # longer than this without a measurement: restart the filter at the next one
MAX_EXTRAPOLATION_S = 0.5  # scene() predicts ahead at most this far


def predict(
    x: np.ndarray, P: np.ndarray, F: np.ndarray, Q: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """filterpy's `kalman.predict` (no control input, alpha 1), without its per-call checks:
    the same `dot` products in the same order, so the same numbers to the last bit
    (`tests/test_lockstep_identical.py` flies it against filterpy's) at a quarter of the cost."""
    return dot(F, x), dot(dot(F, P), F.T) + Q


@dataclass
class _Track:
    """One body's filter and bookkeeping."""

    x: np.ndarray | None = None  # k×3: rows position, velocity (, acceleration); a column per axis
    rows: list[list[float]] | None = None  # x as floats (set with x), for the prediction in body()
    P: np.ndarray | None = None  # k×k covariance, shared by the three axes
    t: float = 0.0  # frame timestamp of the last accepted measurement (server clock)
    received_s: float = -math.inf  # local time of that measurement
    quaternion: np.ndarray | None = None
    updates: int = 0
    rejects_in_row: int = 0
    rejects: int = 0
    resets: int = 0
    invalid: int = 0
    interval_s: float = 0.0  # mean receive interval (EMA): rate = 1/interval, not a mean of 1/Δt
    last_d: float = 0.0  # last Mahalanobis distance


class Tracker:
    """Filters every role's rigid body and hands out a `Scene`."""

    def __init__(self, mocap: MocapSettings, tracker: TrackerSettings) -> None:
        self.mocap = mocap
        self.cfg = tracker
        self.body_ids: dict[str, int] = {}
        self._k = 3 if tracker.model == "ca" else 2  # states per axis
        self._models: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self._eye = np.eye(self._k)
        self._tracks: dict[str, _Track] = {r: _Track() for r in ROLES}
        # This frame's Kalman updates by (R, predicted P): gain column and updated P (_measure).
        self._updates: dict[tuple[float, bytes], tuple[np.ndarray, np.ndarray]] = {}
        self._last_frame: int | None = None
        self._last_timestamp = -math.inf
        self._scene: Scene | None = None  # the last scene(), until a frame or reset changes it
        self.frames_ignored = 0
        self.frames = 0
        self.restarts = 0
        self.airborne = False  # set by the Core: no re-initialisation of the drone on a jump
        self._palm_offset = np.array(mocap.palm_offset_m, dtype=float)
        self._has_palm_offset = bool(np.any(self._palm_offset))  # asked at every scene()
        axis = np.array(mocap.chest_forward_axis, dtype=float)
        n = float(np.linalg.norm(axis))
        self._forward_axis = axis / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])

    # ------------------------------------------------------------------ input

    def set_body_ids(self, roles: Mapping[str, int]) -> None:
        """Which NatNet id each role has, e.g. {"drone": 1, "palm": 2, "chest": 3}."""
        unknown = set(roles) - set(ROLES)
        if unknown:
            raise ValueError(f"unknown body role(s) {sorted(unknown)}; roles are {ROLES}")
        changed = {r for r in roles if self.body_ids.get(r) != roles[r]}
        self._scene = None
        self.body_ids.update({r: int(i) for r, i in roles.items()})
        for r in changed:  # a different body now plays this role: forget the old one
            self._tracks[r] = _Track()

    def reset(self) -> None:
        """Forget every track (e.g. Motive restarted); body ids stay."""
        for r in ROLES:
            self._tracks[r] = _Track(resets=self._tracks[r].resets + 1)
        self._scene = None
        self._last_frame = None
        self._last_timestamp = -math.inf

    def ingest(self, frame: MocapFrame, skip: int | None = None) -> None:
        """One mocap frame (world frame). Repeated or backwards frames are ignored.

        `skip`: a body id to treat as absent from this frame (a pose the gate refused)."""
        self._scene = None
        last = self._last_frame
        if last is not None and frame.frame_number <= last:
            # Motive restarted when its frame numbers jump far back or its clock went back;
            # otherwise it is a duplicate or a reordered datagram.
            clock_back = frame.timestamp_s < self._last_timestamp - RESTART_CLOCK_BACK_S
            if last - frame.frame_number < RESTART_BACKWARDS_FRAMES and not clock_back:
                self.frames_ignored += 1
                return
            self.restarts += 1
            self.reset()
        self._last_frame = frame.frame_number
        self._last_timestamp = frame.timestamp_s
        self.frames += 1
        self._updates.clear()
        for role, body_id in self.body_ids.items():
            sample = frame.body(body_id) if body_id != skip else None
            if sample is None:
                continue
            tr = self._tracks[role]
            if not sample.tracking_valid or not _finite_pose(sample):
                tr.invalid += 1  # never let a NaN into the filter: it would poison it for good
                continue
            self._measure(tr, sample, frame.timestamp_s, frame.received_s, role)

    def _measure(
        self, tr: _Track, s: RigidBodySample, t: float, received_s: float, role: str = ""
    ) -> None:
        z = np.asarray(s.position, dtype=float)
        r_std = max(self.cfg.measurement_noise_m, s.mean_error_m)
        dt = t - tr.t
        if tr.x is None or dt > MAX_GAP_S or dt < -MAX_GAP_S:
            if tr.x is not None:
                tr.resets += 1
            self._restart(tr, z, r_std)
            self._accept(tr, s, t, received_s, dt=None)
            return
        if dt <= 0.0:  # same instant (or out of order within a frame): nothing new
            return
        F, Q = self._model(dt)
        assert tr.P is not None  # a track with a state has its covariance (_restart)
        x, P = predict(tr.x, tr.P, F, Q)
        r2 = r_std * r_std
        y = z - x[0]
        S = float(P[0, 0]) + r2  # H P Hᵀ + R, the same on every axis
        d = math.sqrt(float(y @ y) / S) if S > 0.0 else math.inf
        tr.last_d = d
        if d > self.cfg.gate_sigma:
            tr.rejects += 1
            tr.rejects_in_row += 1
            # As if never received (the prediction is dropped): the next measurement
            # predicts over the whole interval.
            held = self.airborne and role == "drone"  # never adopt a jump in flight
            if tr.rejects_in_row >= self.cfg.reset_after_rejects and not held:
                tr.resets += 1
                self._restart(tr, z, r_std)
                self._accept(tr, s, t, received_s, dt=None)
            return
        # filterpy's update for H = [1 0 (0)], R = r²: K = P Hᵀ / S, x += K y,
        # P = (I - K H) P (I - K H)ᵀ + K R Kᵀ (Joseph form).
        # The covariance does not depend on the measurement: bodies of one frame with the same
        # predicted P and R (the usual case: they started together) share one gain and one
        # updated P, computed once (the same numbers: the same operations on the same inputs).
        shared = (r2, P.tobytes())
        update = self._updates.get(shared)
        if update is None:
            K = P[:, 0] / S
            Kc = K[:, None]
            I_KH = self._eye.copy()
            I_KH[:, 0] -= K
            P1 = dot(dot(I_KH, P), I_KH.T) + r2 * (Kc * K)  # = I_KH @ P @ I_KH.T, bit for bit
            P1.flags.writeable = False  # shared by tracks: never changed in place
            update = self._updates[shared] = (Kc, P1)
        Kc, tr.P = update
        tr.x = x + Kc * y  # np.outer(K, y), without its overhead
        tr.rows = tr.x.tolist()
        self._accept(tr, s, t, received_s, dt=dt)

    def _accept(
        self, tr: _Track, s: RigidBodySample, t: float, received_s: float, dt: float | None
    ) -> None:
        if dt is not None and received_s >= tr.received_s:
            gap = received_s - tr.received_s
            tr.interval_s = gap if tr.interval_s == 0.0 else 0.9 * tr.interval_s + 0.1 * gap
        tr.t = t
        tr.received_s = received_s
        tr.updates += 1
        tr.rejects_in_row = 0
        q = np.asarray(s.quaternion, dtype=float)
        tr.quaternion = quat_continuous(q / math.sqrt(float(q @ q)), tr.quaternion)

    def _model(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Per-axis F and Q for a time step; cached, since Motive's frame period barely varies."""
        key = round(dt, 6)
        fq = self._models.get(key)
        if fq is None:
            if len(self._models) > 256:
                self._models.clear()
            sigma = self.cfg.jerk_noise_mps3 if self._k == 3 else self.cfg.accel_noise_mps2
            var = sigma * sigma
            Q = Q_discrete_white_noise(dim=self._k, dt=key, var=var)
            fq = self._models[key] = (_transition(key, self._k), Q)
        return fq

    def _restart(self, tr: _Track, z: np.ndarray, r_std: float) -> None:
        """A fresh filter at measurement `z`."""
        k = self._k
        tr.x = np.zeros((k, 3))
        tr.x[0] = z
        tr.rows = tr.x.tolist()
        # Unknown velocity (and acceleration) at start: wide priors (people and drones
        # move < 3 m/s and accelerate < 10 m/s² here).
        tr.P = np.diag([r_std**2, 2.0**2, 5.0**2][:k])

    # ------------------------------------------------------------------ output

    def body(self, role: str, now: float) -> BodyState | None:
        """The filtered body of a role at `now` (loop clock), predicted ahead from its last fix."""
        tr = self._tracks[role]
        rows = tr.rows
        if rows is None or tr.quaternion is None:
            return None
        age = max(0.0, now - tr.received_s)
        h = min(age, MAX_EXTRAPOLATION_S)
        # On floats, each product and sum as numpy's element-wise `x[0] + h * x[1] + (0.5 * h
        # * h) * x[2]` and `x[1] + h * x[2]` do them (IEEE: the same numbers), without their
        # eight small-array operations per body.
        (p0, p1, p2), (v0, v1, v2) = rows[0], rows[1]
        if self._k == 3:
            a0, a1, a2 = rows[2]
            hh = 0.5 * h * h
            p = np.array((p0 + h * v0 + hh * a0, p1 + h * v1 + hh * a1, p2 + h * v2 + hh * a2))
            v = np.array((v0 + h * a0, v1 + h * a1, v2 + h * a2))
        else:
            p = np.array((p0 + h * v0, p1 + h * v1, p2 + h * v2))
            v = np.array((v0, v1, v2))
        trusted = tr.updates >= 3 and age <= self.cfg.trusted_age_s
        return BodyState(p, v, tr.quaternion.copy(), age, trusted)

    def scene(self, now: float) -> Scene:
        """Chest, palm (wrist + configured offset) and drone at `now`.

        The same call again before the next frame gives the same (immutable) Scene: a
        deadline asks for it up to four times (frame log, setpoint, gate, tick)."""
        cached = self._scene
        if cached is not None and cached.now == now:
            return cached
        chest = self.body("chest", now)
        wrist = self.body("palm", now)
        drone = self.body("drone", now)
        palm = wrist
        if wrist is not None and self._has_palm_offset:
            p = wrist.position + quat_rotate(wrist.quaternion, self._palm_offset)
            palm = BodyState(p, wrist.velocity, wrist.quaternion, wrist.age_s, wrist.trusted)
        extras = {
            f"{r}_age_s": b.age_s
            for r, b in (("chest", chest), ("palm", palm), ("drone", drone))
            if b is not None
        }
        self._scene = Scene(now, chest, palm, drone, extras)
        return self._scene

    def chest_forward(self, now: float) -> Vec | None:
        """Unit horizontal vector the user faces (the chest's forward axis in the world)."""
        chest = self.body("chest", now)
        if chest is None:
            return None
        f = quat_rotate(chest.quaternion, self._forward_axis)
        f[2] = 0.0
        n = float(np.linalg.norm(f))
        return f / n if n > 1e-6 else None

    def stats(self, now: float) -> dict[str, Any]:
        """JSON-able counters per role."""
        out: dict[str, Any] = {
            "frames": self.frames,
            "frames_ignored": self.frames_ignored,
            "restarts": self.restarts,
        }
        for role in ROLES:
            tr = self._tracks[role]
            out[role] = {
                "id": self.body_ids.get(role),
                "updates": tr.updates,
                "rejects": tr.rejects,
                "resets": tr.resets,
                "invalid": tr.invalid,
                "rate_hz": round(1.0 / tr.interval_s, 2) if tr.interval_s > 0 else 0.0,
                "age_s": None if tr.x is None else round(max(0.0, now - tr.received_s), 4),
                "mahalanobis": round(tr.last_d, 3),
            }
        return out


def _floats(v: Any) -> Any:
    """A flat array as a list of floats (iterating the array itself is slower), else `v`."""
    return v.tolist() if isinstance(v, np.ndarray) and v.ndim == 1 else v


def _finite_pose(s: RigidBodySample) -> bool:
    q = _floats(s.quaternion)
    try:
        finite = all(map(math.isfinite, _floats(s.position))) and all(map(math.isfinite, q))
    except TypeError:  # not a flat sequence of numbers
        return False
    return finite and q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3] > 1e-12


def _transition(dt: float, k: int) -> np.ndarray:
    """Per-axis state transition: constant velocity (k = 2) or acceleration (k = 3)."""
    if k == 3:
        return np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    return np.array([[1.0, dt], [0.0, 1.0]])
