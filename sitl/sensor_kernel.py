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

import dataclasses
import logging
from pathlib import Path

from firmware_py.codegen import FLOAT_OPS, digest, emit_c, load_native, module_definition, plain_slotted, write_or_check
from firmware_py.interface.messages import PoseFix, SensorFrame

__all__ = ["FRAME_DRAWS", "N_STATE", "NATIVE", "STATE_FIELDS", "frame", "frame_python", "generate_c", "imu", "mag",
           "pose", "pose_python", "pose_sample"]

log = logging.getLogger(__name__)

FRAME_DRAWS = 21
"""Normals per IMU frame: gyro 3, gyro walk 3, accel 3, accel walk 3, servo 2, ESC 2, mag 3, baro 2."""

STATE_FIELDS = (
    "gyro_bias_x", "gyro_bias_y", "gyro_bias_z", "accel_bias_x", "accel_bias_y", "accel_bias_z",
    "gyro_density", "gyro_walk", "accel_density", "accel_walk", "servo_sigma", "rotor_sigma",
    "mag_field_n", "mag_field_e", "mag_field_d", "mag_bias_x", "mag_bias_y", "mag_bias_z", "mag_sigma",
    "pose_position_sigma", "pose_attitude_sigma", "mag_x", "mag_y", "mag_z",
)
N_STATE = len(STATE_FIELDS)
_HELD_MAG = STATE_FIELDS.index("mag_x")  # the latest magnetometer sample
_POSE_SIGMA = STATE_FIELDS.index("pose_position_sigma")
_MAG_DRAW = 16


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
    w, x, y, z = q
    mn, me, md = s[12], s[13], s[14]
    # R^T m: NED to body with the body->NED quaternion
    bx = (1 - 2 * (y * y + z * z)) * mn + 2 * (x * y + w * z) * me + 2 * (x * z - w * y) * md
    by = 2 * (x * y - w * z) * mn + (1 - 2 * (x * x + z * z)) * me + 2 * (y * z + w * x) * md
    bz = 2 * (x * z + w * y) * mn + 2 * (y * z - w * x) * me + (1 - 2 * (x * x + y * y)) * md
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
    w, x, y, z = q
    # q_meas = q * dq, dq the small body-frame rotation with components sa*2*n
    a, b, c = sa * e[3], sa * e[4], sa * e[5]
    d = 1.0 / ops.sqrt(1.0 + a * a + b * b + c * c)
    a = a * d
    b = b * d
    c = c * d
    return (
        p[0] + sp * e[0], p[1] + sp * e[1], p[2] + sp * e[2],
        w * d - x * a - y * b - z * c,
        w * a + x * d + y * c - z * b,
        w * b - x * c + y * d + z * a,
        w * c + x * b - y * a + z * d,
    )


# ---------------------------------------------------------------------- interpreted frame
def frame_python(state, block, row: int, truth, dt: float, t_us: int, mag_due: bool, baro_due: bool, baro: tuple,
                 gps, pose_fix) -> SensorFrame:
    """Interpreted :func:`frame`."""
    if len(state) != N_STATE or row < 0 or len(block) < (row + 1) * FRAME_DRAWS:
        raise ValueError("frame: buffer sizes do not match (state, block, row)")
    k = row * FRAME_DRAWS
    (state[0], state[1], state[2], state[3], state[4], state[5], a0, a1, a2, g0, g1, g2, s0, s1, r0,
     r1) = imu(state, dt, truth.angular_velocity_frd_rad_s, truth.specific_force_imu_frd_m_s2, truth.mass_position_m,
               truth.rotor_speed_rad_s, block, k)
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


# ---------------------------------------------------------------------- code generation
# Inputs of the compiled functions: the state, then (imu) dt, the four truth vectors and the
# frame's normals, (mag) the quaternion and the frame's normals, (pose) position, quaternion and
# the six event normals.
_S = N_STATE


