"""The C of the looping binding shapes: :class:`~.bindings.Steps`, :class:`~.bindings.Drain` and
:class:`~.bindings.HistoryLookup` (see :mod:`.emit` for the plain functions)."""

from __future__ import annotations

from . import bindings as b

__all__ = ["GIL_RELEASE_STEPS", "emit_drain", "emit_history", "emit_steps"]

#: Kernel steps (vehicles x count) from which a looping binding lets other threads run: one
#: vehicle's frame (4 steps, a few microseconds) keeps the GIL, since handing it to a waiting
#: thread (a Dask worker's event loop) and taking it back cost more than the frame itself.
GIL_RELEASE_STEPS = 256


def _params(f: b.Function) -> dict:
    return {p.name: i for i, p in enumerate(f.params)}


def _head(f: b.Function, body: str) -> str:
    from .emit import c_string

    signature = f.doc.split("\n", 1)[0].split(" -> ")[0]
    n = len(f.params)
    return (f"PyDoc_STRVAR({f.name}_doc,\n{c_string(f.doc)});\n\n"
            f"static PyObject *py_{f.name}(PyObject *Py_UNUSED(self), PyObject *const *args, Py_ssize_t nargs)\n{{\n"
            f"    if (nargs != {n}) {{\n"
            f'        PyErr_Format(PyExc_TypeError, "{signature} takes {n} arguments (%zd given)", nargs);\n'
            "        return NULL;\n    }\n" + body + "}\n")


def emit_steps(ctx, f: b.Function) -> str:
    """Rows of vehicles times steps, with the finite check (the plant's ``run``)."""
    s: b.Steps = f.loop
    i = _params(f)
    k = s.kernel
    n_in, n_out = ctx.sizes[k]
    nc, ns, nrow, nv = s.consts_size, s.carried, s.state_size, s.varying_size
    if n_in != nc + ns + nv or n_out != nrow:
        raise ValueError(f"{f.name}: {k} takes {n_in} inputs and gives {n_out} outputs, not {nc + ns + nv} and {nrow}")
    ctx.helpers.update({"get_doubles", "get_integer", "all_finite"})
    name = f.name
    body = f"""    long long count;
    if (get_integer(args[{i[s.count]}], &count, "{name}", "{s.count}") < 0)
        return NULL;
    Py_buffer cb = {{0}}, sb = {{0}}, vb = {{0}};
    long long done = -1;
    if (get_doubles(args[{i[s.consts]}], &cb, 0, -1, "{name}", "{s.consts}") < 0
            || get_doubles(args[{i[s.state]}], &sb, 1, -1, "{name}", "{s.state}") < 0
            || get_doubles(args[{i[s.varying]}], &vb, 0, -1, "{name}", "{s.varying}") < 0)
        goto release;
    Py_ssize_t vehicles = cb.len / (8 * {nc});
    Py_ssize_t nvar = vb.len / 8;
    if (count < 0 || cb.len != vehicles * 8 * {nc} || sb.len != vehicles * 8 * {nrow}
            || (nvar != {nv} && nvar != count * {nv})) {{
        PyErr_SetString(PyExc_ValueError,
                        "{name}: buffer sizes do not match ({s.consts}, {s.state}, {s.varying}, {s.count})");
        goto release;
    }}
    done = count;
    const double *consts = cb.buf, *varying = vb.buf;
    double *state = sb.buf;
    Py_ssize_t stride = nvar == {nv} ? 0 : {nv};
    double in[{n_in}], out[{n_out}];
    /* Other threads get the GIL only for a long loop (a batch of vehicles): a vehicle's frame of
       a few steps would pay a hand-over to a waiting thread (an event loop) on every call. */
    PyThreadState *unlocked = vehicles * count >= {GIL_RELEASE_STEPS} ? PyEval_SaveThread() : NULL;
    for (Py_ssize_t v = 0; v < vehicles; v++) {{
        double *row = state + v * {nrow};
        memcpy(in, consts + v * {nc}, {nc} * sizeof(double));
        memcpy(in + {nc}, row, {ns} * sizeof(double));
        for (long long i = 0; i < count; i++) {{
            memcpy(in + {nc + ns}, varying + i * stride, {nv} * sizeof(double));
            {k}(in, out);
            if (!all_finite(out, {n_out})) {{
                if (i < done)
                    done = i;
                break;
            }}
            memcpy(in + {nc}, out, {ns} * sizeof(double));
            memcpy(row, out, {n_out} * sizeof(double));
        }}
    }}
    if (unlocked != NULL)
        PyEval_RestoreThread(unlocked);
release:
    PyBuffer_Release(&cb);
    PyBuffer_Release(&sb);
    PyBuffer_Release(&vb);
    return done < 0 ? NULL : PyLong_FromLongLong(done);
"""
    return _head(f, body)


