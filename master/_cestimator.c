/* The frame estimator's joint model, compiled (master.estimator.FrameEstimator): per joint the
 * segment (t0, q0, v0, target, accel) the last state frame and the commands applied since give, as
 * hil.core.plant.Segment holds it, and whether a state frame has come. The live master asks for the
 * joints' positions at every slot and tells it every state frame (four to five thousand times a
 * second at 1200 slots/s): in Python each was a Segment made and a list of them evaluated.
 *
 * FrameState(q0, accel): n = len(q0) <= MAX_JOINTS joints at rest at q0 at t0 = 0, target 0.
 *   on_state(t, i, position, velocity): segment i = (t, position, velocity, its target, accel[i]).
 *   on_applied(t, i, target): segment i retargeted at max(t, t0) (Segment.retarget).
 *   positions(t, out): out[i] = segment i at max(t, t0) (Segment.at's position), out a float64 buffer;
 *   velocities(t, out): the same, Segment.at's velocity.
 *   segment(i) -> (t0, q0, v0, target, accel); reported -> list of bools.
 * Every number is computed with Segment.at's operations in its order (hil.core.plant.motion_at), so
 * the results are Python's to the bit (tests/test_estimator.py compares them on random sequences).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

#include "../hil/_cargs.h"

#define MAX_JOINTS 32

typedef struct {
    PyObject_HEAD
    int n;
    double t0[MAX_JOINTS], q0[MAX_JOINTS], v0[MAX_JOINTS], target[MAX_JOINTS], accel[MAX_JOINTS];
    char reported[MAX_JOINTS];
} FrameState;

static PyTypeObject FrameStateType;

/* hil.core.plant.motion_at(t0, q0, v0, target, accel, t), its operations in its order */
static void motion(const FrameState *s, int i, double t, double *q, double *v)
{
    double dt = t - s->t0[i];
    double dv = s->target[i] - s->v0[i];
    double ramp = fabs(dv) / s->accel[i];
    if (dt < ramp) {
        double a = dv > 0 ? s->accel[i] : -s->accel[i];
        *q = s->q0[i] + s->v0[i] * dt + 0.5 * a * dt * dt;
        *v = s->v0[i] + a * dt;
        return;
    }
    double q_ramp = s->q0[i] + 0.5 * (s->v0[i] + s->target[i]) * ramp;
    *q = q_ramp + s->target[i] * (dt - ramp);
    *v = s->target[i];
}

static double later(double t, double t0) /* max(t, t0): t unless t0 is greater */
{
    return t0 > t ? t0 : t;
}

static int c_on_state(PyObject *state, double t, int i, double position, double velocity)
{
    FrameState *s = (FrameState *)state;
    if (i < 0 || i >= s->n) {
        PyErr_SetString(PyExc_IndexError, "joint index out of range");
        return -1;
    }
    s->t0[i] = t;
    s->q0[i] = position;
    s->v0[i] = velocity;
    s->reported[i] = 1;
    return 0;
}

static int c_on_applied(PyObject *state, double t, int i, double target)
{
    FrameState *s = (FrameState *)state;
    if (i < 0 || i >= s->n) {
        PyErr_SetString(PyExc_IndexError, "joint index out of range");
        return -1;
    }
    double at = later(t, s->t0[i]), q, v;
    motion(s, i, at, &q, &v);
    s->t0[i] = at;
    s->q0[i] = q;
    s->v0[i] = v;
    s->target[i] = target;
    return 0;
}

static void c_positions(PyObject *state, double t, double *out)
{
    FrameState *s = (FrameState *)state;
    for (int i = 0; i < s->n; i++) {
        double v;
        motion(s, i, later(t, s->t0[i]), &out[i], &v);
    }
}

static void c_velocities(PyObject *state, double t, double *out)
{
    FrameState *s = (FrameState *)state;
    for (int i = 0; i < s->n; i++) {
        double q;
        motion(s, i, later(t, s->t0[i]), &q, &out[i]);
    }
}

/* the numbers of `seq` (1 to MAX_JOINTS of them) into out: their count, or -1 with an exception */
static int joint_numbers(PyObject *seq, double *out, const char *what)
{
    Py_ssize_t n = PySequence_Size(seq);
    if (n < 0)
        return -1;
    if (n < 1 || n > MAX_JOINTS) {
        PyErr_Format(PyExc_ValueError, "%s: 1 to %d joints", what, MAX_JOINTS);
        return -1;
    }
    return read_doubles(seq, out, n, what) < 0 ? -1 : (int)n;
}

static int FrameState_init(FrameState *self, PyObject *args, PyObject *kwds)
{
    static char *kwlist[] = {"q0", "accel", NULL};
    PyObject *q0, *accel;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "OO", kwlist, &q0, &accel))
        return -1;
    int n = joint_numbers(q0, self->q0, "q0");
    if (n < 0)
        return -1;
    if (joint_numbers(accel, self->accel, "accel") != n) {
        if (!PyErr_Occurred())
            PyErr_SetString(PyExc_ValueError, "accel: one per joint");
        return -1;
    }
    for (int i = 0; i < n; i++) {
        if (!(self->accel[i] > 0)) {
            PyErr_SetString(PyExc_ValueError, "accel: every joint's > 0");
            return -1;
        }
        self->t0[i] = self->v0[i] = self->target[i] = 0.0;
        self->reported[i] = 0;
    }
    self->n = n;
    return 0;
}

