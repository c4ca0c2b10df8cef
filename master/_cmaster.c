/* The master's steady run phase around its compiled law, compiled (master.node.MasterNode): a
 * joint's state frame (the answer to a command) and the F/T sensor's force frame, the two it gets at
 * every slot and every sensor sample (on_frame), and a slot's bookkeeping and command frame after the
 * scheduler's choice (_run_slot). In a simulated run these were about a sixth of the time, in some
 * ten Python calls each (decode, fields, the answered command, the estimator, the statusword's
 * state, the force integral, the log; the choice, the command's state, the encoding, the frame).
 *
 * Fast(...) is made by MasterNode._compiled_frames; see there for its arguments. frame(node, now,
 * frame) reads and writes the node's own attributes (its instance dict), so the Python node stays
 * the one state; it returns the frames on_frame sends ([]) or None where anything is off this
 * path, and then nothing has been changed and on_frame goes on in Python. The path:
 *   - the run phase, `now` a Python float;
 *   - on the arm bus: a joint's state frame (standard identifier, data of its length, a compiled
 *     layout whose statusword is an integer) whose statusword is not a fault state: the command it
 *     answers marked answered, the estimator told (unless it is the ideal one, which ignores it),
 *     the drive state kept;
 *   - on the sensor bus: the force frame (the same checks): the force kept, the force task's
 *     integral updated as min(max(integral + error * dt, -limit), limit) with Python's min and max,
 *     the (time, force) logged.
 * slot(node, t, action) -> the command frame MasterNode._run_slot sends for the scheduler's action,
 *   or None (nothing changed) unless the action is a command (not SYNC) with a finite value that
 *   the joint's command layout encodes: the choice logged as a Choice, the command kept as sent and
 *   unanswered (answer deadline t + answer_timeout), latched (a synchronised scheme) or told to the
 *   estimator (not the ideal one, which ignores it), the frame.
 * tests/test_master_compiled.py gives a compiled and a Python master the same frames and slots and
 * compares their whole state after each.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

#include "../hil/_cmessage.h"
#include "../hil/_cnode.h"

static PyObject *s_arbitration_id, *s_is_extended_id, *s_is_remote_frame, *s_is_error_frame, *s_dlc, *s_data;
static PyObject *s_next_hb, *s_next_queued, *s_next_slot, *s_hb_first, *s_enable_deadline;
static PyObject *s_channel, *s_phase, *s_run, *s_stats, *s_rx, *s_unanswered, *s_u_answered, *s_estimator;
static PyObject *s_on_state, *s_drive, *s_decode, *s_force, *s_integral, *s_last_force_t, *s_log, *s_forces;

typedef struct {
    PyObject_HEAD
    PyObject *sensor_channel, *states, *status_name, *pos_name, *vel_name, *by_4f, *by_6f, *faults;
    PyObject *force_layout, *force_name;
    long force_id;
    Py_ssize_t force_len;
    int tell_estimator, integrate;
    double integral_limit, force_target;
    /* slot: per joint (frame id, layout) of its command, the controlword, the Choice class, ... */
    PyObject *commands, *cw_name, *tv_name, *controlword, *choice_type, *message_type, *arm_channel;
    double answer_timeout;
    int synchronized;
    PyObject *made_for; /* ((attribute name, object), ...): the node's own while they are the same */
    MessageLayout message; /* how message_type's frames are made */
} Fast;

static int Fast_traverse(Fast *self, visitproc visit, void *arg)
{
    Py_VISIT(self->states);
    Py_VISIT(self->by_4f);
    Py_VISIT(self->by_6f);
    Py_VISIT(self->faults);
    Py_VISIT(self->force_layout);
    Py_VISIT(self->commands);
    Py_VISIT(self->choice_type);
    Py_VISIT(self->message_type);
    Py_VISIT(self->made_for);
    return 0;
}

