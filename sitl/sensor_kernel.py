"""The per-frame arithmetic of the sensor suite, interpreted or compiled.

:func:`imu`, :func:`mag` and :func:`pose` are the noise, bias and rotation arithmetic of
:class:`sitl.sensors.SensorSuite`: the IMU, servo and ESC readings of every frame, the
magnetometer sample (100 Hz) and the external pose (100 Hz). They are plain scalar
Python; :mod:`firmware_py.codegen` traces them into ``sitl/_sensors_native.c``, which the
package build compiles into the extension ``sitl._sensors_native``, whose :func:`frame`
also builds the :class:`~firmware_py.interface.messages.SensorFrame`. Both paths perform the same
floating-point operations in the same order and give bit-identical frames; without a C
compiler, or with ``MMC_NATIVE=0``, :func:`frame_python` and :func:`pose_python` run.

The random numbers are the suite's: a flat buffer of doubles holding blocks of
:data:`FRAME_DRAWS` normals per frame (the row of the frame is passed in) and, for the
pose, six normals of the event stream. The scheduling, the barometer and the GNSS stay
in :mod:`sitl.sensors`.

``state`` (``array('d')``, :data:`N_STATE` values) holds the gyro and accelerometer biases
(updated in place by :func:`frame`), the per-run noise constants and the latest
magnetometer sample, laid out as :data:`STATE_FIELDS`.
"""

from __future__ import annotations

import logging
from pathlib import Path

from firmware_py.codegen import FLOAT_OPS
from firmware_py.codegen import bindings as b
from firmware_py.codegen.rotation import quat_multiply, rotate_inverse
from firmware_py.interface.messages import PoseFix, SensorFrame

__all__ = [
    "EXTENSION", "FRAME_DRAWS", "N_STATE", "NATIVE", "STATE_FIELDS", "frame", "frame_python", "generate_c", "imu",
    "imu_motion", "interval", "interval_specific_force", "mag", "pose", "pose_python", "pose_sample",
]

log = logging.getLogger(__name__)

FRAME_DRAWS = 21
"""Normals per IMU frame: gyro 3, gyro walk 3, accel 3, accel walk 3, servo 2, ESC 2, mag 3, baro 2."""

STATE_FIELDS = (
    "gyro_bias_x", "gyro_bias_y", "gyro_bias_z", "accel_bias_x", "accel_bias_y", "accel_bias_z",
    "gyro_density", "gyro_walk", "accel_density", "accel_walk", "servo_sigma", "rotor_sigma",
    "mag_field_n", "mag_field_e", "mag_field_d", "mag_bias_x", "mag_bias_y", "mag_bias_z", "mag_sigma",
    "pose_position_sigma", "pose_attitude_sigma", "mag_x", "mag_y", "mag_z",
    # the accelerometer's interval: the IMU position (FRD), gravity, and the IMU point's motion at the
    # previous frame (velocity NED, attitude), its time and whether there is one
    "imu_x", "imu_y", "imu_z", "gravity", "before_vn", "before_ve", "before_vd", "before_qw", "before_qx",
    "before_qy", "before_qz", "before_s", "before_valid",
)
N_STATE = len(STATE_FIELDS)
_HELD_MAG = STATE_FIELDS.index("mag_x")  # the latest magnetometer sample
_POSE_SIGMA = STATE_FIELDS.index("pose_position_sigma")
_IMU_AT = STATE_FIELDS.index("imu_x")
_BEFORE = STATE_FIELDS.index("before_vn")  # 7 values, then before_s and before_valid
_MAG_DRAW = 16


def imu_motion(w, q, v, r) -> tuple:
    """Velocity of the IMU point (NED) and the attitude: ``(vn, ve, vd, qw, qx, qy, qz)``.

    ``v_imu = v_frame + R (omega x r_imu)`` from the angular velocity ``w`` (FRD), the
    quaternion ``q`` (body to NED), the frame's velocity ``v`` (NED) and the IMU position ``r``
    from the frame centre (FRD).
    """
    rx, ry, rz = r[0], r[1], r[2]
    wx, wy, wz = w[0], w[1], w[2]
    cx, cy, cz = wy * rz - wz * ry, wz * rx - wx * rz, wx * ry - wy * rx
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    # R c = c + 2 qw (u x c) + 2 u x (u x c), u = (qx, qy, qz)
    tx, ty, tz = 2.0 * (qy * cz - qz * cy), 2.0 * (qz * cx - qx * cz), 2.0 * (qx * cy - qy * cx)
    vn, ve, vd = v[0], v[1], v[2]
    return (vn + cx + qw * tx + (qy * tz - qz * ty), ve + cy + qw * ty + (qz * tx - qx * tz),
            vd + cz + qw * tz + (qx * ty - qy * tx), qw, qx, qy, qz)


