"""The simulated world: one Flapper, one scripted human, the mocap they would give, the faults.

Sans-IO and deterministic for a seed: `step_to(t)` advances the human and the
drone together in 10 ms chunks (the drone integrates at 500 Hz inside), a
drone resting on the palm rides it, and `mocap_samples(t)` gives what Motive
would stream at t (world Z-up, ids 1 flapper, 2 hand, 3 chest), with the
scenario's noise, dropouts and occlusions applied. The fake Motive, the
vehicle endpoints and the lockstep runner build on this; the link faults
(loss, duplication, latency, silence) are answered by the queries here and
applied by whoever carries the bytes.
"""

from __future__ import annotations

import math
import random
from typing import Any

import numpy as np

from falconryd.scene import RigidBodySample
from falconryd.sim.flapper import Flapper, FlapperParams
from falconryd.sim.human import Human
from falconryd.sim.scenarios import Fault, Scenario

BODY_IDS = {"drone": 1, "palm": 2, "chest": 3}
BODY_NAMES = {1: "flapper", 2: "hand", 3: "chest"}  # as in the authors' lab
CHUNK_S = 0.01
# One body of a mocap frame: id, position, quaternion (x, y, z, w), mean error, tracking valid.
BodyRow = tuple[int, tuple[float, float, float], tuple[float, float, float, float], float, bool]


def _perturb(q: np.ndarray, rx: float, ry: float, rz: float) -> tuple[float, float, float, float]:
    """q rotated by the small world-frame rotation vector (rx, ry, rz) rad; scalar (hot path)."""
    ax, ay, az = 0.5 * rx, 0.5 * ry, 0.5 * rz
    aw = math.sqrt(max(0.0, 1.0 - ax * ax - ay * ay - az * az))
    bx, by, bz, bw = q.tolist() if isinstance(q, np.ndarray) else (float(c) for c in q)
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