def emit_drain(ctx, f: b.Function) -> str:
    """The leading items of a queue through a kernel, removed as they run (the estimator's ``advance``)."""
    d: b.Drain = f.loop
    i = _params(f)
    k = d.kernel
    n_in, n_out = ctx.sizes[k]
    lo, hi = d.numbers
    ns, nm = d.state_size, d.marker_size
    if n_in != ns + (hi - lo) + 1 + 2 * nm:
        raise ValueError(f"{f.name}: {k} takes {n_in} inputs, not {ns + (hi - lo) + 1 + 2 * nm}")
    ctx.helpers.update({"get_doubles", "get_integer", "get_number", "get_values"})
    name = f.name
    pairs = "\n".join(f"        in[{ns + hi - lo + 1 + 2 * j}] = now[{j}];\n"
                      f"        in[{ns + hi - lo + 2 + 2 * j}] = then[{j}];" for j in range(nm))
    body = f"""    long long limit, next_limit = 0;
    if (get_integer(args[{i[d.limit]}], &limit, "{name}", "{d.limit}") < 0)
        return NULL;
    int has_next = args[{i[d.next_limit]}] != Py_None;
    if (has_next && get_integer(args[{i[d.next_limit]}], &next_limit, "{name}", "{d.next_limit}") < 0)
        return NULL;
    PyObject *queue = args[{i[d.queue]}], *marker = args[{i[d.marker]}];
    double now[{nm}];
    if (get_values(marker, now, {nm}, "{name}", "{d.marker}") < 0)
        return NULL;
    Py_buffer sb;
    if (get_doubles(args[{i[d.state]}], &sb, 1, {ns}, "{name}", "{d.state}") < 0)
        return NULL;
    double *s = sb.buf, in[{n_in}], out[{n_out}];
    PyObject *last = NULL;
    for (;;) {{
        Py_ssize_t n = PySequence_Size(queue);
        if (n <= 0)
            break;
        PyObject *item = PySequence_GetItem(queue, 0);
        if (item == NULL)
            break;
        if (!PyTuple_Check(item) || PyTuple_GET_SIZE(item) != {d.item_size}) {{
            Py_DECREF(item);
            PyErr_SetString(PyExc_TypeError, "{name}: {d.queue} must hold tuples of {d.item_size}");
            break;
        }}
        PyObject *time = PyTuple_GET_ITEM(item, {d.time_index});
        long long t;
        if (get_integer(time, &t, "{name}", "an item's time") < 0 || t > limit || (has_next && next_limit < t)) {{
            Py_DECREF(item);
            break;
        }}
        int bad = 0;
        for (int j = 0; j < {hi - lo} && !bad; j++)
            bad = get_number(PyTuple_GET_ITEM(item, {lo} + j), in + {ns} + j, "{name}", "an item's number") < 0;
        PyObject *m = PyTuple_GET_ITEM(item, {d.marker_index});
        double then[{nm}];
        if (bad || get_values(m, then, {nm}, "{name}", "an item's {d.marker}") < 0) {{
            Py_DECREF(item);
            break;
        }}
        in[{ns + hi - lo}] = m != marker ? 1.0 : 0.0;
{pairs}
        memcpy(in, s, {ns} * sizeof(double));
        {k}(in, out);
        memcpy(s + {d.store_at}, out, {n_out} * sizeof(double));
        Py_INCREF(time);
        Py_XSETREF(last, time);
        Py_DECREF(item);
        if (PySequence_DelItem(queue, 0) < 0)
            break;
    }}
    PyBuffer_Release(&sb);
    if (PyErr_Occurred()) {{
        Py_XDECREF(last);
        return NULL;
    }}
    if (last == NULL)
        Py_RETURN_NONE;
    return last;
"""
    if d.store_at + n_out > ns:
        raise ValueError(f"{f.name}: {k}'s outputs do not fit the state from {d.store_at}")
    return _head(f, body)


