/* The joints' positions at a time from their motion segments (hil.core.plant.PlantState.positions),
 * compiled: the master's ideal estimator and the F/T sensor ask at every slot and sample.
 *
 * A Terms object holds, per joint, what PlantState.publish works out of its segment (t0, q0, v0,
 * target, ramp, q_ramp, a); positions(t, out) evaluates each exactly as the Python expression
 * q0 + v0 dt + 0.5 a dt dt (dt < ramp) or q_ramp + target (dt - ramp) does, in its order
 * (compiled without contraction), so the positions are the reference's to the bit.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include "../_cargs.h"
#include "../_ccapi.h"
#include "../_cnode.h"
#include <math.h>
#include <stdlib.h>
#include <string.h>

#define MAX_JOINTS 32

typedef struct {
    PyObject_HEAD
    int n;
    unsigned char known[MAX_JOINTS];
    double terms[MAX_JOINTS][7];
} Terms;

static int Terms_init(Terms *self, PyObject *args, PyObject *kwds)
{
    static char *kwlist[] = {"n", NULL};
    int n;
    self->n = 0;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "i", kwlist, &n))
        return -1;
    if (n < 1 || n > MAX_JOINTS) {
        PyErr_Format(PyExc_ValueError, "n: 1 to %d joints, not %d", MAX_JOINTS, n);
        return -1;
    }
    memset(self->known, 0, sizeof(self->known));
    self->n = n;
    return 0;
}

static PyObject *Terms_set(Terms *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 8) {
        PyErr_SetString(PyExc_TypeError, "set(index, t0, q0, v0, target, ramp, q_ramp, a)");
        return NULL;
    }
    Py_ssize_t index = PyNumber_AsSsize_t(args[0], PyExc_IndexError);
    if (index == -1 && PyErr_Occurred())
        return NULL;
    if (index < 0 || index >= self->n) {
        PyErr_Format(PyExc_IndexError, "joint index %zd of %d", index, self->n);
        return NULL;
    }
    double v[7];
    for (int k = 0; k < 7; k++) {
        v[k] = PyFloat_AsDouble(args[k + 1]);
        if (v[k] == -1.0 && PyErr_Occurred())
            return NULL;
    }
    memcpy(self->terms[index], v, sizeof(v));
    self->known[index] = 1;
    Py_RETURN_NONE;
}

/* every joint's position at t into out (each joint known) */
static void evaluate(const Terms *self, double t, double *out)
{
    for (int i = 0; i < self->n; i++) {
        const double *x = self->terms[i]; /* t0, q0, v0, target, ramp, q_ramp, a */
        double dt = t - x[0];
        out[i] = dt < x[4] ? x[1] + x[2] * dt + 0.5 * x[6] * dt * dt : x[5] + x[3] * (dt - x[4]);
    }
}

/* positions(t, out) -> True, or False (nothing written) while a joint has published nothing */
static PyObject *Terms_positions(Terms *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "positions(t, out)");
        return NULL;
    }
    double t = PyFloat_AsDouble(args[0]);
    if (t == -1.0 && PyErr_Occurred())
        return NULL;
    int n = self->n;
    if (n == 0) {
        PyErr_SetString(PyExc_RuntimeError, "Terms is not initialised");
        return NULL;
    }
    for (int i = 0; i < n; i++)
        if (!self->known[i])
            Py_RETURN_FALSE;
    Py_buffer b;
    if (get_buffer(args[1], &b, n, 1, "positions: out") < 0)
        return NULL;
    evaluate(self, t, b.buf);
    PyBuffer_Release(&b);
    Py_RETURN_TRUE;
}

/* the C API (hil/_ccapi.h): positions into out, 1, or 0 while a joint has published nothing */
static int capi_positions(PyObject *o, double t, double *out)
{
    Terms *self = (Terms *)o;
    for (int i = 0; i < self->n; i++)
        if (!self->known[i])
            return 0;
    if (self->n == 0)
        return 0;
    evaluate(self, t, out);
    return 1;
}

static int capi_count(PyObject *o) { return ((Terms *)o)->n; }

