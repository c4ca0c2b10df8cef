/* FastMessage's encode and decode (hil.core.protocol) compiled: the plain DBC layouts every frame
 * of a run is encoded to or decoded from (little-endian integer signals, identity or linear
 * scaling, at most 8 bytes).
 *
 * A Layout holds each signal's (name, start bit, length, signed, kind, scale, offset, raw range,
 * physical range with cantools' tolerance). It computes what FastMessage's Python loop computes,
 * with Python's semantics: round() to even (rint), (value - offset) / scale, an int value compared
 * and scaled as Python compares and converts it. Wherever that loop hands the message to cantools
 * (a value that is not a number, out of range) it returns None and FastMessage hands it on, and
 * it does the same for the cases the loop would get wrong or slowly (a value that is not finite,
 * an int beyond 2^53), so bytes, values and errors stay cantools' own (tests/test_fast_codec.py
 * checks that against cantools with hypothesis).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>

#include "../_ccapi.h"

#define MAX_SIGNALS 64
#define EXACT_INT (9007199254740992.0) /* 2^53: every int below converts to a double exactly */

typedef struct {
    PyObject *name;                     /* str */
    int start, length, is_signed, kind; /* kind 0: identity, 1: linear */
    uint64_t mask;
    double scale, offset;
    long long lo, hi;                   /* raw range */
    double vmin, vmax;                  /* physical range, cantools' tolerance included (+-inf: none) */
} Signal;

typedef struct {
    PyObject_HEAD
    int length; /* data bytes */
    int count;
    Signal sig[MAX_SIGNALS];
} Layout;

static void clear_signals(Layout *self)
{
    for (int k = 0; k < self->count; k++)
        Py_CLEAR(self->sig[k].name);
    self->count = 0;
}

static void Layout_dealloc(Layout *self)
{
    clear_signals(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int Layout_init(Layout *self, PyObject *args, PyObject *kwds)
{
    static char *kwlist[] = {"length", "signals", NULL};
    PyObject *signals;
    int length;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "iO", kwlist, &length, &signals))
        return -1;
    clear_signals(self); /* a failed __init__ leaves no signals */
    if (length < 0 || length > 8) {
        PyErr_SetString(PyExc_ValueError, "length: 0 to 8 data bytes");
        return -1;
    }
    PyObject *fast = PySequence_Fast(signals, "signals: a sequence");
    if (fast == NULL)
        return -1;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(fast);
    if (n > MAX_SIGNALS) {
        Py_DECREF(fast);
        PyErr_Format(PyExc_ValueError, "signals: at most %d", MAX_SIGNALS);
        return -1;
    }
    Signal parsed[MAX_SIGNALS];
    for (Py_ssize_t k = 0; k < n; k++) {
        Signal s;
        PyObject *name;
        if (!PyArg_ParseTuple(PySequence_Fast_GET_ITEM(fast, k), "UiipiddLLdd;a signal: (name, start, length, "
                              "signed, kind, scale, offset, raw min, raw max, min, max)", &name, &s.start, &s.length,
                              &s.is_signed, &s.kind, &s.scale, &s.offset, &s.lo, &s.hi, &s.vmin, &s.vmax)
            || !PyUnicode_CheckExact(name) || s.length < 1 || s.length > 63 || s.start < 0
            || s.start > 8 * length - s.length || s.kind < 0 || s.kind > 1 || s.lo > s.hi) {
            if (!PyErr_Occurred())
                PyErr_Format(PyExc_ValueError, "signal %zd: a str name, 1 to 63 bits inside the %d bytes, kind 0 or 1",
                             k, length);
            for (Py_ssize_t j = 0; j < k; j++)
                Py_DECREF(parsed[j].name);
            Py_DECREF(fast);
            return -1;
        }
        s.mask = (UINT64_C(1) << s.length) - 1;
        s.name = Py_NewRef(name);
        parsed[k] = s;
    }
    Py_DECREF(fast);
    for (Py_ssize_t k = 0; k < n; k++)
        self->sig[k] = parsed[k];
    self->length = length;
    self->count = (int)n;
    return 0;
}

/* The raw value of `value` for signal s into *raw: 1, or 0 where the Python loop would hand the
 * message to cantools (or should: see the file's comment); -1 with an exception set. */