static int Fast_clear(Fast *self)
{
    Py_CLEAR(self->sensor_channel);
    Py_CLEAR(self->states);
    Py_CLEAR(self->status_name);
    Py_CLEAR(self->pos_name);
    Py_CLEAR(self->vel_name);
    Py_CLEAR(self->by_4f);
    Py_CLEAR(self->by_6f);
    Py_CLEAR(self->faults);
    Py_CLEAR(self->force_layout);
    Py_CLEAR(self->force_name);
    Py_CLEAR(self->commands);
    Py_CLEAR(self->cw_name);
    Py_CLEAR(self->tv_name);
    Py_CLEAR(self->controlword);
    Py_CLEAR(self->choice_type);
    Py_CLEAR(self->message_type);
    Py_CLEAR(self->arm_channel);
    Py_CLEAR(self->made_for);
    return 0;
}

static void Fast_dealloc(Fast *self)
{
    PyObject_GC_UnTrack(self);
    Fast_clear(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int Fast_init(Fast *self, PyObject *args, PyObject *kwds)
{
    static char *kwlist[] = {"sensor_channel", "states", "status_name", "pos_name", "vel_name",
                             "by_4f", "by_6f", "faults", "force_id", "force_len", "force_layout", "force_name",
                             "tell_estimator", "integrate", "integral_limit", "force_target", "commands", "cw_name",
                             "tv_name", "controlword", "choice_type", "message_type", "arm_channel",
                             "answer_timeout", "synchronized", "made_for", NULL};
    PyObject *sensor_channel, *states, *status_name, *pos_name, *vel_name, *by_4f, *by_6f, *faults;
    PyObject *force_layout, *force_name, *commands, *cw_name, *tv_name, *controlword, *choice_type, *message_type;
    PyObject *arm_channel, *made_for;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "OO!OOOO!O!O!lnOOppddO!OOOOOOdpO!", kwlist, &sensor_channel,
                                     &PyDict_Type, &states, &status_name, &pos_name, &vel_name, &PyDict_Type, &by_4f,
                                     &PyDict_Type, &by_6f, &PyTuple_Type, &faults, &self->force_id, &self->force_len,
                                     &force_layout, &force_name, &self->tell_estimator, &self->integrate,
                                     &self->integral_limit, &self->force_target, &PyList_Type, &commands, &cw_name,
                                     &tv_name, &controlword, &choice_type, &message_type, &arm_channel,
                                     &self->answer_timeout, &self->synchronized, &PyTuple_Type, &made_for))
        return -1;
    for (Py_ssize_t k = 0; k < PyTuple_GET_SIZE(made_for); k++) {
        PyObject *pair = PyTuple_GET_ITEM(made_for, k);
        if (!PyTuple_Check(pair) || PyTuple_GET_SIZE(pair) != 2 || !PyUnicode_Check(PyTuple_GET_ITEM(pair, 0))) {
            PyErr_SetString(PyExc_TypeError, "made_for: (attribute name, object) pairs");
            return -1;
        }
    }
    PyObject *key, *entry;
    Py_ssize_t pos = 0;
    while (PyDict_Next(states, &pos, &key, &entry))
        if (!PyTuple_Check(entry) || PyTuple_GET_SIZE(entry) != 3 || !PyLong_Check(PyTuple_GET_ITEM(entry, 0))
            || !PyLong_Check(PyTuple_GET_ITEM(entry, 2))) {
            PyErr_SetString(PyExc_TypeError, "states: frame id -> (index, layout, length)");
            return -1;
        }
    for (Py_ssize_t k = 0; k < PyList_GET_SIZE(commands); k++) {
        PyObject *c = PyList_GET_ITEM(commands, k);
        if (!PyTuple_Check(c) || PyTuple_GET_SIZE(c) != 2) {
            PyErr_SetString(PyExc_TypeError, "commands: (frame id, layout) per joint");
            return -1;
        }
    }
    if (!PyType_Check(choice_type) || !PyType_IsSubtype((PyTypeObject *)choice_type, &PyTuple_Type)) {
        PyErr_SetString(PyExc_TypeError, "choice_type: a NamedTuple class");
        return -1;
    }
    Fast_clear(self);
    PyObject **slots[] = {&self->sensor_channel, &self->states, &self->status_name,
                          &self->pos_name, &self->vel_name, &self->by_4f, &self->by_6f, &self->faults,
                          &self->force_layout, &self->force_name, &self->commands, &self->cw_name, &self->tv_name,
                          &self->controlword, &self->choice_type, &self->message_type, &self->arm_channel,
                          &self->made_for};
    PyObject *given[] = {sensor_channel, states, status_name, pos_name, vel_name, by_4f, by_6f, faults,
                         force_layout, force_name, commands, cw_name, tv_name, controlword, choice_type, message_type,
                         arm_channel, made_for};
    for (size_t k = 0; k < sizeof(given) / sizeof(given[0]); k++) {
        Py_INCREF(given[k]);
        *slots[k] = given[k];
    }
    return message_layout(message_type, &self->message);
}

