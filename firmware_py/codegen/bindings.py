"""Declarations of a kernel extension's Python functions, as data.

A kernel module describes its compiled extension with an :class:`Extension`: the traced
functions (:class:`Kernel`) and the Python functions that call them (:class:`Function`),
each a list of parameters (:class:`Buffer`, :class:`Number`, :class:`Integer`,
:class:`Flag`, :class:`Object`, :class:`Numbers`, :class:`Tuple`, :class:`Attributes`,
:class:`Flattened`), the calls that fill a kernel's ``in[]`` from them (:class:`Call`, sources :class:`Part`,
:class:`Row`, :class:`Attr`, :class:`Out`, :class:`In`, :class:`Const`) and the result
(:class:`Float`, :class:`Floats`, :class:`Bool`, :class:`Above`, :class:`Arg`,
:class:`Pack`, :class:`Record`, :class:`Nothing`). A few shapes loop: :class:`Steps` (rows
of vehicles times steps, the plant's ``run``), :class:`Drain` (consume the leading items of
a queue) and :class:`HistoryLookup` (an attitude interpolated in a time-ordered history).
:mod:`.emit` writes all the C from these; sizes and offsets come from the declarations.
The declarations are named tuples (cheap to create at import; ``_replace`` derives one).
"""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path
from typing import Callable, NamedTuple

__all__ = [
    "Above", "Arg", "Attr", "Attributes", "Bool", "Buffer", "Call", "Const", "Drain", "Extension", "Flag",
    "Flattened", "Float", "Floats", "Function", "HistoryLookup", "In", "Integer", "Kernel", "Nothing", "Number",
    "Numbers", "Object", "Out", "Pack", "Part", "Record", "Row", "Steps", "Tuple", "numeric_fields", "record_fields",
]


# ---------------------------------------------------------------------- traced functions
class Kernel(NamedTuple):
    """A traced function ``function(inputs, ops)`` of ``n_inputs`` doubles, compiled as ``NAME(in, out)``."""

    name: str
    function: Callable
    n_inputs: int


# ---------------------------------------------------------------------- parameters
class Buffer(NamedTuple):
    """A contiguous buffer of doubles: exactly ``size`` of them (any number if None), writable if asked."""

    name: str
    size: int | None = None
    writable: bool = False


class Number(NamedTuple):
    """A real number (a double)."""

    name: str


class Integer(NamedTuple):
    """An integer (C ``long long``); ``optional``: None is allowed too (then ``NAME_given`` is 0)."""

    name: str
    optional: bool = False


class Flag(NamedTuple):
    """Any object, taken for its truth (``NAME_flag``); the object itself is also kept (:class:`Arg`)."""

    name: str


class Object(NamedTuple):
    """Any object, passed through to the result (:class:`Arg`)."""

    name: str


class Numbers(NamedTuple):
    """A sequence of exactly ``size`` numbers.

    With ``bound``, a sequence that is not ``size`` numbers all inside ``(-bound, bound)`` makes
    the function return None (the input is rejected, not an error).
    """

    name: str
    size: int
    bound: float | None = None


class Tuple(NamedTuple):
    """A tuple of exactly ``size`` objects (TypeError otherwise), its items passed through (``Arg(name, item=i)``)."""

    name: str
    size: int


class Attributes(NamedTuple):
    """An object whose attributes ``fields`` (``(name, size)``: a number if 1, else a sequence) are read.

    The attributes named in ``only_when`` are read only if the :class:`Flag` parameter
    ``when`` is true.
    """

    name: str
    fields: tuple[tuple[str, int], ...]
    only_when: tuple[str, ...] = ()
    when: str | None = None


class Flattened(NamedTuple):
    """The remaining arguments: numbers, or tuples or lists of numbers, exactly ``size`` numbers in all."""

    name: str
    size: int


