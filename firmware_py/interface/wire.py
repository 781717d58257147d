"""The sim link's float32 quantisation of frames and commands, interpreted or compiled.

:func:`wire` and :func:`wire_command` give what the other end of the sim link rebuilds
from the wire (float32 fields; the pressure in hPa; the commands as normalised channels).
They are traced by :mod:`firmware_py.codegen` into ``_wire_native.c`` (``ops.float32``),
so that the in-process mode quantises in C, bit for bit as the link does.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

from firmware_py.codegen import FLOAT_OPS, digest, emit_c, load_native, module_definition, plain_slotted

from .messages import ActuatorCommand, SensorFrame

__all__ = ["NATIVE", "generate_c", "wire", "wire_command", "wire_command_of", "wire_command_python", "wire_frame",
           "wire_frame_python"]

log = logging.getLogger(__name__)


def wire(v, ops=FLOAT_OPS) -> tuple:
    """The float fields of a frame as the sim link carries them (float32; pressure in hPa).

    ``v``: accelerometer (3), gyroscope (3), magnetometer (3), pressure (Pa), pressure
    altitude, temperature, servo positions (2), rotor speeds (2), in the order of
    :class:`~firmware_py.interface.messages.SensorFrame`; returns the same 16 values as the autopilot rebuilds
    them (see :func:`~firmware_py.interface.hil_codec.quantise_frame`).
    """
    f = ops.float32
    return (f(v[0]), f(v[1]), f(v[2]), f(v[3]), f(v[4]), f(v[5]), f(v[6]), f(v[7]), f(v[8]),
            f(v[9] / 100.0) * 100.0, f(v[10]), f(v[11]), f(v[12]), f(v[13]), f(v[14]), f(v[15]))


def wire_command(v, ops=FLOAT_OPS) -> tuple:
    """A command's set-points as the vehicle rebuilds them from normalised float32 channels.

    ``v``: rotor speeds (2), mass positions (2), the full-scale rotor speed and mass travel
    (see :func:`~firmware_py.interface.hil_codec.quantise_command`).
    """
    f = ops.float32
    rmax, travel = v[4], v[5]
    return f(v[0] / rmax) * rmax, f(v[1] / rmax) * rmax, f(v[2] / travel) * travel, f(v[3] / travel) * travel


def wire_frame_python(frame, gps, pose_fix) -> SensorFrame:
    """Interpreted :data:`wire_frame`."""
    a, g, m, servo, rotor = (frame.accel_frd_m_s2, frame.gyro_frd_rad_s, frame.mag_frd_gauss, frame.servo_position_m,
                             frame.rotor_speed_rad_s)
    if not (len(a) == len(g) == len(m) == 3 and len(servo) == len(rotor) == 2):
        raise ValueError("wire_frame: the frame's vectors have the wrong sizes")
    v = wire((*a, *g, *m, frame.baro_pressure_pa, frame.baro_altitude_m, frame.temperature_c, *servo, *rotor))
    return SensorFrame(frame.time_us, v[0:3], v[3:6], v[6:9], v[9], v[10], v[11], v[12:14], v[14:16],
                       bool(frame.mag_updated), bool(frame.baro_updated), gps, pose_fix)


def wire_command_python(command, rotor_max_rad_s: float, travel_m: float) -> ActuatorCommand:
    """Interpreted :data:`wire_command_of`."""
    o1, o2 = command.rotor_speed_rad_s
    chi, ups = command.mass_position_m
    c = wire_command((o1, o2, chi, ups, rotor_max_rad_s, travel_m))
    return ActuatorCommand((c[0], c[1]), (c[2], c[3]), bool(command.armed))


_TEMPLATE = r"""
#include <structmember.h>

#define NFIELDS {nfields}

static const char WIRE_DIGEST[] = "{digest}";

/* A record class whose instances wire_frame() or wire_command() builds (set by bind). */
typedef struct {{
    const char *const *fields;  /* names, in the order of the class's constructor */
    int n;
    PyTypeObject *type;
    Py_ssize_t offset[NFIELDS];  /* where an instance keeps each field, if direct */
    int direct;
}} Record;

static const char *const frame_fields[NFIELDS] = {{{fields}}};
static const char *const command_fields[3] = {{"rotor_speed_rad_s", "mass_position_m", "armed"}};
static Record frame_record = {{frame_fields, NFIELDS, NULL, {{0}}, 0}};
static Record command_record = {{command_fields, 3, NULL, {{0}}, 0}};
static PyObject *frame_names[NFIELDS], *command_names[3];  /* interned at import */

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

