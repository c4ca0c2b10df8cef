/* A can.Message made from C without running its Python __init__ (about 1.5 us a frame, a tenth of
 * a simulated run): the object is allocated by its type and its slots are filled as
 * `can.Message(arbitration_id=..., data=..., is_extended_id=..., channel=...)` fills them, every
 * other field at the constructor's default. Used where the type is python-can's own Message with
 * the slots this file knows (message_layout checks); any other type is called as before.
 * tests/test_cmessage.py compares every slot with the constructor's. Included by the nodes' C. */
#ifndef HIL_CMESSAGE_H
#define HIL_CMESSAGE_H

#include <Python.h>
#include <structmember.h>

enum {
    M_TIMESTAMP, M_ARBITRATION_ID, M_IS_EXTENDED_ID, M_IS_REMOTE_FRAME, M_IS_ERROR_FRAME, M_CHANNEL, M_IS_FD,
    M_IS_RX, M_BITRATE_SWITCH, M_ERROR_STATE_INDICATOR, M_DATA, M_DLC, M_COUNT
};

typedef struct {
    PyTypeObject *type; /* borrowed from the owner, who holds the type; NULL: call the type */
    Py_ssize_t offset[M_COUNT];
} MessageLayout;

static PyObject *message_zero_timestamp;

/* the slots' names, in the enum's order */
static const char *const message_field_cnames[M_COUNT] = {
    "timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel", "is_fd",
    "is_rx", "bitrate_switch", "error_state_indicator", "data", "dlc"};

/* Fill `layout` for `type`: the slots' offsets where `type` is can.message.Message with exactly
 * python-can 4's slots and its own __init__, else layout->type = NULL (the type is called). -1 on error. */
static inline int message_layout(PyObject *type, MessageLayout *layout)
{
    layout->type = NULL;
    if (!PyType_Check(type))
        return 0;
    PyTypeObject *tp = (PyTypeObject *)type;
    if (message_zero_timestamp == NULL && (message_zero_timestamp = PyFloat_FromDouble(0.0)) == NULL)
        return -1;
    PyObject *qualname = PyObject_GetAttrString(type, "__qualname__");
    PyObject *module = qualname == NULL ? NULL : PyObject_GetAttrString(type, "__module__");
    PyObject *slots = module == NULL ? NULL : PyObject_GetAttrString(type, "__slots__");
    int known = slots != NULL && PyUnicode_Check(qualname) && PyUnicode_Check(module)
                && PyUnicode_CompareWithASCIIString(qualname, "Message") == 0
                && PyUnicode_CompareWithASCIIString(module, "can.message") == 0
                && PySequence_Check(slots) && PySequence_Size(slots) == M_COUNT + 1 /* and __weakref__ */
                && tp->tp_base == &PyBaseObject_Type;
    Py_XDECREF(qualname);
    Py_XDECREF(module);
    Py_XDECREF(slots);
    if (PyErr_Occurred())
        return -1;
    if (!known)
        return 0;
    PyObject *dict = tp->tp_dict;
    PyObject *init = PyDict_GetItemString(dict, "__init__"); /* its own __init__, not a replaced one */
    if (init == NULL || !PyFunction_Check(init))
        return 0;
    PyObject *init_name = ((PyFunctionObject *)init)->func_qualname;
    if (!PyUnicode_Check(init_name) || PyUnicode_CompareWithASCIIString(init_name, "Message.__init__") != 0)
        return 0;
    for (int k = 0; k < M_COUNT; k++) {
        PyObject *descr = PyDict_GetItemString(dict, message_field_cnames[k]);
        if (descr == NULL || Py_TYPE(descr) != &PyMemberDescr_Type)
            return 0;
        PyMemberDef *member = ((PyMemberDescrObject *)descr)->d_member;
        if (member->type != T_OBJECT_EX || (member->flags & READONLY))
            return 0;
        layout->offset[k] = member->offset;
    }
    layout->type = tp;
    return 0;
}

static inline void message_set(PyObject *msg, Py_ssize_t offset, PyObject *value)
{
    PyObject **slot = (PyObject **)((char *)msg + offset);
    Py_XSETREF(*slot, Py_NewRef(value));
}

