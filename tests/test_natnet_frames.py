"""NatNet frames → world-frame MocapFrames: Y-up to Z-up for positions and orientations."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from falconryd.geometry import quat_from_euler, quat_rotate, quat_tilt, yup_to_zup_position
from falconryd.mocap import natnet as nn
from falconryd.mocap.frames import frame_latency_s, to_mocap_frame


def _frame(pos: tuple, q: tuple, valid: bool = True) -> nn.FrameOfData:
    return nn.FrameOfData(5, rigid_bodies=(nn.RigidBody(1, *pos, *q, 0.001, 1 if valid else 0),))


@settings(max_examples=200, deadline=None)
@given(
    pos=st.tuples(*[st.floats(-5, 5)] * 3),
    rpy=st.tuples(*[st.floats(-3.1, 3.1)] * 3),
    v=st.tuples(*[st.floats(-1, 1)] * 3),
)
def test_yup_to_zup_keeps_the_rigid_motion(pos: tuple, rpy: tuple, v: tuple) -> None:
    """A marker on the body lands in the same physical place either way.

    Motive creates a body with its axes along Motive's world axes (body +Y up); the
    conversion re-expresses both the world and the body frame in Z-up (q' = r q r⁻¹),
    so body-frame offsets convert like positions and a level body stays level.
    """
    q_yup = quat_from_euler(*rpy)
    point_yup = np.array(pos) + quat_rotate(q_yup, np.array(v))
    mf = to_mocap_frame(_frame(pos, tuple(q_yup)), "y", received_s=1.0)
    b = mf.bodies[0]
    point_zup = b.position + quat_rotate(b.quaternion, yup_to_zup_position(np.array(v)))
    assert np.allclose(point_zup, yup_to_zup_position(point_yup), atol=1e-9)


def test_up_axis_cases() -> None:
    f = _frame((1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0))
    assert np.allclose(to_mocap_frame(f, "z", 0.0).bodies[0].position, [1, 2, 3])
    assert np.allclose(to_mocap_frame(f, "y", 0.0).bodies[0].position, [1, -3, 2])  # Y up → Z up
    level = to_mocap_frame(f, "y", 0.0).bodies[0].quaternion
    assert quat_tilt(level) == pytest.approx(0.0)  # created level in Motive: level here
    with pytest.raises(ValueError, match="up_axis"):
        to_mocap_frame(f, "x", 0.0)  # type: ignore[arg-type]


def test_fast_and_full_give_the_same_world_frame(test_data: Path) -> None:
    data = (test_data / "natnet" / "mocapframe_packet_v3.bin").read_bytes()
    full = to_mocap_frame(nn.decode(data, (3, 0)), "y", 2.0, 0.005)
    fast = to_mocap_frame(nn.FastFrameDecoder((3, 0)).decode(data), "y", 2.0, 0.005)
    assert full.frame_number == fast.frame_number == 162734
    assert full.timestamp_s == fast.timestamp_s
    for a, b in zip(full.bodies, fast.bodies, strict=True):
        assert a.body_id == b.body_id == 2
        assert np.array_equal(a.position, b.position)
        assert np.array_equal(a.quaternion, b.quaternion)
        assert a.tracking_valid and b.tracking_valid
    # Motive streamed Y-up: the body at height y=1.447 m is at z=1.447 m in the world.
    assert full.bodies[0].position[2] == pytest.approx(1.4471314)


def test_bad_poses_are_never_valid_measurements() -> None:
    nan = float("nan")
    for pos, q in (((nan, 0, 0), (0, 0, 0, 1)), ((0, 0, 0), (0, 0, 0, 0)), ((0, 0, 0), (nan,) * 4)):
        assert not to_mocap_frame(_frame(pos, q), "z", 0.0).bodies[0].tracking_valid
    assert (
        not to_mocap_frame(_frame((0, 0, 0), (0, 0, 0, 1), valid=False), "z", 0.0)
        .bodies[0]
        .tracking_valid
    )
    q = to_mocap_frame(_frame((0, 0, 0), (0, 0, 0, 2.0)), "z", 0.0).bodies[0].quaternion
    assert np.allclose(q, [0, 0, 0, 1])  # normalised


def test_latency_from_clock_stamps() -> None:
    # the real capture: mid-exposure 1416497730518, transmit 1416497748722 at 3 312 787 Hz
    lat = frame_latency_s((1416497730518, 1416497745808, 1416497748722), 3312787)
    assert lat == pytest.approx(0.005495, abs=1e-5)  # SampleClient: "System latency : 5.50 ms"
    assert frame_latency_s((0, 0, 0), 3312787) is None
    assert frame_latency_s((10, 10, 20), 0) is None
