"""Frame conversions and quaternion helpers: the edges where frames change."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from falconryd import geometry as g

finite = st.floats(-10, 10, allow_nan=False)
vectors = st.tuples(finite, finite, finite).map(np.array)
quats = (
    st.tuples(finite, finite, finite, finite)
    .filter(lambda q: np.linalg.norm(q) > 0.1)
    .map(lambda q: g.quat_normalize(np.array(q)))
)


@settings(max_examples=200, deadline=None)
@given(q=quats, v=vectors)
def test_yup_to_zup_is_one_rotation_for_positions_and_attitudes(q, v) -> None:
    # A point fixed on a body, seen in both frames, must agree after conversion.
    in_yup = g.quat_rotate(q, v)
    in_zup = g.quat_rotate(g.yup_to_zup_quat(q), g.yup_to_zup_position(v))
    assert np.allclose(g.yup_to_zup_position(in_yup), in_zup, atol=1e-9)
    assert np.allclose(g.zup_to_yup_position(g.yup_to_zup_position(v)), v)
    assert np.allclose(g.zup_to_yup_quat(g.yup_to_zup_quat(q)), q)


def test_yup_up_axis_becomes_z() -> None:
    assert np.allclose(g.yup_to_zup_position(np.array([0.0, 1.0, 0.0])), [0, 0, 1])
    # Motive Y-up: +Z points toward the viewer, i.e. -Y in a right-handed Z-up frame.
    assert np.allclose(g.yup_to_zup_position(np.array([0.0, 0.0, 1.0])), [0, -1, 0])


@settings(max_examples=200, deadline=None)
@given(q=quats, v=vectors)
def test_enu_ned_attitude_matches_vector_conversion(q, v) -> None:
    # FLU body vector → ENU world, converted to NED, equals the FRD body vector rotated by q_ned.
    v_frd = np.array([v[0], -v[1], -v[2]])
    lhs = g.enu_to_ned(g.quat_rotate(q, v))
    rhs = g.quat_rotate(g.quat_enu_to_ned(q), v_frd)
    assert np.allclose(lhs, rhs, atol=1e-9)
    back = g.quat_ned_to_enu(g.quat_enu_to_ned(q))
    assert np.allclose(back, q, atol=1e-9) or np.allclose(back, -q, atol=1e-9)


def test_yaw_conventions() -> None:
    assert math.isclose(g.yaw_enu_to_ned(0.0), math.pi / 2)  # east
    assert math.isclose(g.yaw_enu_to_ned(math.pi / 2), 0.0, abs_tol=1e-12)  # north
    for yaw in np.linspace(-3, 3, 13):
        assert math.isclose(g.yaw_ned_to_enu(g.yaw_enu_to_ned(yaw)), yaw, abs_tol=1e-12)
        assert math.isclose(g.quat_yaw(g.quat_from_yaw(yaw)), yaw, abs_tol=1e-12)
    assert np.allclose(g.ned_to_enu(g.enu_to_ned(np.array([1.0, 2.0, 3.0]))), [1, 2, 3])


def test_euler_round_trip_and_tilt() -> None:
    q = g.quat_from_euler(0.1, -0.2, 2.5)
    assert np.allclose(g.quat_to_euler(q), (0.1, -0.2, 2.5))
    assert math.isclose(g.quat_tilt(g.quat_from_euler(0.3, 0.0, 1.0)), 0.3, abs_tol=1e-9)


def test_quat_continuity_and_wrap() -> None:
    q = g.quat_from_yaw(0.2)
    assert np.allclose(g.quat_continuous(-q, q), q)
    assert math.isclose(g.wrap_angle(3 * math.pi), math.pi)
    assert math.isclose(g.wrap_angle(-math.pi / 2 - 2 * math.pi), -math.pi / 2)
    assert np.allclose(g.wxyz_to_xyzw(g.xyzw_to_wxyz(q)), q)


def test_normalize_rejects_zero() -> None:
    import pytest

    with pytest.raises(ValueError):
        g.quat_normalize(np.zeros(4))