static int args_of(PyObject *const *args, Py_ssize_t nargs, Py_ssize_t want, const char *usage, double *t, int *i,
                   double *a, double *b)
{
    if (nargs != want) {
        PyErr_SetString(PyExc_TypeError, usage);
        return -1;
    }
    *t = PyFloat_AsDouble(args[0]);
    long index = PyLong_AsLong(args[1]);
    *a = PyFloat_AsDouble(args[2]);
    *b = want > 3 ? PyFloat_AsDouble(args[3]) : 0.0;
    if (PyErr_Occurred())
        return -1;
    *i = index < -1 || index > MAX_JOINTS ? -1 : (int)index;
    return 0;
}

static PyObject *FrameState_on_state(FrameState *self, PyObject *const *args, Py_ssize_t nargs)
{
    double t, position, velocity;
    int i;
    if (args_of(args, nargs, 4, "on_state(t, index, position, velocity)", &t, &i, &position, &velocity) < 0
        || c_on_state((PyObject *)self, t, i, position, velocity) < 0)
        return NULL;
    Py_RETURN_NONE;
}

static PyObject *FrameState_on_applied(FrameState *self, PyObject *const *args, Py_ssize_t nargs)
{
    double t, target, unused;
    int i;
    if (args_of(args, nargs, 3, "on_applied(t, index, target)", &t, &i, &target, &unused) < 0
        || c_on_applied((PyObject *)self, t, i, target) < 0)
        return NULL;
    Py_RETURN_NONE;
}

static PyObject *into(FrameState *self, PyObject *const *args, Py_ssize_t nargs,
                      void (*fill)(PyObject *, double, double *))
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "positions(t, out) / velocities(t, out)");
        return NULL;
    }
    double t = PyFloat_AsDouble(args[0]);
    if (t == -1.0 && PyErr_Occurred())
        return NULL;
    Py_buffer view;
    if (get_buffer(args[1], &view, self->n, 1, "positions / velocities: out") < 0)
        return NULL;
    fill((PyObject *)self, t, (double *)view.buf);
    PyBuffer_Release(&view);
    Py_RETURN_NONE;
}

static PyObject *FrameState_positions(FrameState *self, PyObject *const *args, Py_ssize_t nargs)
{
    return into(self, args, nargs, c_positions);
}

static PyObject *FrameState_velocities(FrameState *self, PyObject *const *args, Py_ssize_t nargs)
{
    return into(self, args, nargs, c_velocities);
}

static PyObject *FrameState_segment(FrameState *self, PyObject *index)
{
    long i = PyLong_AsLong(index);
    if (i == -1 && PyErr_Occurred())
        return NULL;
    if (i < 0 || i >= self->n) {
        PyErr_SetString(PyExc_IndexError, "joint index out of range");
        return NULL;
    }
    return Py_BuildValue("(ddddd)", self->t0[i], self->q0[i], self->v0[i], self->target[i], self->accel[i]);
}

static PyObject *FrameState_get_reported(FrameState *self, void *closure)
{
    (void)closure;
    PyObject *out = PyList_New(self->n);
    for (int i = 0; out != NULL && i < self->n; i++)
        PyList_SET_ITEM(out, i, PyBool_FromLong(self->reported[i]));
    return out;
}

static PyObject *FrameState_get_n(FrameState *self, void *closure)
{
    (void)closure;
    return PyLong_FromLong(self->n);
}

static PyMethodDef FrameState_methods[] = {
    {"on_state", (PyCFunction)(void (*)(void))FrameState_on_state, METH_FASTCALL,
     "on_state(t, index, position, velocity): the joint's segment from its state frame"},
    {"on_applied", (PyCFunction)(void (*)(void))FrameState_on_applied, METH_FASTCALL,
     "on_applied(t, index, target): the joint's segment retargeted at max(t, t0)"},
    {"positions", (PyCFunction)(void (*)(void))FrameState_positions, METH_FASTCALL,
     "positions(t, out): each joint's position at max(t, t0) into out (n float64)"},
    {"velocities", (PyCFunction)(void (*)(void))FrameState_velocities, METH_FASTCALL,
     "velocities(t, out): each joint's velocity at max(t, t0) into out (n float64)"},
    {"segment", (PyCFunction)FrameState_segment, METH_O, "segment(i) -> (t0, q0, v0, target, accel)"},
    {NULL, NULL, 0, NULL},
};

static PyGetSetDef FrameState_getset[] = {
    {"reported", (getter)FrameState_get_reported, NULL, "per joint: a state frame has come", NULL},
    {"n", (getter)FrameState_get_n, NULL, "joints", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyTypeObject FrameStateType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "master._cestimator.FrameState",
    .tp_basicsize = sizeof(FrameState),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The frame estimator's joint segments, compiled (see the module's source).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)FrameState_init,
    .tp_methods = FrameState_methods,
    .tp_getset = FrameState_getset,
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "master._cestimator", "The frame estimator's joint model, compiled.", -1, NULL,
};

PyMODINIT_FUNC PyInit__cestimator(void)
{
    if (PyType_Ready(&FrameStateType) < 0)
        return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL)
        return NULL;
    if (PyModule_AddObjectRef(m, "FrameState", (PyObject *)&FrameStateType) < 0
        || PyModule_AddIntConstant(m, "MAX_JOINTS", MAX_JOINTS) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
