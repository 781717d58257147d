"""Compile scalar Python kernels into C, by tracing them.

The equations of motion are written once, in Python (:mod:`sitl.dynamics`,
:mod:`sitl.actuators`, :mod:`sitl.kernel`), with scalar arithmetic and a few operations
taken from an ``ops`` namespace. Running them on :class:`Value` objects with
:data:`TRACE_OPS` records every arithmetic operation, in the order Python performs it;
:func:`emit_c` writes that record as straight-line C. The C therefore performs the same
IEEE operations in the same order as the interpreted code and gives bit-identical
results (compiled without contraction into fused multiply-adds), while running about a
hundred times faster. ``python -m firmware_py.codegen`` regenerates every kernel's C; a
test checks that the committed files are what the current code generates.

Branches that would need a Python ``if`` on a traced value are written with
``ops.where`` (both sides evaluated, one selected) or ``ops.cond`` (only the chosen
branch evaluated: a C ``if``/``else`` block). :data:`FLOAT_OPS` runs the same functions
on Python floats. The kernels are listed in :data:`firmware_py.codegen.KERNELS`.
"""

from __future__ import annotations

import logging
import math
import struct
from types import SimpleNamespace
from typing import Callable, Sequence

__all__ = ["FLOAT_OPS", "TRACE_OPS", "Trace", "TraceError", "Value", "emit_c", "float32", "module_definition", "trace"]

log = logging.getLogger(__name__)

_BINARY = {"+": "add", "-": "sub", "*": "mul", "/": "div"}
_COMPARE = {"<": "lt", "<=": "le", ">": "gt", ">=": "ge"}


class TraceError(TypeError):
    """A traced function did something the C translation cannot express."""


class Value:
    """A traced double (or, for comparisons, boolean) value."""

    __slots__ = ("trace", "name", "is_bool")

    def __init__(self, trace: "Trace", name: str, is_bool: bool = False) -> None:
        self.trace = trace
        self.name = name
        self.is_bool = is_bool

    # Arithmetic, in Python's evaluation order.
    def __add__(self, other):
        return self.trace.binary("+", self, other)

    def __radd__(self, other):
        return self.trace.binary("+", other, self)

    def __sub__(self, other):
        return self.trace.binary("-", self, other)

    def __rsub__(self, other):
        return self.trace.binary("-", other, self)

    def __mul__(self, other):
        return self.trace.binary("*", self, other)

    def __rmul__(self, other):
        return self.trace.binary("*", other, self)

    def __truediv__(self, other):
        return self.trace.binary("/", self, other)

    def __rtruediv__(self, other):
        return self.trace.binary("/", other, self)

    def __neg__(self):
        return self.trace.node(f"-{self.name}", False)

    def __pos__(self):
        return self

    def __abs__(self):
        return self.trace.node(f"fabs({self.name})", False)

    def __lt__(self, other):
        return self.trace.compare("<", self, other)

    def __le__(self, other):
        return self.trace.compare("<=", self, other)

    def __gt__(self, other):
        return self.trace.compare(">", self, other)

    def __ge__(self, other):
        return self.trace.compare(">=", self, other)

    def __and__(self, other):
        return self.trace.logical("&&", self, other)

    __rand__ = __and__

    def __or__(self, other):
        return self.trace.logical("||", self, other)

    __ror__ = __or__

    def __bool__(self):
        raise TraceError("a traced value decides a Python branch: write it with ops.where or ops.cond")

    def __pow__(self, other):
        raise TraceError("** is not traced (its rounding differs between Python and C): multiply")

    __rpow__ = __pow__

    def __float__(self):
        raise TraceError("a traced value was converted to a Python float")


def _literal(x) -> str:
    if isinstance(x, bool):
        return "1" if x else "0"
    x = float(x)
    if not math.isfinite(x):
        raise TraceError(f"non-finite constant {x!r} in traced code")
    text = repr(x)
    return text if ("." in text or "e" in text) else text + ".0"