static int raw_of(const Signal *s, PyObject *value, int strict, long long *raw)
{
    double x;
    if (PyFloat_Check(value)) {
        x = PyFloat_AS_DOUBLE(value);
    } else if (PyLong_Check(value)) {
        int overflow;
        long long v = PyLong_AsLongLongAndOverflow(value, &overflow);
        if (v == -1 && PyErr_Occurred())
            return -1;
        if (overflow || v > (long long)EXACT_INT || v < -(long long)EXACT_INT)
            return 0;
        x = (double)v;
    } else {
        return 0;
    }
    if (!isfinite(x) || (strict && !(s->vmin <= x && x <= s->vmax)))
        return 0;
    double r = rint(s->kind == 0 ? x : (x - s->offset) / s->scale);
    if (!(r >= -EXACT_INT * 1024.0 && r < EXACT_INT * 1024.0)) /* not in [-2^63, 2^63): out of every range */
        return 0;
    long long v = (long long)r;
    if (v < s->lo || v > s->hi)
        return 0;
    *raw = v;
    return 1;
}

static PyObject *to_bytes(uint64_t acc, int length)
{
    unsigned char out[8];
    for (int k = 0; k < length; k++)
        out[k] = (unsigned char)(acc >> (8 * k));
    return PyBytes_FromStringAndSize((const char *)out, length);
}

/* the value named `name` among names/values (the last of that name, as a dict of them holds it);
 * NULL without an exception where there is none, NULL with one on error */
static PyObject *named_value(PyObject *name, PyObject *const *names, PyObject *const *values, int n)
{
    for (int j = n - 1; j >= 0; j--) {
        int same = names[j] == name ? 1 : PyObject_RichCompareBool(names[j], name, Py_EQ);
        if (same < 0)
            return NULL;
        if (same)
            return values[j];
    }
    return NULL;
}

/* Layout.encode on the values of `data` (a dict) or, where data is NULL, of names/values */
static PyObject *encode_from(Layout *self, PyObject *data, PyObject *const *names, PyObject *const *values, int n,
                             int strict)
{
    uint64_t acc = 0;
    for (int k = 0; k < self->count; k++) {
        const Signal *s = &self->sig[k];
        /* borrowed */
        PyObject *value = data != NULL ? PyDict_GetItemWithError(data, s->name) : named_value(s->name, names, values, n);
        if (value == NULL) {
            if (PyErr_Occurred())
                return NULL;
            Py_RETURN_NONE;
        }
        long long raw;
        int got = raw_of(s, value, strict, &raw);
        if (got < 0)
            return NULL;
        if (got == 0)
            Py_RETURN_NONE;
        acc |= ((uint64_t)raw & s->mask) << s->start;
    }
    return to_bytes(acc, self->length);
}

static PyObject *Layout_encode(Layout *self, PyObject *args)
{
    PyObject *data;
    int strict;
    if (!PyArg_ParseTuple(args, "O!p", &PyDict_Type, &data, &strict))
        return NULL;
    return encode_from(self, data, NULL, NULL, 0, strict);
}

/* Layout.encode_values on values[:n] */
static PyObject *encode_values_of(Layout *self, PyObject *const *values, Py_ssize_t n)
{
    if (n > self->count)
        n = self->count; /* as zip() */
    uint64_t acc = 0;
    for (Py_ssize_t k = 0; k < n; k++) {
        const Signal *s = &self->sig[k];
        long long raw;
        int got = raw_of(s, values[k], 0, &raw);
        if (got <= 0) {
            if (got < 0)
                return NULL;
            Py_RETURN_NONE;
        }
        acc |= ((uint64_t)raw & s->mask) << s->start;
    }
    return to_bytes(acc, self->length);
}

static PyObject *Layout_encode_values(Layout *self, PyObject *values)
{
    PyObject *fast = PySequence_Fast(values, "encode_values: a sequence");
    if (fast == NULL)
        return NULL;
    PyObject *out = encode_values_of(self, PySequence_Fast_ITEMS(fast), PySequence_Fast_GET_SIZE(fast));
    Py_DECREF(fast);
    return out;
}

/* signal k's decoded value: an int (raw, kind 0) or a float */
static inline void decode_signal(const Signal *s, uint64_t bits, long long *raw_out, double *value, int *is_int)
{
    uint64_t u = (bits >> s->start) & s->mask;
    long long raw = (long long)u;
    if (s->is_signed && (u >> (s->length - 1)) & 1)
        raw = -(long long)(s->mask - u) - 1; /* u - 2^length, without overflowing */
    *raw_out = raw;
    *is_int = s->kind == 0;
    *value = s->kind == 0 ? (double)raw : (double)raw * s->scale + s->offset;
}

