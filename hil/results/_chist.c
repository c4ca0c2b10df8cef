/* The histogram of durations (hil.results.percentiles.Histogram's base), compiled: `add` in constant
 * time and memory, callable from C through a capsule (hil/_ccapi.h HistogramCAPI) by the bus
 * process's compiled loop (hil/core/_cmedium.c), which adds one sample per frame delivered.
 *
 * The bins are percentiles.py's: 1 us wide below LINEAR_US, then each STEP times wider up to TOP_US,
 * everything above (and NaN) in the last; negative durations in the first. The index is computed with
 * the operations Python's int(math.log(us / LINEAR_US) / math.log(STEP)) does (libm's log, a
 * truncation), so a sample lands in the same bin as the Python definition puts it
 * (tests/test_histogram_compiled.py compares them). */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>

#include <math.h>
#include <stdint.h>

#include "../_ccapi.h"

#define LINEAR_US 1000
#define STEP 1.01
#define TOP_US 1e9

static double log_step;
static Py_ssize_t nbins;

typedef struct {
    PyObject_HEAD
    long long *counts;
    long long n;
    double total, min, max;
} HistogramObject;

static inline Py_ssize_t
bin_of(double seconds)
{
    double us = seconds * 1e6;
    if (us < LINEAR_US) return us > 0.0 ? (Py_ssize_t)us : 0;
    if (us < TOP_US) return LINEAR_US + (Py_ssize_t)(log(us / LINEAR_US) / log_step);
    return nbins - 1;
}

static inline void
hist_add(HistogramObject *self, double seconds)
{
    self->counts[bin_of(seconds)] += 1;
    self->n += 1;
    self->total += seconds;
    if (seconds < self->min) self->min = seconds;
    if (seconds > self->max) self->max = seconds;
}

static PyObject *
Histogram_new(PyTypeObject *type, PyObject *args, PyObject *kwds)
{
    (void)args;
    (void)kwds;
    HistogramObject *self = (HistogramObject *)type->tp_alloc(type, 0);
    if (self == NULL) return NULL;
    self->counts = PyMem_Calloc((size_t)nbins, sizeof(long long));
    if (self->counts == NULL) {
        Py_DECREF(self);
        return PyErr_NoMemory();
    }
    self->min = INFINITY;
    self->max = -INFINITY;
    return (PyObject *)self;
}

static int
Histogram_init(PyObject *self, PyObject *args, PyObject *kwds)
{
    (void)self;
    if (PyTuple_GET_SIZE(args) || (kwds != NULL && PyDict_GET_SIZE(kwds))) {
        PyErr_SetString(PyExc_TypeError, "Histogram() takes no arguments");
        return -1;
    }
    return 0;
}