class Trace:
    """The record of one traced function: C statements in scopes, with common subexpressions shared."""

    def __init__(self) -> None:
        self._scopes: list[tuple[list[str], dict[str, Value]]] = [([], {})]
        self._count = 0

    # ------------------------------------------------------------------ recording
    def _operand(self, x) -> str:
        if isinstance(x, Value):
            if x.trace is not self:
                raise TraceError("values from two traces mixed")
            return x.name
        if isinstance(x, (int, float)):
            return _literal(x)
        raise TraceError(f"unsupported operand {type(x).__name__} in traced code")

    def node(self, expression: str, is_bool: bool) -> Value:
        """The value of a C expression over earlier values (shared if already computed in scope)."""
        for _, table in reversed(self._scopes):
            if expression in table:
                return table[expression]
        name = f"t{self._count}"
        self._count += 1
        ctype = "int" if is_bool else "double"
        lines, table = self._scopes[-1]
        lines.append(f"const {ctype} {name} = {expression};")
        value = Value(self, name, is_bool)
        table[expression] = value
        return value

    def binary(self, op: str, a, b) -> Value:
        for x in (a, b):
            if isinstance(x, Value) and x.is_bool:
                raise TraceError(f"arithmetic {op} on a boolean")
        return self.node(f"{self._operand(a)} {op} {self._operand(b)}", False)

    def compare(self, op: str, a, b) -> Value:
        return self.node(f"{self._operand(a)} {op} {self._operand(b)}", True)

    def logical(self, op: str, a, b) -> Value:
        for x in (a, b):
            if not (isinstance(x, bool) or (isinstance(x, Value) and x.is_bool)):
                raise TraceError(f"{op} needs booleans")
        return self.node(f"{self._operand(a)} {op} {self._operand(b)}", True)

    def call(self, function: str, *args) -> Value:
        return self.node(f"{function}({', '.join(self._operand(a) for a in args)})", False)

    def select(self, condition, if_true, if_false) -> Value:
        if isinstance(condition, bool):
            return if_true if condition else if_false
        if not (isinstance(condition, Value) and condition.is_bool):
            raise TraceError("ops.where needs a boolean condition")
        return self.node(f"{condition.name} ? {self._operand(if_true)} : {self._operand(if_false)}", False)

    def branch(self, condition, if_true: Callable[..., Sequence], if_false: Callable[..., Sequence],
               args: tuple = ()) -> tuple:
        """Trace ``if_true(*args)`` and ``if_false(*args)`` into a C if/else; returns the merged outputs."""
        if isinstance(condition, bool):
            return tuple(if_true(*args) if condition else if_false(*args))
        if not (isinstance(condition, Value) and condition.is_bool):
            raise TraceError("ops.cond needs a boolean condition")
        bodies = []
        results = []
        for f in (if_true, if_false):
            self._scopes.append(([], {}))
            out = tuple(f(*args))
            lines, _ = self._scopes.pop()
            bodies.append(lines)
            results.append(out)
        if len(results[0]) != len(results[1]):
            raise TraceError("ops.cond branches return different numbers of values")
        names = [f"t{self._count + i}" for i in range(len(results[0]))]
        self._count += len(names)
        lines, _ = self._scopes[-1]
        lines.append(f"double {', '.join(names)};")
        for keyword, body, out in (("if", bodies[0], results[0]), ("else", bodies[1], results[1])):
            lines.append(f"if ({condition.name}) {{" if keyword == "if" else "} else {")
            lines.extend("    " + line for line in body)
            lines.extend(f"    {n} = {self._operand(v)};" for n, v in zip(names, out))
        lines.append("}")
        return tuple(Value(self, n) for n in names)

    # ------------------------------------------------------------------ output
    def statements(self) -> list[str]:
        if len(self._scopes) != 1:
            raise TraceError("trace ended inside a branch")
        return list(self._scopes[0][0])


def _any(x):
    return x


def _libm(name: str):
    """A math function that Python's ``math`` and C both take from the C library (same rounding)."""
    python = getattr(math, name)

    def f(*args):
        for a in args:
            if isinstance(a, Value):
                return a.trace.call(name, *args)
        return python(*args)

    return f