def _imu_flat(v, ops):
    return imu(v, v[_S], v[_S + 1:_S + 4], v[_S + 4:_S + 7], v[_S + 7:_S + 9], v[_S + 9:_S + 11], v, _S + 11, ops)


def _mag_flat(v, ops):
    return mag(v, v[_S:_S + 4], v, _S + 4 - _MAG_DRAW)


def _pose_flat(v, ops):
    return pose(v, v[_S:_S + 3], v[_S + 3:_S + 7], v[_S + 7:], ops)


_TEMPLATE = r"""
#include <structmember.h>

#define NSTATE {nstate}
#define NDRAWS {ndraws}
#define IMU_DRAWS {imu_draws}
#define HELD_MAG {held_mag}
#define NFIELDS {nfields}
#define NPOSEFIELDS {npose}
#define POSE_SIGMA {pose_sigma}

static const char SENSORS_DIGEST[] = "{digest}";

static PyObject *names[6];  /* truth attributes, interned at import */
static const char *const name_text[6] = {{
    "angular_velocity_frd_rad_s", "specific_force_imu_frd_m_s2", "mass_position_m", "rotor_speed_rad_s",
    "quaternion_wxyz", "position_ned_m",
}};
static const int name_size[6] = {{3, 3, 2, 2, 4, 3}};

/* A record class whose instances frame() or pose_sample() builds (set by bind). */
typedef struct {{
    const char *const *fields;  /* names, in the order of the class's constructor */
    int n;
    PyTypeObject *type;
    Py_ssize_t offset[NFIELDS];  /* where an instance keeps each field, if direct */
    int direct;
}} Record;

static const char *const frame_fields[NFIELDS] = {{{fields}}};
static const char *const pose_fields[NPOSEFIELDS] = {{{pose_fields}}};
static Record frame_record = {{frame_fields, NFIELDS, NULL, {{0}}, 0}};
static Record pose_record = {{pose_fields, NPOSEFIELDS, NULL, {{0}}, 0}};
static PyObject *frame_names[NFIELDS];  /* interned at import */

/* Bind r to type: direct if asked and every field is a writable object slot of type. */
static int bind_record(Record *r, PyObject *type_obj, PyObject *want_direct)
{{
    if (!PyType_Check(type_obj)) {{
        PyErr_SetString(PyExc_TypeError, "bind: not a class");
        return -1;
    }}
    PyTypeObject *type = (PyTypeObject *)type_obj;
    int ok = PyObject_IsTrue(want_direct);
    if (ok < 0)
        return -1;
    for (int i = 0; ok && i < r->n; i++) {{
        PyObject *d = PyDict_GetItemString(type->tp_dict, r->fields[i]);
        if (d == NULL || !Py_IS_TYPE(d, &PyMemberDescr_Type)) {{
            ok = 0;
            break;
        }}
        PyMemberDef *m = ((PyMemberDescrObject *)d)->d_member;
        ok = m->type == T_OBJECT_EX && !(m->flags & READONLY) && PyDescr_TYPE(d) == type;
        r->offset[i] = m->offset;
    }}
    Py_INCREF(type);
    Py_XSETREF(r->type, type);
    r->direct = ok;
    return ok;
}}

/* A new instance of r's class from values[0 .. r->n - 1] (new references, all released). */
static PyObject *build_record(Record *r, PyObject **values)
{{
    PyObject *result = NULL;
    int complete = 1;
    for (int i = 0; i < r->n; i++)
        complete &= values[i] != NULL;
    if (complete && r->direct) {{
        result = r->type->tp_alloc(r->type, 0);
        if (result != NULL) {{
            for (int i = 0; i < r->n; i++)
                *(PyObject **)((char *)result + r->offset[i]) = values[i];
            return result;
        }}
    }} else if (complete) {{
        result = PyObject_Vectorcall((PyObject *)r->type, values, r->n, NULL);
    }}
    for (int i = 0; i < r->n; i++)
        Py_XDECREF(values[i]);
    return result;
}}

/* n doubles from obj, a sequence of exactly n numbers. */
static int get_values(PyObject *obj, double *x, Py_ssize_t n, const char *what)
{{
    PyObject *seq = PySequence_Fast(obj, "");
    if (seq == NULL) {{
        PyErr_Format(PyExc_TypeError, "%s must be a sequence of %zd numbers", what, n);
        return -1;
    }}
    int rc = 0;
    if (PySequence_Fast_GET_SIZE(seq) != n) {{
        PyErr_Format(PyExc_ValueError, "%s must hold %zd numbers", what, n);
        rc = -1;
    }}
    PyObject **items = PySequence_Fast_ITEMS(seq);
    for (Py_ssize_t i = 0; rc == 0 && i < n; i++) {{
        x[i] = PyFloat_CheckExact(items[i]) ? PyFloat_AS_DOUBLE(items[i]) : PyFloat_AsDouble(items[i]);
        if (x[i] == -1.0 && PyErr_Occurred())
            rc = -1;
    }}
    Py_DECREF(seq);
    return rc;
}}

/* The doubles of truth's attribute k. */
static int get_truth(PyObject *truth, int k, double *x)
{{
    PyObject *obj = PyObject_GetAttr(truth, names[k]);
    if (obj == NULL)
        return -1;
    int rc = get_values(obj, x, name_size[k], name_text[k]);
    Py_DECREF(obj);
    return rc;
}}

PyDoc_STRVAR(bind_doc,
"bind(frame_cls, frame_direct, pose_cls, pose_direct) -> (bool, bool)\n\n"
"Make frame() return frame_cls instances and pose_sample() pose_cls ones, classes with the\n"
"fields of SensorFrame and PoseFix in order. With *_direct true and every field a writable\n"
"slot, a new instance's slots are filled here (what the generated __init__ of a plain slotted\n"
"dataclass does); otherwise the class is called. Returns whether each is filled directly.");

static PyObject *py_bind(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{{
    if (nargs != 4) {{
        PyErr_SetString(PyExc_TypeError, "bind(frame_cls, frame_direct, pose_cls, pose_direct)");
        return NULL;
    }}
    int a = bind_record(&frame_record, args[0], args[1]);
    if (a < 0)
        return NULL;
    int b = bind_record(&pose_record, args[2], args[3]);
    if (b < 0)
        return NULL;
    return Py_BuildValue("(OO)", a ? Py_True : Py_False, b ? Py_True : Py_False);
}}

PyDoc_STRVAR(frame_doc,
"frame(state, block, row, truth, dt, t_us, mag_due, baro_due, baro, gps, pose) -> SensorFrame\n\n"
"One IMU frame of sitl.sensor_kernel: the IMU, servo and ESC readings from truth and the normals\n"
"of block row `row`, a new magnetometer sample in state if mag_due; the frame holds t_us, the\n"
"flags, the barometer tuple (pressure, altitude, temperature) and the gps and pose fixes.");

static PyObject *py_frame(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{{
    if (nargs != 11) {{
        PyErr_SetString(PyExc_TypeError,
                        "frame(state, block, row, truth, dt, t_us, mag_due, baro_due, baro, gps, pose)");
        return NULL;
    }}
    if (frame_record.type == NULL) {{
        PyErr_SetString(PyExc_RuntimeError, "frame: bind() has not been called");
        return NULL;
    }}
    Py_ssize_t row = PyLong_AsSsize_t(args[2]);
    if (row == -1 && PyErr_Occurred())
        return NULL;
    double dt = PyFloat_CheckExact(args[4]) ? PyFloat_AS_DOUBLE(args[4]) : PyFloat_AsDouble(args[4]);
    if (dt == -1.0 && PyErr_Occurred())
        return NULL;
    int mag_due = PyObject_IsTrue(args[6]);
    if (mag_due < 0)
        return NULL;
    PyObject *baro = args[8];
    if (!PyTuple_Check(baro) || PyTuple_GET_SIZE(baro) != 3) {{
        PyErr_SetString(PyExc_TypeError, "frame: baro must be a tuple (pressure, altitude, temperature)");
        return NULL;
    }}
    double imu_in[IMU_IN], imu_out[IMU_OUT], mag_in[MAG_IN];
    double *x = imu_in + NSTATE + 1;  /* angular velocity, specific force, mass positions, rotor speeds */
    PyObject *truth = args[3];
    if (get_truth(truth, 0, x) < 0 || get_truth(truth, 1, x + 3) < 0 || get_truth(truth, 2, x + 6) < 0
            || get_truth(truth, 3, x + 8) < 0)
        return NULL;
    if (mag_due && get_truth(truth, 4, mag_in + NSTATE) < 0)
        return NULL;
    Py_buffer sb, bb;
    if (get_doubles(args[0], &sb, 1, NSTATE, "state") < 0)
        return NULL;
    if (get_doubles(args[1], &bb, 0, -1, "block") < 0) {{
        PyBuffer_Release(&sb);
        return NULL;
    }}
    if (row < 0 || bb.len / 8 < (row + 1) * NDRAWS) {{
        PyBuffer_Release(&sb);
        PyBuffer_Release(&bb);
        PyErr_SetString(PyExc_ValueError, "frame: buffer sizes do not match (state, block, row)");
        return NULL;
    }}
    double *state = sb.buf;
    const double *n = (const double *)bb.buf + row * NDRAWS;
    memcpy(imu_in, state, NSTATE * sizeof(double));
    imu_in[NSTATE] = dt;
    memcpy(imu_in + NSTATE + 11, n, IMU_DRAWS * sizeof(double));
    imu(imu_in, imu_out);
    memcpy(state, imu_out, 6 * sizeof(double));
    if (mag_due) {{
        memcpy(mag_in, state, NSTATE * sizeof(double));
        memcpy(mag_in + NSTATE + 4, n + IMU_DRAWS, 3 * sizeof(double));
        mag(mag_in, state + HELD_MAG);
    }}
    PyObject *values[NFIELDS] = {{
        Py_NewRef(args[5]), double_tuple(imu_out + 6, 3), double_tuple(imu_out + 9, 3), double_tuple(state + HELD_MAG, 3),
        Py_NewRef(PyTuple_GET_ITEM(baro, 0)), Py_NewRef(PyTuple_GET_ITEM(baro, 1)),
        Py_NewRef(PyTuple_GET_ITEM(baro, 2)), double_tuple(imu_out + 12, 2), double_tuple(imu_out + 14, 2),
        Py_NewRef(args[6]), Py_NewRef(args[7]), Py_NewRef(args[9]), Py_NewRef(args[10]),
    }};
    PyBuffer_Release(&sb);
    PyBuffer_Release(&bb);
    return build_record(&frame_record, values);
}}

PyDoc_STRVAR(pose_doc,
"pose_sample(state, truth, events, k, t_us) -> PoseFix\n\n"
"sitl.sensor_kernel.pose of truth with the normals events[k:k + 6], stamped t_us.");

static PyObject *py_pose(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{{
    if (nargs != 5) {{
        PyErr_SetString(PyExc_TypeError, "pose_sample(state, truth, events, k, t_us)");
        return NULL;
    }}
    if (pose_record.type == NULL) {{
        PyErr_SetString(PyExc_RuntimeError, "pose_sample: bind() has not been called");
        return NULL;
    }}
    Py_ssize_t k = PyLong_AsSsize_t(args[3]);
    if (k == -1 && PyErr_Occurred())
        return NULL;
    double in[POSE_IN], out[POSE_OUT];
    if (get_truth(args[1], 5, in + NSTATE) < 0 || get_truth(args[1], 4, in + NSTATE + 3) < 0)
        return NULL;
    Py_buffer sb, eb;
    if (get_doubles(args[0], &sb, 0, NSTATE, "state") < 0)
        return NULL;
    if (get_doubles(args[2], &eb, 0, -1, "events") < 0) {{
        PyBuffer_Release(&sb);
        return NULL;
    }}
    int fits = k >= 0 && eb.len / 8 >= k + 6;
    if (fits) {{
        memcpy(in, sb.buf, NSTATE * sizeof(double));
        memcpy(in + NSTATE + 7, (const double *)eb.buf + k, 6 * sizeof(double));
    }}
    PyBuffer_Release(&sb);
    PyBuffer_Release(&eb);
    if (!fits) {{
        PyErr_SetString(PyExc_ValueError, "pose_sample: buffer sizes do not match (state, events, k)");
        return NULL;
    }}
    pose(in, out);
    PyObject *values[NPOSEFIELDS] = {{
        Py_NewRef(args[4]), double_tuple(out, 3), double_tuple(out + 3, 4), PyFloat_FromDouble(in[POSE_SIGMA]),
        PyFloat_FromDouble(in[POSE_SIGMA + 1]),
    }};
    return build_record(&pose_record, values);
}}

"""

