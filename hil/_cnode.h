/* What the nodes' compiled steady paths (firmware_emu/_cjoint.c, firmware_emu/_csensor.c,
 * master/_cmaster.c) share: reading a node's numbers and flags, counting in its statistics, and
 * the interned attribute names they look up. Included by each C source. */
#ifndef HIL_CNODE_H
#define HIL_CNODE_H

#include <Python.h>
#include <structmember.h>
#include <limits.h>

/* o (borrowed, NULL: missing) as a double into out: 1, or 0 where it is not a Python float */
static inline int exact_float(PyObject *o, double *out)
{
    if (o == NULL || !PyFloat_CheckExact(o))
        return 0;
    *out = PyFloat_AS_DOUBLE(o);
    return 1;
}

/* o (borrowed, NULL: missing) as a double (a float or an int, as Python's arithmetic takes it): 1,
 * 0 (neither, missing, or an int too large for a double: Python's path) */
static inline int exact_number(PyObject *o, double *out)
{
    if (o == NULL)
        return 0;
    if (PyFloat_CheckExact(o)) {
        *out = PyFloat_AS_DOUBLE(o);
        return 1;
    }
    if (!PyLong_CheckExact(o))
        return 0;
    *out = PyLong_AsDouble(o);
    if (*out == -1.0 && PyErr_Occurred()) {
        PyErr_Clear();
        return 0;
    }
    return 1;
}

/* d[key] as a double into out: 1, or 0 where it is not a Python float (or missing), -1 on error */
static inline int dict_exact_float(PyObject *d, PyObject *key, double *out)
{
    PyObject *o = PyDict_GetItemWithError(d, key);
    if (o == NULL)
        return PyErr_Occurred() ? -1 : 0;
    return exact_float(o, out);
}

/* d[key] as a double (a float or an int, as Python's arithmetic takes it): 1, 0 (neither, missing,
 * or an int too large for a double: Python's path), -1 on error */
static inline int dict_number(PyObject *d, PyObject *key, double *out)
{
    PyObject *o = PyDict_GetItemWithError(d, key);
    if (o == NULL)
        return PyErr_Occurred() ? -1 : 0;
    return exact_number(o, out);
}

/* Where `type`'s objects keep their __slots__ members `names` (a dataclass with slots=True, such as
 * hil.core.plant.Segment): 1 with offsets filled, 0 where one of them is not a plain writable
 * object slot of the class (then this is not to be used), -1 on error. Read with slot_of. */
static inline int slot_offsets(PyTypeObject *type, PyObject *const *names, int count, Py_ssize_t *offsets)
{
    for (int k = 0; k < count; k++) {
        PyObject *descr = PyObject_GetAttr((PyObject *)type, names[k]);
        if (descr == NULL) {
            if (!PyErr_ExceptionMatches(PyExc_AttributeError))
                return -1;
            PyErr_Clear();
            return 0;
        }
        int plain = Py_IS_TYPE(descr, &PyMemberDescr_Type) && ((PyMemberDescrObject *)descr)->d_common.d_type == type;
        PyMemberDef *member = plain ? ((PyMemberDescrObject *)descr)->d_member : NULL;
        Py_DECREF(descr);
        if (member == NULL || member->type != T_OBJECT_EX || (member->flags & READONLY))
            return 0;
        offsets[k] = member->offset;
    }
    return 1;
}

/* the member of obj (an object of the type the offset was found for) at offset: borrowed, NULL where unset */
static inline PyObject *slot_of(PyObject *obj, Py_ssize_t offset)
{
    return *(PyObject **)((char *)obj + offset);
}

/* obj.name += by (an int attribute, a node's statistics); -1 on error. Where name is a plain
 * __slots__ member of obj's class (hil.core.node.NodeStats) holding an int, and obj's attribute
 * access is the generic one, the slot is read and written directly: what getattr and setattr do there. */
static inline int attr_add(PyObject *obj, PyObject *name, long by)
{
    PyTypeObject *type = Py_TYPE(obj);
    PyObject *descr = type->tp_getattro == PyObject_GenericGetAttr && type->tp_setattro == PyObject_GenericSetAttr
                          ? _PyType_Lookup(type, name) /* borrowed (the type's attribute cache) */
                          : NULL;
    if (descr != NULL && Py_IS_TYPE(descr, &PyMemberDescr_Type)) {
        PyMemberDef *member = ((PyMemberDescrObject *)descr)->d_member;
        PyObject **slot = (PyObject **)((char *)obj + member->offset);
        if (member->type == T_OBJECT_EX && !(member->flags & READONLY) && *slot != NULL && PyLong_CheckExact(*slot)) {
            int overflow;
            long v = PyLong_AsLongAndOverflow(*slot, &overflow);
            if (!overflow && (by >= 0 ? v <= LONG_MAX - by : v >= LONG_MIN - by)) {
                PyObject *sum = PyLong_FromLong(v + by);
                if (sum == NULL)
                    return -1;
                Py_SETREF(*slot, sum);
                return 0;
            }
        }
    }
    PyObject *o = PyObject_GetAttr(obj, name);
    if (o == NULL)
        return -1;
    PyObject *step = PyLong_FromLong(by);
    PyObject *sum = step == NULL ? NULL : PyNumber_Add(o, step);
    Py_DECREF(o);
    Py_XDECREF(step);
    if (sum == NULL)
        return -1;
    int rc = PyObject_SetAttr(obj, name, sum);
    Py_DECREF(sum);
    return rc;
}

/* min(*first, d[keys[0]], d[keys[1]], ...) (without *first where it is NULL) as Python's min() takes
 * it over numbers (the first unless a later one is smaller, NaN included), as a new float: NULL with
 * no exception where one is not a number (the node's Python method answers then), NULL with one on
 * error */
static inline PyObject *dict_min(PyObject *d, PyObject *const *keys, int count, const double *first)
{
    double m = first != NULL ? *first : 0.0, v;
    for (int k = 0; k < count; k++) {
        int ok = dict_number(d, keys[k], &v);
        if (ok <= 0)
            return NULL;
        if ((k == 0 && first == NULL) || v < m)
            m = v;
    }
    return PyFloat_FromDouble(m);
}

/* a module's interned attribute names, made at import */
typedef struct {
    PyObject **slot;
    const char *name;
} Interned;

static inline int intern_all(const Interned *names, size_t count)
{
    for (size_t k = 0; k < count; k++)
        if ((*names[k].slot = PyUnicode_InternFromString(names[k].name)) == NULL)
            return -1;
    return 0;
}

#endif