_FLOAT32 = struct.Struct("<f")


def float32(x: float) -> float:
    """``x`` rounded to the nearest float32, as the C cast ``(float)x`` rounds it (overflow: +-inf)."""
    try:
        return _FLOAT32.unpack(_FLOAT32.pack(x))[0]
    except OverflowError:  # struct refuses what the cast (IEEE 754) takes to infinity
        return math.copysign(math.inf, x)
    except struct.error:
        raise TypeError(f"float32: a number is required, got {type(x).__name__}") from None


TRACE_OPS = SimpleNamespace(
    # Not math.hypot or **: Python computes those with its own algorithms, not the C library's.
    **{name: _libm(name) for name in ("sqrt", "exp", "log", "sin", "cos", "tan", "asin", "acos", "atan", "atan2")},
    relu=lambda x: x.trace.select(x > 0.0, x, 0.0) if isinstance(x, Value) else (x if x > 0.0 else 0.0),
    float32=lambda x: x.trace.call("float32_round", x) if isinstance(x, Value) else float32(x),
    # Python's min(a, b) keeps a unless b < a; max(a, b) keeps a unless b > a.
    minimum=lambda a, b: _trace_of(a, b).select(b < a, b, a),
    maximum=lambda a, b: _trace_of(a, b).select(b > a, b, a),
    any=_any,
    all=_any,
    where=lambda c, a, b: _trace_of(c, a, b).select(c, a, b),
    cond=lambda c, f, g, args=(): _trace_of(c).branch(c, f, g, args),
)
"""Operations that record into the trace of their (traced) arguments."""


FLOAT_OPS = SimpleNamespace(
    **{name: getattr(math, name) for name in ("sqrt", "exp", "log", "sin", "cos", "tan", "asin", "acos", "atan",
                                              "atan2")},
    relu=lambda x: x if x > 0.0 else 0.0,
    float32=float32,
    minimum=min,
    maximum=max,
    any=bool,
    all=bool,
    where=lambda c, a, b: a if c else b,
    cond=lambda c, f, g, args=(): f(*args) if c else g(*args),
)
"""The same operations on Python floats: a traceable function run with these is the interpreted path.

``cond(c, f, g, args)`` calls only the branch taken, ``f(*args)`` or ``g(*args)``, as the C
``if``/``else`` does. Pass the branch's inputs in ``args`` rather than closing over them: in
CPython, a local that a nested function captures becomes slower to use everywhere in its function."""


def _trace_of(*xs) -> Trace:
    for x in xs:
        if isinstance(x, Value):
            return x.trace
    raise TraceError("an ops function was called on constants only")


def trace(function: Callable, n_inputs: int) -> tuple[list[str], int]:
    """Trace ``function(inputs, ops)`` on ``n_inputs`` doubles ``in[i]``.

    Returns
    -------
    statements, n_outputs : list of str, int
        C statements assigning ``out[0 .. n_outputs - 1]``.
    """
    t = Trace()
    inputs = [Value(t, f"in[{i}]") for i in range(n_inputs)]
    outputs = list(function(inputs, TRACE_OPS))
    lines = t.statements()
    for i, v in enumerate(outputs):
        if isinstance(v, Value) and v.is_bool:
            raise TraceError(f"output {i} is a boolean")
        lines.append(f"out[{i}] = {t._operand(v)};")
    return lines, len(outputs)


_BINDING_HELPERS = r"""/* x rounded to float32 (ops.float32). Through a volatile: GCC 12's SLP vectoriser drops a plain
 * (double)(float)x round trip from vectorised code (seen at -O2), which would change the results. */
static inline double float32_round(double x)
{
    volatile float y = (float)x;
    return y;
}

/* A contiguous buffer of doubles (writable if asked) holding exactly n of them (any number if n < 0):
 * TypeError for another kind of buffer, ValueError for another length; nothing held on failure. */
static int get_doubles(PyObject *obj, Py_buffer *view, int writable, Py_ssize_t n, const char *what)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0)
        return -1;
    if (view->itemsize != 8 || (view->format != NULL && strcmp(view->format, "d") != 0)) {
        PyBuffer_Release(view);
        PyErr_Format(PyExc_TypeError, "%s must be a contiguous buffer of doubles", what);
        return -1;
    }
    if (n >= 0 && view->len != 8 * n) {
        PyBuffer_Release(view);
        PyErr_Format(PyExc_ValueError, "%s must hold %zd doubles, not %zd", what, n, view->len / 8);
        return -1;
    }
    return 0;
}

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
"""


