"""Per-call CPU of the lockstep hot paths issue 16's third pass replaced, old way against new.

    python3 bench/lockstep_hot_paths.py [--repeat 7] [--number 2000]

In one process, interleaved, min of `--repeat` timings of `--number` calls each
(CPU time): a machine others load inflates both sides alike, so the ratio holds
where whole-flight A/B runs minutes apart do not. The old ways are rebuilt
here from the public reference paths (the codec's `encode`, pymavlink's
`send`, numpy's element-wise prediction); each pair gives the same bytes or
numbers (the tests check that), only the cost differs.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

from falconryd.mocap import natnet
from falconryd.radio.mavlink_codec import MavCodec, mavlink2
from falconryd.sim.motive import MotiveServer, MotiveSettings
from falconryd.sim.scenarios import load_scenario
from falconryd.sim.world import World


def _cpu(fn: Callable[[], object], number: int, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        c0 = time.process_time()
        for _ in range(number):
            fn()
        best = min(best, time.process_time() - c0)
    return best / number * 1e6


def _old_frame(motive: MotiveServer, world: World, t: float) -> bytes:
    """World samples (numpy) → RigidBody → FrameOfData → the reference encoder (before)."""
    import math

    bodies = []
    for s in world.mocap_samples(t):
        px, py, pz = np.asarray(s.position, dtype=float).tolist()
        qx, qy, qz, qw = np.asarray(s.quaternion, dtype=float).tolist()
        px, py, pz, qx, qy, qz = px, pz, -py, qx, qz, -qy
        bodies.append(natnet.RigidBody(s.body_id, px, py, pz, qx, qy, qz, qw, s.mean_error_m, 1))
    ticks = int(t * 10_000_000)
    frac, whole = math.modf(t)
    msg = natnet.FrameOfData(
        frame_number=1, rigid_bodies=tuple(bodies), timestamp=t, stamp_mid_exposure=ticks,
        stamp_data_received=ticks, stamp_transmit=ticks, precision_timestamp_s=int(whole),
        precision_timestamp_frac=int(frac * 2**32) & 0xFFFFFFFF,
    )  # fmt: skip
    return natnet.encode(msg, motive.version)


class _Sink:
    def write(self, data: bytes) -> None:
        pass


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--number", type=int, default=2000)
    args = ap.parse_args()
    n, r = args.number, args.repeat
    rows: list[tuple[str, float, float]] = []

    world = World(load_scenario("palm-landing"), seed=0)
    world.step_to(5.0)
    motive = MotiveServer(MotiveSettings())
    rows.append((
        "mocap frame: world → Motive bytes (120 Hz)",
        _cpu(lambda: _old_frame(motive, world, 5.0), n, r),
        _cpu(lambda: motive.frame_of_rows(world.mocap_rows(5.0), 5.0), n, r),
    ))  # fmt: skip

    M = mavlink2
    pose = M.MAVLink_att_pos_mocap_message(123456, [1.0, 0.0, 0.0, 0.0], 0.1, 0.2, -0.3, [0.0] * 21)
    sp = M.MAVLink_set_position_target_local_ned_message(
        1000, 1, 1, 1, 0b0000110111111000, 0.1, 0.2, -0.5, 0, 0, 0, 0, 0, 0, 0.3, 0
    )
    ref = M.MAVLink(_Sink(), 255, 190)
    codec = MavCodec(255, 190)
    for name, msg in (
        ("MAVLink ATT_POS_MOCAP pack", pose),
        ("MAVLink SET_POSITION_TARGET pack", sp),
    ):
        rows.append((name, _cpu(lambda m=msg: ref.send(m), n, r),
                     _cpu(lambda m=msg: codec.pack(m, 0.0), n, r)))  # fmt: skip

    x = np.array([[0.1, 0.2, 1.0], [0.3, -0.1, 0.0], [0.5, 0.2, -0.1]])
    rows_f = x.tolist()
    h = 0.004

    def old_body() -> object:
        return x[0] + h * x[1] + (0.5 * h * h) * x[2], x[1] + h * x[2]

    def new_body() -> object:
        (p0, p1, p2), (v0, v1, v2), (a0, a1, a2) = rows_f
        hh = 0.5 * h * h
        return (np.array((p0 + h * v0 + hh * a0, p1 + h * v1 + hh * a1, p2 + h * v2 + hh * a2)),
                np.array((v0 + h * a0, v1 + h * a1, v2 + h * a2)))  # fmt: skip

    rows.append(("tracker body() prediction", _cpu(old_body, n, r), _cpu(new_body, n, r)))
    print(f"min of {r} × {n} calls, CPU µs per call")
    print(f"{'path':<44} {'before':>8} {'after':>8} {'after/before':>13}")
    for name, before, after in rows:
        print(f"{name:<44} {before:8.2f} {after:8.2f} {after / before:13.2f}")


if __name__ == "__main__":
    main()
