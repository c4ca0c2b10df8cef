/* Reading the compiled pieces' arguments (hil/arm/_cchain.c, master/_claw.c, hil/core/_cplant.c): numbers from a
 * Python sequence, and float64 arrays through the buffer protocol. Included by each C source. */
#ifndef HIL_CARGS_H
#define HIL_CARGS_H

#include <Python.h>
#include <string.h>

/* count numbers of the sequence `seq` into out; -1 with an exception naming `what` */
static inline int read_doubles(PyObject *seq, double *out, Py_ssize_t count, const char *what)
{
    PyObject *fast = PySequence_Fast(seq, what);
    if (fast == NULL)
        return -1;
    if (PySequence_Fast_GET_SIZE(fast) != count) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd numbers", what, count);
        Py_DECREF(fast);
        return -1;
    }
    for (Py_ssize_t k = 0; k < count; k++) {
        out[k] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(fast, k));
        if (out[k] == -1.0 && PyErr_Occurred()) {
            Py_DECREF(fast);
            return -1;
        }
    }
    Py_DECREF(fast);
    return 0;
}

/* the C-contiguous float64 buffer of `count` numbers of o into b (writable if asked); -1 with an
 * exception naming `what` (b released) */
static inline int get_buffer(PyObject *o, Py_buffer *b, Py_ssize_t count, int writable, const char *what)
{
    if (PyObject_GetBuffer(o, b, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0)) < 0)
        return -1;
    if (strcmp(b->format ? b->format : "B", "d") || b->len != (Py_ssize_t)sizeof(double) * count) {
        PyErr_Format(PyExc_ValueError, "%s: a float64 array of %zd", what, count);
        PyBuffer_Release(b);
        return -1;
    }
    return 0;
}

#endif
