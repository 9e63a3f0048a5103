"""Vectors, quaternions and frame conversions.

Inside the daemon there is one world frame: right-handed, Z up, metres.
Quaternions are (x, y, z, w), as NatNet and cflib send them. Conversions to
other frames (Motive's Y-up, MAVLink's NED) happen at the edges only, through
the named functions here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

Vec = np.ndarray  # shape (3,), float64
Quat = np.ndarray  # shape (4,), (x, y, z, w)

IDENTITY_QUAT = np.array([0.0, 0.0, 0.0, 1.0])


def vec(x: float, y: float, z: float) -> Vec:
    """A 3-vector of float64."""
    return np.array([x, y, z], dtype=float)


def norm(v: Vec) -> float:
    """Euclidean length."""
    return math.sqrt(float(v[0]) ** 2 + float(v[1]) ** 2 + float(v[2]) ** 2)


def horizontal(v: Vec) -> Vec:
    """The vector with its Z component zeroed."""
    return np.array([v[0], v[1], 0.0])


def horizontal_distance(a: Vec, b: Vec) -> float:
    """Distance between a and b projected on the floor plane."""
    return math.hypot(float(a[0] - b[0]), float(a[1] - b[1]))


def is_finite(*arrays: np.ndarray | float) -> bool:
    """True when every number in every argument is finite (no NaN, no inf)."""
    for a in arrays:
        # The hot case (a position, a quaternion: ~25 000 calls a lockstep flight): Python
        # floats, without numpy's per-call reduction machinery. The same answer.
        if type(a) is np.ndarray and a.dtype.kind == "f" and a.size <= 8:
            if not all(map(math.isfinite, a.tolist() if a.ndim == 1 else a.ravel().tolist())):
                return False
        elif not np.all(np.isfinite(a)):
            return False
    return True


def wrap_angle(a: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    a = math.fmod(a + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def yaw_towards(src: Vec, dst: Vec) -> float:
    """Yaw (rad, about +Z, from +X) of the horizontal direction from src to dst."""
    return math.atan2(float(dst[1] - src[1]), float(dst[0] - src[0]))


# --- quaternions (x, y, z, w) -------------------------------------------------


def quat_normalize(q: Quat) -> Quat:
    """Unit quaternion; raises ValueError on a zero or non-finite one."""
    n = float(np.linalg.norm(q))
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"cannot normalise quaternion {q!r}")
    return np.asarray(q, dtype=float) / n


def quat_multiply(a: Quat, b: Quat) -> Quat:
    """Hamilton product a ⊗ b."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def quat_conjugate(q: Quat) -> Quat:
    """Inverse of a unit quaternion."""
    return np.array([-q[0], -q[1], -q[2], q[3]])


def quat_rotate(q: Quat, v: Vec) -> Vec:
    """Rotate vector v by unit quaternion q (body → world when q is the body's attitude)."""
    qv = np.array([v[0], v[1], v[2], 0.0])
    return quat_multiply(quat_multiply(q, qv), quat_conjugate(q))[:3]


def quat_from_yaw(yaw: float) -> Quat:
    """Rotation of `yaw` rad about +Z."""
    return np.array([0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)])


def quat_from_euler(roll: float, pitch: float, yaw: float) -> Quat:
    """Quaternion of intrinsic Z-Y-X (yaw, then pitch, then roll) Euler angles, rad."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array(
        [
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy,
        ]
    )


def quat_to_euler(q: Quat) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in rad, Z-Y-X convention, of a unit quaternion."""
    x, y, z, w = (float(c) for c in q)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    sinp = max(-1.0, min(1.0, 2 * (w * y - z * x)))
    pitch = math.asin(sinp)
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def quat_yaw(q: Quat) -> float:
    """Heading (rad) of a unit quaternion."""
    return quat_to_euler(q)[2]


def quat_tilt(q: Quat) -> float:
    """Angle (rad) between the body's +Z axis and world +Z."""
    x, y = float(q[0]), float(q[1])
    c = max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y)))
    return math.acos(c)