/* python-can's Message (message_fields_init), whose slots frame_attr reads directly, and its fields'
 * names (interned: the callers' interned names are these very objects) */
static MessageLayout message_fields;
static PyObject *message_field_names[M_COUNT];

/* at a module's init: 0, or -1 with an exception (the type stays held: it outlives the module) */
static inline int message_fields_init(void)
{
    for (int k = 0; k < M_COUNT; k++)
        if (message_field_names[k] == NULL && (message_field_names[k] = PyUnicode_InternFromString(message_field_cnames[k])) == NULL)
            return -1;
    PyObject *module = PyImport_ImportModule("can.message");
    PyObject *type = module == NULL ? NULL : PyObject_GetAttrString(module, "Message");
    Py_XDECREF(module);
    return type == NULL ? -1 : message_layout(type, &message_fields);
}

/* getattr(frame, name), a new reference: read from its slot where frame is exactly python-can's
 * Message (generic attribute access, plain slots: message_layout), name one of its fields (an
 * interned name) and the slot set; else by name (an unset slot's AttributeError, as getattr gives it) */
static inline PyObject *frame_attr(PyObject *frame, PyObject *name)
{
    if (message_fields.type != NULL && Py_IS_TYPE(frame, message_fields.type)
        && message_fields.type->tp_getattro == PyObject_GenericGetAttr) {
        for (int k = 0; k < M_COUNT; k++) {
            if (message_field_names[k] != name)
                continue;
            PyObject *v = *(PyObject **)((char *)frame + message_fields.offset[k]);
            if (v != NULL)
                return Py_NewRef(v);
            break;
        }
    }
    return PyObject_GetAttr(frame, name);
}

/* the truth of frame.name (a flag); -1 on error */
static inline int frame_flag(PyObject *frame, PyObject *name)
{
    PyObject *o = frame_attr(frame, name);
    if (o == NULL)
        return -1;
    int value = PyObject_IsTrue(o);
    Py_DECREF(o);
    return value;
}

/* `type(arbitration_id=id, data=data, is_extended_id=extended, channel=channel)`: data a bytes-like
 * object (kept if a bytearray, copied into one otherwise, as the constructor does) */
static inline PyObject *new_message(const MessageLayout *layout, PyObject *type, PyObject *id, PyObject *data,
                             PyObject *extended, PyObject *channel)
{
    static PyObject *kwnames;
    if (layout->type == NULL) {
        if (kwnames == NULL
            && (kwnames = Py_BuildValue("(ssss)", "arbitration_id", "data", "is_extended_id", "channel")) == NULL)
            return NULL;
        PyObject *args[] = {id, data, extended, channel};
        return PyObject_Vectorcall(type, args, 0, kwnames);
    }
    PyObject *array = PyByteArray_CheckExact(data) ? Py_NewRef(data) : PyByteArray_FromObject(data);
    if (array == NULL)
        return NULL;
    PyObject *dlc = PyLong_FromSsize_t(PyByteArray_GET_SIZE(array));
    PyObject *msg = dlc == NULL ? NULL : layout->type->tp_alloc(layout->type, 0);
    if (msg == NULL) {
        Py_DECREF(array);
        Py_XDECREF(dlc);
        return NULL;
    }
    const Py_ssize_t *at = layout->offset;
    message_set(msg, at[M_TIMESTAMP], message_zero_timestamp);
    message_set(msg, at[M_ARBITRATION_ID], id);
    message_set(msg, at[M_IS_EXTENDED_ID], extended);
    message_set(msg, at[M_IS_REMOTE_FRAME], Py_False);
    message_set(msg, at[M_IS_ERROR_FRAME], Py_False);
    message_set(msg, at[M_CHANNEL], channel);
    message_set(msg, at[M_IS_FD], Py_False);
    message_set(msg, at[M_IS_RX], Py_True);
    message_set(msg, at[M_BITRATE_SWITCH], Py_False);
    message_set(msg, at[M_ERROR_STATE_INDICATOR], Py_False);
    message_set(msg, at[M_DATA], array);
    message_set(msg, at[M_DLC], dlc);
    Py_DECREF(array);
    Py_DECREF(dlc);
    return msg;
}

#endif