def emit_history(ctx, blend: str, helpers: set) -> str:
    """``history_lookup_BLEND``: an attitude of a time-ordered history of ``(t, q, c)``, carried to ``corr``."""
    n_in, n_out = ctx.sizes[blend]
    if (n_in, n_out) != (24, 4):
        raise ValueError(f"{blend} must take 24 inputs and give 4 outputs (see HistoryLookup)")
    helpers.update({"get_integer", "get_values"})
    return f"""/* Entry i of the history: (t, q, c), q and c into x[0 .. 3] and x[4 .. 7] (if x), c's object in *c. */
static int history_entry_{blend}(PyObject *hist, Py_ssize_t i, long long *t, double *x, PyObject **c)
{{
    PyObject *e = PySequence_GetItem(hist, i);
    if (e == NULL)
        return -1;
    int rc = -1;
    if (!PyTuple_Check(e) || PyTuple_GET_SIZE(e) != 3) {{
        PyErr_SetString(PyExc_TypeError, "history entries must be tuples (t, q, c)");
        goto done;
    }}
    if (get_integer(PyTuple_GET_ITEM(e, 0), t, "history", "an entry's time") < 0)
        goto done;
    if (x != NULL) {{
        PyObject *q = PyTuple_GET_ITEM(e, 1), *c = PyTuple_GET_ITEM(e, 2);
        if (!PyTuple_Check(q) || PyTuple_GET_SIZE(q) != 4 || !PyTuple_Check(c) || PyTuple_GET_SIZE(c) != 4) {{
            PyErr_SetString(PyExc_TypeError, "history entries must hold q and c as tuples of four numbers");
            goto done;
        }}
        if (get_values(q, x, 4, "history", "an entry's q") < 0
                || get_values(c, x + 4, 4, "history", "an entry's c") < 0)
            goto done;
    }}
    if (c != NULL)
        *c = PyTuple_GET_ITEM(e, 2);  /* borrowed: the history holds the entry */
    rc = 0;
done:
    Py_DECREF(e);
    return rc;
}}

/* The attitude at t_us from the history, carried forward to corr (whose numbers are corr_x), into q:
 * 1; 0 if before the history; -1 on error. *same is the entry's q (borrowed) when that is the answer as it is. */
static int history_lookup_{blend}(PyObject *hist, long long t_us, PyObject *corr, const double *corr_x, double *q,
                                  PyObject **same)
{{
    *same = NULL;
    Py_ssize_t n = PySequence_Size(hist);
    if (n < 0)
        return -1;
    long long t0, t1;
    if (n == 0)
        return 0;
    if (history_entry_{blend}(hist, 0, &t0, NULL, NULL) < 0)
        return -1;
    if (t_us < t0)
        return 0;
    Py_ssize_t i = n - 1;
    for (;;) {{
        if (history_entry_{blend}(hist, i, &t0, NULL, NULL) < 0)
            return -1;
        if (i == 0 || t0 <= t_us)
            break;
        i--;
    }}
    double in[24];
    PyObject *c0, *c1;
    if (history_entry_{blend}(hist, i, &t0, in, &c0) < 0)
        return -1;
    memcpy(in + 16, corr_x, 4 * sizeof(double));
    if (t0 < t_us && i + 1 < n) {{
        if (history_entry_{blend}(hist, i + 1, &t1, in + 8, &c1) < 0)
            return -1;
        in[20] = (double)(t_us - t0) / (double)(t1 - t0);
        in[21] = 1.0;
        in[22] = c1 != c0 ? 1.0 : 0.0;
    }} else {{
        if (c0 == corr) {{
            PyObject *e = PySequence_GetItem(hist, i);
            if (e == NULL)
                return -1;
            *same = PyTuple_GET_ITEM(e, 1);  /* borrowed: the history holds the entry */
            Py_DECREF(e);
            memcpy(q, in, 4 * sizeof(double));
            return 1;
        }}
        memcpy(in + 8, in, 8 * sizeof(double));
        in[20] = in[21] = in[22] = 0.0;
    }}
    in[23] = c0 != corr ? 1.0 : 0.0;
    {blend}(in, q);
    return 1;
}}
"""
