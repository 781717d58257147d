/* The sim link's MAVLink 2 framing in C: firmware_py.interface.framing.Packer.pack and the
 * fast path of firmware_py.interface.framing.DatagramParser.parse.
 *
 * The message layouts are the dialect's (pymavlink's struct formats), handed over once by
 * init(). pack() gives the bytes Packer's Python code gives; parse() takes a datagram only
 * when every frame in it is what the fast path takes (unsigned MAVLink 2, from the peer, an
 * accepted message id, the CRC right) and returns None otherwise, so that the Python code
 * applies the general checks and counts the bad input. Anything pack() cannot convert
 * exactly as struct would (an unusual value type, an out-of-range value) raises, and the
 * caller repeats the work in Python, which gives struct's result or error.
 *
 * Hand-written, not generated. Change CODEC_VERSION with any change to this file: the framing
 * uses a build only if its version string appears here (an old build runs the Python code).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#define CODEC_VERSION "mmc-framing-codec-2"
#define MAGIC_V2 0xFD
#define HEADER_LEN 10
#define MAX_PAYLOAD 255

typedef struct {
    char code;      /* struct code: b B h H i I q Q f d s */
    int count;      /* array length (for s: the byte count, one value) */
} Field;

typedef struct {
    long id;
    PyObject *id_obj;  /* the id as a Python int */
    int size;          /* payload size */
    int crc_extra;
    int n_fields;
    int n_values;      /* values in the wire tuple */
    Field *fields;
} Layout;

static Layout *layouts;  /* sorted by id */
static Py_ssize_t n_layouts;

static uint16_t crc_accumulate(const uint8_t *data, Py_ssize_t n, uint16_t crc)
{
    for (Py_ssize_t i = 0; i < n; i++) {
        uint8_t tmp = data[i] ^ (uint8_t)(crc & 0xFF);
        tmp ^= (uint8_t)(tmp << 4);
        crc = (uint16_t)((crc >> 8) ^ ((uint16_t)tmp << 8) ^ ((uint16_t)tmp << 3) ^ (tmp >> 4));
    }
    return crc;
}

static const Layout *find_layout(long id)
{
    Py_ssize_t lo = 0, hi = n_layouts - 1;
    while (lo <= hi) {
        Py_ssize_t mid = (lo + hi) / 2;
        if (layouts[mid].id == id)
            return &layouts[mid];
        if (layouts[mid].id < id)
            lo = mid + 1;
        else
            hi = mid - 1;
    }
    return NULL;
}

static int code_size(char code)
{
    switch (code) {
    case 'b': case 'B': case 's': return 1;
    case 'h': case 'H': return 2;
    case 'i': case 'I': case 'f': return 4;
    case 'q': case 'Q': case 'd': return 8;
    default: return 0;
    }
}

static void free_layouts(void)
{
    for (Py_ssize_t i = 0; i < n_layouts; i++) {
        Py_XDECREF(layouts[i].id_obj);
        PyMem_Free(layouts[i].fields);
    }
    PyMem_Free(layouts);
    layouts = NULL;
    n_layouts = 0;
}

static int compare_layouts(const void *a, const void *b)
{
    long x = ((const Layout *)a)->id, y = ((const Layout *)b)->id;
    return (x > y) - (x < y);
}