static void
Histogram_dealloc(HistogramObject *self)
{
    PyMem_Free(self->counts);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyObject *
Histogram_add(HistogramObject *self, PyObject *arg)
{
    double seconds = PyFloat_AsDouble(arg);
    if (seconds == -1.0 && PyErr_Occurred()) return NULL;
    hist_add(self, seconds);
    Py_RETURN_NONE;
}

static Py_ssize_t
Histogram_len(HistogramObject *self)
{
    return (Py_ssize_t)self->n;
}

static PyObject *
Histogram_get_counts(HistogramObject *self, void *closure)
{
    (void)closure;
    PyObject *list = PyList_New(nbins);
    if (list == NULL) return NULL;
    for (Py_ssize_t i = 0; i < nbins; i++) {
        PyObject *v = PyLong_FromLongLong(self->counts[i]);
        if (v == NULL) {
            Py_DECREF(list);
            return NULL;
        }
        PyList_SET_ITEM(list, i, v);
    }
    return list;
}

static PyObject *
py_bin_of(PyObject *module, PyObject *arg)
{
    (void)module;
    double seconds = PyFloat_AsDouble(arg);
    if (seconds == -1.0 && PyErr_Occurred()) return NULL;
    return PyLong_FromSsize_t(bin_of(seconds));
}

static PyMethodDef Histogram_methods[] = {
    {"add", (PyCFunction)Histogram_add, METH_O, "add(seconds): one sample"},
    {"append", (PyCFunction)Histogram_add, METH_O, "append(seconds): add (where a list of samples was)"},
    {NULL, NULL, 0, NULL},
};

static PyGetSetDef Histogram_getset[] = {
    {"counts", (getter)Histogram_get_counts, NULL, "the samples in each bin (a new list)", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyMemberDef Histogram_members[] = {
    {"n", T_LONGLONG, offsetof(HistogramObject, n), READONLY, "samples"},
    {"total", T_DOUBLE, offsetof(HistogramObject, total), READONLY, "their sum (s)"},
    {"min", T_DOUBLE, offsetof(HistogramObject, min), READONLY, "the smallest (s; inf when empty)"},
    {"max", T_DOUBLE, offsetof(HistogramObject, max), READONLY, "the largest (s; -inf when empty)"},
    {NULL, 0, 0, 0, NULL},
};

static PySequenceMethods Histogram_as_sequence = {.sq_length = (lenfunc)Histogram_len};

static PyTypeObject HistogramType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "hil.results._chist.Histogram",
    .tp_basicsize = sizeof(HistogramObject),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_BASETYPE,
    .tp_doc = "Durations in seconds, binned (see hil.results.percentiles.Histogram)",
    .tp_new = Histogram_new,
    .tp_init = Histogram_init,
    .tp_dealloc = (destructor)Histogram_dealloc,
    .tp_methods = Histogram_methods,
    .tp_getset = Histogram_getset,
    .tp_members = Histogram_members,
    .tp_as_sequence = &Histogram_as_sequence,
};

/* whether `h` is a histogram whose class keeps the compiled add (a subclass may replace it) */
static int
capi_plain(PyObject *h)
{
    if (!PyObject_TypeCheck(h, &HistogramType)) return 0;
    PyObject *bound = PyObject_GetAttrString(h, "add");
    if (bound == NULL) return -1;
    int own = PyCFunction_Check(bound) && PyCFunction_GET_SELF(bound) == h &&
              PyCFunction_GET_FUNCTION(bound) == (PyCFunction)Histogram_add;
    Py_DECREF(bound);
    return own;
}

static void
capi_add(PyObject *h, double seconds)
{
    hist_add((HistogramObject *)h, seconds);
}

static HistogramCAPI histogram_api = {&HistogramType, capi_plain, capi_add};

static PyMethodDef module_methods[] = {
    {"bin_of", py_bin_of, METH_O, "bin_of(seconds) -> the index of the bin a sample goes in"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef chist_module = {
    PyModuleDef_HEAD_INIT, "hil.results._chist", "The histogram of durations, compiled.", -1, module_methods,
};

PyMODINIT_FUNC
PyInit__chist(void)
{
    log_step = log(STEP);
    nbins = LINEAR_US + (Py_ssize_t)(log(TOP_US / LINEAR_US) / log_step) + 2;
    if (PyType_Ready(&HistogramType) < 0) return NULL;
    PyObject *m = PyModule_Create(&chist_module);
    if (m == NULL) return NULL;
    if (PyModule_AddObjectRef(m, "Histogram", (PyObject *)&HistogramType) < 0 ||
        PyModule_AddIntConstant(m, "BINS", nbins) < 0 || PyModule_AddIntConstant(m, "LINEAR_US", LINEAR_US) < 0 ||
        PyModule_AddObject(m, "STEP", PyFloat_FromDouble(STEP)) < 0 ||
        PyModule_AddObject(m, "TOP_US", PyFloat_FromDouble(TOP_US)) < 0 ||
        hil_capi_export(m, HIL_HISTOGRAM_CAPI, &histogram_api) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