/* 1 while every attribute in made_for is still the object this was made for (0: the Python path), -1 */
static int mine(Fast *self, PyObject *d)
{
    for (Py_ssize_t k = 0; k < PyTuple_GET_SIZE(self->made_for); k++) {
        PyObject *pair = PyTuple_GET_ITEM(self->made_for, k);
        PyObject *o = PyDict_GetItemWithError(d, PyTuple_GET_ITEM(pair, 0));
        if (o == NULL)
            return PyErr_Occurred() ? -1 : 0;
        if (o != PyTuple_GET_ITEM(pair, 1))
            return 0;
    }
    return 1;
}

/* the decoded values (a dict, new reference) of a data frame of `length` bytes, standard identifier,
 * neither remote nor error; Py_None (new reference) where it is not one; NULL on error */
static PyObject *values_of(PyObject *frame, PyObject *layout, Py_ssize_t length)
{
    int ext = attr_flag(frame, s_is_extended_id), remote = attr_flag(frame, s_is_remote_frame);
    int error = attr_flag(frame, s_is_error_frame);
    if (ext < 0 || remote < 0 || error < 0)
        return NULL;
    if (ext || remote || error)
        Py_RETURN_NONE;
    PyObject *dlc = PyObject_GetAttr(frame, s_dlc);
    if (dlc == NULL)
        return NULL;
    Py_ssize_t n = PyLong_Check(dlc) ? PyLong_AsSsize_t(dlc) : -1;
    Py_DECREF(dlc);
    if (n == -1 && PyErr_Occurred())
        PyErr_Clear();
    if (n != length)
        Py_RETURN_NONE;
    PyObject *data = PyObject_GetAttr(frame, s_data);
    if (data == NULL)
        return NULL;
    PyObject *bytes = PyBytes_FromObject(data);
    Py_DECREF(data);
    if (bytes == NULL)
        return NULL;
    if (PyBytes_GET_SIZE(bytes) != length) {
        Py_DECREF(bytes);
        Py_RETURN_NONE;
    }
    PyObject *call[] = {layout, bytes};
    PyObject *values = PyObject_VectorcallMethod(s_decode, call, 2 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
    Py_DECREF(bytes);
    if (values != NULL && !PyDict_Check(values)) {
        Py_DECREF(values);
        Py_RETURN_NONE;
    }
    return values;
}

/* float(values[name]) of an int or a float (new reference); NULL with no error where it is neither */
static PyObject *as_float(PyObject *values, PyObject *name)
{
    PyObject *o = PyDict_GetItemWithError(values, name);
    if (o == NULL)
        return NULL;
    if (PyFloat_CheckExact(o)) {
        Py_INCREF(o);
        return o;
    }
    if (!PyLong_CheckExact(o))
        return NULL;
    double x = PyLong_AsDouble(o);
    if (x == -1.0 && PyErr_Occurred()) {
        PyErr_Clear();
        return NULL;
    }
    return PyFloat_FromDouble(x);
}

#define FALLBACK()          \
    do {                    \
        rc = 0;             \
        goto done;          \
    } while (0)
#define FAIL()              \
    do {                    \
        rc = -1;            \
        goto done;          \
    } while (0)

static PyObject *state_frame(Fast *self, PyObject *d, PyObject *now, PyObject *frame)
{
    int rc = 1;
    PyObject *values = NULL, *pos = NULL, *vel = NULL, *entry = NULL, *fid = NULL;
    fid = PyObject_GetAttr(frame, s_arbitration_id);
    if (fid == NULL)
        FAIL();
    entry = PyDict_GetItemWithError(self->states, fid); /* (index, layout, length) */
    if (entry == NULL) {
        if (PyErr_Occurred())
            FAIL();
        FALLBACK();
    }
    Py_INCREF(entry);
    PyObject *index = PyTuple_GET_ITEM(entry, 0), *layout = PyTuple_GET_ITEM(entry, 1);
    Py_ssize_t length = PyLong_AsSsize_t(PyTuple_GET_ITEM(entry, 2));
    if (length == -1 && PyErr_Occurred())
        FAIL();
    values = values_of(frame, layout, length);
    if (values == NULL)
        FAIL();
    if (values == Py_None)
        FALLBACK();
    PyObject *status_obj = PyDict_GetItemWithError(values, self->status_name);
    if (status_obj == NULL || !PyLong_CheckExact(status_obj)) {
        if (PyErr_Occurred())
            FAIL();
        FALLBACK();
    }
    long status = PyLong_AsLong(status_obj);
    if (status == -1 && PyErr_Occurred()) {
        PyErr_Clear();
        FALLBACK();
    }
    pos = as_float(values, self->pos_name);
    vel = pos == NULL ? NULL : as_float(values, self->vel_name);
    if (vel == NULL) {
        if (PyErr_Occurred())
            FAIL();
        FALLBACK();
    }
    /* cia402.state_of: the 0x4F mask's states, else the 0x6F mask's */
    PyObject *key = PyLong_FromLong(status & 0x4F);
    if (key == NULL)
        FAIL();
    PyObject *state = PyDict_GetItemWithError(self->by_4f, key);
    Py_DECREF(key);
    if (state == NULL) {
        if (PyErr_Occurred())
            FAIL();
        key = PyLong_FromLong(status & 0x6F);
        if (key == NULL)
            FAIL();
        state = PyDict_GetItemWithError(self->by_6f, key);
        Py_DECREF(key);
        if (state == NULL && PyErr_Occurred())
            FAIL();
    }
    for (Py_ssize_t k = 0; state != NULL && k < PyTuple_GET_SIZE(self->faults); k++)
        if (PyTuple_GET_ITEM(self->faults, k) == state)
            FALLBACK(); /* the master stops the arm: Python */
    Py_XINCREF(state);
    PyObject *unanswered = PyDict_GetItemWithError(d, s_unanswered), *u_answered = PyDict_GetItemWithError(d, s_u_answered);
    PyObject *drive = PyDict_GetItemWithError(d, s_drive), *stats = PyDict_GetItemWithError(d, s_stats);
    if (unanswered == NULL || u_answered == NULL || drive == NULL || stats == NULL || !PyList_Check(unanswered)
        || !PyList_Check(drive)) {
        Py_XDECREF(state);
        if (PyErr_Occurred())
            FAIL();
        FALLBACK();
    }
    Py_ssize_t i = PyLong_AsSsize_t(index);
    if (i < 0 || i >= PyList_GET_SIZE(unanswered) || i >= PyList_GET_SIZE(drive)) {
        Py_XDECREF(state);
        if (PyErr_Occurred())
            FAIL();
        FALLBACK();
    }
    /* on the path: the changes, in on_frame's order */
    if (attr_add(stats, s_rx, 1) < 0) {
        Py_XDECREF(state);
        FAIL();
    }
    PyObject *pending = PyList_GET_ITEM(unanswered, i);
    if (pending != Py_None) {
        PyObject *value = PySequence_GetItem(pending, 0);
        int bad = value == NULL || PyObject_SetItem(u_answered, index, value) < 0;
        Py_XDECREF(value);
        if (bad) {
            Py_XDECREF(state);
            FAIL();
        }
        Py_INCREF(Py_None);
        PyList_SetItem(unanswered, i, Py_None);
    }
    if (self->tell_estimator) {
        PyObject *estimator = PyDict_GetItemWithError(d, s_estimator);
        if (estimator == NULL) {
            Py_XDECREF(state);
            if (!PyErr_Occurred())
                PyErr_SetString(PyExc_AttributeError, "estimator");
            FAIL();
        }
        PyObject *call[] = {estimator, now, index, pos, vel};
        PyObject *r = PyObject_VectorcallMethod(s_on_state, call, 5 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
        if (r == NULL) {
            Py_XDECREF(state);
            FAIL();
        }
        Py_DECREF(r);
    }
    if (state != NULL)
        PyList_SetItem(drive, i, state); /* steals */
done:
    Py_XDECREF(fid);
    Py_XDECREF(entry);
    Py_XDECREF(values);
    Py_XDECREF(pos);
    Py_XDECREF(vel);
    if (rc < 0)
        return NULL;
    if (rc == 0)
        Py_RETURN_NONE;
    return PyList_New(0);
}

static PyObject *force_frame(Fast *self, PyObject *d, PyObject *now_obj, PyObject *frame)
{
    int rc = 1;
    PyObject *values = NULL, *force = NULL;
    if (self->force_id < 0)
        FALLBACK();
    PyObject *fid = PyObject_GetAttr(frame, s_arbitration_id);
    if (fid == NULL)
        FAIL();
    long id = PyLong_Check(fid) ? PyLong_AsLong(fid) : -1;
    Py_DECREF(fid);
    if (id == -1 && PyErr_Occurred())
        PyErr_Clear();
    if (id != self->force_id)
        FALLBACK();
    values = values_of(frame, self->force_layout, self->force_len);
    if (values == NULL)
        FAIL();
    if (values == Py_None)
        FALLBACK();
    force = as_float(values, self->force_name);
    if (force == NULL) {
        if (PyErr_Occurred())
            FAIL();
        FALLBACK();
    }
    PyObject *stats = PyDict_GetItemWithError(d, s_stats), *log = PyDict_GetItemWithError(d, s_log);
    PyObject *last = PyDict_GetItemWithError(d, s_last_force_t), *integral = PyDict_GetItemWithError(d, s_integral);
    if (stats == NULL || log == NULL || last == NULL || integral == NULL) {
        if (PyErr_Occurred())
            FAIL();
        FALLBACK();
    }
    double new_integral = 0.0;
    int integrate = self->integrate && last != Py_None;
    if (integrate) {
        if (!PyFloat_CheckExact(last) || !PyFloat_CheckExact(integral))
            FALLBACK();
        double limit = self->integral_limit;
        double f_err = self->force_target - PyFloat_AS_DOUBLE(force);
        double x = PyFloat_AS_DOUBLE(integral) + f_err * (PyFloat_AS_DOUBLE(now_obj) - PyFloat_AS_DOUBLE(last));
        double lo = -limit;
        x = lo > x ? lo : x;         /* max(x, -limit) */
        new_integral = limit < x ? limit : x; /* min(., limit) */
    }
    PyObject *forces = PyObject_GetAttr(log, s_forces);
    if (forces == NULL)
        FAIL();
    if (!PyList_Check(forces)) {
        Py_DECREF(forces);
        FALLBACK();
    }
    /* on the path: the changes, in on_frame's order */
    PyObject *pair = PyTuple_Pack(2, now_obj, force);
    int bad = pair == NULL || attr_add(stats, s_rx, 1) < 0 || PyDict_SetItem(d, s_force, force) < 0;
    if (!bad && integrate) {
        PyObject *x = PyFloat_FromDouble(new_integral);
        bad = x == NULL || PyDict_SetItem(d, s_integral, x) < 0;
        Py_XDECREF(x);
    }
    if (!bad && self->integrate)
        bad = PyDict_SetItem(d, s_last_force_t, now_obj) < 0;
    if (!bad)
        bad = PyList_Append(forces, pair) < 0;
    Py_XDECREF(pair);
    Py_DECREF(forces);
    if (bad)
        FAIL();
done:
    Py_XDECREF(values);
    Py_XDECREF(force);
    if (rc < 0)
        return NULL;
    if (rc == 0)
        Py_RETURN_NONE;
    return PyList_New(0);
}

static PyObject *Fast_frame(Fast *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "frame(node, now, frame)");
        return NULL;
    }
    PyObject *node = args[0], *now = args[1], *frame = args[2];
    if (!PyFloat_CheckExact(now))
        Py_RETURN_NONE;
    PyObject *d = PyObject_GenericGetDict(node, NULL);
    if (d == NULL)
        return NULL;
    PyObject *out = NULL;
    PyObject *phase = PyDict_GetItemWithError(d, s_phase);
    if (phase == NULL || !PyUnicode_Check(phase)) {
        if (!PyErr_Occurred())
            out = Py_NewRef(Py_None);
        goto end;
    }
    int run = PyUnicode_Compare(phase, s_run);
    if (run == -1 && PyErr_Occurred())
        goto end;
    if (run != 0) {
        out = Py_NewRef(Py_None);
        goto end;
    }
    int same = mine(self, d);
    if (same <= 0) {
        if (same == 0)
            out = Py_NewRef(Py_None);
        goto end;
    }
    PyObject *channel = PyObject_GetAttr(frame, s_channel);
    if (channel == NULL)
        goto end;
    int sensor = self->sensor_channel == Py_None ? 0 : PyObject_RichCompareBool(channel, self->sensor_channel, Py_EQ);
    Py_DECREF(channel);
    if (sensor < 0)
        goto end;
    out = sensor ? force_frame(self, d, now, frame) : state_frame(self, d, now, frame);
end:
    Py_DECREF(d);
    return out;
}