/* Parse a struct format such as "<QffI20sB" into fields; returns -1 with an exception set. */
static int parse_format(const char *fmt, Layout *layout)
{
    if (fmt[0] != '<') {
        PyErr_Format(PyExc_ValueError, "init: format %s is not little-endian standard", fmt);
        return -1;
    }
    Py_ssize_t len = (Py_ssize_t)strlen(fmt);
    layout->fields = PyMem_Calloc(len > 0 ? len : 1, sizeof(Field));
    if (layout->fields == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    int n = 0, size = 0, values = 0;
    for (const char *p = fmt + 1; *p; ) {
        int count = 0, digits = 0;
        while (*p >= '0' && *p <= '9') {
            count = count * 10 + (*p++ - '0');
            digits = 1;
            if (count > 4096)
                break;
        }
        if (!digits)
            count = 1;
        char code = *p ? *p++ : 0;
        int width = code_size(code);
        if (width == 0 || count < 1 || count > 4096) {
            PyErr_Format(PyExc_ValueError, "init: unsupported format %s", fmt);
            return -1;
        }
        layout->fields[n].code = code;
        layout->fields[n].count = count;
        n++;
        size += width * count;
        values += code == 's' ? 1 : count;
    }
    if (size > MAX_PAYLOAD) {
        PyErr_Format(PyExc_ValueError, "init: format %s is longer than a MAVLink payload", fmt);
        return -1;
    }
    layout->n_fields = n;
    layout->size = size;
    layout->n_values = values;
    return 0;
}

PyDoc_STRVAR(init_doc,
"init(table) -> int\n\n"
"Take the dialect's layouts: table maps message id -> (struct format, CRC extra byte).\n"
"Returns the number of layouts.");

static PyObject *py_init(PyObject *self, PyObject *table)
{
    if (!PyDict_Check(table)) {
        PyErr_SetString(PyExc_TypeError, "init: table must be a dict");
        return NULL;
    }
    free_layouts();
    Py_ssize_t n = PyDict_Size(table);
    layouts = PyMem_Calloc(n > 0 ? n : 1, sizeof(Layout));
    if (layouts == NULL)
        return PyErr_NoMemory();
    PyObject *key, *value;
    Py_ssize_t pos = 0;
    while (PyDict_Next(table, &pos, &key, &value)) {
        Layout *layout = &layouts[n_layouts++];
        layout->id = PyLong_AsLong(key);
        if (layout->id == -1 && PyErr_Occurred())
            goto fail;
        if (layout->id < 0 || layout->id > 0xFFFFFF) {
            PyErr_SetString(PyExc_ValueError, "init: message id out of range");
            goto fail;
        }
        layout->id_obj = Py_NewRef(key);
        const char *fmt;
        int extra;
        if (!PyArg_ParseTuple(value, "si", &fmt, &extra))
            goto fail;
        layout->crc_extra = extra & 0xFF;
        if (parse_format(fmt, layout) < 0)
            goto fail;
    }
    qsort(layouts, n_layouts, sizeof(Layout), compare_layouts);
    return PyLong_FromSsize_t(n_layouts);
fail:
    free_layouts();
    return NULL;
}

/* Write one value of a field to out; -1 with an exception set if it is not packed exactly
 * as struct would pack it here (the caller then lets struct do it). */
static int put_value(char code, PyObject *v, uint8_t *out)
{
    if (code == 'f' || code == 'd') {
        double x;
        if (PyFloat_Check(v))
            x = PyFloat_AS_DOUBLE(v);
        else if (PyLong_CheckExact(v)) {
            x = PyLong_AsDouble(v);
            if (x == -1.0 && PyErr_Occurred())
                return -1;
        } else {
            PyErr_SetString(PyExc_TypeError, "not a float");
            return -1;
        }
        if (code == 'd') {
            memcpy(out, &x, 8);
            return 0;
        }
        float y = (float)x;
        if (isinf(y) && !isinf(x)) {
            PyErr_SetString(PyExc_OverflowError, "float too large to pack with f format");
            return -1;
        }
        memcpy(out, &y, 4);
        return 0;
    }
    if (!PyLong_Check(v)) {
        PyErr_SetString(PyExc_TypeError, "not an integer");
        return -1;
    }
    if (code == 'Q') {
        unsigned long long u = PyLong_AsUnsignedLongLong(v);
        if (u == (unsigned long long)-1 && PyErr_Occurred())
            return -1;
        memcpy(out, &u, 8);
        return 0;
    }
    long long x = PyLong_AsLongLong(v);
    if (x == -1 && PyErr_Occurred())
        return -1;
    long long lo, hi;
    switch (code) {
    case 'b': lo = -128; hi = 127; break;
    case 'B': lo = 0; hi = 255; break;
    case 'h': lo = -32768; hi = 32767; break;
    case 'H': lo = 0; hi = 65535; break;
    case 'i': lo = INT32_MIN; hi = INT32_MAX; break;
    case 'I': lo = 0; hi = UINT32_MAX; break;
    default: lo = INT64_MIN; hi = INT64_MAX; break;  /* q */
    }
    if (x < lo || x > hi) {
        PyErr_SetString(PyExc_OverflowError, "integer out of range");
        return -1;
    }
    switch (code_size(code)) {
    case 1: { uint8_t b = (uint8_t)x; memcpy(out, &b, 1); break; }
    case 2: { uint16_t h = (uint16_t)x; memcpy(out, &h, 2); break; }
    case 4: { uint32_t i = (uint32_t)x; memcpy(out, &i, 4); break; }
    default: memcpy(out, &x, 8); break;
    }
    return 0;
}

/* The payload of one message (size bytes, zero-filled first); -1 with an exception set. */
static int put_payload(const Layout *layout, PyObject *values, uint8_t *out)
{
    if (!PyTuple_Check(values) || PyTuple_GET_SIZE(values) != layout->n_values) {
        PyErr_SetString(PyExc_ValueError, "wrong number of values");
        return -1;
    }
    PyObject **items = &PyTuple_GET_ITEM(values, 0);
    Py_ssize_t k = 0;
    uint8_t *at = out;
    for (int f = 0; f < layout->n_fields; f++) {
        char code = layout->fields[f].code;
        int count = layout->fields[f].count;
        if (code == 's') {
            PyObject *v = items[k++];
            if (!PyBytes_CheckExact(v)) {
                PyErr_SetString(PyExc_TypeError, "not bytes");
                return -1;
            }
            Py_ssize_t n = PyBytes_GET_SIZE(v);
            memcpy(at, PyBytes_AS_STRING(v), n < count ? n : count);
            at += count;
            continue;
        }
        int width = code_size(code);
        for (int i = 0; i < count; i++, at += width) {
            if (put_value(code, items[k++], at) < 0)
                return -1;
        }
    }
    return 0;
}

PyDoc_STRVAR(pack_doc,
"pack(system, component, seq, messages) -> (bytes, seq)\n\n"
"Frame messages, a sequence of (message id, wire values), into one datagram of unsigned\n"
"MAVLink 2 frames (trailing zeros of each payload cut) numbered from seq; returns it and\n"
"the next sequence number. Raises on anything it does not pack as struct would.");

static PyObject *py_pack(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "pack(system, component, seq, messages)");
        return NULL;
    }
    long system = PyLong_AsLong(args[0]), component = PyLong_AsLong(args[1]), seq = PyLong_AsLong(args[2]);
    if (PyErr_Occurred())
        return NULL;
    PyObject *messages = PySequence_Fast(args[3], "pack: messages must be a sequence");
    if (messages == NULL)
        return NULL;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(messages);
    PyObject **items = PySequence_Fast_ITEMS(messages);
    PyObject *result = PyBytes_FromStringAndSize(NULL, n * (HEADER_LEN + MAX_PAYLOAD + 2));
    if (result == NULL) {
        Py_DECREF(messages);
        return NULL;
    }
    uint8_t *out = (uint8_t *)PyBytes_AS_STRING(result);
    Py_ssize_t used = 0;
    for (Py_ssize_t m = 0; m < n; m++) {
        PyObject *item = items[m];
        if (!PyTuple_Check(item) || PyTuple_GET_SIZE(item) != 2) {
            PyErr_SetString(PyExc_TypeError, "pack: a message is (message id, values)");
            goto fail;
        }
        long id = PyLong_AsLong(PyTuple_GET_ITEM(item, 0));
        if (id == -1 && PyErr_Occurred())
            goto fail;
        const Layout *layout = find_layout(id);
        if (layout == NULL) {
            PyErr_Format(PyExc_KeyError, "%ld", id);
            goto fail;
        }
        uint8_t *frame = out + used, *payload = frame + HEADER_LEN;
        memset(payload, 0, layout->size);
        if (put_payload(layout, PyTuple_GET_ITEM(item, 1), payload) < 0)
            goto fail;
        int len = layout->size;
        while (len > 1 && payload[len - 1] == 0)
            len--;
        seq &= 0xFF;
        frame[0] = MAGIC_V2;
        frame[1] = (uint8_t)len;
        frame[2] = 0;
        frame[3] = 0;
        frame[4] = (uint8_t)seq;
        frame[5] = (uint8_t)system;
        frame[6] = (uint8_t)component;
        frame[7] = (uint8_t)(id & 0xFF);
        frame[8] = (uint8_t)((id >> 8) & 0xFF);
        frame[9] = (uint8_t)(id >> 16);
        uint16_t crc = crc_accumulate(frame + 1, HEADER_LEN - 1 + len, 0xFFFF);
        uint8_t extra = (uint8_t)layout->crc_extra;
        crc = crc_accumulate(&extra, 1, crc);
        payload[len] = (uint8_t)(crc & 0xFF);
        payload[len + 1] = (uint8_t)(crc >> 8);
        used += HEADER_LEN + len + 2;
        seq = (seq + 1) & 0xFF;
    }
    Py_DECREF(messages);
    if (_PyBytes_Resize(&result, used) < 0)
        return NULL;
    PyObject *next = PyLong_FromLong(seq);
    if (next == NULL) {
        Py_DECREF(result);
        return NULL;
    }
    PyObject *pair = PyTuple_Pack(2, result, next);
    Py_DECREF(result);
    Py_DECREF(next);
    return pair;
