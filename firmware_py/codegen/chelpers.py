"""The C helpers of the generated bindings, each emitted only into an extension that uses it.

Every helper leaves nothing held on failure and sets a Python exception saying which
function and argument were wrong. :mod:`.emit` picks them by name (with their
dependencies).
"""

from __future__ import annotations

__all__ = ["HELPERS", "helper_text"]

HELPERS: dict[str, tuple[tuple[str, ...], str]] = {}
"""``name -> (dependencies, C text)``."""


def _helper(name: str, text: str, needs: tuple[str, ...] = ()) -> None:
    HELPERS[name] = (needs, text.strip("\n") + "\n")


def helper_text(names: set[str]) -> str:
    """The C text of the helpers ``names`` and of their dependencies, dependencies first."""
    order: list[str] = []

    def visit(name: str) -> None:
        if name in order:
            return
        for dep in HELPERS[name][0]:
            visit(dep)
        order.append(name)

    for name in sorted(names):
        visit(name)
    return "\n".join(HELPERS[name][1] for name in order)


_helper("float32_round", r"""
/* x rounded to float32 (ops.float32). Through a volatile: GCC 12's SLP vectoriser drops a plain
 * (double)(float)x round trip from vectorised code (seen at -O2), which would change the results. */
static inline double float32_round(double x)
{
    volatile float y = (float)x;
    return y;
}
""")

_helper("get_doubles", r"""
/* A contiguous buffer of doubles (writable if asked) holding exactly n of them (any number if n < 0):
 * TypeError for another kind of buffer, ValueError for another length; nothing held on failure. */
static int get_doubles(PyObject *obj, Py_buffer *view, int writable, Py_ssize_t n, const char *fn, const char *what)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) {
        if (PyErr_ExceptionMatches(PyExc_TypeError) || PyErr_ExceptionMatches(PyExc_BufferError)) {
            PyErr_Clear();
            PyErr_Format(PyExc_TypeError, "%s: %s must be a contiguous%s buffer of doubles, not %.80s", fn, what,
                         writable ? " writable" : "", Py_TYPE(obj)->tp_name);
        }
        return -1;
    }
    if (view->itemsize != 8 || (view->format != NULL && strcmp(view->format, "d") != 0)) {
        PyBuffer_Release(view);
        PyErr_Format(PyExc_TypeError, "%s: %s must be a contiguous buffer of doubles", fn, what);
        return -1;
    }
    if (n >= 0 && view->len != 8 * n) {
        PyBuffer_Release(view);
        PyErr_Format(PyExc_ValueError, "%s: %s must hold %zd doubles, not %zd", fn, what, n, view->len / 8);
        return -1;
    }
    return 0;
}
""")

_helper("double_tuple", r"""
/* A tuple of the n doubles x (a new reference), or NULL with an exception set. */
static inline PyObject *double_tuple(const double *x, int n)
{
    PyObject *t = PyTuple_New(n);
    for (int i = 0; t != NULL && i < n; i++) {
        PyObject *v = PyFloat_FromDouble(x[i]);
        if (v == NULL) {
            Py_CLEAR(t);
            break;
        }
        PyTuple_SET_ITEM(t, i, v);
    }
    return t;
}
""")

_helper("pack", r"""
/* A tuple of the n new references items (stolen; NULL items: all released, NULL returned). */
static PyObject *pack(PyObject **items, int n)
{
    PyObject *t = NULL;
    int complete = 1;
    for (int i = 0; i < n; i++)
        complete &= items[i] != NULL;
    if (complete && (t = PyTuple_New(n)) != NULL) {
        for (int i = 0; i < n; i++)
            PyTuple_SET_ITEM(t, i, items[i]);
        return t;
    }
    for (int i = 0; i < n; i++)
        Py_XDECREF(items[i]);
    return NULL;
}
""")

_helper("call_class", r"""
/* cls(*values), the n new references values stolen (NULL items: all released, NULL returned). */
static PyObject *call_class(PyObject *cls, PyObject **values, int n)
{
    PyObject *result = NULL;
    int complete = 1;
    for (int i = 0; i < n; i++)
        complete &= values[i] != NULL;
    if (complete)
        result = PyObject_Vectorcall(cls, values, n, NULL);
    for (int i = 0; i < n; i++)
        Py_XDECREF(values[i]);
    return result;
}
""")