def interval_specific_force(before, after, dt_s, gravity_m_s2, ops=FLOAT_OPS) -> tuple:
    """Mean specific force at the IMU over an interval (FRD), from :func:`imu_motion` at its ends.

    ``R_mid^T (delta v_imu / dt - g)``, ``R_mid`` the attitude half-way (the normalised sum of
    the two quaternions): what a delta-velocity accelerometer reports, including the velocity
    steps of the frame (a mass servo changing speed abruptly) that a point sample misses. The
    rotation over one IMU period is small, so the mid-interval attitude is exact to its square.
    """
    vn0, ve0, vd0, aw, ax, ay, az = before[0], before[1], before[2], before[3], before[4], before[5], before[6]
    vn1, ve1, vd1, bw, bx, by, bz = after[0], after[1], after[2], after[3], after[4], after[5], after[6]
    k = 1.0 / dt_s
    fn, fe, fd = (vn1 - vn0) * k, (ve1 - ve0) * k, (vd1 - vd0) * k - gravity_m_s2
    flip = aw * bw + ax * bx + ay * by + az * bz < 0.0  # the same rotation, the other sign: take the near one
    where = ops.where
    aw, ax, ay, az = where(flip, -aw, aw), where(flip, -ax, ax), where(flip, -ay, ay), where(flip, -az, az)
    qw, qx, qy, qz = aw + bw, ax + bx, ay + by, az + bz
    n = 1.0 / ops.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw, qx, qy, qz = qw * n, -qx * n, -qy * n, -qz * n  # the conjugate: NED to body
    tx, ty, tz = 2.0 * (qy * fd - qz * fe), 2.0 * (qz * fn - qx * fd), 2.0 * (qx * fe - qy * fn)
    return (fn + qw * tx + (qy * tz - qz * ty), fe + qw * ty + (qz * tx - qx * tz),
            fd + qw * tz + (qx * ty - qy * tx))


def interval(s, w, q, v, t, f, ops=FLOAT_OPS) -> tuple:
    """The accelerometer's input of a frame, and the state of the next interval.

    The interval-mean specific force (:func:`interval_specific_force`) since the motion held in
    ``s`` (``before_*``), or the instantaneous specific force ``f`` of the truth when there is no
    earlier frame or time did not advance (a restart).

    Returns
    -------
    tuple
        12 values: the specific force (3), then what goes into ``s`` from ``before_vn``: the IMU
        point's motion now (7), the time ``t`` and 1 (there is a frame before the next).
    """
    motion = imu_motion(w, q, v, s[_IMU_AT:_IMU_AT + 3])
    before_s = s[_BEFORE + 7]
    valid = (s[_BEFORE + 8] > 0.5) & (t > before_s)
    where = ops.where
    dt = where(valid, t - before_s, 1.0)
    fi = interval_specific_force(s[_BEFORE:_BEFORE + 7], motion, dt, s[_IMU_AT + 3], ops)
    return (where(valid, fi[0], f[0]), where(valid, fi[1], f[1]), where(valid, fi[2], f[2]), *motion, t, 1.0)