fail:
    Py_DECREF(messages);
    Py_DECREF(result);
    return NULL;
}

/* The wire values of one payload (zero-extended to the layout's size). */
static PyObject *get_values(const Layout *layout, const uint8_t *data, int len)
{
    uint8_t payload[MAX_PAYLOAD + 1];
    memset(payload, 0, sizeof payload);
    memcpy(payload, data, len < layout->size ? len : layout->size);
    PyObject *values = PyTuple_New(layout->n_values);
    if (values == NULL)
        return NULL;
    Py_ssize_t k = 0;
    const uint8_t *at = payload;
    for (int f = 0; f < layout->n_fields; f++) {
        char code = layout->fields[f].code;
        int count = layout->fields[f].count;
        if (code == 's') {
            PyObject *v = PyBytes_FromStringAndSize((const char *)at, count);
            if (v == NULL)
                goto fail;
            PyTuple_SET_ITEM(values, k++, v);
            at += count;
            continue;
        }
        int width = code_size(code);
        for (int i = 0; i < count; i++, at += width) {
            PyObject *v;
            switch (code) {
            case 'f': { float y; memcpy(&y, at, 4); v = PyFloat_FromDouble(y); break; }
            case 'd': { double y; memcpy(&y, at, 8); v = PyFloat_FromDouble(y); break; }
            case 'b': v = PyLong_FromLong((int8_t)at[0]); break;
            case 'B': v = PyLong_FromLong(at[0]); break;
            case 'h': { int16_t y; memcpy(&y, at, 2); v = PyLong_FromLong(y); break; }
            case 'H': { uint16_t y; memcpy(&y, at, 2); v = PyLong_FromLong(y); break; }
            case 'i': { int32_t y; memcpy(&y, at, 4); v = PyLong_FromLong(y); break; }
            case 'I': { uint32_t y; memcpy(&y, at, 4); v = PyLong_FromUnsignedLong(y); break; }
            case 'q': { int64_t y; memcpy(&y, at, 8); v = PyLong_FromLongLong(y); break; }
            default: { uint64_t y; memcpy(&y, at, 8); v = PyLong_FromUnsignedLongLong(y); break; }
            }
            if (v == NULL)
                goto fail;
            PyTuple_SET_ITEM(values, k++, v);
        }
    }
    return values;
fail:
    Py_DECREF(values);
    return NULL;
}

