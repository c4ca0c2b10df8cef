/* When an emulated joint's motion first reaches a position limit (firmware_emu.joint.limit_crossing),
 * compiled: the joint computes it after every command, to set its limit timer.
 *
 * The same operations as the Python reference (firmware_emu.joint.limit_crossing_reference and
 * first_exceed, hil.core.plant.motion_at), in the same order, with Python's min/max rules (the
 * first argument unless the second is strictly smaller/larger); compiled without contraction
 * (setup.py: -ffp-contract=off), so the result is the reference's to the bit
 * (tests/test_joint_limits_compiled.py compares them with hypothesis).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

#include "_climit.h"

static PyObject *limit_crossing(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    if (nargs != 8) {
        PyErr_SetString(PyExc_TypeError, "limit_crossing(t0, q0, v0, target, accel, now, lower, upper)");
        return NULL;
    }
    double x[8];
    for (int k = 0; k < 8; k++) {
        x[k] = PyFloat_AsDouble(args[k]);
        if (x[k] == -1.0 && PyErr_Occurred())
            return NULL;
    }
    double t0 = x[0], q0 = x[1], v0 = x[2], target = x[3], accel = x[4], now = x[5], lower = x[6], upper = x[7];
    if (accel == 0.0) { /* the reference's Segment.t_reach divides by it */
        PyErr_SetString(PyExc_ZeroDivisionError, "float division by zero");
        return NULL;
    }
    return PyFloat_FromDouble(crossing(t0, q0, v0, target, accel, now, lower, upper));
}

static PyMethodDef methods[] = {
    {"limit_crossing", (PyCFunction)(void (*)(void))limit_crossing, METH_FASTCALL,
     "limit_crossing(t0, q0, v0, target, accel, now, lower, upper) -> the first time >= now at which the "
     "segment is at or beyond a limit and moving outward (inf if never)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "firmware_emu._climit", "An emulated joint's position-limit crossing, compiled.", -1,
    methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__climit(void) { return PyModule_Create(&module); }