def emit_c(functions: dict[str, tuple[Callable, int]], header: str, template: str) -> str:
    """C source: one ``static void NAME(const double *in, double *out)`` per traced function.

    Parameters
    ----------
    functions : dict
        ``name -> (function, n_inputs)``; ``function(inputs, ops)`` returns the outputs.
    header : str
        Comment text for the top of the file.
    template : str
        C text that follows the functions (the Python bindings). ``NAME_IN`` and
        ``NAME_OUT`` are defined as the functions' sizes, ``get_doubles(obj, view,
        writable, n, what)`` acquires a buffer of ``n`` doubles (any number if ``n < 0``)
        and ``double_tuple(x, n)`` makes a tuple of ``n`` doubles.
    """
    parts = ["/* " + "\n * ".join(header.strip().splitlines()) + " */",
             "#define PY_SSIZE_T_CLEAN", "#include <Python.h>", "#include <math.h>", "#include <string.h>", "",
             _BINDING_HELPERS]
    for name, (function, n_inputs) in functions.items():
        lines, n_outputs = trace(function, n_inputs)
        parts.append(f"#define {name.upper()}_IN {n_inputs}")
        parts.append(f"#define {name.upper()}_OUT {n_outputs}")
        parts.append(f"static void {name}(const double *restrict in, double *restrict out)")
        parts.append("{")
        parts.extend("    " + line for line in lines)
        parts.append("}")
        parts.append("")
    parts.append(template)
    return "\n".join(parts).rstrip() + "\n"


def module_definition(module: str, doc: str, methods: Sequence[tuple[str, str, str]], digest_attr: str,
                      digest_constant: str, init: str = "") -> str:
    """C text that ends a generated extension: its method table, module and init function.

    Parameters
    ----------
    module : str
        Dotted name of the extension (``PyInit_`` takes its last part).
    doc : str
        Module docstring.
    methods : sequence of tuple
        ``(Python name, C function, docstring variable)``, a ``METH_FASTCALL`` function, or
        with a fourth item ``"METH_O"`` for a function of one argument.
    digest_attr, digest_constant : str
        The module attribute :func:`load_native` checks, and the C string constant it holds.
    init : str
        C statements run first (returning NULL on failure), e.g. interning names.
    """
    rows = "".join(f'    {{"{name}", (PyCFunction)(void (*)(void)){function}, METH_FASTCALL, {doc_var}}},\n'
                   if flags == "METH_FASTCALL" else f'    {{"{name}", (PyCFunction){function}, {flags}, {doc_var}}},\n'
                   for name, function, doc_var, flags in ((*m, "METH_FASTCALL")[:4] for m in methods))
    init_text = "".join(f"    {line}\n" if line else "\n" for line in init.strip("\n").splitlines())
    return (f"static PyMethodDef methods[] = {{\n{rows}    {{NULL, NULL, 0, NULL}},\n}};\n\n"
            f"static struct PyModuleDef module = {{\n    PyModuleDef_HEAD_INIT, \"{module}\",\n    \"{doc}\", -1, methods,\n}};\n\n"
            f"PyMODINIT_FUNC PyInit_{module.rsplit('.', 1)[-1]}(void)\n{{\n{init_text}"
            f"    PyObject *m = PyModule_Create(&module);\n"
            f"    if (m != NULL && PyModule_AddStringConstant(m, \"{digest_attr}\", {digest_constant}) < 0)\n"
            f"        Py_CLEAR(m);\n    return m;\n}}\n")