class World:
    """Flapper + human + mocap model + fault schedule of one scenario run.

    `seed` draws the scenario's randomisation ranges (unless `randomize` is
    False: the nominal scenario) and seeds every noise source.
    """

    def __init__(
        self,
        scenario: Scenario,
        seed: int = 0,
        *,
        randomize: bool = True,
        flapper_params: FlapperParams | None = None,
    ) -> None:
        self.seed = seed
        self.scenario = scenario.resolve(seed) if randomize else scenario
        sc = self.scenario
        self.human = Human(sc.human, seed=seed * 7919 + 1)
        self.flapper = Flapper(
            flapper_params, seed=seed * 7919 + 2, position=sc.drone.position,
            yaw=math.radians(sc.drone.yaw_deg), battery_charge=sc.drone.battery_charge,
        )  # fmt: skip
        self._noise = random.Random(seed * 7919 + 3)
        self._mocap_rng = np.random.default_rng(seed * 7919 + 4)  # batched draws: hot path
        self.t = 0.0
        self._on_palm = False
        self._last: dict[int, BodyRow] = {}  # the last valid row of each body
        self.touchdowns: list[tuple[float, str]] = []  # (t, "palm" | "floor")
        self.flapper.set_support(self._support)

    # ----------------------------------------------------------------- stepping

    def _support(self, x: float, y: float) -> float | None:
        h = self.human.support_height(x, y)
        f = self.flapper
        # The palm carries the drone only from above (not a drone sitting on the floor under it).
        if h is not None and f.pz >= h - 0.03:
            self._on_palm = True
            return h
        self._on_palm = False
        return 0.0

    def step_to(self, t: float) -> None:
        """Advance the human and the drone to time t (s)."""
        if self.t >= t - 1e-9:  # most events find the world already there
            return
        f, hu = self.flapper, self.human
        faulty = bool(self.scenario.faults)
        while self.t < t - 1e-9:
            tc = min(round(self.t + CHUNK_S, 9), t)
            was_resting = f.resting
            # The human's step does not change these: a drone resting on the palm rides it.
            palm0 = hu.palm_xyz if was_resting and self._on_palm else None
            hu.drone_xy = (f.px, f.py)
            hu.step_to(tc)
            if palm0 is not None:
                p1 = hu.palm_xyz
                f.carry(p1[0] - palm0[0], p1[1] - palm0[1], p1[2] - palm0[2])
            if faulty:
                f.battery_sag_v = sum(x.volts for x in self._active("battery_sag", tc))
            f.step_to(tc)
            if f.resting and not was_resting:
                self.touchdowns.append((tc, "palm" if self._on_palm else "floor"))
            self.t = tc

    # ----------------------------------------------------------------- faults

    def _active(self, kind: str, t: float) -> list[Fault]:
        faults = self.scenario.faults
        if not faults:  # the common case, on the hot path
            return []
        return [x for x in faults if x.kind == kind and x.active(t)]

    def faults_at(self, t: float) -> list[Fault]:
        """Faults active at t."""
        return self.scenario.faults_at(t)

    def body_dropped(self, role: str, t: float) -> bool:
        return any(x.body == role for x in self._active("mocap_dropout", t))

    def body_occluded(self, role: str, t: float) -> bool:
        return any(x.body == role for x in self._active("occlusion", t))

    def radio_silent(self, t: float) -> bool:
        return bool(self._active("radio_silence", t))

    def link_loss_rate(self, link: str, t: float) -> float:
        """Probability a datagram on `link` ("radio" | "mocap") is lost at t."""
        base = self.scenario.radio.loss_rate if link == "radio" else 0.0
        if link == "radio" and self.radio_silent(t):
            return 1.0
        rates = [x.rate for x in self._active("packet_loss", t) if x.link == link]
        return max([base, *rates])

    def link_duplicate_rate(self, link: str, t: float) -> float:
        base = self.scenario.radio.duplicate_rate if link == "radio" else 0.0
        return max([base, *(x.rate for x in self._active("duplication", t) if x.link == link)])

    def link_delay(self, link: str, t: float, rng: random.Random | None = None) -> float:
        """One-way delay (s) of a datagram on `link` sent at t: base + faults, with jitter."""
        rng = rng or self._noise
        if link == "radio":
            base, jit = self.scenario.radio.latency_s, self.scenario.radio.jitter_s
        else:
            base, jit = self.scenario.mocap.latency_s, self.scenario.mocap.jitter_s
        kinds = ("link_latency",) if link == "radio" else ("link_latency", "mocap_latency")
        for k in kinds:
            for x in self._active(k, t):
                if x.kind == "mocap_latency" or x.link == link:
                    base += x.extra_s
                    jit = math.hypot(jit, x.jitter_s)
        delay = max(0.0, base + (rng.gauss(0.0, jit) if jit > 0 else 0.0))
        if link == "mocap":
            delay = self._bunched(t, delay)
        return delay

    def _bunched(self, t: float, delay: float) -> float:
        """`mocap_bunched`: a receiver starved of CPU reads its socket only every `period_s`,
        so the frames that arrived meanwhile are delivered together at the next read (each
        fresh on arrival but the newest, the stream as a whole late)."""
        for x in self._active("mocap_bunched", t):
            arrive = t + delay
            k = math.ceil((arrive - x.t) / x.period_s - 1e-9)
            delay = max(delay, x.t + k * x.period_s - t)
        return delay

    def mocap_frame_lost(self, t: float) -> bool:
        """A whole mocap frame lost at random (scenario `mocap.drop_rate`)."""
        r = self.scenario.mocap.drop_rate
        return r > 0 and self._noise.random() < r

    def sigterm_time(self) -> float | None:
        ts = [x.t for x in self.scenario.faults if x.kind == "sigterm"]
        return min(ts) if ts else None

    # ----------------------------------------------------------------- observations

    def _true_poses(self) -> dict[int, tuple[tuple[float, float, float], np.ndarray]]:
        f, h = self.flapper, self.human
        return {
            1: ((f.px, f.py, f.pz), f.quaternion),
            2: (h.palm_xyz, h.palm_quaternion),
            3: (h.chest_xyz, h.chest_quaternion),
        }

    def mocap_samples(self, t: float) -> list[RigidBodySample]:
        """What Motive streams for the current state (call after step_to(t)), world Z-up.

        Dropped bodies are missing; occluded ones come with tracking_valid False
        and their last valid pose; `mocap_freeze` repeats the last frame.
        """
        return [
            RigidBodySample(bid, np.array(p), np.array(q), err, valid)
            for bid, p, q, err, valid in self.mocap_rows(t)
        ]

    def mocap_rows(self, t: float) -> list[BodyRow]:
        """`mocap_samples` as plain tuples of floats, for the fake Motive's frame (hot path)."""
        faulty = bool(self.scenario.faults)
        if faulty and self._active("mocap_freeze", t) and self._last:
            return list(self._last.values())
        mo = self.scenario.mocap
        z = self._mocap_rng.standard_normal(18)
        # float64 products and sums element by element: the numbers numpy's vector ops give
        zp = (z[:9] * mo.noise_m).tolist()
        zq = (z[9:] * mo.noise_rad).tolist()
        poses = self._true_poses()
        out: list[BodyRow] = []
        for k, (role, bid) in enumerate(BODY_IDS.items()):
            if faulty and self.body_dropped(role, t):
                continue
            if faulty and self.body_occluded(role, t):
                last = self._last.get(bid)
                if last is not None:
                    out.append((bid, last[1], last[2], 0.0, False))
                else:
                    out.append((bid, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0.0, False))
                continue
            (x, y, z_), q = poses[bid]
            if mo.noise_m > 0:
                i = 3 * k
                x, y, z_ = x + zp[i], y + zp[i + 1], z_ + zp[i + 2]
            if faulty:
                for f in self._active("mocap_offset", t):
                    if f.body == role:  # what Motive streams, not the truth
                        ox, oy, oz = (float(c) for c in f.offset)
                        x, y, z_ = x + ox, y + oy, z_ + oz
            if mo.noise_rad > 0:
                quat = _perturb(q, zq[3 * k], zq[3 * k + 1], zq[3 * k + 2])
            else:
                quat = tuple(q.tolist()) if isinstance(q, np.ndarray) else tuple(map(float, q))
            row: BodyRow = (bid, (x, y, z_), quat, mo.noise_m, True)
            self._last[bid] = row
            out.append(row)
        return out

    @property
    def drone_on_palm(self) -> bool:
        return self.flapper.resting and self._on_palm

    def truth(self, t: float | None = None) -> dict[str, Any]:
        """True state for metrics and the /truth log channel (JSON-able)."""
        f, h = self.flapper, self.human
        return {
            "t": self.t if t is None else t,
            "drone": [f.px, f.py, f.pz],
            "drone_vel": [f.vx, f.vy, f.vz],
            "drone_quat": f.quaternion.tolist(),
            "chest": list(h.chest_xyz),
            "palm": list(h.palm_xyz),
            "facing": h.facing.tolist(),
            "gesture": h.gesture,
            "d": h.hand_distance,
            "on_palm": self.drone_on_palm,
            "motors_on": f.motors_on,
            "locked": f.locked,
            "battery_v": f.battery_v,
            "battery_soc": f.lipo.soc,
        }