def imu(s, dt, w, f, m, o, n, k=0, ops=FLOAT_OPS) -> tuple:
    """One frame of gyroscope, accelerometer, servo potentiometers and ESC telemetry.

    Parameters
    ----------
    s : sequence
        The state (see :data:`STATE_FIELDS`).
    dt : float
        Sample period (s).
    w, f, m, o : sequence
        True angular velocity (3), specific force at the IMU (3), mass positions (2) and
        rotor speeds (2).
    n : sequence
        Normals: the frame's are ``n[k:k + FRAME_DRAWS]``.
    k : int
        Offset of the frame's normals in ``n``.

    Returns
    -------
    tuple
        16 values: gyro and accelerometer biases after the walk (6), accelerometer (3),
        gyroscope (3), servo positions (2), rotor speeds clipped at zero (2).
    """
    rdt = ops.sqrt(dt)
    gs = s[6] / rdt
    gw = s[7] * rdt
    acs = s[8] / rdt
    aw = s[9] * rdt
    bgx = s[0] + gw * n[k + 3]
    bgy = s[1] + gw * n[k + 4]
    bgz = s[2] + gw * n[k + 5]
    bax = s[3] + aw * n[k + 9]
    bay = s[4] + aw * n[k + 10]
    baz = s[5] + aw * n[k + 11]
    ss = s[10]
    rs = s[11]
    relu = ops.relu
    return (
        bgx, bgy, bgz, bax, bay, baz,
        f[0] + bax + acs * n[k + 6], f[1] + bay + acs * n[k + 7], f[2] + baz + acs * n[k + 8],
        w[0] + bgx + gs * n[k], w[1] + bgy + gs * n[k + 1], w[2] + bgz + gs * n[k + 2],
        m[0] + ss * n[k + 12], m[1] + ss * n[k + 13],
        relu(o[0] + rs * n[k + 14]), relu(o[1] + rs * n[k + 15]),
    )


def mag(s, q, n, k=0) -> tuple:
    """A magnetometer sample: the earth field rotated into the body, plus bias and noise.

    Parameters
    ----------
    s : sequence
        The state (see :data:`STATE_FIELDS`).
    q : sequence
        Body-to-NED quaternion ``(w, x, y, z)``.
    n : sequence
        Normals: the frame's are ``n[k:k + FRAME_DRAWS]``.
    k : int
        Offset of the frame's normals in ``n``.

    Returns
    -------
    tuple
        The field in the body frame (FRD, gauss).
    """
    bx, by, bz = rotate_inverse(q, s[12:15])  # the NED field in the body frame
    sigma = s[18]
    k += _MAG_DRAW
    return bx + s[15] + sigma * n[k], by + s[16] + sigma * n[k + 1], bz + s[17] + sigma * n[k + 2]


def pose(s, p, q, e, ops=FLOAT_OPS) -> tuple:
    """An external pose: position plus white noise, attitude times a small body-frame rotation.

    Parameters
    ----------
    s : sequence
        The state (see :data:`STATE_FIELDS`).
    p, q : sequence
        True position (NED) and quaternion ``(w, x, y, z)``.
    e : sequence
        Six normals of the event stream (position 3, rotation 3).

    Returns
    -------
    tuple
        Position (3) and quaternion (4).
    """
    sp = s[_POSE_SIGMA]
    sa = 0.5 * s[_POSE_SIGMA + 1]
    # q_meas = q * dq, dq the small body-frame rotation with components sa*2*n
    a, b, c = sa * e[3], sa * e[4], sa * e[5]
    d = 1.0 / ops.sqrt(1.0 + a * a + b * b + c * c)
    return (p[0] + sp * e[0], p[1] + sp * e[1], p[2] + sp * e[2], *quat_multiply(q, (d, a * d, b * d, c * d)))


# ---------------------------------------------------------------------- interpreted frame
def frame_python(state, block, row: int, truth, dt: float, t_us: int, mag_due: bool, baro_due: bool, baro: tuple,
                 gps, pose_fix) -> SensorFrame:
    """Interpreted :func:`frame`."""
    if len(state) != N_STATE or row < 0 or len(block) < (row + 1) * FRAME_DRAWS:
        raise ValueError("frame: buffer sizes do not match (state, block, row)")
    k = row * FRAME_DRAWS
    w = truth.angular_velocity_frd_rad_s
    out = interval(state, w, truth.quaternion_wxyz, truth.velocity_ned_m_s, float(truth.time_s),
                   truth.specific_force_imu_frd_m_s2)
    for j in range(9):
        state[_BEFORE + j] = out[3 + j]
    (state[0], state[1], state[2], state[3], state[4], state[5], a0, a1, a2, g0, g1, g2, s0, s1, r0,
     r1) = imu(state, dt, w, out[:3], truth.mass_position_m, truth.rotor_speed_rad_s, block, k)
    h = _HELD_MAG
    if mag_due:
        state[h], state[h + 1], state[h + 2] = mag(state, truth.quaternion_wxyz, block, k)
    pressure, altitude, temperature = baro
    return SensorFrame(t_us, (a0, a1, a2), (g0, g1, g2), (state[h], state[h + 1], state[h + 2]), pressure, altitude,
                       temperature, (s0, s1), (r0, r1), mag_due, baro_due, gps, pose_fix)