PyDoc_STRVAR(parse_doc,
"parse(data, system, component, accepted) -> list or None\n\n"
"The messages of a datagram as [(message id, wire values)] if every frame in it is an\n"
"unsigned MAVLink 2 frame from (system, component) with a message id in the set accepted\n"
"and a correct CRC; None otherwise (the caller then applies the general checks).");

static PyObject *py_parse(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 4 || !PyBytes_Check(args[0]) || !PyAnySet_Check(args[3])) {
        PyErr_SetString(PyExc_TypeError, "parse(data: bytes, system, component, accepted: set)");
        return NULL;
    }
    long system = PyLong_AsLong(args[1]), component = PyLong_AsLong(args[2]);
    if (PyErr_Occurred())
        return NULL;
    const uint8_t *data = (const uint8_t *)PyBytes_AS_STRING(args[0]);
    Py_ssize_t end = PyBytes_GET_SIZE(args[0]);
    PyObject *out = PyList_New(0);
    if (out == NULL)
        return NULL;
    Py_ssize_t pos = 0;
    while (pos < end) {
        if (pos + HEADER_LEN > end || data[pos] != MAGIC_V2 || data[pos + 2] != 0 || data[pos + 5] != system
                || data[pos + 6] != component)
            goto other;
        long id = data[pos + 7] | (long)data[pos + 8] << 8 | (long)data[pos + 9] << 16;
        const Layout *layout = find_layout(id);
        if (layout == NULL)
            goto other;
        int accepted = PySet_Contains(args[3], layout->id_obj);
        if (accepted < 0) {
            Py_DECREF(out);
            return NULL;
        }
        int len = data[pos + 1];
        Py_ssize_t crc_at = pos + HEADER_LEN + len;
        if (!accepted || crc_at + 2 > end)
            goto other;
        uint8_t extra = (uint8_t)layout->crc_extra;
        uint16_t crc = crc_accumulate(&extra, 1, crc_accumulate(data + pos + 1, HEADER_LEN - 1 + len, 0xFFFF));
        if (crc != (data[crc_at] | data[crc_at + 1] << 8))
            goto other;
        PyObject *values = get_values(layout, data + pos + HEADER_LEN, len);
        PyObject *pair = values != NULL ? PyTuple_Pack(2, layout->id_obj, values) : NULL;
        Py_XDECREF(values);
        if (pair == NULL || PyList_Append(out, pair) < 0) {
            Py_XDECREF(pair);
            Py_DECREF(out);
            return NULL;
        }
        Py_DECREF(pair);
        pos = crc_at + 2;
    }
    return out;
other:
    Py_DECREF(out);
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"init", (PyCFunction)py_init, METH_O, init_doc},
    {"pack", (PyCFunction)(void (*)(void))py_pack, METH_FASTCALL, pack_doc},
    {"parse", (PyCFunction)(void (*)(void))py_parse, METH_FASTCALL, parse_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "firmware_py.interface._framing_native", "The sim link's MAVLink 2 framing in C (see firmware_py.interface.framing).", -1,
    methods,
};

PyMODINIT_FUNC PyInit__framing_native(void)
{
    PyObject *m = PyModule_Create(&module);
    if (m != NULL && PyModule_AddStringConstant(m, "codec_version", CODEC_VERSION) < 0)
        Py_CLEAR(m);
    return m;
}
