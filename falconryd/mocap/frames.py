"""NatNet frame (full or fast-path) → `MocapFrame` in the world frame (Z up).

Used by the receiver and by the lockstep simulation, so both see the same
conversion. Motive streams Y-up by default; positions *and* orientations are
turned to Z-up here, through the named functions of `geometry`.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from falconryd.geometry import yup_to_zup_position, yup_to_zup_quat
from falconryd.mocap.natnet import FastFrame, FrameOfData
from falconryd.scene import MocapFrame, RigidBodySample


def frame_latency_s(stamps: tuple[int, int, int], clock_frequency_hz: int) -> float | None:
    """Motive's own latency: camera mid-exposure → transmit, from the frame's clock stamps."""
    mid, _received, transmit = stamps
    if clock_frequency_hz <= 0 or mid <= 0 or transmit < mid:
        return None
    return (transmit - mid) / clock_frequency_hz


def _sample(
    body_id: int,
    pos: tuple[float, float, float],
    quat: tuple[float, float, float, float],
    err: float,
    valid: bool,
    yup: bool,
) -> RigidBodySample:
    if yup:
        p = yup_to_zup_position(pos)
        q = yup_to_zup_quat(quat)
    else:
        p = np.array(pos, dtype=float)
        q = np.array(quat, dtype=float)
    # A non-finite pose or a zero quaternion is never a measurement, whatever the flag says.
    # (Finiteness checked on the decoded numbers: the axis swap keeps it; math is cheaper here.)
    qn = math.sqrt(float(q @ q)) if all(map(math.isfinite, quat)) else 0.0
    ok = valid and all(map(math.isfinite, pos)) and qn > 1e-6
    if ok:
        q = q / qn
    e = float(err) if math.isfinite(err) and err >= 0.0 else 0.0
    return RigidBodySample(body_id, p, q, e, ok)


def to_mocap_frame(
    frame: FrameOfData | FastFrame,
    up_axis: Literal["y", "z"],
    received_s: float,
    latency_s: float | None = None,
    wait_s: float = 0.0,
) -> MocapFrame:
    """A decoded frame (either decoder's result) as a world-frame MocapFrame."""
    if up_axis not in ("y", "z"):
        raise ValueError(f"up_axis must be 'y' or 'z', got {up_axis!r}")
    yup = up_axis == "y"
    if isinstance(frame, FrameOfData):
        bodies = tuple(
            _sample(rb.id, rb.position, rb.orientation, rb.mean_error, rb.tracking_valid, yup)
            for rb in frame.rigid_bodies
        )
        return MocapFrame(
            frame.frame_number, frame.timestamp, received_s, bodies, latency_s, wait_s
        )
    number, timestamp, fast_bodies, _params = frame
    bodies = tuple(_sample(b[0], b[1], b[2], b[3], b[4], yup) for b in fast_bodies)
    return MocapFrame(number, timestamp, received_s, bodies, latency_s, wait_s)