def pose_python(state, truth, events, k: int, t_us: int) -> PoseFix:
    """Interpreted :func:`pose_sample`."""
    if len(state) != N_STATE or k < 0 or len(events) < k + 6:
        raise ValueError("pose_sample: buffer sizes do not match (state, events, k)")
    (n, e, d, qw, qx, qy, qz) = pose(state, truth.position_ned_m, truth.quaternion_wxyz, events[k:k + 6])
    return PoseFix(t_us, (n, e, d), (qw, qx, qy, qz), state[_POSE_SIGMA], state[_POSE_SIGMA + 1])


# ---------------------------------------------------------------------- the compiled extension
# Inputs of the compiled functions: the state, then (imu) dt, the truth of _TRUTH_READ and the
# frame's normals, (mag) the quaternion and the frame's normals, (pose) position, quaternion and
# the six event normals.
_S = N_STATE
_TRUTH_READ = (("angular_velocity_frd_rad_s", 3), ("specific_force_imu_frd_m_s2", 3), ("mass_position_m", 2),
               ("rotor_speed_rad_s", 2))
"""The truth the IMU frame reads, in the order :func:`imu` takes it."""
_IMU_TRUTH = tuple(_S + 1 + sum(n for _, n in _TRUTH_READ[:i]) for i in range(len(_TRUTH_READ) + 1))
"""Where each of :data:`_TRUTH_READ` starts in the IMU's inputs (and, last, where its normals start)."""
_POSE_DRAWS = 6


def _imu_flat(v, ops):
    w, f, m, o = (v[a:z] for a, z in zip(_IMU_TRUTH, _IMU_TRUTH[1:]))
    return imu(v, v[_S], w, f, m, o, v, _IMU_TRUTH[-1], ops)


_INTERVAL_TRUTH = (("angular_velocity_frd_rad_s", 3), ("quaternion_wxyz", 4), ("velocity_ned_m_s", 3),
                   ("time_s", 1), ("specific_force_imu_frd_m_s2", 3))
"""The truth the accelerometer's interval reads, in the order :func:`interval` takes it."""


def _interval_flat(v, ops):
    w, q, vel, t, f = (v[_S:_S + 3], v[_S + 3:_S + 7], v[_S + 7:_S + 10], v[_S + 10], v[_S + 11:_S + 14])
    return interval(v, w, q, vel, t, f, ops)


def _mag_flat(v, ops):
    return mag(v, v[_S:_S + 4], v, _S + 4 - _MAG_DRAW)


def _pose_flat(v, ops):
    return pose(v, v[_S:_S + 3], v[_S + 3:_S + 7], v[_S + 7:], ops)


def _frame_fields() -> dict:
    out = {"time_us": b.Arg("t_us"), "accel_frd_m_s2": b.Floats(b.Out("imu", 6, 3)),
           "gyro_frd_rad_s": b.Floats(b.Out("imu", 9, 3)), "mag_frd_gauss": b.Floats(b.Part("state", _HELD_MAG, 3)),
           "servo_position_m": b.Floats(b.Out("imu", 12, 2)), "rotor_speed_rad_s": b.Floats(b.Out("imu", 14, 2)),
           "mag_updated": b.Arg("mag_due"), "baro_updated": b.Arg("baro_due"), "gps": b.Arg("gps"),
           "pose": b.Arg("pose")}
    for i, name in enumerate(("baro_pressure_pa", "baro_altitude_m", "temperature_c")):
        out[name] = b.Arg("baro", item=i)
    return out