static PyObject *s_choices, *s_law, *s_last_error, *s_u_sent, *s_latched, *s_on_applied, *s_encode;

/* MasterNode._run_slot after the scheduler's choice, for a command (not SYNC) with a finite value
 * that the command's layout encodes: the choice logged, the command kept as sent and unanswered,
 * latched or told to the estimator, the frame; None (nothing changed) for anything else */
static PyObject *Fast_slot(Fast *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "slot(node, t, action)");
        return NULL;
    }
    PyObject *node = args[0], *t = args[1], *action = args[2];
    if (!PyFloat_CheckExact(t) || !PyTuple_Check(action) || PyTuple_GET_SIZE(action) != 2)
        Py_RETURN_NONE;
    PyObject *joint = PyTuple_GET_ITEM(action, 0), *value = PyTuple_GET_ITEM(action, 1);
    if (!PyLong_CheckExact(joint) || !PyFloat_CheckExact(value) || !isfinite(PyFloat_AS_DOUBLE(value)))
        Py_RETURN_NONE;
    Py_ssize_t k = PyLong_AsSsize_t(joint);
    if (k == -1 && PyErr_Occurred()) {
        PyErr_Clear();
        Py_RETURN_NONE;
    }
    if (k < 0 || k >= PyList_GET_SIZE(self->commands))
        Py_RETURN_NONE;
    PyObject *command = PyList_GET_ITEM(self->commands, k);
    /* the frame's data first: where the layout leaves it to cantools, the Python path */
    PyObject *values = PyDict_New();
    if (values == NULL || PyDict_SetItem(values, self->cw_name, self->controlword) < 0
        || PyDict_SetItem(values, self->tv_name, value) < 0) {
        Py_XDECREF(values);
        return NULL;
    }
    PyObject *call[] = {PyTuple_GET_ITEM(command, 1), values, Py_True};
    PyObject *data = PyObject_VectorcallMethod(s_encode, call, 3 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
    Py_DECREF(values);
    if (data == NULL)
        return NULL;
    if (!PyBytes_Check(data)) {
        Py_DECREF(data);
        Py_RETURN_NONE;
    }
    PyObject *d = PyObject_GenericGetDict(node, NULL), *out = NULL, *choice = NULL, *fields = NULL;
    PyObject *choices = NULL, *last_error = NULL, *pending = NULL;
    if (d == NULL)
        goto end;
    int same = mine(self, d);
    if (same <= 0) {
        if (same == 0)
            out = Py_NewRef(Py_None);
        goto end;
    }
    PyObject *log = PyDict_GetItemWithError(d, s_log), *force = PyDict_GetItemWithError(d, s_force);
    PyObject *law = PyDict_GetItemWithError(d, s_law), *u_sent = PyDict_GetItemWithError(d, s_u_sent);
    PyObject *unanswered = PyDict_GetItemWithError(d, s_unanswered);
    PyObject *latched = PyDict_GetItemWithError(d, s_latched), *estimator = PyDict_GetItemWithError(d, s_estimator);
    if (log == NULL || force == NULL || law == NULL || u_sent == NULL || unanswered == NULL || latched == NULL
        || estimator == NULL || !PyList_Check(unanswered) || k >= PyList_GET_SIZE(unanswered)) {
        if (!PyErr_Occurred())
            out = Py_NewRef(Py_None);
        goto end;
    }
    choices = PyObject_GetAttr(log, s_choices);
    last_error = choices == NULL ? NULL : PyObject_GetAttr(law, s_last_error);
    if (last_error == NULL)
        goto end;
    if (!PyList_Check(choices)) {
        out = Py_NewRef(Py_None);
        goto end;
    }
    /* Choice(t, joint, value, force, task_error), as its NamedTuple __new__ makes it */
    fields = PyTuple_Pack(5, t, joint, value, force, last_error);
    PyObject *pack = fields == NULL ? NULL : PyTuple_Pack(1, fields);
    choice = pack == NULL ? NULL : PyTuple_Type.tp_new((PyTypeObject *)self->choice_type, pack, NULL);
    Py_XDECREF(pack);
    if (choice == NULL)
        goto end;
    pending = Py_BuildValue("(Od)", value, PyFloat_AS_DOUBLE(t) + self->answer_timeout);
    if (pending == NULL || PyList_Append(choices, choice) < 0 || PyObject_SetItem(u_sent, joint, value) < 0)
        goto end;
    PyList_SetItem(unanswered, k, pending); /* steals */
    pending = NULL;
    if (self->synchronized) {
        if (PyObject_SetItem(latched, joint, value) < 0)
            goto end;
    } else if (self->tell_estimator) {
        PyObject *ecall[] = {estimator, t, joint, value};
        PyObject *r = PyObject_VectorcallMethod(s_on_applied, ecall, 4 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
        if (r == NULL)
            goto end;
        Py_DECREF(r);
    }
    out = new_message(&self->message, self->message_type, PyTuple_GET_ITEM(command, 0), data, Py_False,
                      self->arm_channel);
end:
    Py_XDECREF(d);
    Py_XDECREF(data);
    Py_XDECREF(choices);
    Py_XDECREF(last_error);
    Py_XDECREF(fields);
    Py_XDECREF(choice);
    Py_XDECREF(pending);
    return out;
}

/* wakeup(node) -> MasterNode.next_wakeup() in the run phase (the heartbeat, queue, slot, heartbeat
 * deadline and enable deadline, the earliest); None in any other phase or where one is not a number
 * (the Python method's) */
static PyObject *Fast_wakeup(Fast *self, PyObject *node)
{
    (void)self;
    PyObject *d = PyObject_GenericGetDict(node, NULL);
    if (d == NULL)
        return NULL;
    PyObject *out = NULL;
    PyObject *phase = PyDict_GetItemWithError(d, s_phase);
    int run = phase != NULL && PyUnicode_CheckExact(phase) ? PyUnicode_Compare(phase, s_run) : 1;
    if (!PyErr_Occurred()) {
        PyObject *keys[] = {s_next_hb, s_next_queued, s_next_slot, s_hb_first, s_enable_deadline};
        out = run == 0 ? dict_min(d, keys, 5, NULL) : NULL; /* (and min(..., inf): the retry, not in "run") */
        if (out == NULL && !PyErr_Occurred())
            out = Py_NewRef(Py_None);
    }
    Py_DECREF(d);
    return out;
}

/* timer(node, now): None (the slot's Python, which calls `slot`) */
static PyObject *Fast_timer(Fast *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    (void)args;
    (void)nargs;
    Py_RETURN_NONE;
}

static PyMethodDef Fast_methods[] = {
    {"wakeup", (PyCFunction)Fast_wakeup, METH_O,
     "wakeup(node) -> node.next_wakeup() in the run phase, or None where the Python method must answer"},
    {"timer", (PyCFunction)(void (*)(void))Fast_timer, METH_FASTCALL, "timer(node, now) -> None: on_timer answers"},
    {"frame", (PyCFunction)(void (*)(void))Fast_frame, METH_FASTCALL,
     "frame(node, now, frame) -> the frames on_frame sends for a run-phase state or force frame, or None"},
    {"slot", (PyCFunction)(void (*)(void))Fast_slot, METH_FASTCALL,
     "slot(node, t, action) -> the command frame _run_slot sends for the scheduler's action, or None"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject FastType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "master._cmaster.Fast",
    .tp_basicsize = sizeof(Fast),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_doc = "The master's run-phase state and force frames, compiled (see the module's source).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Fast_init,
    .tp_dealloc = (destructor)Fast_dealloc,
    .tp_traverse = (traverseproc)Fast_traverse,
    .tp_clear = (inquiry)Fast_clear,
    .tp_methods = Fast_methods,
};

/* new_message(type, arbitration_id, data, is_extended_id, channel): a frame as the compiled paths make
 * it (hil/_cmessage.h), for the test that compares it with the constructor's */
static PyObject *module_new_message(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "new_message(type, arbitration_id, data, is_extended_id, channel)");
        return NULL;
    }
    MessageLayout layout;
    if (message_layout(args[0], &layout) < 0)
        return NULL;
    return new_message(&layout, args[0], args[1], args[2], args[3], args[4]);
}