def quat_continuous(q: Quat, previous: Quat | None) -> Quat:
    """q or -q, whichever is closer to `previous` (q and -q are the same rotation)."""
    if previous is not None and float(np.dot(q, previous)) < 0.0:
        return -q
    return q


# --- frame conversions (edges only) --------------------------------------------

_SQRT_HALF = math.sqrt(0.5)
# Motive Y-up → our Z-up is a +90° rotation about X: (x, y, z) → (x, -z, y).
_Q_YUP_TO_ZUP = np.array([_SQRT_HALF, 0.0, 0.0, _SQRT_HALF])


def yup_to_zup_position(p: Vec | Sequence[float]) -> Vec:
    """Motive Y-up position → world Z-up position."""
    return np.array([p[0], -p[2], p[1]], dtype=float)


def zup_to_yup_position(p: Vec) -> Vec:
    """World Z-up position → Motive Y-up position (the fake Motive streams this)."""
    return np.array([p[0], p[2], -p[1]], dtype=float)


def yup_to_zup_quat(q: Quat | Sequence[float]) -> Quat:
    """Attitude streamed by Motive in Y-up → attitude in world Z-up.

    The body's own axes are the ones Motive defined for the rigid body, so
    only the world frame changes: q' = r ⊗ q ⊗ r⁻¹ with r the Y→Z rotation,
    which rotates the vector part like a position.
    """
    return np.array([q[0], -q[2], q[1], q[3]], dtype=float)


def zup_to_yup_quat(q: Quat) -> Quat:
    """World Z-up attitude → Motive Y-up attitude."""
    return np.array([q[0], q[2], -q[1], q[3]], dtype=float)


def enu_to_ned(v: Vec) -> Vec:
    """World (ENU, Z up) vector → MAVLink local NED."""
    return np.array([v[1], v[0], -v[2]], dtype=float)


def ned_to_enu(v: Vec) -> Vec:
    """MAVLink local NED vector → world (ENU, Z up)."""
    return np.array([v[1], v[0], -v[2]], dtype=float)


def yaw_enu_to_ned(yaw: float) -> float:
    """Heading from +X (east) counter-clockwise → heading from north clockwise."""
    return wrap_angle(math.pi / 2.0 - yaw)


def yaw_ned_to_enu(yaw: float) -> float:
    """Heading from north clockwise → heading from +X (east) counter-clockwise."""
    return wrap_angle(math.pi / 2.0 - yaw)


# FLU body (ours, Crazyflie) ↔ FRD body (PX4) and ENU ↔ NED world.
_Q_ENU_TO_NED = np.array([_SQRT_HALF, _SQRT_HALF, 0.0, 0.0])  # 180° about (x+y)/√2
_Q_FLU_TO_FRD = np.array([1.0, 0.0, 0.0, 0.0])  # 180° about x


def quat_enu_to_ned(q: Quat) -> Quat:
    """Attitude of a FLU body in ENU → attitude of the FRD body in NED (MAVLink, PX4)."""
    return quat_multiply(quat_multiply(_Q_ENU_TO_NED, q), _Q_FLU_TO_FRD)


def quat_ned_to_enu(q: Quat) -> Quat:
    """Attitude of an FRD body in NED → attitude of the FLU body in ENU."""
    return quat_multiply(quat_multiply(quat_conjugate(_Q_ENU_TO_NED), q), _Q_FLU_TO_FRD)


def xyzw_to_wxyz(q: Quat) -> tuple[float, float, float, float]:
    """(x, y, z, w) → (w, x, y, z), the order MAVLink messages carry."""
    return float(q[3]), float(q[0]), float(q[1]), float(q[2])


def wxyz_to_xyzw(q: tuple[float, float, float, float] | np.ndarray) -> Quat:
    """(w, x, y, z) → (x, y, z, w)."""
    return np.array([q[1], q[2], q[3], q[0]], dtype=float)
