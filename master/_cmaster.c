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
#include <string.h>

#include "../hil/_ccapi.h"
#include "../hil/_cmessage.h"
#include "../hil/_cnode.h"

static PlantCAPI *plant_api;
static ChainCAPI *chain_api;
static LawCAPI *law_api;
static CodecCAPI *codec_api;

static PyObject *s_arbitration_id, *s_is_extended_id, *s_is_remote_frame, *s_is_error_frame, *s_dlc, *s_data;
static PyObject *s_next_hb, *s_next_queued, *s_next_slot, *s_hb_first, *s_enable_deadline;
static PyObject *s_channel, *s_phase, *s_run, *s_stats, *s_rx, *s_unanswered, *s_u_answered, *s_estimator;
static PyObject *s_on_state, *s_drive, *s_decode, *s_force, *s_integral, *s_last_force_t, *s_log, *s_forces;

static PyTypeObject FastType;

typedef struct {
    PyObject_HEAD
    PyObject *sensor_channel, *states, *status_name, *pos_name, *vel_name, *by_4f, *by_6f, *faults;
    PyObject *force_layout, *force_name;
    PyObject *heartbeats; /* frame id -> (joint index, layout, length) of the joints' heartbeats */
    double heartbeat_timeout;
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
    /* timer: the scheduler's slot (see Fast_timer); scheme 0 where there is none */
    int scheme, n, force_task;
    double duration, max_catch_up, stiffness;
    PyObject *claw, *chain, *terms; /* the law's, arm's and plant's compiled parts (terms: Py_None to ask the estimator) */
    PyObject *parts; /* ((object, attribute name, the object it was made for), ...) */
    PyObject *empty; /* numpy.empty: scheme A's kept command */
    /* schemes C and D's SYNC slot: the frame's id, data and extended flag (codec.sync()'s) and the
     * value its Choice logs (master.schedulers.SYNC's); sync_id NULL: the slot is Python's */
    PyObject *sync_id, *sync_data, *sync_extended, *sync_value, *sync_joint;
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
    Py_VISIT(self->heartbeats);
    Py_VISIT(self->claw);
    Py_VISIT(self->chain);
    Py_VISIT(self->terms);
    Py_VISIT(self->parts);
    Py_VISIT(self->empty);
    Py_VISIT(self->sync_data);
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
    Py_CLEAR(self->heartbeats);
    Py_CLEAR(self->claw);
    Py_CLEAR(self->chain);
    Py_CLEAR(self->terms);
    Py_CLEAR(self->parts);
    Py_CLEAR(self->empty);
    Py_CLEAR(self->sync_id);
    Py_CLEAR(self->sync_data);
    Py_CLEAR(self->sync_extended);
    Py_CLEAR(self->sync_value);
    Py_CLEAR(self->sync_joint);
    self->scheme = 0;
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
                             "answer_timeout", "synchronized", "made_for", "slot", "heartbeats",
                             "heartbeat_timeout", "sync", NULL};
    PyObject *sensor_channel, *states, *status_name, *pos_name, *vel_name, *by_4f, *by_6f, *faults;
    PyObject *force_layout, *force_name, *commands, *cw_name, *tv_name, *controlword, *choice_type, *message_type;
    PyObject *arm_channel, *made_for, *slot = Py_None, *heartbeats = NULL, *sync = Py_None;
    double heartbeat_timeout = 0.0;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "OO!OOOO!O!O!lnOOppddO!OOOOOOdpO!|OO!dO", kwlist, &sensor_channel,
                                     &PyDict_Type, &states, &status_name, &pos_name, &vel_name, &PyDict_Type, &by_4f,
                                     &PyDict_Type, &by_6f, &PyTuple_Type, &faults, &self->force_id, &self->force_len,
                                     &force_layout, &force_name, &self->tell_estimator, &self->integrate,
                                     &self->integral_limit, &self->force_target, &PyList_Type, &commands, &cw_name,
                                     &tv_name, &controlword, &choice_type, &message_type, &arm_channel,
                                     &self->answer_timeout, &self->synchronized, &PyTuple_Type, &made_for, &slot,
                                     &PyDict_Type, &heartbeats, &heartbeat_timeout, &sync))
        return -1;
    PyObject *sync_id = NULL, *sync_data = NULL, *sync_extended = NULL, *sync_value = NULL;
    if (sync != Py_None && !PyArg_ParseTuple(sync, "O!O!O!O!;sync: (frame id, data, extended, the Choice's value)",
                                             &PyLong_Type, &sync_id, &PyBytes_Type, &sync_data, &PyBool_Type,
                                             &sync_extended, &PyFloat_Type, &sync_value))
        return -1;
    if (heartbeats != NULL) {
        PyObject *hk, *he;
        Py_ssize_t hp = 0;
        while (PyDict_Next(heartbeats, &hp, &hk, &he))
            if (!PyTuple_Check(he) || PyTuple_GET_SIZE(he) != 3 || !PyLong_Check(PyTuple_GET_ITEM(he, 0))
                || !PyLong_Check(PyTuple_GET_ITEM(he, 2))) {
                PyErr_SetString(PyExc_TypeError, "heartbeats: frame id -> (index, layout, length)");
                return -1;
            }
    }
    int scheme = 0, n = 0, force_task = 0;
    double duration = 0.0, max_catch_up = 0.0, stiffness = 0.0;
    PyObject *claw = NULL, *chain = NULL, *terms = NULL, *parts = NULL, *empty = NULL;
    if (slot != Py_None) {
        const char *name;
        if (!PyArg_ParseTuple(slot, "sOOOO!Odddp;slot: (scheme, Law, Chain, Terms or None, parts, numpy.empty, "
                              "duration, max_catch_up, stiffness_model, force task)", &name, &claw,
                              &chain, &terms, &PyTuple_Type, &parts, &empty, &duration, &max_catch_up, &stiffness,
                              &force_task))
            return -1;
        if (strlen(name) != 1 || name[0] < 'A' || name[0] > 'E') {
            PyErr_SetString(PyExc_ValueError, "slot: scheme A to E");
            return -1;
        }
        scheme = name[0];
        if (!PyObject_TypeCheck(claw, law_api->law_type) || !PyObject_TypeCheck(chain, chain_api->chain_type)
            || (terms != Py_None && !PyObject_TypeCheck(terms, plant_api->terms_type))) {
            PyErr_SetString(PyExc_TypeError, "slot: a compiled Law, Chain and Terms (or None)");
            return -1;
        }
        int cn, cm;
        chain_api->size(chain, &cn, &cm);
        n = law_api->size(claw);
        if (n < 1 || cn != n || cm != n || (terms != Py_None && plant_api->count(terms) != n)
            || n != PyList_GET_SIZE(commands)) {
            PyErr_SetString(PyExc_ValueError, "slot: the law, the chain, the plant and the commands for one n x n arm");
            return -1;
        }
        for (Py_ssize_t k = 0; k < PyTuple_GET_SIZE(parts); k++) {
            PyObject *part = PyTuple_GET_ITEM(parts, k);
            if (!PyTuple_Check(part) || PyTuple_GET_SIZE(part) != 3 || !PyUnicode_Check(PyTuple_GET_ITEM(part, 1))) {
                PyErr_SetString(PyExc_TypeError, "slot: parts: (object, attribute name, object) triples");
                return -1;
            }
        }
    }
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
    self->heartbeats = heartbeats != NULL ? Py_NewRef(heartbeats) : PyDict_New();
    self->heartbeat_timeout = heartbeat_timeout;
    if (self->heartbeats == NULL)
        return -1;
    if (scheme) {
        self->claw = Py_NewRef(claw);
        self->chain = Py_NewRef(chain);
        self->terms = Py_NewRef(terms);
        self->parts = Py_NewRef(parts);
        self->empty = Py_NewRef(empty);
        self->n = n;
        self->duration = duration;
        self->max_catch_up = max_catch_up;
        self->stiffness = stiffness;
        self->force_task = force_task;
        self->scheme = scheme;
    }
    if (sync_id != NULL) {
        self->sync_joint = PyLong_FromLong(-1);
        if (self->sync_joint == NULL)
            return -1;
        self->sync_id = Py_NewRef(sync_id);
        self->sync_data = Py_NewRef(sync_data);
        self->sync_extended = Py_NewRef(sync_extended);
        self->sync_value = Py_NewRef(sync_value);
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

/* whether the frame is a data frame with a dlc of `length`, standard identifier, neither remote
 * nor error: 1, 0, or -1 on error */
static int data_frame_of(PyObject *frame, Py_ssize_t length)
{
    int ext = frame_flag(frame, s_is_extended_id), remote = frame_flag(frame, s_is_remote_frame);
    int error = frame_flag(frame, s_is_error_frame);
    if (ext < 0 || remote < 0 || error < 0)
        return -1;
    if (ext || remote || error)
        return 0;
    PyObject *dlc = frame_attr(frame, s_dlc);
    if (dlc == NULL)
        return -1;
    Py_ssize_t n = PyLong_Check(dlc) ? PyLong_AsSsize_t(dlc) : -1;
    Py_DECREF(dlc);
    if (n == -1 && PyErr_Occurred())
        PyErr_Clear();
    return n == length;
}

/* the decoded values (a dict, new reference) of a data frame of `length` bytes (data_frame_of);
 * Py_None (new reference) where it is not one; NULL on error */
static PyObject *values_of(PyObject *frame, PyObject *layout, Py_ssize_t length)
{
    int is = data_frame_of(frame, length);
    if (is <= 0)
        return is < 0 ? NULL : Py_NewRef(Py_None);
    PyObject *data = frame_attr(frame, s_data);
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

/* A data frame of `length` bytes (standard identifier, neither remote nor error) decoded by a
 * compiled Layout into C arrays (hil/_ccapi.h), without the dict values_of makes: 1 with *out
 * filled, 0 where values_of answers None, 2 where values_of must answer (another layout type, data
 * that is neither bytes nor a bytearray), -1 on error. The values are the dict's: for a signal name,
 * codec_api->index_of gives the one the dict holds. */
#define MAX_DECODED 64
typedef struct {
    long long raw[MAX_DECODED];
    double value[MAX_DECODED];
    int is_int[MAX_DECODED];
} Decoded;

/* A frame as the paths below read it: the can.Message, or (frame NULL) a standard data frame's
 * fields from a record (SteadyRecordCAPI, hil/_ccapi.h), where nothing but a compiled layout decodes */
typedef struct {
    PyObject *frame;
    const RecordFrame *record;
} View;

static int decode_frame(PyObject *frame, PyObject *layout, Py_ssize_t length, Decoded *out);

/* decode_frame of either kind: for a record, 0 (Python's path) where decode_frame would say 2 */
static int decode_view(const View *v, PyObject *layout, Py_ssize_t length, Decoded *out)
{
    if (v->frame != NULL)
        return decode_frame(v->frame, layout, length, out);
    if (!Py_IS_TYPE(layout, codec_api->layout_type) || codec_api->length(layout) != length
        || v->record->dlc != length)
        return 0;
    codec_api->decode(layout, v->record->data, out->raw, out->value, out->is_int);
    return 1;
}

/* the frame's identifier (a new reference), NULL on error */
static PyObject *view_id(const View *v)
{
    return v->frame != NULL ? PyObject_GetAttr(v->frame, s_arbitration_id) : PyLong_FromUnsignedLong(v->record->ident);
}

static int decode_frame(PyObject *frame, PyObject *layout, Py_ssize_t length, Decoded *out)
{
    if (!Py_IS_TYPE(layout, codec_api->layout_type) || codec_api->length(layout) != length)
        return 2;
    int is = data_frame_of(frame, length);
    if (is <= 0)
        return is;
    PyObject *data = frame_attr(frame, s_data);
    if (data == NULL)
        return -1;
    int rc = 2;
    const unsigned char *bytes = NULL;
    Py_ssize_t size = 0;
    if (PyByteArray_CheckExact(data)) {
        bytes = (const unsigned char *)PyByteArray_AS_STRING(data);
        size = PyByteArray_GET_SIZE(data);
    } else if (PyBytes_CheckExact(data)) {
        bytes = (const unsigned char *)PyBytes_AS_STRING(data);
        size = PyBytes_GET_SIZE(data);
    }
    if (bytes != NULL && size != length) {
        rc = 0;
    } else if (bytes != NULL) {
        codec_api->decode(layout, bytes, out->raw, out->value, out->is_int);
        rc = 1;
    }
    Py_DECREF(data);
    return rc;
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

static PyObject *s_hb_deadline;

/* a joint's heartbeat in the run phase (on_frame's "heartbeat"): its deadline now + heartbeat_timeout,
 * the earliest deadline as min() takes it (the element itself); None (nothing changed) for a frame the
 * layout does not decode as one or deadlines that are not a list of floats */
static PyObject *heartbeat_frame(Fast *self, PyObject *d, PyObject *now, const View *v, PyObject *entry)
{
    Py_ssize_t i = PyLong_AsSsize_t(PyTuple_GET_ITEM(entry, 0));
    Py_ssize_t length = PyLong_AsSsize_t(PyTuple_GET_ITEM(entry, 2));
    if ((i == -1 || length == -1) && PyErr_Occurred())
        return NULL;
    Decoded dec;
    int got = decode_view(v, PyTuple_GET_ITEM(entry, 1), length, &dec);
    if (got < 0)
        return NULL;
    if (got == 0)
        Py_RETURN_NONE;
    if (got == 2) {
        PyObject *values = values_of(v->frame, PyTuple_GET_ITEM(entry, 1), length); /* (a can.Message's) */
        if (values == NULL || values == Py_None)
            return values;
        Py_DECREF(values);
    }
    PyObject *deadlines = PyDict_GetItemWithError(d, s_hb_deadline), *stats = PyDict_GetItemWithError(d, s_stats);
    if (deadlines == NULL || stats == NULL || !PyList_CheckExact(deadlines) || i < 0
        || i >= PyList_GET_SIZE(deadlines)) {
        if (PyErr_Occurred())
            return NULL;
        Py_RETURN_NONE;
    }
    Py_ssize_t n = PyList_GET_SIZE(deadlines);
    for (Py_ssize_t k = 0; k < n; k++)
        if (k != i && !PyFloat_CheckExact(PyList_GET_ITEM(deadlines, k)))
            Py_RETURN_NONE;
    PyObject *deadline = PyFloat_FromDouble(PyFloat_AS_DOUBLE(now) + self->heartbeat_timeout);
    if (deadline == NULL || attr_add(stats, s_rx, 1) < 0) {
        Py_XDECREF(deadline);
        return NULL;
    }
    PyList_SetItem(deadlines, i, deadline); /* steals */
    PyObject *first = PyList_GET_ITEM(deadlines, 0);
    for (Py_ssize_t k = 1; k < n; k++) /* min(): the first unless a later one is smaller */
        if (PyFloat_AS_DOUBLE(PyList_GET_ITEM(deadlines, k)) < PyFloat_AS_DOUBLE(first))
            first = PyList_GET_ITEM(deadlines, k);
    if (PyDict_SetItem(d, s_hb_first, first) < 0)
        return NULL;
    return PyList_New(0);
}

static PyObject *state_frame(Fast *self, PyObject *d, PyObject *now, const View *v)
{
    int rc = 1;
    PyObject *values = NULL, *pos = NULL, *vel = NULL, *entry = NULL, *fid = NULL;
    fid = view_id(v);
    if (fid == NULL)
        FAIL();
    entry = PyDict_GetItemWithError(self->states, fid); /* (index, layout, length) */
    if (entry == NULL) {
        if (PyErr_Occurred())
            FAIL();
        PyObject *heartbeat = PyDict_GetItemWithError(self->heartbeats, fid);
        if (heartbeat == NULL) {
            if (PyErr_Occurred())
                FAIL();
            FALLBACK();
        }
        Py_DECREF(fid);
        return heartbeat_frame(self, d, now, v, heartbeat);
    }
    Py_INCREF(entry);
    PyObject *index = PyTuple_GET_ITEM(entry, 0), *layout = PyTuple_GET_ITEM(entry, 1);
    Py_ssize_t length = PyLong_AsSsize_t(PyTuple_GET_ITEM(entry, 2));
    if (length == -1 && PyErr_Occurred())
        FAIL();
    Decoded dec;
    long status;
    int got = decode_view(v, layout, length, &dec);
    if (got < 0)
        FAIL();
    if (got == 0)
        FALLBACK();
    if (got == 1) { /* the values as the dict below would hold them */
        int ks = codec_api->index_of(layout, self->status_name), kp = codec_api->index_of(layout, self->pos_name);
        int kv = codec_api->index_of(layout, self->vel_name);
        if (ks < 0 || !dec.is_int[ks] || kp < 0 || kv < 0)
            FALLBACK();
        status = (long)dec.raw[ks];
        pos = PyFloat_FromDouble(dec.value[kp]);
        vel = pos == NULL ? NULL : PyFloat_FromDouble(dec.value[kv]);
        if (vel == NULL)
            FAIL();
    } else {
        values = values_of(v->frame, layout, length); /* (a can.Message's: a record's got is 0 or 1) */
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
        status = PyLong_AsLong(status_obj);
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

static PyObject *force_frame(Fast *self, PyObject *d, PyObject *now_obj, const View *v)
{
    int rc = 1;
    PyObject *values = NULL, *force = NULL;
    if (self->force_id < 0)
        FALLBACK();
    PyObject *fid = view_id(v);
    if (fid == NULL)
        FAIL();
    long id = PyLong_Check(fid) ? PyLong_AsLong(fid) : -1;
    Py_DECREF(fid);
    if (id == -1 && PyErr_Occurred())
        PyErr_Clear();
    if (id != self->force_id)
        FALLBACK();
    Decoded dec;
    int got = decode_view(v, self->force_layout, self->force_len, &dec);
    if (got < 0)
        FAIL();
    if (got == 0)
        FALLBACK();
    if (got == 1) { /* the value as the dict below would hold it */
        int kf = codec_api->index_of(self->force_layout, self->force_name);
        if (kf < 0)
            FALLBACK();
        if ((force = PyFloat_FromDouble(dec.value[kf])) == NULL)
            FAIL();
    } else {
        values = values_of(v->frame, self->force_layout, self->force_len);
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

/* frame() on a view of the frame, its channel (borrowed) given */
static PyObject *frame_view(Fast *self, PyObject *node, PyObject *now, PyObject *channel, const View *v)
{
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
    int sensor = self->sensor_channel == Py_None ? 0 : PyObject_RichCompareBool(channel, self->sensor_channel, Py_EQ);
    if (sensor < 0)
        goto end;
    out = sensor ? force_frame(self, d, now, v) : state_frame(self, d, now, v);
end:
    Py_DECREF(d);
    return out;
}

static PyObject *Fast_frame(Fast *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "frame(node, now, frame)");
        return NULL;
    }
    PyObject *frame = args[2];
    if (!PyFloat_CheckExact(args[1]))
        Py_RETURN_NONE;
    PyObject *channel = frame_attr(frame, s_channel);
    if (channel == NULL)
        return NULL;
    View v = {frame, NULL};
    PyObject *out = frame_view(self, args[0], args[1], channel, &v);
    Py_DECREF(channel);
    return out;
}

/* SteadyRecordCAPI.frame (hil/_ccapi.h): frame() on a record's fields */
static PyObject *record_frame(PyObject *steady, PyObject *node, PyObject *now, PyObject *channel,
                              const RecordFrame *record)
{
    if (!Py_IS_TYPE(steady, &FastType)) {
        PyErr_SetString(PyExc_TypeError, "record_frame: not a master._cmaster.Fast");
        return NULL;
    }
    if (record->extended || record->remote || record->error)
        Py_RETURN_NONE; /* (on_frame's data_frame_of: not on the path) */
    View v = {NULL, record};
    return frame_view((Fast *)steady, node, now, channel, &v);
}

static SteadyRecordCAPI record_capi = {record_frame};

static PyObject *s_choices, *s_law, *s_last_error, *s_u_sent, *s_latched, *s_on_applied, *s_encode;

/* the command frame's data for joint k's command `value` (bytes, new reference), Py_None (new
 * reference) where the layout leaves it to cantools, NULL on error */
static PyObject *command_data(Fast *self, Py_ssize_t k, PyObject *value)
{
    PyObject *names[] = {self->cw_name, self->tv_name}, *values[] = {self->controlword, value};
    return layout_encode(codec_api, PyTuple_GET_ITEM(PyList_GET_ITEM(self->commands, k), 1), s_encode, names, values,
                         2, 1);
}

/* what a command slot changes in the node (borrowed from its dict, but `choices`: a new reference) */
typedef struct {
    PyObject *log, *force, *law, *u_sent, *unanswered, *latched, *estimator, *choices;
} SlotParts;

/* the node's parts a command slot for joint k changes: 1, 0 where one is missing or not as the
 * path needs it (Python's), -1 on error; on 1, parts->choices is a new reference */
static int slot_parts(PyObject *d, Py_ssize_t k, SlotParts *sp)
{
    sp->choices = NULL;
    sp->log = PyDict_GetItemWithError(d, s_log);
    sp->force = PyDict_GetItemWithError(d, s_force);
    sp->law = PyDict_GetItemWithError(d, s_law);
    sp->u_sent = PyDict_GetItemWithError(d, s_u_sent);
    sp->unanswered = PyDict_GetItemWithError(d, s_unanswered);
    sp->latched = PyDict_GetItemWithError(d, s_latched);
    sp->estimator = PyDict_GetItemWithError(d, s_estimator);
    if (sp->log == NULL || sp->force == NULL || sp->law == NULL || sp->u_sent == NULL || sp->unanswered == NULL
        || sp->latched == NULL || sp->estimator == NULL || !PyList_Check(sp->unanswered)
        || k >= PyList_GET_SIZE(sp->unanswered))
        return PyErr_Occurred() ? -1 : 0;
    sp->choices = PyObject_GetAttr(sp->log, s_choices);
    if (sp->choices == NULL)
        return -1;
    if (!PyList_Check(sp->choices)) {
        Py_CLEAR(sp->choices);
        return 0;
    }
    return 1;
}

/* the slot's changes, in _run_slot's order: the choice logged (Choice(t, joint, value, force,
 * last_error)), the command kept as sent and unanswered, latched or told to the estimator; the
 * frame (new reference), NULL on error */
static PyObject *slot_commit(Fast *self, SlotParts *sp, PyObject *t, PyObject *joint, Py_ssize_t k, PyObject *value,
                             PyObject *last_error, PyObject *data)
{
    PyObject *out = NULL, *choice = NULL, *pending = NULL;
    PyObject *fields = PyTuple_Pack(5, t, joint, value, sp->force, last_error);
    PyObject *pack = fields == NULL ? NULL : PyTuple_Pack(1, fields);
    choice = pack == NULL ? NULL : PyTuple_Type.tp_new((PyTypeObject *)self->choice_type, pack, NULL);
    Py_XDECREF(pack);
    Py_XDECREF(fields);
    if (choice == NULL)
        goto end;
    pending = Py_BuildValue("(Od)", value, PyFloat_AS_DOUBLE(t) + self->answer_timeout);
    if (pending == NULL || PyList_Append(sp->choices, choice) < 0 || PyObject_SetItem(sp->u_sent, joint, value) < 0)
        goto end;
    PyList_SetItem(sp->unanswered, k, pending); /* steals */
    pending = NULL;
    if (self->synchronized) {
        if (PyObject_SetItem(sp->latched, joint, value) < 0)
            goto end;
    } else if (self->tell_estimator) {
        PyObject *ecall[] = {sp->estimator, t, joint, value};
        PyObject *r = PyObject_VectorcallMethod(s_on_applied, ecall, 4 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
        if (r == NULL)
            goto end;
        Py_DECREF(r);
    }
    out = new_message(&self->message, self->message_type, PyTuple_GET_ITEM(PyList_GET_ITEM(self->commands, k), 0),
                      data, Py_False, self->arm_channel);
end:
    Py_XDECREF(choice);
    Py_XDECREF(pending);
    return out;
}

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
    /* the frame's data first: where the layout leaves it to cantools, the Python path */
    PyObject *data = command_data(self, k, value);
    if (data == NULL || data == Py_None)
        return data;
    PyObject *d = PyObject_GenericGetDict(node, NULL), *out = NULL, *last_error = NULL;
    SlotParts sp = {0};
    if (d == NULL)
        goto end;
    int same = mine(self, d);
    if (same <= 0) {
        if (same == 0)
            out = Py_NewRef(Py_None);
        goto end;
    }
    int ok = slot_parts(d, k, &sp);
    if (ok <= 0) {
        if (ok == 0)
            out = Py_NewRef(Py_None);
        goto end;
    }
    last_error = PyObject_GetAttr(sp.law, s_last_error);
    if (last_error != NULL)
        out = slot_commit(self, &sp, t, joint, k, value, last_error, data);
end:
    Py_XDECREF(d);
    Py_XDECREF(data);
    Py_XDECREF(sp.choices);
    Py_XDECREF(last_error);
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

static PyObject *s_queue, *s_slot_index, *s_t0, *s_slot_period, *s_scheduler, *s_slot, *s_u, *s_weights, *s_positions,
    *s_tx;

/* a Python number as a double: 1, 0 where it is neither a float nor an int that a double holds. Unlike
 * _cnode.h's dict_number it takes float subclasses (numpy's float64) too: the force and integral it
 * reads go into the law as doubles, as ControlLaw.__call__'s float() makes them */
static int number(PyObject *o, double *out)
{
    if (PyFloat_Check(o)) {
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

/* n float64 numbers from a buffer into out: 1, 0 where it is not such a buffer */
static int read_buffer(PyObject *o, int n, double *out)
{
    Py_buffer b;
    if (PyObject_GetBuffer(o, &b, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
        PyErr_Clear();
        return 0;
    }
    int ok = b.format != NULL && strcmp(b.format, "d") == 0 && b.len == (Py_ssize_t)sizeof(double) * n;
    if (ok)
        memcpy(out, b.buf, sizeof(double) * n);
    PyBuffer_Release(&b);
    return ok;
}

/* what the slot reads of the node, and works out */
typedef struct {
    PyObject *estimator;
    double t0, slot_period, force, integral;
    long slot_index;
    /* out */
    double u[32], last_error;
    int called_law;
} SlotState;

/* estimator.positions(t) into q: from the plant's terms where the ideal estimator reads them, else
 * the estimator's method; 1, 0 (not float64 numbers: Python's), -1 on error */
static int positions_at(Fast *self, SlotState *st, double t, double *q)
{
    if (self->terms != Py_None && plant_api->positions(self->terms, t, q))
        return 1;
    PyObject *tobj = PyFloat_FromDouble(t);
    if (tobj == NULL)
        return -1;
    PyObject *call[] = {st->estimator, tobj};
    PyObject *r = PyObject_VectorcallMethod(s_positions, call, 2 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
    Py_DECREF(tobj);
    if (r == NULL)
        return -1;
    int ok = read_buffer(r, self->n, q);
    Py_DECREF(r);
    return ok;
}

/* law(tau, q, force, integral) into st->u, as ControlLaw.__call__ on its compiled path: 1, 0, -1 */
static int law_at(Fast *self, SlotState *st, double tau, const double *q, double force, double integral, double *jac)
{
    double p[32];
    if (chain_api->jacobian(self->chain, q, p, jac) < 0
        || law_api->command(self->claw, tau, p, jac, force, integral, st->u, &st->last_error) < 0)
        return -1;
    st->called_law = 1;
    return 1;
}

/* MasterNode.control(t) (schemes A, B, C, E) */
static int control_at(Fast *self, SlotState *st, double t, double *jac)
{
    double q[32];
    int ok = positions_at(self, st, t, q);
    return ok <= 0 ? ok : law_at(self, st, t - st->t0, q, st->force, st->integral, jac);
}

/* MasterNode.predicted_control(t_apply) (scheme D) */
static int predicted_at(Fast *self, SlotState *st, double t_apply, double *jac)
{
    double q_pred[32], q_now[32];
    double t_now = (double)st->slot_index * st->slot_period;
    int ok = positions_at(self, st, t_apply, q_pred);
    if (ok <= 0)
        return ok;
    double force = st->force, integral = st->integral;
    if (self->force_task) {
        ok = positions_at(self, st, t_now, q_now);
        if (ok <= 0)
            return ok;
        double z_now[3], z_pred[3];
        chain_api->tool_position(self->chain, q_now, z_now);
        chain_api->tool_position(self->chain, q_pred, z_pred);
        double x = st->force + self->stiffness * (z_now[2] - z_pred[2]);
        force = x > 0.0 ? x : 0.0; /* max(0.0, x) */
        integral = st->integral + (self->force_target - st->force) * (t_apply - t_now);
    }
    return law_at(self, st, t_apply - st->t0, q_pred, force, integral, jac);
}

/* 1 while every (object, name, part) of self->parts has obj.name is part and the compiled parts are
 * still of the arm's size (an object re-initialised in place), 0 else, -1 on error */
static int parts_same(Fast *self)
{
    int cn, cm;
    chain_api->size(self->chain, &cn, &cm);
    if (law_api->size(self->claw) != self->n || cn != self->n || cm != self->n
        || (self->terms != Py_None && plant_api->count(self->terms) != self->n))
        return 0;
    for (Py_ssize_t k = 0; k < PyTuple_GET_SIZE(self->parts); k++) {
        PyObject *part = PyTuple_GET_ITEM(self->parts, k);
        PyObject *o = PyObject_GetAttr(PyTuple_GET_ITEM(part, 0), PyTuple_GET_ITEM(part, 1));
        if (o == NULL)
            return -1;
        Py_DECREF(o);
        if (o != PyTuple_GET_ITEM(part, 2))
            return 0;
    }
    return 1;
}

/* timer(node, now) -> the frames on_timer sends for a run-phase command slot of schemes A-E, or
 * None (nothing changed) for anything else: a heartbeat due, a heartbeat deadline passed, no slot
 * due, a slot to skip or the run's end, queued frames, a SYNC slot, a non-finite command, a value
 * the layout leaves to cantools, a node, scheduler, law, arm or plant not the one this was made
 * for. The path: the scheduler's choice as its `next` computes it (the joints' positions, the task
 * Jacobian, the compiled law, E's choice; A's command kept for its cycle; D's at the SYNC's time
 * and state), its slot counter, the law's last error, the slot (see `slot`), the node's slot count
 * and next slot time, and its sent frames counted. */
/* MasterNode._run_slot for schemes C and D's SYNC slot (the scheduler's slot n): the scheduler's slot
 * back to 0, the Choice logged, the estimator told of every latched command, codec.sync()'s frame.
 * The frame (new reference) with *ok 1; NULL with *ok 0 where something is not as this path needs
 * it (nothing changed: Python's), NULL with *ok -1 on error */
static PyObject *sync_slot(Fast *self, PyObject *d, PyObject *sd, PyObject *t, PyObject *estimator, int *ok)
{
    SlotParts sp = {0};
    PyObject *last_error = NULL, *fields = NULL, *pack = NULL, *choice = NULL, *zero = NULL, *frame = NULL;
    *ok = slot_parts(d, 0, &sp);
    if (*ok <= 0)
        return NULL;
    *ok = -1;
    if (self->tell_estimator && !PySequence_Check(sp.latched)) {
        *ok = 0;
        goto end;
    }
    /* (made before anything changes: a failure leaves the node as it was) */
    frame = new_message(&self->message, self->message_type, self->sync_id, self->sync_data, self->sync_extended,
                        self->arm_channel);
    last_error = frame == NULL ? NULL : PyObject_GetAttr(sp.law, s_last_error);
    fields = last_error == NULL ? NULL : PyTuple_Pack(5, t, self->sync_joint, self->sync_value, sp.force, last_error);
    pack = fields == NULL ? NULL : PyTuple_Pack(1, fields);
    choice = pack == NULL ? NULL : PyTuple_Type.tp_new((PyTypeObject *)self->choice_type, pack, NULL);
    zero = choice == NULL ? NULL : PyLong_FromLong(0);
    if (zero == NULL || PyDict_SetItem(sd, s_slot, zero) < 0 || PyList_Append(sp.choices, choice) < 0)
        goto end;
    for (Py_ssize_t i = 0; self->tell_estimator && i < self->n; i++) {
        PyObject *latched = PySequence_GetItem(sp.latched, i), *index = PyLong_FromSsize_t(i);
        PyObject *ecall[] = {estimator, t, index, latched};
        PyObject *r = latched == NULL || index == NULL ? NULL
            : PyObject_VectorcallMethod(s_on_applied, ecall, 4 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
        Py_XDECREF(latched);
        Py_XDECREF(index);
        if (r == NULL)
            goto end;
        Py_DECREF(r);
    }
    *ok = 1;
end:
    Py_XDECREF(sp.choices);
    Py_XDECREF(last_error);
    Py_XDECREF(fields);
    Py_XDECREF(pack);
    Py_XDECREF(choice);
    Py_XDECREF(zero);
    if (*ok <= 0)
        Py_CLEAR(frame);
    return frame;
}

static PyObject *Fast_timer(Fast *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "timer(node, now)");
        return NULL;
    }
    PyObject *node = args[0], *now_obj = args[1];
    if (self->scheme == 0 || !PyFloat_CheckExact(now_obj))
        Py_RETURN_NONE;
    double now = PyFloat_AS_DOUBLE(now_obj);
    PyObject *d = PyObject_GenericGetDict(node, NULL), *sd = NULL, *data = NULL, *value = NULL, *joint = NULL;
    PyObject *out = NULL, *last_error = NULL, *frame = NULL, *t = NULL, *stats = NULL;
    SlotParts sp = {0};
    SlotState st = {0};
    if (d == NULL)
        return NULL;
#define PYTHONS()                                   \
    do {                                            \
        if (!PyErr_Occurred())                      \
            out = Py_NewRef(Py_None);               \
        goto end;                                   \
    } while (0)
    PyObject *phase = PyDict_GetItemWithError(d, s_phase);
    if (phase == NULL || !PyUnicode_CheckExact(phase) || PyUnicode_Compare(phase, s_run) != 0)
        PYTHONS();
    int ok = mine(self, d);
    if (ok <= 0)
        PYTHONS();
    if ((ok = parts_same(self)) <= 0)
        PYTHONS();
    double next_hb, hb_first, next_slot;
    if (dict_exact_float(d, s_next_hb, &next_hb) <= 0 || dict_exact_float(d, s_hb_first, &hb_first) <= 0
        || dict_exact_float(d, s_next_slot, &next_slot) <= 0 || dict_exact_float(d, s_t0, &st.t0) <= 0
        || dict_exact_float(d, s_slot_period, &st.slot_period) <= 0)
        PYTHONS();
    if (now >= next_hb || hb_first <= now || !(now >= next_slot) || now - next_slot > self->max_catch_up
        || next_slot >= st.t0 + self->duration)
        PYTHONS(); /* a heartbeat, a heartbeat lost, no slot, a stall, the end: on_timer's own */
    PyObject *queue = PyDict_GetItemWithError(d, s_queue), *slot_obj = PyDict_GetItemWithError(d, s_slot_index);
    PyObject *force = PyDict_GetItemWithError(d, s_force), *integral = PyDict_GetItemWithError(d, s_integral);
    PyObject *scheduler = PyDict_GetItemWithError(d, s_scheduler);
    t = PyDict_GetItemWithError(d, s_next_slot); /* the slot's time, the object _run_slot gets */
    st.estimator = PyDict_GetItemWithError(d, s_estimator);
    if (queue == NULL || !PyList_CheckExact(queue) || PyList_GET_SIZE(queue) != 0 || slot_obj == NULL
        || !PyLong_CheckExact(slot_obj) || force == NULL || !number(force, &st.force) || integral == NULL
        || !number(integral, &st.integral) || scheduler == NULL || t == NULL || st.estimator == NULL) {
        t = NULL;
        st.estimator = NULL;
        PYTHONS();
    }
    /* held: the calls below run Python code (the estimator, the encoding), which may rebind them */
    Py_INCREF(t);
    Py_INCREF(st.estimator);
    st.slot_index = PyLong_AsLong(slot_obj);
    if (st.slot_index == -1 && PyErr_Occurred()) {
        PyErr_Clear(); /* an int beyond a long: Python's */
        PYTHONS();
    }
    sd = PyObject_GenericGetDict(scheduler, NULL);
    if (sd == NULL)
        goto end;
    PyObject *kobj = PyDict_GetItemWithError(sd, s_slot);
    if (kobj == NULL || !PyLong_CheckExact(kobj))
        PYTHONS();
    long kslot = PyLong_AsLong(kobj);
    int n = self->n;
    if (kslot == -1 && PyErr_Occurred())
        PyErr_Clear(); /* an int beyond a long: Python's */
    if (kslot < 0 || kslot > n)
        PYTHONS();
    /* the scheduler's choice: joint k, command u[k] */
    double tt = PyFloat_AS_DOUBLE(t), jac[32 * 32];
    long k = kslot, next_kslot = kslot;
    switch (self->scheme) {
    case 'A':
        if (kslot == n)
            PYTHONS();
        if (kslot == 0)
            ok = control_at(self, &st, tt, jac);
        else {
            PyObject *kept = PyDict_GetItemWithError(sd, s_u);
            ok = kept != NULL && read_buffer(kept, n, st.u);
        }
        next_kslot = (kslot + 1) % n;
        break;
    case 'B':
        if (kslot == n)
            PYTHONS();
        ok = control_at(self, &st, tt, jac);
        next_kslot = (kslot + 1) % n;
        break;
    case 'C':
    case 'D':
        if (kslot == n) { /* the SYNC slot */
            stats = self->sync_id == NULL ? NULL : Py_XNewRef(PyDict_GetItemWithError(d, s_stats));
            if (stats == NULL)
                PYTHONS();
            frame = sync_slot(self, d, sd, t, st.estimator, &ok);
            if (frame == NULL || ok <= 0) {
                Py_CLEAR(frame);
                if (ok < 0)
                    goto end;
                PYTHONS();
            }
            goto counted;
        }
        ok = self->scheme == 'C' ? control_at(self, &st, tt, jac)
                                 : predicted_at(self, &st, tt + (double)(n - kslot) * st.slot_period, jac);
        next_kslot = (kslot + 1) % (n + 1);
        break;
    default: { /* E */
        PyObject *weights = PyDict_GetItemWithError(sd, s_weights), *u_sent = PyDict_GetItemWithError(d, s_u_sent);
        double w[32], u_old[32];
        if (weights == NULL || u_sent == NULL || !read_buffer(u_sent, n, u_old)
            || (weights != Py_None && !read_buffer(weights, n, w)))
            PYTHONS();
        ok = control_at(self, &st, tt, jac);
        if (ok > 0)
            k = (long)law_api->choose(n, n, st.u, jac, u_old, weights == Py_None ? NULL : w);
    }
    }
    if (ok <= 0)
        PYTHONS();
    if (!isfinite(st.u[k]))
        PYTHONS(); /* the arm is stopped: Python's */
    value = PyFloat_FromDouble(st.u[k]);
    joint = PyLong_FromLong(k);
    if (value == NULL || joint == NULL)
        goto end;
    data = command_data(self, k, value);
    if (data == NULL || data == Py_None)
        PYTHONS();
    if ((ok = slot_parts(d, k, &sp)) <= 0)
        PYTHONS();
    stats = Py_XNewRef(PyDict_GetItemWithError(d, s_stats));
    if (stats == NULL)
        PYTHONS();
    /* on the path: the changes, in on_timer's order */
    if (st.called_law) {
        last_error = PyFloat_FromDouble(st.last_error);
        if (last_error == NULL || PyObject_SetAttr(sp.law, s_last_error, last_error) < 0)
            goto end;
    } else if ((last_error = PyObject_GetAttr(sp.law, s_last_error)) == NULL) {
        goto end;
    }
    if (self->scheme == 'A' && kslot == 0) {
        PyObject *u = PyObject_CallFunction(self->empty, "i", n);
        Py_buffer b;
        if (u == NULL || PyObject_GetBuffer(u, &b, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0) {
            Py_XDECREF(u);
            goto end;
        }
        memcpy(b.buf, st.u, sizeof(double) * n);
        PyBuffer_Release(&b);
        int bad = PyDict_SetItem(sd, s_u, u) < 0;
        Py_DECREF(u);
        if (bad)
            goto end;
    }
    if (self->scheme != 'E') {
        PyObject *next = PyLong_FromLong(next_kslot);
        int bad = next == NULL || PyDict_SetItem(sd, s_slot, next) < 0;
        Py_XDECREF(next);
        if (bad)
            goto end;
    }
    frame = slot_commit(self, &sp, t, joint, k, value, last_error, data);
    if (frame == NULL)
        goto end;
counted: /* (stats: the node's, held) */
    ;
    PyObject *index = PyLong_FromLong(st.slot_index + 1);
    PyObject *next_time = PyFloat_FromDouble((double)(st.slot_index + 1) * st.slot_period);
    int bad = index == NULL || next_time == NULL || PyDict_SetItem(d, s_slot_index, index) < 0
              || PyDict_SetItem(d, s_next_slot, next_time) < 0 || attr_add(stats, s_tx, 1) < 0;
    Py_XDECREF(index);
    Py_XDECREF(next_time);
    if (bad)
        goto end;
    out = PyList_New(1);
    if (out != NULL) {
        PyList_SET_ITEM(out, 0, frame);
        frame = NULL;
    }
#undef PYTHONS
end:
    Py_DECREF(d);
    Py_XDECREF(sd);
    Py_XDECREF(data);
    Py_XDECREF(value);
    Py_XDECREF(joint);
    Py_XDECREF(last_error);
    Py_XDECREF(frame);
    Py_XDECREF(sp.choices);
    Py_XDECREF(t);
    Py_XDECREF(st.estimator);
    Py_XDECREF(stats);
    return out;
}

static PyMethodDef Fast_methods[] = {
    {"wakeup", (PyCFunction)Fast_wakeup, METH_O,
     "wakeup(node) -> node.next_wakeup() in the run phase, or None where the Python method must answer"},
    {"timer", (PyCFunction)(void (*)(void))Fast_timer, METH_FASTCALL,
     "timer(node, now) -> the frames on_timer sends for a run-phase command slot of schemes A-E, or None"},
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
    (void)module;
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
        {&s_enable_deadline, "_enable_deadline"}, {&s_queue, "_queue"}, {&s_slot_index, "_slot"}, {&s_t0, "t0"},
        {&s_slot_period, "slot_period"}, {&s_scheduler, "scheduler"}, {&s_slot, "slot"}, {&s_u, "u"},
        {&s_weights, "_weights"}, {&s_positions, "positions"}, {&s_tx, "tx"}, {&s_hb_deadline, "hb_deadline"},
    };
    if (intern_all(names, sizeof(names) / sizeof(names[0])) < 0)
        return NULL;
    if ((plant_api = hil_capi_import(HIL_PLANT_CAPI)) == NULL || (chain_api = hil_capi_import(HIL_CHAIN_CAPI)) == NULL
        || (law_api = hil_capi_import(HIL_LAW_CAPI)) == NULL || (codec_api = hil_capi_import(HIL_CODEC_CAPI)) == NULL)
        return NULL;
    if (PyType_Ready(&FastType) < 0 || message_fields_init() < 0)
        return NULL;
    static SteadyCAPI steady_capi = {
        NULL, (PyObject * (*)(PyObject *, PyObject *const *, Py_ssize_t)) Fast_frame,
        (PyObject * (*)(PyObject *, PyObject *const *, Py_ssize_t)) Fast_timer, (PyObject * (*)(PyObject *, PyObject *)) Fast_wakeup};
    if (steady_record_capi_attach(&FastType, &record_capi) < 0 || steady_capi_attach(&FastType, &steady_capi) < 0)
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
