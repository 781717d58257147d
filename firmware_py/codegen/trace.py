"""Compile scalar Python kernels into C, by tracing them.

The equations of motion are written once, in Python (:mod:`sitl.dynamics`,
:mod:`sitl.actuators`, :mod:`sitl.kernel`), with scalar arithmetic and a few operations
taken from an ``ops`` namespace. Running them on :class:`Value` objects with
:data:`TRACE_OPS` records every arithmetic operation, in the order Python performs it;
:func:`trace` gives that record as straight-line C (:mod:`.emit` writes the extension
around it). The C therefore performs the same IEEE operations in the same order as the
interpreted code and gives bit-identical results (compiled without contraction into fused
multiply-adds), while running about a hundred times faster. ``python -m firmware_py.codegen``
regenerates every kernel's C; a test checks that the committed files are what the current
code generates.

Branches that would need a Python ``if`` on a traced value are written with
``ops.where`` (both sides evaluated, one selected) or ``ops.cond`` (only the chosen
branch evaluated: a C ``if``/``else`` block). :data:`FLOAT_OPS` runs the same functions
on Python floats. The kernels are listed in pyproject.toml (``[[tool.mmc.extensions]]``).
"""

from __future__ import annotations

import logging
import math
import re
import struct
from types import SimpleNamespace
from typing import Callable, Sequence

__all__ = ["FLOAT_OPS", "TRACE_OPS", "Trace", "TraceError", "Value", "float32", "trace"]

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
    return _without_dead_values(lines), len(outputs)


_NAME = re.compile(r"\bt[0-9]+\b")
_DEFINITION = re.compile(r"\s*(?:const (?:double|int) )?(t[0-9]+) = ")
_DECLARATION = re.compile(r"(\s*)double (t[0-9]+(?:, t[0-9]+)*);$")


def _without_dead_values(lines: list[str]) -> list[str]:
    """``lines`` without the values nothing uses (traced, or merged from a branch, but not needed by the outputs)."""
    while True:
        uses: dict[str, int] = {}
        for line in lines:
            if _DECLARATION.match(line):
                continue
            defined = _DEFINITION.match(line)
            for name in _NAME.findall(line[defined.end():] if defined else line):
                uses[name] = uses.get(name, 0) + 1
        kept = []
        for line in lines:
            declared = _DECLARATION.match(line)
            if declared:
                live = [n for n in declared.group(2).split(", ") if n in uses]
                if live:
                    kept.append(f"{declared.group(1)}double {', '.join(live)};")
                continue
            defined = _DEFINITION.match(line)
            if not (defined and defined.group(1) not in uses):
                kept.append(line)
        if kept == lines:
            return kept
        lines = kept