static uint64_t bits_of(const Layout *self, const unsigned char *data)
{
    uint64_t bits = 0;
    for (int k = 0; k < self->length; k++)
        bits |= (uint64_t)data[k] << (8 * k);
    return bits;
}

static PyObject *Layout_decode(Layout *self, PyObject *arg)
{
    Py_buffer b;
    if (PyObject_GetBuffer(arg, &b, PyBUF_SIMPLE) < 0)
        return NULL;
    if (b.len != self->length) {
        PyBuffer_Release(&b);
        PyErr_Format(PyExc_ValueError, "decode: %d data bytes, not %zd", self->length, b.len);
        return NULL;
    }
    uint64_t bits = bits_of(self, (const unsigned char *)b.buf);
    PyBuffer_Release(&b);
    PyObject *out = PyDict_New();
    if (out == NULL)
        return NULL;
    for (int k = 0; k < self->count; k++) {
        const Signal *s = &self->sig[k];
        long long raw;
        double x;
        int is_int;
        decode_signal(s, bits, &raw, &x, &is_int);
        PyObject *value = is_int ? PyLong_FromLongLong(raw) : PyFloat_FromDouble(x);
        if (value == NULL || PyDict_SetItem(out, s->name, value) < 0) {
            Py_XDECREF(value);
            Py_DECREF(out);
            return NULL;
        }
        Py_DECREF(value);
    }
    return out;
}

static PyMethodDef Layout_methods[] = {
    {"encode", (PyCFunction)Layout_encode, METH_VARARGS,
     "encode(values: dict, strict) -> bytes, or None where cantools must encode it (see the module)."},
    {"encode_values", (PyCFunction)Layout_encode_values, METH_O,
     "encode_values(values in signal order) -> bytes (strict=False), or None where cantools must."},
    {"decode", (PyCFunction)Layout_decode, METH_O, "decode(data of the message's length) -> {signal: value}."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject LayoutType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "hil.core._ccodec.Layout",
    .tp_doc = "Layout(length, signals): a plain DBC message layout, encoded and decoded as FastMessage does.",
    .tp_basicsize = sizeof(Layout),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Layout_init,
    .tp_dealloc = (destructor)Layout_dealloc,
    .tp_methods = Layout_methods,
};

/* the C API (hil/_ccapi.h) */
static int capi_length(PyObject *o) { return ((Layout *)o)->length; }

static int capi_index_of(PyObject *o, PyObject *name)
{
    const Layout *self = (const Layout *)o;
    for (int k = self->count - 1; k >= 0; k--) { /* the dict keeps the last value of a name */
        if (self->sig[k].name == name)
            return k;
        int eq = PyUnicode_Check(name) ? PyUnicode_Compare(self->sig[k].name, name) : -1;
        if (eq == -1 && PyErr_Occurred())
            PyErr_Clear();
        if (eq == 0)
            return k;
    }
    return -1;
}

static void capi_decode(PyObject *o, const unsigned char *data, long long *raw, double *value, int *is_int)
{
    const Layout *self = (const Layout *)o;
    uint64_t bits = bits_of(self, data);
    for (int k = 0; k < self->count; k++)
        decode_signal(&self->sig[k], bits, &raw[k], &value[k], &is_int[k]);
}

static PyObject *capi_encode(PyObject *o, PyObject *const *names, PyObject *const *values, int n, int strict)
{
    return encode_from((Layout *)o, NULL, names, values, n, strict);
}

static PyObject *capi_encode_values(PyObject *o, PyObject *const *values, Py_ssize_t n)
{
    return encode_values_of((Layout *)o, values, n);
}

static CodecCAPI codec_api = {&LayoutType, capi_length, capi_index_of, capi_decode, capi_encode, capi_encode_values};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "hil.core._ccodec", "FastMessage's encode and decode, compiled (see hil.core.protocol).",
    -1, NULL, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__ccodec(void)
{
    if (PyType_Ready(&LayoutType) < 0)
        return NULL;
    PyObject *mod = PyModule_Create(&module);
    if (mod == NULL)
        return NULL;
    if (PyModule_AddObjectRef(mod, "Layout", (PyObject *)&LayoutType) < 0 || hil_capi_export(mod, HIL_CODEC_CAPI, &codec_api) < 0) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
