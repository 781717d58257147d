"""Plain-float quaternion helpers (scalar first, body->NED, Hamilton product).

The rotation, product and Euler formulas are :mod:`firmware_py.codegen.rotation`'s, the ones
the kernels trace; this module adds what only the estimator's Python needs.
"""

from __future__ import annotations

import math

from firmware_py.codegen.rotation import euler_zyx, quat_conjugate, quat_multiply, rotate, rotate_inverse

__all__ = [
    "quat_conjugate",
    "quat_from_euler",
    "quat_from_rotvec",
    "quat_multiply",
    "quat_normalize",
    "quat_rotate",
    "quat_rotate_inverse",
    "quat_to_euler",
    "quat_to_rotvec",
    "rotation_angle",
]

Quat = tuple[float, float, float, float]
Vec3 = tuple[float, float, float]

quat_rotate = rotate
"""``R(q) v``: a body vector in NED (:func:`firmware_py.codegen.rotation.rotate`)."""

quat_rotate_inverse = rotate_inverse
"""``R(q)^T v``: an NED vector in the body frame (:func:`firmware_py.codegen.rotation.rotate_inverse`)."""


def quat_to_euler(q: Quat) -> Vec3:
    """ZYX Euler angles (roll, pitch, yaw) of a unit quaternion (:func:`firmware_py.codegen.rotation.euler_zyx`)."""
    return euler_zyx(*q)


def quat_normalize(q: Quat) -> Quat:
    """``q`` scaled to unit norm, with a non-negative scalar part.

    Raises
    ------
    ValueError
        If the norm is zero or not finite.
    """
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not (n > 0.0) or math.isinf(n):
        raise ValueError(f"cannot normalise quaternion {q!r}")
    if q[0] < 0.0:
        n = -n
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def quat_from_rotvec(rx: float, ry: float, rz: float) -> Quat:
    """The rotation of angle ``|r|`` about ``r / |r|``."""
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle < 1e-12:
        return quat_normalize((1.0, 0.5 * rx, 0.5 * ry, 0.5 * rz))
    s = math.sin(0.5 * angle) / angle
    return (math.cos(0.5 * angle), rx * s, ry * s, rz * s)


def quat_to_rotvec(q: Quat) -> Vec3:
    """Rotation vector (axis times angle, |angle| <= pi) of a unit quaternion."""
    w, x, y, z = q
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    v = math.sqrt(x * x + y * y + z * z)
    if v < 1e-12:
        return (2.0 * x, 2.0 * y, 2.0 * z)
    k = 2.0 * math.atan2(v, w) / v
    return (k * x, k * y, k * z)


def rotation_angle(a: Quat, b: Quat) -> float:
    """Angle (rad) of the rotation between two attitudes."""
    d = abs(a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3])
    return 2.0 * math.acos(min(1.0, d))


def quat_from_euler(roll: float, pitch: float, yaw: float) -> Quat:
    """Unit quaternion of ZYX Euler angles."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )
