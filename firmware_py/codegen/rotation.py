"""Rotations and quaternions, once, for every kernel: traced into C or run on floats.

Quaternions are scalar first, ``(w, x, y, z)``, body to NED (FRD inside), Hamilton
products. Every function is plain scalar arithmetic in the subset :mod:`.trace` records
(``ops`` is :data:`~.trace.FLOAT_OPS` or :data:`~.trace.TRACE_OPS` where a library function
is needed), so the plant, the sensors, the estimator and the control law share these
formulas, operation for operation. The order of the operations is part of the results
(bit-identical flights): change it only knowingly.
"""

from __future__ import annotations

from .trace import FLOAT_OPS

__all__ = ["euler_zyx", "matrix_rotate", "matrix_rotate_inverse", "normalised", "quat_conjugate", "quat_multiply",
           "renormalised_first_order", "rotate", "rotate_inverse", "rotation_matrix"]


def rotation_matrix(qw, qx, qy, qz) -> tuple:
    """Row-major body-to-NED rotation matrix ``R`` of a unit quaternion, as a 9-tuple."""
    xx, yy, zz = qx * qx, qy * qy, qz * qz
    xy, xz, yz = qx * qy, qx * qz, qy * qz
    wx, wy, wz = qw * qx, qw * qy, qw * qz
    return (
        1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz), 2.0 * (xz + wy),
        2.0 * (xy + wz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx),
        2.0 * (xz - wy), 2.0 * (yz + wx), 1.0 - 2.0 * (xx + yy),
    )


def matrix_rotate(r, v) -> tuple:
    """``R v`` for a row-major 9-tuple ``R`` (a body vector in NED)."""
    vx, vy, vz = v
    return (r[0] * vx + r[1] * vy + r[2] * vz, r[3] * vx + r[4] * vy + r[5] * vz, r[6] * vx + r[7] * vy + r[8] * vz)


def matrix_rotate_inverse(r, v) -> tuple:
    """``R^T v`` for a row-major 9-tuple ``R`` (an NED vector in the body frame)."""
    vx, vy, vz = v
    return (r[0] * vx + r[3] * vy + r[6] * vz, r[1] * vx + r[4] * vy + r[7] * vz, r[2] * vx + r[5] * vy + r[8] * vz)


def rotate(q, v) -> tuple:
    """``R(q) v``: a body vector in NED."""
    return matrix_rotate(rotation_matrix(*q), v)


def rotate_inverse(q, v) -> tuple:
    """``R(q)^T v``: an NED vector in the body frame."""
    return matrix_rotate_inverse(rotation_matrix(*q), v)


def euler_zyx(qw, qx, qy, qz, ops=FLOAT_OPS) -> tuple:
    """ZYX Euler angles ``(roll, pitch, yaw)`` of a body-to-NED quaternion (the pitch's sine clamped to [-1, 1])."""
    s = 2.0 * (qw * qy - qz * qx)
    return (ops.atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy)),
            ops.asin(ops.where(s > 1.0, 1.0, ops.where(s < -1.0, -1.0, s))),
            ops.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz)))


def quat_multiply(a, b) -> tuple:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def quat_conjugate(q) -> tuple:
    """The inverse rotation of a unit quaternion."""
    return (q[0], -q[1], -q[2], -q[3])


def normalised(q, ops=FLOAT_OPS) -> tuple:
    """``q / |q|`` (through ``1 / sqrt``; no check of the norm)."""
    w, x, y, z = q
    n = 1.0 / ops.sqrt(w * w + x * x + y * y + z * z)
    return w * n, x * n, y * n, z * n


def renormalised_first_order(q) -> tuple:
    """``q (3 - |q|^2) / 2``: back to unit norm to first order (for a quaternion already close to it)."""
    w, x, y, z = q
    n = 1.5 - 0.5 * (w * w + x * x + y * y + z * z)
    return w * n, x * n, y * n, z * n