# ---------------------------------------------------------------------- sources of doubles
class Part(NamedTuple):
    """``size`` doubles of a parameter (a buffer, :class:`Numbers`, :class:`Flattened` or a number) from ``start``.

    ``size`` None: to the end of a fixed-size parameter.
    """

    param: str
    start: int = 0
    size: int | None = None


class Row(NamedTuple):
    """``size`` doubles of the buffer ``param`` at ``index * stride + start``, ``index`` an :class:`Integer`.

    The buffer must hold them and the whole row ``index`` (``stride`` doubles; ValueError otherwise).
    """

    param: str
    index: str
    stride: int
    size: int
    start: int = 0


class Attr(NamedTuple):
    """Attribute ``attribute`` of the :class:`Attributes` parameter ``param``."""

    param: str
    attribute: str


class Out(NamedTuple):
    """Outputs ``start .. start + size - 1`` of the call of ``kernel`` (``indices``: these outputs, in order)."""

    kernel: str
    start: int = 0
    size: int | None = 1
    indices: tuple[int, ...] | None = None


class In(NamedTuple):
    """Inputs of the call of ``kernel``, as :class:`Out`."""

    kernel: str
    start: int = 0
    size: int | None = 1
    indices: tuple[int, ...] | None = None


class Const(NamedTuple):
    """Constant doubles."""

    values: tuple[float, ...]


class Call(NamedTuple):
    """Run ``kernel`` on its inputs, the sources concatenated in order (they must fill ``in[]``).

    ``stores``: ``(buffer, at, source)`` writes the doubles of ``source`` into the writable
    buffer from ``at``; ``when``: the name of a :class:`Flag` that must be true for the call
    and its stores to happen.
    """

    kernel: str
    inputs: tuple
    stores: tuple = ()
    when: str | None = None


# ---------------------------------------------------------------------- results
class Float(NamedTuple):
    """A Python float of one double."""

    source: object


class Floats(NamedTuple):
    """A tuple of Python floats."""

    source: object


class Bool(NamedTuple):
    """True if the double is not zero."""

    source: object


class Above(NamedTuple):
    """True if the double exceeds ``threshold``."""

    source: object
    threshold: float


class Arg(NamedTuple):
    """A parameter's object as given, its attribute ``attribute`` or its item ``item`` (a :class:`Tuple`).

    ``truth``: True or False by the object's truth.
    """

    param: str
    truth: bool = False
    attribute: str | None = None
    item: int | None = None


class Pack(NamedTuple):
    """A tuple of results."""

    items: tuple


class Nothing(NamedTuple):
    """None."""


class Record(NamedTuple):
    """An instance of the dataclass ``cls`` with each field's result (``fields``: field name -> result).

    ``param``: the class is that argument (called with the values). Otherwise the class is
    bound once at import (the extension's ``bind``) and, if a plain slotted dataclass, its
    instances are made by filling their slots here, as its generated ``__init__`` does.
    """

    cls: type
    fields: dict
    param: str | None = None


def record_fields(cls) -> tuple[str, ...]:
    """The field names of a dataclass, in the order of its constructor."""
    return tuple(f.name for f in dataclasses.fields(cls))


def numeric_fields(cls) -> tuple[tuple[str, int], ...]:
    """``(name, size)`` of the fields of a dataclass annotated ``float`` (1) or ``tuple[float, ...]`` (its length)."""
    hints = typing.get_type_hints(cls)
    found = []
    for name in record_fields(cls):
        hint = hints[name]
        if hint is float:
            found.append((name, 1))
        elif typing.get_origin(hint) is tuple and hint.__args__ and all(a is float for a in hint.__args__):
            found.append((name, len(hint.__args__)))
    return tuple(found)