PyDoc_STRVAR(bind_doc,
"bind(frame_cls, frame_direct, command_cls, command_direct) -> (bool, bool)\n\n"
"Make wire_frame() return frame_cls instances and wire_command() command_cls ones, classes\n"
"with the fields of SensorFrame and ActuatorCommand in order. With *_direct true and every\n"
"field a writable slot, a new instance's slots are filled here (what the generated __init__\n"
"of a plain slotted dataclass does); otherwise the class is called. Returns whether each is\n"
"filled directly.");

static PyObject *py_bind(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{{
    if (nargs != 4) {{
        PyErr_SetString(PyExc_TypeError, "bind(frame_cls, frame_direct, command_cls, command_direct)");
        return NULL;
    }}
    int a = bind_record(&frame_record, args[0], args[1]);
    if (a < 0)
        return NULL;
    int c = bind_record(&command_record, args[2], args[3]);
    if (c < 0)
        return NULL;
    return Py_BuildValue("(OO)", a ? Py_True : Py_False, c ? Py_True : Py_False);
}}

/* n doubles from attribute `name` of obj: a number if n == 1, else a sequence of n numbers. */
static int get_field(PyObject *obj, PyObject *name, double *x, Py_ssize_t n)
{{
    PyObject *value = PyObject_GetAttr(obj, name);
    if (value == NULL)
        return -1;
    int rc = 0;
    if (n == 1) {{
        x[0] = PyFloat_CheckExact(value) ? PyFloat_AS_DOUBLE(value) : PyFloat_AsDouble(value);
        rc = x[0] == -1.0 && PyErr_Occurred() ? -1 : 0;
    }} else {{
        rc = get_values(value, x, n, PyUnicode_AsUTF8(name));
    }}
    Py_DECREF(value);
    return rc;
}}

/* A new reference to True or False: the truth of attribute `name` of obj. */
static PyObject *get_flag(PyObject *obj, PyObject *name)
{{
    PyObject *value = PyObject_GetAttr(obj, name);
    if (value == NULL)
        return NULL;
    int truth = PyObject_IsTrue(value);
    Py_DECREF(value);
    return truth < 0 ? NULL : PyBool_FromLong(truth);
}}

/* Where wire() finds each float field of a frame: (index in SensorFrame, number of doubles). */
static const int wire_field[8][2] = {{{{1, 3}}, {{2, 3}}, {{3, 3}}, {{4, 1}}, {{5, 1}}, {{6, 1}}, {{7, 2}}, {{8, 2}}}};

PyDoc_STRVAR(wire_frame_doc,
"wire_frame(frame, gps, pose) -> SensorFrame\n\n"
"The frame as the sim link carries it (firmware_py.interface.wire.wire of its float fields, the flags\n"
"as bools), with the gps and pose fixes given (already quantised by the caller).");

static PyObject *py_wire_frame(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{{
    if (nargs != 3) {{
        PyErr_SetString(PyExc_TypeError, "wire_frame(frame, gps, pose)");
        return NULL;
    }}
    if (frame_record.type == NULL) {{
        PyErr_SetString(PyExc_RuntimeError, "wire_frame: bind() has not been called");
        return NULL;
    }}
    PyObject *frame = args[0];
    double in[WIRE_IN], out[WIRE_OUT];
    for (int i = 0, k = 0; i < 8; k += wire_field[i][1], i++) {{
        if (get_field(frame, frame_names[wire_field[i][0]], in + k, wire_field[i][1]) < 0)
            return NULL;
    }}
    PyObject *time_us = PyObject_GetAttr(frame, frame_names[0]);
    if (time_us == NULL)
        return NULL;
    PyObject *mag_updated = get_flag(frame, frame_names[9]);
    PyObject *baro_updated = mag_updated != NULL ? get_flag(frame, frame_names[10]) : NULL;
    if (baro_updated == NULL) {{
        Py_DECREF(time_us);
        Py_XDECREF(mag_updated);
        return NULL;
    }}
    wire(in, out);
    PyObject *values[NFIELDS] = {{
        time_us, double_tuple(out, 3), double_tuple(out + 3, 3), double_tuple(out + 6, 3), PyFloat_FromDouble(out[9]),
        PyFloat_FromDouble(out[10]), PyFloat_FromDouble(out[11]), double_tuple(out + 12, 2), double_tuple(out + 14, 2),
        mag_updated, baro_updated, Py_NewRef(args[1]), Py_NewRef(args[2]),
    }};
    return build_record(&frame_record, values);
}}

PyDoc_STRVAR(wire_command_doc,
"wire_command(command, rotor_max_rad_s, travel_m) -> ActuatorCommand\n\n"
"The command as the vehicle rebuilds it from the sim link (firmware_py.interface.wire.wire_command).");

static PyObject *py_wire_command(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{{
    if (nargs != 3) {{
        PyErr_SetString(PyExc_TypeError, "wire_command(command, rotor_max_rad_s, travel_m)");
        return NULL;
    }}
    if (command_record.type == NULL) {{
        PyErr_SetString(PyExc_RuntimeError, "wire_command: bind() has not been called");
        return NULL;
    }}
    double in[WIRE_COMMAND_IN], out[WIRE_COMMAND_OUT];
    if (get_field(args[0], command_names[0], in, 2) < 0 || get_field(args[0], command_names[1], in + 2, 2) < 0)
        return NULL;
    for (int i = 1; i < 3; i++) {{
        in[3 + i] = PyFloat_CheckExact(args[i]) ? PyFloat_AS_DOUBLE(args[i]) : PyFloat_AsDouble(args[i]);
        if (in[3 + i] == -1.0 && PyErr_Occurred())
            return NULL;
    }}
    PyObject *armed = get_flag(args[0], command_names[2]);
    if (armed == NULL)
        return NULL;
    wire_command(in, out);
    PyObject *values[3] = {{double_tuple(out, 2), double_tuple(out + 2, 2), armed}};
    return build_record(&command_record, values);
}}

"""

#: The extension's method table, module and init function (the attribute names are interned first).
_MODULE = module_definition(
    "firmware_py.interface._wire_native",
    "Compiled firmware_py.interface.wire (generated by python -m firmware_py.codegen).",
    [("bind", "py_bind", "bind_doc"), ("wire_frame", "py_wire_frame", "wire_frame_doc"),
     ("wire_command", "py_wire_command", "wire_command_doc")],
    "wire_digest", "WIRE_DIGEST", init="""
for (int i = 0; i < NFIELDS; i++) {
    if (frame_names[i] == NULL && (frame_names[i] = PyUnicode_InternFromString(frame_fields[i])) == NULL)
        return NULL;
}
for (int i = 0; i < 3; i++) {
    if (command_names[i] == NULL && (command_names[i] = PyUnicode_InternFromString(command_fields[i])) == NULL)
        return NULL;
}
""")


_HEADER = """Generated by `python -m firmware_py.codegen` from firmware_py/interface/wire.py: do not edit.
Compile without floating-point contraction (-ffp-contract=off) so that the results are
bit-identical to the interpreted quantisation."""

SOURCE = Path(__file__).with_name("_wire_native.c")
_FIELDS = tuple(f.name for f in dataclasses.fields(SensorFrame))
_COMMAND_FIELDS = tuple(f.name for f in dataclasses.fields(ActuatorCommand))
_WIRE_FIELDS = ("accel_frd_m_s2", "gyro_frd_rad_s", "mag_frd_gauss", "baro_pressure_pa", "baro_altitude_m",
                "temperature_c", "servo_position_m", "rotor_speed_rad_s")
if (_FIELDS[1:9] != _WIRE_FIELDS or _FIELDS[0] != "time_us" or _FIELDS[9:11] != ("mag_updated", "baro_updated")
        or _COMMAND_FIELDS != ("rotor_speed_rad_s", "mass_position_m", "armed")):
    raise ImportError("firmware_py.interface.wire: the fields of SensorFrame or ActuatorCommand moved; update it")


def generate_c() -> str:
    """The C source of ``firmware_py.interface._wire_native`` for the current quantisation."""
    body = emit_c({"wire": (wire, 16), "wire_command": (wire_command, 6)}, _HEADER, "")
    fields = ", ".join(f'"{name}"' for name in _FIELDS)
    return body + _TEMPLATE.format(nfields=len(_FIELDS), fields=fields,
                                   digest=digest(body + _TEMPLATE + fields + _MODULE)).lstrip("\n") + _MODULE


NATIVE = load_native("firmware_py.interface._wire_native", SOURCE, "wire_digest", "the wire quantisation")
"""The compiled quantisation, or None (then :data:`wire_frame` and :data:`wire_command_of` are interpreted)."""

if NATIVE is not None and not all(NATIVE.bind(SensorFrame, plain_slotted(SensorFrame, _FIELDS), ActuatorCommand,
                                                plain_slotted(ActuatorCommand, _COMMAND_FIELDS))):
    log.info("SensorFrame or ActuatorCommand is not a plain slotted dataclass: the compiled quantisation calls the "
             "class")

wire_frame = NATIVE.wire_frame if NATIVE is not None else wire_frame_python
"""``wire_frame(frame, gps, pose) -> SensorFrame``: the frame as the sim link carries it.

:func:`wire` of its float fields, its flags as bools, and the (already quantised) ``gps``
and ``pose`` fixes given. :func:`firmware_py.interface.hil_codec.quantise_frame` is the public entry."""

wire_command_of = NATIVE.wire_command if NATIVE is not None else wire_command_python
"""``wire_command_of(command, rotor_max_rad_s, travel_m) -> ActuatorCommand``: :func:`wire_command`.

The command as the vehicle rebuilds it from the sim link;
:func:`firmware_py.interface.hil_codec.quantise_command` is the public entry."""