static PyMethodDef Terms_methods[] = {
    {"set", (PyCFunction)(void (*)(void))Terms_set, METH_FASTCALL,
     "set(index, t0, q0, v0, target, ramp, q_ramp, a): joint index's segment terms."},
    {"positions", (PyCFunction)(void (*)(void))Terms_positions, METH_FASTCALL,
     "positions(t, out) -> bool: write every joint's position at t into out (False while one has no segment)."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject TermsType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "hil.core._cplant.Terms",
    .tp_doc = "Terms(n): the joints' segment terms, evaluated as PlantState.positions does.",
    .tp_basicsize = sizeof(Terms),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Terms_init,
    .tp_methods = Terms_methods,
};

static PyObject *s_t0, *s_q0, *s_v0, *s_target, *s_accel;

/* history_positions(history, times, out) -> True, or False (out then holds nothing to use; it may be
 * partly written): PlantState.positions_many
 * from every joint's published segments (history: a list per joint of objects with t0, q0, v0, target
 * and accel), at each time the last segment started by then (on the running maximum of t0, the first
 * segment before it), evaluated as hil.core.plant.segment_positions does, elementwise, in its order
 * (numpy's operations on float64 are each rounded once, as C's are here, compiled without
 * contraction). False where a joint has no segment or a time or a start is NaN (numpy's ordering of
 * NaN is left to numpy). */
static PyObject *plant_history_positions(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    if (nargs != 3 || !PyList_Check(args[0])) {
        PyErr_SetString(PyExc_TypeError, "history_positions(history: list, times, out)");
        return NULL;
    }
    PyObject *history = args[0];
    Py_ssize_t n = PyList_GET_SIZE(history);
    Py_buffer tb, ob;
    if (PyObject_GetBuffer(args[1], &tb, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
        return NULL;
    if (PyObject_GetBuffer(args[2], &ob, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0) {
        PyBuffer_Release(&tb);
        return NULL;
    }
    PyObject *result = NULL;
    double *rows = NULL;
    Py_ssize_t count = tb.len / (Py_ssize_t)sizeof(double);
    if (!tb.format || strcmp(tb.format, "d") || !ob.format || strcmp(ob.format, "d")
        || ob.len != count * n * (Py_ssize_t)sizeof(double)) {
        PyErr_SetString(PyExc_ValueError, "history_positions: float64 times (N) and out (N x joints)");
        goto done;
    }
    const double *times = tb.buf;
    double *out = ob.buf;
    int sorted = 1; /* times in order (the sample grid): each search goes on from the last */
    PyTypeObject *seen = NULL; /* the last segment's type; slotted: 1 where its slots' offsets are in offsets */
    int slotted = 0;
    Py_ssize_t offsets[5];
    for (Py_ssize_t j = 0; j < count; j++) {
        if (isnan(times[j]))
            goto python;
        if (j > 0 && times[j] < times[j - 1])
            sorted = 0;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *segments = PyList_GET_ITEM(history, i);
        if (!PyList_Check(segments) || PyList_GET_SIZE(segments) == 0)
            goto python;
        Py_ssize_t m = PyList_GET_SIZE(segments);
        free(rows);
        rows = malloc(sizeof(double) * 6 * (size_t)m); /* t0, q0, v0, target, accel, running max of t0 */
        if (rows == NULL) {
            PyErr_NoMemory();
            goto done;
        }
        PyObject *names[5] = {s_t0, s_q0, s_v0, s_target, s_accel};
        for (Py_ssize_t k = 0; k < m; k++) {
            PyObject *seg = PyList_GET_ITEM(segments, k);
            if (Py_TYPE(seg) != seen) { /* the members' places in this type's objects, where it has slots */
                seen = Py_TYPE(seg);
                slotted = slot_offsets(seen, names, 5, offsets);
                if (slotted < 0)
                    goto done;
            }
            for (int f = 0; f < 5; f++) {
                PyObject *o = slotted ? Py_XNewRef(slot_of(seg, offsets[f])) : NULL;
                if (o == NULL) /* no slots, or unset (its AttributeError) */
                    o = PyObject_GetAttr(seg, names[f]);
                double v = o == NULL ? -1.0 : PyFloat_AsDouble(o);
                Py_XDECREF(o);
                if (v == -1.0 && PyErr_Occurred())
                    goto done;
                rows[6 * k + f] = v;
            }
            double t0 = rows[6 * k];
            if (isnan(t0))
                goto python;
            rows[6 * k + 5] = k == 0 || t0 > rows[6 * (k - 1) + 5] ? t0 : rows[6 * (k - 1) + 5];
        }
        Py_ssize_t lo = 0;
        for (Py_ssize_t j = 0; j < count; j++) {
            double t = times[j];
            /* lo = searchsorted(running max, t, side="right"): the starts at or before t; the segment is
             * the last of them, or the first */
            if (sorted) {
                while (lo < m && rows[6 * lo + 5] <= t)
                    lo++;
            } else {
                Py_ssize_t hi = m;
                lo = 0;
                while (lo < hi) {
                    Py_ssize_t mid = lo + (hi - lo) / 2;
                    if (rows[6 * mid + 5] <= t)
                        lo = mid + 1;
                    else
                        hi = mid;
                }
            }
            const double *x = rows + 6 * (lo > 0 ? lo - 1 : 0);
            double dt = t - x[0], q0 = x[1], v0 = x[2], target = x[3], accel = x[4];
            double dv = target - v0;
            double ramp = fabs(dv) / accel;
            double a = dv > 0 ? accel : -accel;
            double q_ramp = q0 + 0.5 * (v0 + target) * ramp;
            out[j * n + i] = dt < ramp ? q0 + v0 * dt + 0.5 * a * dt * dt : q_ramp + target * (dt - ramp);
        }
    }
    result = Py_NewRef(Py_True);
    goto done;
python:
    result = Py_NewRef(Py_False);
done:
    free(rows);
    PyBuffer_Release(&tb);
    PyBuffer_Release(&ob);
    return result;
}

static PyMethodDef module_methods[] = {
    {"history_positions", (PyCFunction)(void (*)(void))plant_history_positions, METH_FASTCALL,
     "history_positions(history, times, out) -> bool: every joint's position at each time from its published "
     "segments into out (False where numpy must: a joint with none, a NaN time or start; out is then not to be used)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "hil.core._cplant", "The joints' positions from their segments, compiled (hil.core.plant).",
    -1, module_methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__cplant(void)
{
    struct { PyObject **slot; const char *name; } names[] = {
        {&s_t0, "t0"}, {&s_q0, "q0"}, {&s_v0, "v0"}, {&s_target, "target"}, {&s_accel, "accel"}};
    for (size_t k = 0; k < sizeof(names) / sizeof(names[0]); k++)
        if ((*names[k].slot = PyUnicode_InternFromString(names[k].name)) == NULL)
            return NULL;
    if (PyType_Ready(&TermsType) < 0)
        return NULL;
    PyObject *mod = PyModule_Create(&module);
    if (mod == NULL)
        return NULL;
    static PlantCAPI api = {&TermsType, capi_positions, capi_count};
    if (PyModule_AddObjectRef(mod, "Terms", (PyObject *)&TermsType) < 0
        || hil_capi_export(mod, HIL_PLANT_CAPI, &api) < 0) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