EXTENSION = b.Extension(
    module="sitl._sensors_native", source=Path(__file__).with_name("_sensors_native.c"), what="the sensor arithmetic",
    header="""Generated by `python -m firmware_py.codegen` from sitl/sensor_kernel.py: do not edit.
Compile without floating-point contraction (-ffp-contract=off) so that the results are
bit-identical to the interpreted sensor arithmetic.""",
    kernels=(b.Kernel("interval", _interval_flat, _S + 14), b.Kernel("imu", _imu_flat, _IMU_TRUTH[-1] + _MAG_DRAW),
             b.Kernel("mag", _mag_flat, _S + 4 + 3),
             b.Kernel("pose", _pose_flat, _S + 3 + 4 + _POSE_DRAWS)),
    functions=(
        b.Function(
            "frame", "frame(state, block, row, truth, dt, t_us, mag_due, baro_due, baro, gps, pose) -> SensorFrame\n\n"
            "One IMU frame of sitl.sensor_kernel: the IMU, servo and ESC readings from truth and the normals\n"
            "of block row `row`, a new magnetometer sample in state if mag_due; the frame holds t_us, the\n"
            "flags, the barometer tuple (pressure, altitude, temperature) and the gps and pose fixes.",
            params=(b.Buffer("state", N_STATE, writable=True), b.Buffer("block"), b.Integer("row"),
                    b.Attributes("truth", (*_TRUTH_READ, ("quaternion_wxyz", 4), ("velocity_ned_m_s", 3),
                                           ("time_s", 1))),
                    b.Number("dt"), b.Object("t_us"), b.Flag("mag_due"), b.Object("baro_due"), b.Tuple("baro", 3),
                    b.Object("gps"), b.Object("pose")),
            calls=(b.Call("interval", (b.Part("state"), *(b.Attr("truth", name) for name, _ in _INTERVAL_TRUTH)),
                          stores=(("state", _BEFORE, b.Out("interval", 3, 9)),)),
                   b.Call("imu", (b.Part("state"), b.Part("dt"), b.Attr("truth", "angular_velocity_frd_rad_s"),
                                  b.Out("interval", 0, 3), b.Attr("truth", "mass_position_m"),
                                  b.Attr("truth", "rotor_speed_rad_s"), b.Row("block", "row", FRAME_DRAWS, _MAG_DRAW)),
                          stores=(("state", 0, b.Out("imu", 0, 6)),)),
                   b.Call("mag", (b.Part("state"), b.Attr("truth", "quaternion_wxyz"),
                                  b.Row("block", "row", FRAME_DRAWS, 3, _MAG_DRAW)),
                          stores=(("state", _HELD_MAG, b.Out("mag", 0, 3)),), when="mag_due")),
            result=b.Record(SensorFrame, _frame_fields())),
        b.Function(
            "pose_sample", "pose_sample(state, truth, events, k, t_us) -> PoseFix\n\n"
            "sitl.sensor_kernel.pose of truth with the normals events[k:k + 6], stamped t_us.",
            params=(b.Buffer("state", N_STATE), b.Attributes("truth", (("position_ned_m", 3), ("quaternion_wxyz", 4))),
                    b.Buffer("events"), b.Integer("k"), b.Object("t_us")),
            calls=(b.Call("pose", (b.Part("state"), b.Attr("truth", "position_ned_m"),
                                   b.Attr("truth", "quaternion_wxyz"), b.Row("events", "k", 1, _POSE_DRAWS))),),
            result=b.Record(PoseFix, {"time_us": b.Arg("t_us"), "position_ned_m": b.Floats(b.Out("pose", 0, 3)),
                                      "quaternion_wxyz": b.Floats(b.Out("pose", 3, 4)),
                                      "position_std_m": b.Float(b.Part("state", _POSE_SIGMA)),
                                      "attitude_std_rad": b.Float(b.Part("state", _POSE_SIGMA + 1))})),
    ),
)
"""The compiled extension: its traced functions and its Python functions (see :mod:`firmware_py.codegen.bindings`)."""

NATIVE = EXTENSION.load()
"""The compiled sensor arithmetic, or None (then :func:`frame` and :func:`pose_sample` are interpreted)."""

frame = NATIVE.frame if NATIVE is not None else frame_python
"""``frame(state, block, row, truth, dt, t_us, mag_due, baro_due, baro, gps, pose) -> SensorFrame``.

One IMU frame: the IMU, servo and ESC readings from ``truth`` and the normals of row
``row`` of ``block`` (a flat buffer of doubles, :data:`FRAME_DRAWS` per row), with the
sample period ``dt``; if ``mag_due``, a new magnetometer sample (held in ``state``). The
biases in ``state`` are updated in place. The frame carries ``t_us``, the two flags, the
barometer tuple ``(pressure, altitude, temperature)`` and the ``gps`` and ``pose`` fixes
(or None) as given."""

pose_sample = NATIVE.pose_sample if NATIVE is not None else pose_python
"""``pose_sample(state, truth, events, k, t_us) -> PoseFix``: :func:`pose` of ``truth``.

With the normals ``events[k:k + 6]`` (a buffer of doubles) and the noise figures of ``state``."""


def generate_c() -> str:
    """The C source of ``sitl._sensors_native`` for the current sensor arithmetic."""
    return EXTENSION.generate_c()