# ---------------------------------------------------------------------- loops
class Steps(NamedTuple):
    """Rows of vehicles times steps (the plant's ``run``): returns ``count`` or the first non-finite step.

    Each row of ``consts`` (``consts_size`` doubles) and of ``state`` (``state_size``, writable)
    is one vehicle; ``varying`` holds ``varying_size`` doubles per step, or one row for all.
    ``kernel``'s inputs are the consts row, the first ``carried`` doubles of the state row and
    the step's varying row; after each step its first ``carried`` outputs become the next
    inputs and all its outputs are the new state row, unless one is not finite (then the
    vehicle keeps its last finite state).
    """

    kernel: str
    consts: str
    consts_size: int
    state: str
    state_size: int
    carried: int
    varying: str
    varying_size: int
    count: str


class Drain(NamedTuple):
    """Run ``kernel`` on the leading items of the queue ``queue`` (removing them) while their time allows.

    Each item is a tuple of ``item_size``: ``item[time_index]`` (an integer) must not exceed
    the :class:`Integer` ``limit`` nor the optional :class:`Integer` ``next_limit``. The
    kernel's inputs are the first ``state_size`` doubles of the writable buffer ``state``,
    the numbers ``item[numbers[0]:numbers[1]]``, then 1.0 if ``item[marker_index]`` is not the
    object ``marker`` (a tuple parameter of ``marker_size`` numbers) else 0.0, then, for each
    ``i``, ``marker[i]`` and ``item[marker_index][i]``. Its outputs go to ``state`` from
    ``store_at``. Returns the time of the last item run, or None.
    """

    kernel: str
    state: str
    state_size: int
    queue: str
    item_size: int
    time_index: int
    limit: str
    next_limit: str
    numbers: tuple[int, int]
    marker: str
    marker_index: int
    marker_size: int
    store_at: int


class HistoryLookup(NamedTuple):
    """The attitude at the :class:`Integer` ``time`` in the history ``hist``, carried forward to ``corr``.

    ``hist`` holds tuples ``(t, q, c)`` in time order (``q`` and ``c`` tuples of four
    numbers, ``c`` the product of the corrections made up to ``t``); ``corr`` (a
    :class:`Numbers` of four) is the current product. ``blend`` is the traced function of
    ``q0 (4), c0 (4), q1 (4), c1 (4), corr (4), s, between, c1_differs, corr_differs`` (the
    entries before and after the instant, which are compared by identity). The attitude's four
    doubles are the source ``Part(name)``; before the history the function returns None.
    """

    name: str
    hist: str
    time: str
    corr: str
    blend: str


# ---------------------------------------------------------------------- functions and extensions
class Function(NamedTuple):
    """A Python function of the extension.

    Parameters
    ----------
    name : str
        Its Python name.
    doc : str
        Its docstring: the signature line, a blank line, the description.
    params : tuple
        The positional parameters, in order (a :class:`Flattened` only last).
    calls : tuple of Call
        Kernel calls, in order (a kernel at most once).
    result : object
        What it returns (built after the calls).
    lookups : tuple of HistoryLookup
        Values looked up before the calls.
    loop : Steps or Drain, optional
        A looping function instead (then ``calls`` and ``result`` are unused).
    """

    name: str
    doc: str
    params: tuple
    calls: tuple = ()
    result: object = None
    lookups: tuple = ()
    loop: object = None


class Extension(NamedTuple):
    """A compiled kernel extension: its module, C file, traced functions and Python functions."""

    module: str
    source: Path
    what: str
    header: str
    kernels: tuple
    functions: tuple
    doc: str = ""

    def records(self) -> list[type]:
        """The record classes bound at import (``bind``), in order of first use."""
        seen: list[type] = []

        def visit(result):
            if isinstance(result, Record):
                if result.param is None and result.cls not in seen:
                    seen.append(result.cls)
                for item in result.fields.values():
                    visit(item)
            elif isinstance(result, Pack):
                for item in result.items:
                    visit(item)

        for f in self.functions:
            visit(f.result)
        return seen

    def generate_c(self) -> str:
        """The C source of the extension (see :mod:`.emit`)."""
        from .emit import generate

        return generate(self)

    def load(self):
        """The compiled extension, or None (see :func:`.native.load_native`)."""
        from .native import load_native

        return load_native(self.module, self.source, self.what, self.records())