_helper("get_number", r"""
/* The double of a number (TypeError naming fn and what otherwise). */
static inline int get_number(PyObject *obj, double *x, const char *fn, const char *what)
{
    if (PyFloat_CheckExact(obj)) {
        *x = PyFloat_AS_DOUBLE(obj);
        return 0;
    }
    *x = PyFloat_AsDouble(obj);
    if (*x == -1.0 && PyErr_Occurred()) {
        if (PyErr_ExceptionMatches(PyExc_TypeError)) {
            PyErr_Clear();
            PyErr_Format(PyExc_TypeError, "%s: %s must be a number, not %.80s", fn, what, Py_TYPE(obj)->tp_name);
        }
        return -1;
    }
    return 0;
}
""")

_helper("get_integer", r"""
/* The value of an integer (TypeError naming fn and what otherwise). */
static inline int get_integer(PyObject *obj, long long *x, const char *fn, const char *what)
{
    if (!PyLong_Check(obj)) {
        PyErr_Format(PyExc_TypeError, "%s: %s must be an integer, not %.80s", fn, what, Py_TYPE(obj)->tp_name);
        return -1;
    }
    *x = PyLong_AsLongLong(obj);
    return *x == -1 && PyErr_Occurred() ? -1 : 0;
}
""")

_helper("get_values", r"""
/* n doubles from obj, a sequence of exactly n numbers (TypeError or ValueError naming fn and what). */
static int get_values(PyObject *obj, double *x, Py_ssize_t n, const char *fn, const char *what)
{
    if (PyTuple_CheckExact(obj) && PyTuple_GET_SIZE(obj) == n) {
        for (Py_ssize_t i = 0; i < n; i++)
            if (get_number(PyTuple_GET_ITEM(obj, i), x + i, fn, what) < 0)
                return -1;
        return 0;
    }
    PyObject *seq = PyUnicode_Check(obj) || PyBytes_Check(obj) ? NULL : PySequence_Fast(obj, "");
    if (seq == NULL) {
        PyErr_Clear();
        PyErr_Format(PyExc_TypeError, "%s: %s must be a sequence of %zd numbers, not %.80s", fn, what, n,
                     Py_TYPE(obj)->tp_name);
        return -1;
    }
    int rc = 0;
    if (PySequence_Fast_GET_SIZE(seq) != n) {
        PyErr_Format(PyExc_ValueError, "%s: %s must hold %zd numbers, not %zd", fn, what, n,
                     PySequence_Fast_GET_SIZE(seq));
        rc = -1;
    }
    PyObject **items = PySequence_Fast_ITEMS(seq);
    for (Py_ssize_t i = 0; rc == 0 && i < n; i++)
        rc = get_number(items[i], x + i, fn, what);
    Py_DECREF(seq);
    return rc;
}
""", ("get_number",))

_helper("get_bounded", r"""
/* n numbers of a sequence into x, all inside (-limit, limit): 1; 0 if not (or not n numbers). */
static int get_bounded(PyObject *obj, double limit, double *x, Py_ssize_t n)
{
    PyObject *seq = PySequence_Fast(obj, "");
    if (seq == NULL) {
        PyErr_Clear();
        return 0;
    }
    int ok = PySequence_Fast_GET_SIZE(seq) == n;
    for (Py_ssize_t i = 0; ok && i < n; i++) {
        PyObject *a = PySequence_Fast_GET_ITEM(seq, i);
        x[i] = PyFloat_CheckExact(a) ? PyFloat_AS_DOUBLE(a) : PyFloat_AsDouble(a);
        if (x[i] == -1.0 && PyErr_Occurred()) {
            PyErr_Clear();
            ok = 0;
        }
        ok = ok && -limit < x[i] && x[i] < limit;
    }
    Py_DECREF(seq);
    return ok;
}
""")

_helper("get_attribute", r"""
/* n doubles from attribute `name` of obj: a number if n == 1, else a sequence of n numbers. */
static int get_attribute(PyObject *obj, PyObject *name, double *x, Py_ssize_t n, const char *fn)
{
    PyObject *value = PyObject_GetAttr(obj, name);
    if (value == NULL)
        return -1;
    const char *what = PyUnicode_AsUTF8(name);
    int rc = what == NULL ? -1 : n == 1 ? get_number(value, x, fn, what) : get_values(value, x, n, fn, what);
    Py_DECREF(value);
    return rc;
}
""", ("get_number", "get_values"))