#: The extension's method table, module and init function (the attribute names are interned first).
_MODULE = module_definition(
    "sitl._sensors_native", "Compiled sitl.sensor_kernel (generated by python -m sitl.sensor_kernel).",
    [("bind", "py_bind", "bind_doc"), ("frame", "py_frame", "frame_doc"), ("pose_sample", "py_pose", "pose_doc"),
],
    "sensors_digest", "SENSORS_DIGEST", init="""
for (int i = 0; i < 6; i++) {
    if (names[i] == NULL && (names[i] = PyUnicode_InternFromString(name_text[i])) == NULL)
        return NULL;
}
for (int i = 0; i < NFIELDS; i++) {
    if (frame_names[i] == NULL && (frame_names[i] = PyUnicode_InternFromString(frame_fields[i])) == NULL)
        return NULL;
}
""")


_HEADER = """Generated by `python -m sitl.sensor_kernel` from sitl/sensor_kernel.py: do not edit.
Compile without floating-point contraction (-ffp-contract=off) so that the results are
bit-identical to the interpreted sensor arithmetic."""

_SOURCE = Path(__file__).with_name("_sensors_native.c")
_FIELDS = tuple(f.name for f in dataclasses.fields(SensorFrame))
_POSE_FIELDS = tuple(f.name for f in dataclasses.fields(PoseFix))


