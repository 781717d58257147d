"""The shared rotation helpers give, bit for bit, what the formulas they replaced gave."""

from __future__ import annotations

import math
import random
import struct

from firmware_py.codegen import FLOAT_OPS, TRACE_OPS, Trace, Value
from firmware_py.codegen import rotation as rot
from firmware_py.estimation import quaternion


def _bits(values) -> tuple:
    return tuple(struct.pack("<d", v) for v in values)


def _cases(n: int = 4000):
    rng = random.Random(11)
    specials = [0.0, -0.0, 1.0, -1.0, 5e-324, -5e-324, 1e-200, 0.7071067811865476, 1e150]
    for _ in range(n):
        q = [rng.choice(specials) if rng.random() < 0.1 else rng.uniform(-1.0, 1.0) for _ in range(4)]
        v = [rng.choice(specials) if rng.random() < 0.1 else rng.uniform(-50.0, 50.0) for _ in range(3)]
        yield q, v, [rng.uniform(-1.0, 1.0) for _ in range(4)], rng.uniform(-0.1, 0.1)


# The formulas as the kernels wrote them before the helpers (sitl/dynamics.py, sitl/sensor_kernel.py,
# firmware_py/estimation/kernel.py and quaternion.py, firmware_py/control/law.py).
def _old_rotate(q, v):
    w, x, y, z = q
    vx, vy, vz = v
    return ((1 - 2 * (y * y + z * z)) * vx + 2 * (x * y - w * z) * vy + 2 * (x * z + w * y) * vz,
            2 * (x * y + w * z) * vx + (1 - 2 * (x * x + z * z)) * vy + 2 * (y * z - w * x) * vz,
            2 * (x * z - w * y) * vx + 2 * (y * z + w * x) * vy + (1 - 2 * (x * x + y * y)) * vz)


def _old_mag(q, m):
    w, x, y, z = q
    mn, me, md = m
    return ((1 - 2 * (y * y + z * z)) * mn + 2 * (x * y + w * z) * me + 2 * (x * z - w * y) * md,
            2 * (x * y - w * z) * mn + (1 - 2 * (x * x + z * z)) * me + 2 * (y * z + w * x) * md,
            2 * (x * z + w * y) * mn + 2 * (y * z - w * x) * me + (1 - 2 * (x * x + y * y)) * md)


def _old_left_correct(c_new, c_old, q):
    aw, ax, ay, az = c_new
    bw, bx, by, bz = c_old
    dw = aw * bw + ax * bx + ay * by + az * bz
    dx = -aw * bx + ax * bw - ay * bz + az * by
    dy = -aw * by + ax * bz + ay * bw - az * bx
    dz = -aw * bz - ax * by + ay * bx + az * bw
    qw, qx, qy, qz = q
    return (dw * qw - dx * qx - dy * qy - dz * qz, dw * qx + dx * qw + dy * qz - dz * qy,
            dw * qy - dx * qz + dy * qw + dz * qx, dw * qz + dx * qy - dy * qx + dz * qw)


def _old_rotated(q, h, c):
    hx, hy, hz = h
    qw, qx, qy, qz = q
    w = qw - hx * qx - hy * qy - hz * qz
    x = qx + hx * qw + hy * qz - hz * qy
    y = qy - hx * qz + hy * qw + hz * qx
    z = qz + hx * qy - hy * qx + hz * qw
    n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    cw, cx, cy, cz = c
    w2 = cw - hx * cx - hy * cy - hz * cz
    x2 = cx + hx * cw + hy * cz - hz * cy
    y2 = cy - hx * cz + hy * cw + hz * cx
    z2 = cz + hx * cy - hy * cx + hz * cw
    m = 1.5 - 0.5 * (w2 * w2 + x2 * x2 + y2 * y2 + z2 * z2)
    return (w * n, x * n, y * n, z * n, w2 * m, x2 * m, y2 * m, z2 * m)


def _old_mag_bias_row(q, k):
    qw, qx, qy, qz = q
    return (k * 2.0 * (qx * qz - qw * qy), k * 2.0 * (qy * qz + qw * qx), k * (1.0 - 2.0 * (qx * qx + qy * qy)))


def _old_euler(q):
    qw, qx, qy, qz = q
    roll = math.atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
    s = 2.0 * (qw * qy - qz * qx)
    pitch = math.asin(1.0 if s > 1.0 else (-1.0 if s < -1.0 else s))
    return roll, pitch, math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def test_the_helpers_equal_the_formulas_they_replaced_bit_for_bit():
    for q, v, c, k in _cases():
        assert _bits(rot.rotate(q, v)) == _bits(_old_rotate(q, v)) == _bits(quaternion.quat_rotate(q, v))
        conjugate = (q[0], -q[1], -q[2], -q[3])
        assert _bits(rot.rotate_inverse(q, v)) == _bits(_old_mag(q, v)) == _bits(_old_rotate(conjugate, v))
        assert _bits(rot.quat_multiply(rot.quat_multiply(c, rot.quat_conjugate(q)), v + [k])) == \
            _bits(_old_left_correct(c, q, v + [k]))
        h = (0.5 * v[0] * 1e-3, 0.5 * v[1] * 1e-3, 0.5 * v[2] * 1e-3)
        dq = (1.0, *h)
        if any(x != 0.0 for x in q):
            assert _bits(rot.normalised(rot.quat_multiply(dq, q)) + rot.renormalised_first_order(
                rot.quat_multiply(dq, c))) == _bits(_old_rotated(q, h, c))
        r = rot.rotation_matrix(*q)
        assert _bits((k * r[6], k * r[7], k * r[8])) == _bits(_old_mag_bias_row(q, k))
        assert _bits(rot.euler_zyx(*q)) == _bits(_old_euler(q)) == _bits(quaternion.quat_to_euler(q))


def test_the_helpers_trace():
    t = Trace()
    q = [Value(t, f"in[{i}]") for i in range(4)]
    roll, pitch, yaw = rot.euler_zyx(*q, TRACE_OPS)
    assert all(isinstance(x, Value) for x in (roll, pitch, yaw))
    assert any("asin(" in line for line in t.statements())
    assert rot.normalised((3.0, 0.0, 4.0, 0.0), FLOAT_OPS) == (3.0 * 0.2, 0.0, 4.0 * 0.2, 0.0)  # times 1 / |q|