_helper("attribute_truth", r"""
/* A new reference to True or False: the truth of attribute `name` of obj (NULL on error). */
static PyObject *attribute_truth(PyObject *obj, PyObject *name)
{
    PyObject *value = PyObject_GetAttr(obj, name);
    if (value == NULL)
        return NULL;
    int truth = PyObject_IsTrue(value);
    Py_DECREF(value);
    return truth < 0 ? NULL : PyBool_FromLong(truth);
}
""")

_helper("get_flattened", r"""
/* The numbers, or tuples or lists of numbers, args[0 .. nargs - 1]: exactly n of them in all, into x. */
static int get_flattened(PyObject *const *args, Py_ssize_t nargs, double *x, int n, const char *fn)
{
    int k = 0;
    for (Py_ssize_t a = 0; a < nargs; a++) {
        PyObject *obj = args[a];
        PyObject *const *items = &args[a];
        Py_ssize_t size = 1;
        if (PyTuple_Check(obj) || PyList_Check(obj)) {
            size = PySequence_Fast_GET_SIZE(obj);
            items = PySequence_Fast_ITEMS(obj);
        }
        if (k + size > n) {
            PyErr_Format(PyExc_ValueError, "%s needs %d inputs, got more", fn, n);
            return -1;
        }
        for (Py_ssize_t i = 0; i < size; i++)
            if (get_number(items[i], x + k++, fn, "an input") < 0)
                return -1;
    }
    if (k != n) {
        PyErr_Format(PyExc_ValueError, "%s needs %d inputs, got %d", fn, n, k);
        return -1;
    }
    return 0;
}
""", ("get_number",))

_helper("all_finite", r"""
static int all_finite(const double *x, int n)
{
    for (int i = 0; i < n; i++)
        if (!isfinite(x[i]))
            return 0;
    return 1;
}
""")

_helper("records", r"""
/* A record class whose instances a function builds (set by bind). */
typedef struct {
    const char *const *fields;  /* names, in the order of the class's constructor */
    int n;
    PyTypeObject *type;
    Py_ssize_t *offset;  /* where an instance keeps each field, if direct */
    int direct;
} Record;

/* Bind r to type: direct if asked and every field is a writable object slot of type. */
static int bind_record(Record *r, PyObject *type_obj, PyObject *want_direct)
{
    if (!PyType_Check(type_obj)) {
        PyErr_SetString(PyExc_TypeError, "bind: not a class");
        return -1;
    }
    PyTypeObject *type = (PyTypeObject *)type_obj;
    int ok = PyObject_IsTrue(want_direct);
    if (ok < 0)
        return -1;
    for (int i = 0; ok && i < r->n; i++) {
        PyObject *d = PyDict_GetItemString(type->tp_dict, r->fields[i]);
        if (d == NULL || !Py_IS_TYPE(d, &PyMemberDescr_Type)) {
            ok = 0;
            break;
        }
        PyMemberDef *m = ((PyMemberDescrObject *)d)->d_member;
        ok = m->type == T_OBJECT_EX && !(m->flags & READONLY) && PyDescr_TYPE(d) == type;
        r->offset[i] = m->offset;
    }
    Py_INCREF(type);
    Py_XSETREF(r->type, type);
    r->direct = ok;
    return ok;
}

/* A new instance of r's class from values[0 .. r->n - 1] (new references, stolen; NULL if one is NULL). */
static PyObject *build_record(Record *r, PyObject **values)
{
    PyObject *result = NULL;
    int complete = 1;
    for (int i = 0; i < r->n; i++)
        complete &= values[i] != NULL;
    if (complete && r->direct) {
        result = r->type->tp_alloc(r->type, 0);
        if (result != NULL) {
            for (int i = 0; i < r->n; i++)
                *(PyObject **)((char *)result + r->offset[i]) = values[i];
            return result;
        }
    } else if (complete) {
        result = PyObject_Vectorcall((PyObject *)r->type, values, r->n, NULL);
    }
    for (int i = 0; i < r->n; i++)
        Py_XDECREF(values[i]);
    return result;
}
""")
