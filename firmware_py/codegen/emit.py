"""The C of a kernel extension, written from its declaration (:mod:`.bindings`).

:func:`generate` traces the kernels (:func:`.trace.trace`) and writes their bindings:
argument parsing, buffers, the kernel calls, the results and records, the method table,
the module and its init. The text ends up holding its own digest: the SHA-256 of the whole
text with :data:`DIGEST_PLACEHOLDER` in its place, compiled in as ``source_digest``
(:func:`.native.load_native` refuses a build whose digest is not the committed file's).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math

from . import bindings as b
from .chelpers import helper_text
from .shapes import emit_drain, emit_history, emit_steps
from .trace import trace

__all__ = ["DIGEST_PLACEHOLDER", "c_string", "generate", "source_digest"]

DIGEST_PLACEHOLDER = "0" * 64
"""What stands for the digest in the text the digest is computed from."""

_DIGEST_LINE = 'static const char SOURCE_DIGEST[] = "{}";'


def source_digest(text: str) -> str:
    """The digest of generated C whose digest line holds :data:`DIGEST_PLACEHOLDER` (or any digest)."""
    start = text.find(_DIGEST_LINE.split('"')[0])
    if start < 0:
        raise ValueError("not a generated kernel extension: no SOURCE_DIGEST line")
    start += len(_DIGEST_LINE.split('"')[0]) + 1
    blank = text[:start] + DIGEST_PLACEHOLDER + text[start + len(DIGEST_PLACEHOLDER):]
    return hashlib.sha256(blank.encode()).hexdigest()


def c_string(text: str) -> str:
    """``text`` as C string literal lines (one per line of text)."""
    lines = text.split("\n")
    out = []
    for i, line in enumerate(lines):
        escaped = line.replace("\\", "\\\\").replace('"', '\\"')
        out.append(f'"{escaped}' + ('\\n"' if i < len(lines) - 1 else '"'))
    return "\n".join(out)


def _double(x: float) -> str:
    if not math.isfinite(x):
        raise ValueError(f"non-finite constant {x!r} in a binding")
    return repr(float(x))


class Context:
    """What the functions of one extension share: kernel sizes, helpers, interned names, records."""

    def __init__(self, ext: b.Extension, sizes: dict[str, tuple[int, int]]) -> None:
        self.ext = ext
        self.sizes = sizes
        self.helpers: set[str] = set()
        self.names: list[str] = []
        self.records = ext.records()

    def name_index(self, attribute: str) -> int:
        if attribute not in self.names:
            self.names.append(attribute)
        return self.names.index(attribute)

    def record_index(self, cls) -> int:
        return self.records.index(cls)


class FunctionWriter:
    """The C of one (non-looping) :class:`~.bindings.Function`."""

    def __init__(self, ctx: Context, f: b.Function) -> None:
        self.ctx, self.f = ctx, f
        self.params = {p.name: (i, p) for i, p in enumerate(f.params)}
        self.lookups = {h.name: h for h in f.lookups}
        self.called: set[str] = set()
        self.lines: list[str] = []
        self.uses_done = False

    # ------------------------------------------------------------------ sources
    def param(self, name: str):
        if name not in self.params:
            raise ValueError(f"{self.f.name}: no parameter {name!r}")
        return self.params[name]

    def buffer(self, name: str) -> str:
        return f"((double *)a_{name}_view.buf)"

    def resolve(self, source) -> tuple[str | None, list[str] | None, int]:
        """``(pointer, None, n)`` or ``(None, values, n)`` for a source of doubles."""
        if isinstance(source, (b.Out, b.In)):
            if source.kernel not in self.called:
                raise ValueError(f"{self.f.name}: {source.kernel} is used before it is called")
            n_in, n_out = self.ctx.sizes[source.kernel]
            total, side = (n_out, "out") if isinstance(source, b.Out) else (n_in, "in")
            array = f"k_{source.kernel}_{side}"
            if source.indices is not None:
                return None, [f"{array}[{i}]" for i in source.indices], len(source.indices)
            n = total - source.start if source.size is None else source.size
            if source.start + n > total:
                raise ValueError(f"{self.f.name}: {source} beyond {total} values")
            return f"{array} + {source.start}" if source.start else array, None, n
        if isinstance(source, b.Const):
            return None, [_double(v) for v in source.values], len(source.values)
        if isinstance(source, b.Attr):
            _, p = self.param(source.param)
            size = dict(p.fields)[source.attribute]
            return f"a_{p.name}__{source.attribute}", None, size
        if isinstance(source, b.Row):
            _, p = self.param(source.param)
            return f"{self.buffer(p.name)} + a_{source.index} * {source.stride} + {source.start}", None, source.size
        if isinstance(source, b.Part):
            if source.param in self.lookups:
                base, total = f"l_{source.param}", 4
            else:
                _, p = self.param(source.param)
                if isinstance(p, b.Buffer):
                    base, total = self.buffer(p.name), p.size
                elif isinstance(p, b.Number):
                    if source.start or source.size not in (None, 1):
                        raise ValueError(f"{self.f.name}: {source.param} is one number")
                    return None, [f"a_{p.name}"], 1
                elif isinstance(p, (b.Numbers, b.Flattened)):
                    base, total = f"a_{p.name}", p.size
                else:
                    raise ValueError(f"{self.f.name}: {source.param} holds no doubles")
            if source.size is None and total is None:
                raise ValueError(f"{self.f.name}: {source.param} has no fixed size: give the part's size")
            n = total - source.start if source.size is None else source.size
            if total is not None and source.start + n > total:
                raise ValueError(f"{self.f.name}: {source} beyond {total} values")
            return (f"{base} + {source.start}" if source.start else base), None, n
        raise ValueError(f"{self.f.name}: unknown source {source!r}")

    def scalar(self, source) -> str:
        if isinstance(source, b.Part) and source.size is None:
            source = source._replace(size=1)
        pointer, values, n = self.resolve(source)
        if n != 1:
            raise ValueError(f"{self.f.name}: {source} is {n} values, not one")
        if values:
            return values[0]
        base, plus, offset = pointer.rpartition(" + ")
        return f"{base}[{offset}]" if plus and offset.isdigit() else f"{pointer}[0]"

    # ------------------------------------------------------------------ results
    def result(self, r) -> str:
        if isinstance(r, b.Float):
            return f"PyFloat_FromDouble({self.scalar(r.source)})"
        if isinstance(r, b.Floats):
            self.ctx.helpers.add("double_tuple")
            if isinstance(r.source, b.Part) and r.source.param in self.lookups and r.source == b.Part(r.source.param):
                name = r.source.param  # the history's own tuple when it is the answer as it is
                return f"(l_{name}_same != NULL ? Py_NewRef(l_{name}_same) : double_tuple(l_{name}, 4))"
            pointer, values, n = self.resolve(r.source)
            if values is not None:
                return f"double_tuple((const double[]){{{', '.join(values)}}}, {n})"
            return f"double_tuple({pointer}, {n})"
        if isinstance(r, b.Bool):
            return f"PyBool_FromLong({self.scalar(r.source)} != 0.0)"
        if isinstance(r, b.Above):
            return f"PyBool_FromLong({self.scalar(r.source)} > {_double(r.threshold)})"
        if isinstance(r, b.Arg):
            i, p = self.param(r.param)
            if r.item is not None:
                if not (isinstance(p, b.Tuple) and 0 <= r.item < p.size):
                    raise ValueError(f"{self.f.name}: {r.param} has no item {r.item}")
                return f"Py_NewRef(PyTuple_GET_ITEM(args[{i}], {r.item}))"
            if r.attribute is not None:
                k = self.ctx.name_index(r.attribute)
                if r.truth:
                    self.ctx.helpers.add("attribute_truth")
                    return f"attribute_truth(args[{i}], names[{k}])"
                return f"PyObject_GetAttr(args[{i}], names[{k}])"
            if r.truth:
                if not isinstance(p, b.Flag):
                    raise ValueError(f"{self.f.name}: {r.param} is not a Flag")
                return f"PyBool_FromLong(a_{p.name})"
            return f"Py_NewRef(args[{i}])"
        if isinstance(r, b.Nothing):
            return "Py_NewRef(Py_None)"
        if isinstance(r, b.Pack):
            self.ctx.helpers.add("pack")
            return f"pack((PyObject *[]){{{self._items(r.items)}}}, {len(r.items)})"
        if isinstance(r, b.Record):
            fields = b.record_fields(r.cls)
            required = {f.name for f in dataclasses.fields(r.cls)
                        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
            given = fields[:len(r.fields)]
            if set(given) != set(r.fields) or not required <= set(given) or (r.param is None and given != fields):
                raise ValueError(f"{self.f.name}: the {r.cls.__name__} record needs the fields {fields} in order "
                                 f"(those with defaults may end it early, unless its slots are filled), "
                                 f"not {tuple(r.fields)}")
            fields = given
            items = self._items([r.fields[name] for name in fields])
            if r.param is not None:
                self.ctx.helpers.add("call_class")
                return f"call_class(args[{self.param(r.param)[0]}], (PyObject *[]){{{items}}}, {len(fields)})"
            self.ctx.helpers.add("records")
            return f"build_record(&record_{self.ctx.record_index(r.cls)}, (PyObject *[]){{{items}}})"
        raise ValueError(f"{self.f.name}: unknown result {r!r}")

    def _items(self, results) -> str:
        """The C of ``results``, one a line (indented under the statement)."""
        items = [self.result(item) for item in results]
        if sum(len(i) for i in items) < 60:
            return ", ".join(items)
        pad = "\n" + "    " * 2
        return pad + ("," + pad).join(item.replace("\n    ", "\n        ") for item in items) + ",\n    "

    # ------------------------------------------------------------------ body
    def emit(self, line: str = "", depth: int = 1) -> None:
        self.lines.append("    " * depth + line if line else "")

    def fail(self) -> str:
        if self.has_buffers:
            self.uses_done = True
            return "goto done;"
        return "return NULL;"

    def write(self) -> str:
        f, ctx = self.f, self.ctx
        name = f.name
        signature = f.doc.split("\n", 1)[0].split(" -> ")[0]
        flattened = bool(f.params) and isinstance(f.params[-1], b.Flattened)
        buffers = [p for p in f.params if isinstance(p, b.Buffer)]
        self.has_buffers = bool(buffers)
        n = len(f.params)
        if flattened:
            self.emit(f"if (nargs < {n - 1}) {{")
            self.emit(f'PyErr_Format(PyExc_TypeError, "{signature} takes at least {n - 1} arguments (%zd given)", '
                      "nargs);", 2)
        else:
            self.emit(f"if (nargs != {n}) {{")
            self.emit(f'PyErr_Format(PyExc_TypeError, "{signature} takes {n} arguments (%zd given)", nargs);', 2)
        self.emit("return NULL;", 2)
        self.emit("}")
        for cls in self._bound_records(f.result):
            self.emit(f"if (record_{ctx.record_index(cls)}.type == NULL) {{")
            self.emit(f'PyErr_SetString(PyExc_RuntimeError, "{name}: bind() has not been called");', 2)
            self.emit("return NULL;", 2)
            self.emit("}")
        if buffers:
            self.emit("PyObject *result = NULL;")
            self.emit(f"Py_buffer {', '.join(f'a_{p.name}_view = {{0}}' for p in buffers)};")
        for i, p in sorted(enumerate(f.params), key=lambda ip: isinstance(ip[1], b.Attributes)):
            self._parse(i, p)  # the attributes last: they may depend on a flag
        for h in f.lookups:
            self._lookup(h)
        for p in buffers:
            i = self.params[p.name][0]
            size = -1 if p.size is None else p.size
            self.emit(f'if (get_doubles(args[{i}], &a_{p.name}_view, {int(p.writable)}, {size}, "{name}", '
                      f'"{p.name}") < 0)')
            self.emit(self.fail(), 2)
            ctx.helpers.add("get_doubles")
        self._row_checks()
        for call in f.calls:
            self._call(call)
        if buffers:
            self.emit(f"result = {self.result(f.result)};")
            if self.uses_done:
                self.lines.append("done:")
            for p in buffers:
                self.emit(f"PyBuffer_Release(&a_{p.name}_view);")
            self.emit("return result;")
        else:
            self.emit(f"return {self.result(f.result)};")
        return self._function_text(self.lines)

    def _function_text(self, lines: list[str]) -> str:
        return (f"PyDoc_STRVAR({self.f.name}_doc,\n{c_string(self.f.doc)});\n\n"
                f"static PyObject *py_{self.f.name}(PyObject *Py_UNUSED(self), PyObject *const *args, "
                f"Py_ssize_t nargs)\n{{\n" + "\n".join(lines) + "\n}\n")

    def _bound_records(self, r) -> list:
        found = []
        if isinstance(r, b.Record):
            if r.param is None:
                found.append(r.cls)
            for item in r.fields.values():
                found += self._bound_records(item)
        elif isinstance(r, b.Pack):
            for item in r.items:
                found += self._bound_records(item)
        return list(dict.fromkeys(found))

    def _parse(self, i: int, p) -> None:
        name, ctx = self.f.name, self.ctx
        if isinstance(p, b.Number):
            ctx.helpers.add("get_number")
            self.emit(f"double a_{p.name};")
            self.emit(f'if (get_number(args[{i}], &a_{p.name}, "{name}", "{p.name}") < 0)')
            self.emit("return NULL;", 2)
        elif isinstance(p, b.Integer):
            ctx.helpers.add("get_integer")
            self.emit(f"long long a_{p.name} = 0;")
            if p.optional:
                self.emit(f"int a_{p.name}_given = args[{i}] != Py_None;")
                self.emit(f'if (a_{p.name}_given && get_integer(args[{i}], &a_{p.name}, "{name}", "{p.name}") < 0)')
            else:
                self.emit(f'if (get_integer(args[{i}], &a_{p.name}, "{name}", "{p.name}") < 0)')
            self.emit("return NULL;", 2)
        elif isinstance(p, b.Flag):
            self.emit(f"int a_{p.name} = PyObject_IsTrue(args[{i}]);")
            self.emit(f"if (a_{p.name} < 0)")
            self.emit("return NULL;", 2)
        elif isinstance(p, b.Numbers):
            self.emit(f"double a_{p.name}[{p.size}];")
            if p.bound is not None:
                ctx.helpers.add("get_bounded")
                self.emit(f"if (!get_bounded(args[{i}], {_double(p.bound)}, a_{p.name}, {p.size}))")
                self.emit("Py_RETURN_NONE;", 2)
            else:
                ctx.helpers.add("get_values")
                self.emit(f'if (get_values(args[{i}], a_{p.name}, {p.size}, "{name}", "{p.name}") < 0)')
                self.emit("return NULL;", 2)
        elif isinstance(p, b.Attributes):
            ctx.helpers.add("get_attribute")
            for attribute, size in p.fields:
                self.emit(f"double a_{p.name}__{attribute}[{size}];")
            for attribute, size in p.fields:
                k = ctx.name_index(attribute)
                test = f"get_attribute(args[{i}], names[{k}], a_{p.name}__{attribute}, {size}, \"{name}\") < 0"
                if attribute in p.only_when:
                    test = f"a_{p.when} && {test}"
                self.emit(f"if ({test})")
                self.emit("return NULL;", 2)
        elif isinstance(p, b.Flattened):
            ctx.helpers.add("get_flattened")
            self.emit(f"double a_{p.name}[{p.size}];")
            self.emit(f'if (get_flattened(args + {i}, nargs - {i}, a_{p.name}, {p.size}, "{name}") < 0)')
            self.emit("return NULL;", 2)
        elif isinstance(p, b.Tuple):
            self.emit(f"if (!PyTuple_Check(args[{i}]) || PyTuple_GET_SIZE(args[{i}]) != {p.size}) {{")
            self.emit(f'PyErr_Format(PyExc_TypeError, "{name}: {p.name} must be a tuple of {p.size}, not %.80s", '
                      f"Py_TYPE(args[{i}])->tp_name);", 2)
            self.emit("return NULL;", 2)
            self.emit("}")
        elif not isinstance(p, (b.Buffer, b.Object)):
            raise ValueError(f"{name}: unknown parameter {p!r}")

    def _lookup(self, h: b.HistoryLookup) -> None:
        hist, corr = self.param(h.hist)[0], self.param(h.corr)[0]
        self.emit(f"double l_{h.name}[4];")
        self.emit(f"PyObject *l_{h.name}_same;")
        self.emit(f"int l_{h.name}_found = history_lookup_{h.blend}(args[{hist}], a_{h.time}, args[{corr}], "
                  f"a_{h.corr}, l_{h.name}, &l_{h.name}_same);")
        self.emit(f"if (l_{h.name}_found < 0)")
        self.emit("return NULL;", 2)
        self.emit(f"if (l_{h.name}_found == 0)")
        self.emit("Py_RETURN_NONE;", 2)
        self.ctx.helpers.add(("history", h.blend))

    def _row_checks(self) -> None:
        rows, tests, names = [], [], []
        for call in self.f.calls:
            for source in call.inputs:
                if isinstance(source, b.Row):
                    rows.append(source)
                elif isinstance(source, b.Part) and source.param in self.params:
                    p = self.params[source.param][1]
                    if isinstance(p, b.Buffer) and p.size is None:
                        tests.append(f"a_{p.name}_view.len / 8 >= {source.start + source.size}")
                        names.append(p.name)
        if not rows and not tests:
            return
        for r in rows:
            n = f"a_{r.param}_view.len / 8 - {max(r.stride, r.start + r.size)}"
            tests.append(f"(a_{r.index} >= 0 && {n} >= 0 && a_{r.index} <= ({n}) / {r.stride})")
            names += [r.param, r.index]
        buffers = [p.name for p in self.f.params if isinstance(p, b.Buffer)]
        listed = ", ".join(dict.fromkeys(buffers + names))
        self.emit(f"if (!({' && '.join(dict.fromkeys(tests))})) {{")
        self.emit(f'PyErr_SetString(PyExc_ValueError, "{self.f.name}: buffer sizes do not match ({listed})");', 2)
        self.emit(self.fail(), 2)
        self.emit("}")

    def _call(self, call: b.Call) -> None:
        k = call.kernel
        if k not in self.ctx.sizes:
            raise ValueError(f"{self.f.name}: no kernel {k!r}")
        if k in self.called:
            raise ValueError(f"{self.f.name}: {k} is called twice")
        n_in, n_out = self.ctx.sizes[k]
        self.emit(f"double k_{k}_in[{n_in}], k_{k}_out[{n_out}];")
        depth = 1
        if call.when is not None:
            self.emit(f"if (a_{call.when}) {{")
            depth = 2
        at = 0
        for source in call.inputs:
            pointer, values, n = self.resolve(source)
            if values is not None:
                for j, v in enumerate(values):
                    self.emit(f"k_{k}_in[{at + j}] = {v};", depth)
            elif n == 1:
                self.emit(f"k_{k}_in[{at}] = ({pointer})[0];", depth)
            else:
                self.emit(f"memcpy(k_{k}_in + {at}, {pointer}, {n} * sizeof(double));", depth)
            at += n
        if at != n_in:
            raise ValueError(f"{self.f.name}: the inputs of {k} are {at} doubles, not {n_in}")
        self.emit(f"{k}(k_{k}_in, k_{k}_out);", depth)
        self.called.add(k)
        for buffer, offset, source in call.stores:
            _, p = self.param(buffer)
            if not (isinstance(p, b.Buffer) and p.writable):
                raise ValueError(f"{self.f.name}: {buffer} is not a writable buffer")
            pointer, values, n = self.resolve(source)
            if p.size is not None and offset + n > p.size:
                raise ValueError(f"{self.f.name}: a store beyond the {p.size} doubles of {buffer}")
            self.emit(f"memcpy({self.buffer(buffer)} + {offset}, {pointer}, {n} * sizeof(double));", depth)
        if call.when is not None:
            self.emit("}")


def _module_text(ctx: Context, methods: list[str]) -> str:
    ext = ctx.ext
    rows = "".join(f'    {{"{m}", (PyCFunction)(void (*)(void))py_{m}, METH_FASTCALL, {m}_doc}},\n' for m in methods)
    init = ""
    if ctx.names:
        init = (f"    for (int i = 0; i < {len(ctx.names)}; i++) {{\n"
                "        if (names[i] == NULL && (names[i] = PyUnicode_InternFromString(name_text[i])) == NULL)\n"
                "            return NULL;\n    }\n")
    doc = ext.doc or f"The compiled kernels of {ext.what} (generated by python -m firmware_py.codegen)."
    return (f"static PyMethodDef methods[] = {{\n{rows}    {{NULL, NULL, 0, NULL}},\n}};\n\n"
            f"static struct PyModuleDef module = {{\n    PyModuleDef_HEAD_INIT, \"{ext.module}\",\n"
            f"    {c_string(doc)}, -1, methods, NULL, NULL, NULL, NULL,\n}};\n\n"
            f"PyMODINIT_FUNC PyInit_{ext.module.rsplit('.', 1)[-1]}(void)\n{{\n{init}"
            "    PyObject *m = PyModule_Create(&module);\n"
            "    if (m != NULL && PyModule_AddStringConstant(m, \"source_digest\", SOURCE_DIGEST) < 0)\n"
            "        Py_CLEAR(m);\n    return m;\n}\n")


def _records_text(ctx: Context) -> str:
    parts = []
    for i, cls in enumerate(ctx.records):
        fields = b.record_fields(cls)
        parts.append(f"static const char *const record_{i}_fields[{len(fields)}] = {{"
                     + ", ".join(f'"{f}"' for f in fields) + "};")
        parts.append(f"static Py_ssize_t record_{i}_offset[{len(fields)}];")
        parts.append(f"static Record record_{i} = {{record_{i}_fields, {len(fields)}, NULL, record_{i}_offset, 0}};")
    return "\n".join(parts) + "\n"


def _bind_text(ctx: Context) -> str:
    names = [cls.__name__ for cls in ctx.records]
    signature = "bind(" + ", ".join(f"{n.lower()}_cls, {n.lower()}_direct" for n in names) + ")"
    doc = (f"{signature} -> tuple of bool\n\nMake the functions build instances of these classes, with the fields "
           f"of {', '.join(names)}\nin order. With *_direct true and every field a writable slot, a new "
           "instance's slots are filled\nhere (what the generated __init__ of a plain slotted dataclass does); "
           "otherwise the class is\ncalled. Returns whether each is filled directly.")
    n = 2 * len(names)
    body = [f"    if (nargs != {n}) {{",
            f'        PyErr_Format(PyExc_TypeError, "{signature} takes {n} arguments (%zd given)", nargs);',
            "        return NULL;", "    }", f"    PyObject *direct[{len(names)}];"]
    for i in range(len(names)):
        body += [f"    int d{i} = bind_record(&record_{i}, args[{2 * i}], args[{2 * i + 1}]);",
                 f"    if (d{i} < 0)", "        return NULL;", f"    direct[{i}] = PyBool_FromLong(d{i});"]
    body.append(f"    return pack(direct, {len(names)});")
    ctx.helpers.add("pack")
    return (f"PyDoc_STRVAR(bind_doc,\n{c_string(doc)});\n\n"
            "static PyObject *py_bind(PyObject *Py_UNUSED(self), PyObject *const *args, Py_ssize_t nargs)\n{\n"
            + "\n".join(body) + "\n}\n")


def generate(ext: b.Extension) -> str:
    """The C source of ``ext``, its digest in it."""
    traced = {k.name: trace(k.function, k.n_inputs) for k in ext.kernels}
    ctx = Context(ext, {k.name: (k.n_inputs, traced[k.name][1]) for k in ext.kernels})
    functions, methods = [], []
    for f in ext.functions:
        if isinstance(f.loop, b.Steps):
            functions.append(emit_steps(ctx, f))
        elif isinstance(f.loop, b.Drain):
            functions.append(emit_drain(ctx, f))
        else:
            functions.append(FunctionWriter(ctx, f).write())
        methods.append(f.name)
    if ctx.records:
        functions.append(_bind_text(ctx))
        methods.append("bind")
    histories = sorted(h for h in ctx.helpers if isinstance(h, tuple))
    plain = {h for h in ctx.helpers if isinstance(h, str)}
    kernel_text = []
    for k in ext.kernels:
        lines, n_out = traced[k.name]
        if any("float32_round(" in line for line in lines):
            plain.add("float32_round")
        kernel_text += [f"#define {k.name.upper()}_IN {k.n_inputs}", f"#define {k.name.upper()}_OUT {n_out}",
                        f"static void {k.name}(const double *restrict in, double *restrict out)", "{",
                        *("    " + line for line in lines), "}", ""]
    history_text = [emit_history(ctx, blend, plain) for _, blend in histories]
    header = "/* " + "\n * ".join(ext.header.strip().splitlines()) + " */"
    includes = ["#define PY_SSIZE_T_CLEAN", "#include <Python.h>"]
    if "records" in plain:
        includes.append("#include <structmember.h>")
    includes += ["#include <math.h>", "#include <string.h>"]
    names = []
    if ctx.names:
        names = [f"static PyObject *names[{len(ctx.names)}];  /* attribute names, interned at import */",
                 f"static const char *const name_text[{len(ctx.names)}] = {{"
                 + ", ".join(f'"{n}"' for n in ctx.names) + "};", ""]
    parts = [header, "", *includes, "", _DIGEST_LINE.format(DIGEST_PLACEHOLDER), "", *names,
             helper_text(plain), *kernel_text, *history_text, *([_records_text(ctx)] if ctx.records else []),
             *functions, _module_text(ctx, methods)]
    text = "\n".join(parts).rstrip() + "\n"
    return text.replace(_DIGEST_LINE.format(DIGEST_PLACEHOLDER), _DIGEST_LINE.format(source_digest(text)), 1)
