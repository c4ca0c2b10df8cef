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

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "hil.core._cplant", "The joints' positions from their segments, compiled (hil.core.plant).",
    -1, NULL, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__cplant(void)
{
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