def generate_c() -> str:
    """The C source of ``sitl._sensors_native`` for the current sensor arithmetic."""
    functions = {"imu": (_imu_flat, _S + 11 + _MAG_DRAW), "mag": (_mag_flat, _S + 4 + 3),
                 "pose": (_pose_flat, _S + 3 + 4 + 6)}
    body = emit_c(functions, _HEADER, "")
    fields = ", ".join(f'"{name}"' for name in _FIELDS)
    pose_fields = ", ".join(f'"{name}"' for name in _POSE_FIELDS)
    return body + _TEMPLATE.format(
        nstate=N_STATE, ndraws=FRAME_DRAWS, imu_draws=_MAG_DRAW, held_mag=_HELD_MAG, nfields=len(_FIELDS),
        fields=fields, npose=len(_POSE_FIELDS), pose_fields=pose_fields, pose_sigma=_POSE_SIGMA,
        digest=digest(body + _TEMPLATE + fields + pose_fields + _MODULE)).lstrip("\n") + _MODULE


NATIVE = load_native("sitl._sensors_native", _SOURCE, "sensors_digest", "the sensor arithmetic")
"""The compiled sensor arithmetic, or None (then :func:`frame` and :func:`pose_sample` are interpreted)."""

if NATIVE is not None and not all(NATIVE.bind(SensorFrame, plain_slotted(SensorFrame, _FIELDS), PoseFix,
                                                plain_slotted(PoseFix, _POSE_FIELDS))):
    log.info("SensorFrame or PoseFix is not a plain slotted dataclass: the compiled kernel calls the class")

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


def _main(argv=None) -> int:
    return write_or_check(_SOURCE, generate_c(), argv, "Regenerate sitl/_sensors_native.c from the sensor arithmetic.")


if __name__ == "__main__":
    raise SystemExit(_main())