static PyMethodDef module_methods[] = {
    {"new_message", (PyCFunction)(void (*)(void))module_new_message, METH_FASTCALL,
     "new_message(type, arbitration_id, data, is_extended_id, channel) -> a frame as the compiled paths make it"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "master._cmaster", "The master's run-phase frames, compiled.", -1,
    module_methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__cmaster(void)
{
    static const Interned names[] = {
        {&s_arbitration_id, "arbitration_id"}, {&s_is_extended_id, "is_extended_id"},
        {&s_is_remote_frame, "is_remote_frame"}, {&s_is_error_frame, "is_error_frame"}, {&s_dlc, "dlc"},
        {&s_data, "data"}, {&s_channel, "channel"}, {&s_phase, "phase"}, {&s_run, "run"}, {&s_stats, "stats"},
        {&s_rx, "rx"}, {&s_unanswered, "_unanswered"}, {&s_u_answered, "u_answered"}, {&s_estimator, "estimator"},
        {&s_on_state, "on_state"}, {&s_drive, "drive"}, {&s_decode, "decode"}, {&s_force, "force"},
        {&s_integral, "integral"}, {&s_last_force_t, "_last_force_t"}, {&s_log, "log"}, {&s_forces, "forces"},
        {&s_choices, "choices"}, {&s_law, "law"}, {&s_last_error, "last_error"}, {&s_u_sent, "u_sent"},
        {&s_latched, "latched"}, {&s_on_applied, "on_applied"}, {&s_encode, "encode"}, {&s_next_hb, "_next_hb"},
        {&s_next_queued, "_next_queued"}, {&s_next_slot, "_next_slot"}, {&s_hb_first, "_hb_first"},
        {&s_enable_deadline, "_enable_deadline"},
    };
    if (intern_all(names, sizeof(names) / sizeof(names[0])) < 0)
        return NULL;
    if (PyType_Ready(&FastType) < 0)
        return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL)
        return NULL;
    Py_INCREF(&FastType);
    if (PyModule_AddObject(m, "Fast", (PyObject *)&FastType) < 0) {
        Py_DECREF(&FastType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
