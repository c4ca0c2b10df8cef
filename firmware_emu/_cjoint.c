/* An emulated joint's steady state, compiled (firmware_emu.joint.JointNode): the target-velocity
 * command while the drive is enabled, and the answer to it. In a simulated run they were a third
 * of the time, in some fifteen Python calls each (decode, CiA 402 state, clamp, segment, plant,
 * limit timer, statusword, encode, frame).
 *
 * Fast(...) is made by JointNode._compiled_fast for the PDO configuration of the moment (made again
 * whenever _build_pdos runs); see there for its arguments. Its two methods read and write the
 * node's own attributes (its instance dict), so the Python node stays the one state:
 *
 * command(node, now, frame) -> the frames JointNode.on_frame sends for `frame` ([]), or None where
 *   anything is off the steady path, and then nothing has been changed and on_frame goes on in
 *   Python. The steady path: the command RPDO (the controlword and the target velocity, nothing
 *   else mapped, a compiled layout), a data frame of its length; NMT operational; the drive in
 *   operation enabled and the controlword the last one and one that keeps it there; a finite
 *   target velocity (above the limit only with over_velocity "clamp"); the segment's and the
 *   accelerations' numbers and `now` Python floats, the accelerations not zero.
 *   A SYNC (the node's sync_id, not an RPDO's, at most one data byte) while NMT operational with no
 *   SYNC-cyclic TPDO is taken too: the watchdog fed, a latched target applied if the drive is in
 *   operation enabled (as the command does it), nothing sent.
 * answer(node, now) -> the frames JointNode.on_timer sends at `now`, or None (nothing changed) unless
 *   the only things due are answers (the deque `responses`), the event-driven TPDO is the answer
 *   PDO alone (statusword, position, velocity, nothing else, a compiled layout that encodes the
 *   values) and the drive is in operation enabled.
 *
 * Every number is computed with the Python expression's double operations, in its order (setup.py
 * compiles without contraction): hil.core.plant.motion_at, Segment.retarget, PlantState.publish's
 * terms, _climit.h's crossing, min(max(x, lo), hi) as Python's min and max pick. The new Segment
 * is the dataclass, its fields set in their order as its __init__ sets them.
 * tests/test_joint_compiled.py drives a compiled and a Python joint with the same random frames
 * and compares every frame sent and the whole state after each.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

#include "../hil/_ccapi.h"
#include "../hil/_cmessage.h"
#include "../hil/_cnode.h"
#include "_climit.h"

static CodecCAPI *codec_api; /* a command decoded into C arrays (hil/core/_ccodec.c) */

static PyObject *s_arbitration_id, *s_is_extended_id, *s_is_remote_frame, *s_dlc, *s_data, *s_channel;
static PyObject *s_nmt_state, *s_drive, *s_last_cw, *s_watchdog_timeout, *s_watchdog_deadline, *s_max_velocity;
static PyObject *s_sync_mode, *s_accel_up, *s_accel_down, *s_segment, *s_lower, *s_upper, *s_limit_deadline;
static PyObject *s_responses, *s_stats, *s_rx, *s_tx, *s_now, *s_target, *s_warning, *s_clamped, *s_pending;
static PyObject *s_commands_applied, *s_acyclic_due, *s_next_heartbeat, *s_stop_deadline, *s_event_deadline;
static PyObject *s_t0, *s_q0, *s_v0, *s_accel, *s_decode, *s_encode, *s_set, *s_publish, *s_append, *s_popleft;
static PyObject *s_sync_id, *s_rpdos, *s_config, *s_codec, *s_plant, *empty_tuple;
static PyObject *s_heartbeat_period, *s_is_error_frame;

typedef struct {
    PyObject_HEAD
    long rpdo_id, tpdo_id; /* -1: that part is not compiled */
    Py_ssize_t rpdo_len;
    PyObject *rpdo_layout, *cw_name, *tv_name;
    PyObject *tpdo_layout, *status_name, *pos_name, *vel_name;
    double pos_lo, pos_hi, vel_lo, vel_hi;
    PyObject *enabled, *segment_type, *message_type, *channel, *index;
    long operational;
    int respond, reject, answers, sync_answers, plant_kind; /* plant_kind 0: none, 1: a PlantState (inlined), 2: publish() */
    double turnaround;
    PyObject *plant, *segments, *terms, *compiled_terms, *history;
    PyObject *config, *codec; /* what it was made for: the node's own while it is the same */
    PyObject *hb_id, *hb_layout, *hb_name; /* the heartbeat it sends (hb_layout None: Python's) */
    long master_hb_id; /* the master's heartbeat it is fed by (-1: Python's) */
    Py_ssize_t master_hb_len;
    PyObject *master_hb_layout;
    MessageLayout message; /* how message_type's frames are made */
    int seg_slots; /* 1: segment_type keeps t0, q0, v0, target, accel in slots at seg_offset (else Python's path) */
    Py_ssize_t seg_offset[5];
} Fast;

static int Fast_traverse(Fast *self, visitproc visit, void *arg)
{
    Py_VISIT(self->rpdo_layout);
    Py_VISIT(self->tpdo_layout);
    Py_VISIT(self->enabled);
    Py_VISIT(self->segment_type);
    Py_VISIT(self->message_type);
    Py_VISIT(self->plant);
    Py_VISIT(self->segments);
    Py_VISIT(self->terms);
    Py_VISIT(self->compiled_terms);
    Py_VISIT(self->history);
    Py_VISIT(self->config);
    Py_VISIT(self->codec);
    Py_VISIT(self->hb_id);
    Py_VISIT(self->hb_layout);
    Py_VISIT(self->hb_name);
    Py_VISIT(self->master_hb_layout);
    return 0;
}

static int Fast_clear(Fast *self)
{
    Py_CLEAR(self->rpdo_layout);
    Py_CLEAR(self->cw_name);
    Py_CLEAR(self->tv_name);
    Py_CLEAR(self->tpdo_layout);
    Py_CLEAR(self->status_name);
    Py_CLEAR(self->pos_name);
    Py_CLEAR(self->vel_name);
    Py_CLEAR(self->enabled);
    Py_CLEAR(self->segment_type);
    Py_CLEAR(self->message_type);
    Py_CLEAR(self->channel);
    Py_CLEAR(self->index);
    Py_CLEAR(self->plant);
    Py_CLEAR(self->segments);
    Py_CLEAR(self->terms);
    Py_CLEAR(self->compiled_terms);
    Py_CLEAR(self->history);
    Py_CLEAR(self->config);
    Py_CLEAR(self->codec);
    Py_CLEAR(self->hb_id);
    Py_CLEAR(self->hb_layout);
    Py_CLEAR(self->hb_name);
    Py_CLEAR(self->master_hb_layout);
    self->master_hb_id = -1;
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
    static char *kwlist[] = {"rpdo_id", "rpdo_len", "rpdo_layout", "cw_name", "tv_name", "tpdo_id", "tpdo_layout",
                             "status_name", "pos_name", "pos_lo", "pos_hi", "vel_name", "vel_lo", "vel_hi", "enabled",
                             "segment_type", "message_type", "channel", "index", "operational", "respond", "reject",
                             "answers", "sync_answers", "turnaround", "plant_kind", "plant", "segments", "terms", "compiled_terms",
                             "history", "config", "codec", "heartbeat", "master_heartbeat", NULL};
    PyObject *rpdo_layout, *cw_name, *tv_name, *tpdo_layout, *status_name, *pos_name, *vel_name, *enabled;
    PyObject *segment_type, *message_type, *channel, *index, *plant, *segments, *terms, *compiled_terms, *history;
    PyObject *config, *codec, *heartbeat = Py_None, *master_heartbeat = Py_None;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "lnOOOlOOOddOddOOOOOlppppdiOOOOOOO|OO", kwlist, &self->rpdo_id,
                                     &self->rpdo_len, &rpdo_layout, &cw_name, &tv_name, &self->tpdo_id, &tpdo_layout,
                                     &status_name, &pos_name, &self->pos_lo, &self->pos_hi, &vel_name, &self->vel_lo,
                                     &self->vel_hi, &enabled, &segment_type, &message_type, &channel, &index,
                                     &self->operational, &self->respond, &self->reject, &self->answers,
                                     &self->sync_answers, &self->turnaround, &self->plant_kind, &plant, &segments, &terms, &compiled_terms,
                                     &history, &config, &codec, &heartbeat, &master_heartbeat))
        return -1;
    PyObject *hb_id = Py_None, *hb_layout = Py_None, *hb_name = Py_None, *mhb_layout = Py_None;
    long mhb_id = -1;
    Py_ssize_t mhb_len = 0;
    if (heartbeat != Py_None && !PyArg_ParseTuple(heartbeat, "O!OO;heartbeat: (frame id, layout, signal name)",
                                                  &PyLong_Type, &hb_id, &hb_layout, &hb_name))
        return -1;
    if (master_heartbeat != Py_None && !PyArg_ParseTuple(master_heartbeat, "lOn;master_heartbeat: (frame id, layout, length)",
                                                         &mhb_id, &mhb_layout, &mhb_len))
        return -1;
    if (self->plant_kind < 0 || self->plant_kind > 2) {
        PyErr_SetString(PyExc_ValueError, "plant_kind: 0, 1 or 2");
        return -1;
    }
    if (self->plant_kind == 1 && (!PyList_Check(segments) || !PyList_Check(terms))) {
        PyErr_SetString(PyExc_TypeError, "a PlantState's segments and terms: lists");
        return -1;
    }
    if (!PyType_Check(segment_type)) {
        PyErr_SetString(PyExc_TypeError, "segment_type: a class");
        return -1;
    }
    Fast_clear(self);
    PyObject **slots[] = {&self->rpdo_layout, &self->cw_name, &self->tv_name, &self->tpdo_layout, &self->status_name,
                          &self->pos_name, &self->vel_name, &self->enabled, &self->segment_type, &self->message_type,
                          &self->channel, &self->index, &self->plant, &self->segments, &self->terms,
                          &self->compiled_terms, &self->history, &self->config, &self->codec};
    PyObject *given[] = {rpdo_layout, cw_name, tv_name, tpdo_layout, status_name, pos_name, vel_name, enabled,
                         segment_type, message_type, channel, index, plant, segments, terms, compiled_terms, history,
                         config, codec};
    for (size_t k = 0; k < sizeof(given) / sizeof(given[0]); k++) {
        Py_INCREF(given[k]);
        *slots[k] = given[k];
    }
    self->hb_id = Py_NewRef(hb_id);
    self->hb_layout = Py_NewRef(hb_layout);
    self->hb_name = Py_NewRef(hb_name);
    self->master_hb_id = mhb_id;
    self->master_hb_len = mhb_len;
    self->master_hb_layout = Py_NewRef(mhb_layout);
    PyObject *const seg_names[5] = {s_t0, s_q0, s_v0, s_target, s_accel};
    /* (made as object() makes its objects: the slots are the class's own, at the offsets found) */
    int slotted = ((PyTypeObject *)segment_type)->tp_new == PyBaseObject_Type.tp_new
                      ? slot_offsets((PyTypeObject *)segment_type, seg_names, 5, self->seg_offset) : 0;
    self->seg_slots = slotted > 0;
    if (slotted < 0)
        return -1;
    return message_layout(message_type, &self->message);
}

/* an int attribute of the frame; -1 with *ok = 0 where it is not an int */
static long frame_long(PyObject *frame, PyObject *name, int *ok)
{
    PyObject *o = frame_attr(frame, name);
    if (o == NULL) {
        *ok = -1;
        return 0;
    }
    long value = PyLong_Check(o) ? PyLong_AsLong(o) : -1;
    if (value == -1 && PyErr_Occurred()) {
        PyErr_Clear();
        *ok = 0;
    } else
        *ok = PyLong_Check(o) ? 1 : 0;
    Py_DECREF(o);
    return value;
}

/* d[key] = a new float; -1 on error */
static int set_float(PyObject *d, PyObject *key, double value)
{
    PyObject *o = PyFloat_FromDouble(value);
    if (o == NULL)
        return -1;
    int rc = PyDict_SetItem(d, key, o);
    Py_DECREF(o);
    return rc;
}

/* a Segment(t0, q0, v0, target, accel) of the node's segment class, as its dataclass __init__ makes it */
static PyObject *new_segment(Fast *self, PyObject *t0, PyObject *q0, PyObject *v0, PyObject *target, PyObject *accel)
{
    PyTypeObject *type = (PyTypeObject *)self->segment_type;
    PyObject *seg = type->tp_new(type, empty_tuple, NULL);
    if (seg == NULL)
        return NULL;
    if (self->seg_slots) { /* its slots, as the dataclass's __init__ fills them */
        PyObject *values[5] = {t0, q0, v0, target, accel};
        for (int k = 0; k < 5; k++)
            Py_XSETREF(*(PyObject **)((char *)seg + self->seg_offset[k]), Py_NewRef(values[k]));
        return seg;
    }
    if (PyObject_GenericSetAttr(seg, s_t0, t0) < 0 || PyObject_GenericSetAttr(seg, s_q0, q0) < 0
        || PyObject_GenericSetAttr(seg, s_v0, v0) < 0 || PyObject_GenericSetAttr(seg, s_target, target) < 0
        || PyObject_GenericSetAttr(seg, s_accel, accel) < 0) {
        Py_DECREF(seg);
        return NULL;
    }
    return seg;
}

/* PlantState.publish(index, seg) of the segment (t0, q0, v0, target, accel): its terms hold the
 * segment's own objects, as the Python tuple does, and new floats for what it computes */
static int publish(Fast *self, PyObject *seg, PyObject *const fields[5])
{
    if (self->plant_kind == 2) {
        PyObject *args[] = {self->plant, self->index, seg};
        PyObject *r = PyObject_VectorcallMethod(s_publish, args, 3 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
        Py_XDECREF(r);
        return r == NULL ? -1 : 0;
    }
    Py_ssize_t i = PyLong_AsSsize_t(self->index);
    if (i == -1 && PyErr_Occurred())
        return -1;
    if (i < 0 || i >= PyList_GET_SIZE(self->segments) || i >= PyList_GET_SIZE(self->terms)) {
        PyErr_SetString(PyExc_IndexError, "joint index beyond the plant store");
        return -1;
    }
    Py_INCREF(seg);
    PyList_SetItem(self->segments, i, seg);
    double q0 = PyFloat_AS_DOUBLE(fields[1]), v0 = PyFloat_AS_DOUBLE(fields[2]);
    double target = PyFloat_AS_DOUBLE(fields[3]), accel = PyFloat_AS_DOUBLE(fields[4]);
    double dv = target - v0;
    double ramp = fabs(dv) / accel;
    PyObject *terms = PyTuple_New(7);
    if (terms == NULL)
        return -1;
    for (int k = 0; k < 4; k++) {
        Py_INCREF(fields[k]);
        PyTuple_SET_ITEM(terms, k, fields[k]);
    }
    PyObject *computed[3] = {PyFloat_FromDouble(ramp), PyFloat_FromDouble(q0 + 0.5 * (v0 + target) * ramp),
                             dv > 0 ? Py_NewRef(fields[4]) : PyFloat_FromDouble(-accel)};
    for (int k = 0; k < 3; k++) {
        if (computed[k] == NULL) {
            for (int m = k + 1; m < 3; m++)
                Py_XDECREF(computed[m]);
            Py_DECREF(terms);
            return -1;
        }
        PyTuple_SET_ITEM(terms, 4 + k, computed[k]);
    }
    PyList_SetItem(self->terms, i, terms); /* steals */
    if (self->compiled_terms != Py_None) {
        PyObject *args[9] = {self->compiled_terms, self->index};
        for (int k = 0; k < 7; k++)
            args[2 + k] = PyTuple_GET_ITEM(terms, k);
        PyObject *r = PyObject_VectorcallMethod(s_set, args, 9 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
        if (r == NULL)
            return -1;
        Py_DECREF(r);
    }
    if (self->history != Py_None) {
        PyObject *mine = PyObject_GetItem(self->history, self->index);
        if (mine == NULL)
            return -1;
        int rc = PyList_Check(mine) ? PyList_Append(mine, seg) : -1;
        if (rc < 0 && !PyErr_Occurred())
            PyErr_SetString(PyExc_TypeError, "a plant history: lists");
        Py_DECREF(mine);
        if (rc < 0)
            return -1;
    }
    return 0;
}

/* the node's instance dict (new reference) */
static PyObject *dict_of(PyObject *node)
{
    PyObject *d = PyObject_GenericGetDict(node, NULL);
    if (d != NULL && !PyDict_Check(d)) {
        Py_DECREF(d);
        PyErr_SetString(PyExc_TypeError, "a node with a plain instance dict");
        return NULL;
    }
    return d;
}

/* 1 while the node's config, codec and plant are those this was made for (0: the Python path), -1 */
static int made_for(Fast *self, PyObject *d)
{
    PyObject *keys[3] = {s_config, s_codec, s_plant}, *objs[3] = {self->config, self->codec, self->plant};
    for (int k = 0; k < 3; k++) {
        PyObject *o = PyDict_GetItemWithError(d, keys[k]);
        if (o == NULL)
            return PyErr_Occurred() ? -1 : 0;
        if (o != objs[k])
            return 0;
    }
    return 1;
}

/* the node's __dict__ (a new reference in *d) where this path was made for the node's parts: 1; 0
 * where it was not (the node's Python method answers; nothing held); -1 on error */
static int node_dict(Fast *self, PyObject *node, PyObject **d)
{
    *d = dict_of(node);
    if (*d == NULL)
        return -1;
    int mine = made_for(self, *d);
    if (mine <= 0)
        Py_CLEAR(*d);
    return mine;
}

static int is_true(PyObject *d, PyObject *key)
{
    PyObject *o = PyDict_GetItemWithError(d, key);
    if (o == NULL)
        return PyErr_Occurred() ? -1 : 0;
    return PyObject_IsTrue(o);
}

#define FALLBACK(d)     \
    do {                \
        Py_DECREF(d);   \
        Py_RETURN_NONE; \
    } while (0)
#define FAIL(d)       \
    do {              \
        Py_XDECREF(d); \
        return NULL;  \
    } while (0)

/* what _set_target needs of the node, read and checked before anything is changed */
typedef struct {
    PyObject *seg_accel;       /* the segment's accel object (borrowed: the node holds the segment) */
    PyObject *up_obj, *down_obj; /* the node's accel_up and accel_down objects (borrowed, the node's) */
    double t0, q0, v0, target, accel, up, down, lower, upper, limit_deadline;
} Retarget;

/* 1 with r filled, 0 where the node's numbers are not all Python floats (or an acceleration is zero:
 * Python raises), -1 on error */
static int retarget_prepare(Fast *self, PyObject *d, Retarget *r)
{
    PyObject *seg = PyDict_GetItemWithError(d, s_segment);
    if (seg == NULL)
        return PyErr_Occurred() ? -1 : 0;
    if (Py_TYPE(seg) != (PyTypeObject *)self->segment_type || !self->seg_slots)
        return 0;
    const Py_ssize_t *at = self->seg_offset;
    r->seg_accel = slot_of(seg, at[4]);
    if (!exact_float(slot_of(seg, at[0]), &r->t0) || !exact_float(slot_of(seg, at[1]), &r->q0)
        || !exact_float(slot_of(seg, at[2]), &r->v0) || !exact_float(slot_of(seg, at[3]), &r->target)
        || !exact_float(r->seg_accel, &r->accel))
        return 0;
    int ga = dict_exact_float(d, s_accel_up, &r->up), gd = dict_exact_float(d, s_accel_down, &r->down);
    r->up_obj = PyDict_GetItemWithError(d, s_accel_up);
    r->down_obj = PyDict_GetItemWithError(d, s_accel_down);
    int gl = dict_number(d, s_lower, &r->lower), gu = dict_number(d, s_upper, &r->upper);
    int gdl = dict_number(d, s_limit_deadline, &r->limit_deadline);
    if (ga < 0 || gd < 0 || gl < 0 || gu < 0 || gdl < 0)
        return -1;
    if (!ga || !gd || !gl || !gu || !gdl || r->up == 0.0 || r->down == 0.0 || r->accel == 0.0)
        return 0;
    return 1;
}

/* _set_target(now, velocity) in operation enabled and the commands_applied += 1 after it: the
 * acceleration, then Segment.retarget or a new segment, published, the limit timer; 0 or -1 */
static int retarget_apply(Fast *self, PyObject *node, PyObject *d, const Retarget *r, PyObject *now_obj, double now,
                          PyObject *velocity_obj, double velocity)
{
    double q, v;
    motion_at(r->t0, r->q0, r->v0, r->target, r->accel, now, &q, &v);
    PyObject *accel_obj = r->up_obj; /* self.accel_up, or accel_down when slowing down (they differ) */
    if (r->up != r->down)
        accel_obj = fabs(velocity) > fabs(v) && velocity * v >= 0 ? r->up_obj : r->down_obj;
    double chosen = PyFloat_AS_DOUBLE(accel_obj);
    if (chosen == r->accel) /* Segment.retarget: the segment's own accel */
        accel_obj = r->seg_accel;
    Py_INCREF(accel_obj);
    PyObject *q_obj = PyFloat_FromDouble(q), *v_obj = PyFloat_FromDouble(v);
    PyObject *new_seg = q_obj == NULL || v_obj == NULL ? NULL
                                                       : new_segment(self, now_obj, q_obj, v_obj, velocity_obj, accel_obj);
    int rc = new_seg == NULL ? -1 : PyDict_SetItem(d, s_segment, new_seg); /* the old segment may go now */
    if (rc == 0 && self->plant_kind) {
        PyObject *fields[5] = {now_obj, q_obj, v_obj, velocity_obj, accel_obj};
        rc = publish(self, new_seg, fields);
    }
    double new_accel = PyFloat_AS_DOUBLE(accel_obj);
    Py_XDECREF(new_seg);
    Py_XDECREF(q_obj);
    Py_XDECREF(v_obj);
    Py_DECREF(accel_obj);
    if (rc == 0 && (r->limit_deadline != INFINITY || r->upper < INFINITY || r->lower > -INFINITY)) {
        /* _update_limit_deadline(now), in operation enabled */
        double deadline = (r->upper < INFINITY || r->lower > -INFINITY)
                              ? crossing(now, q, v, velocity, new_accel, now, r->lower, r->upper)
                              : INFINITY;
        rc = set_float(d, s_limit_deadline, deadline);
    }
    if (rc == 0)
        rc = attr_add(node, s_commands_applied, 1);
    return rc;
}

/* JointNode._sync for a SYNC while NMT operational with no SYNC-cyclic TPDO: the watchdog fed, a
 * latched target applied (in operation enabled), nothing sent; None for anything else */
static PyObject *sync_frame(Fast *self, PyObject *node, PyObject *now_obj, PyObject *frame, long fid)
{
    if (self->sync_answers)
        Py_RETURN_NONE;
    PyObject *d;
    int mine = node_dict(self, node, &d);
    if (mine <= 0)
        return mine < 0 ? NULL : Py_NewRef(Py_None);
    PyObject *sync_id = PyDict_GetItemWithError(d, s_sync_id), *rpdos = PyDict_GetItemWithError(d, s_rpdos);
    if (sync_id == NULL || rpdos == NULL || !PyLong_CheckExact(sync_id) || !PyDict_CheckExact(rpdos)) {
        if (PyErr_Occurred())
            FAIL(d);
        FALLBACK(d);
    }
    long want = PyLong_AsLong(sync_id);
    if (want == -1 && PyErr_Occurred())
        FAIL(d);
    if (fid != want)
        FALLBACK(d);
    PyObject *key = PyLong_FromLong(fid);
    int is_rpdo = key == NULL ? -1 : PyDict_Contains(rpdos, key);
    Py_XDECREF(key);
    if (is_rpdo < 0)
        FAIL(d);
    int ok, ext = frame_flag(frame, s_is_extended_id), remote = frame_flag(frame, s_is_remote_frame);
    long dlc = frame_long(frame, s_dlc, &ok);
    if (ext < 0 || remote < 0 || ok < 0)
        FAIL(d);
    if (is_rpdo || ext || remote || !ok || dlc > 1)
        FALLBACK(d);
    PyObject *nmt = PyDict_GetItemWithError(d, s_nmt_state), *pending = PyDict_GetItemWithError(d, s_pending);
    PyObject *drive = PyDict_GetItemWithError(d, s_drive);
    if (nmt == NULL || pending == NULL || drive == NULL || !PyLong_CheckExact(nmt)) {
        if (PyErr_Occurred())
            FAIL(d);
        FALLBACK(d);
    }
    long nmt_state = PyLong_AsLong(nmt);
    if (nmt_state == -1 && PyErr_Occurred())
        FAIL(d);
    double watchdog;
    int got = dict_number(d, s_watchdog_timeout, &watchdog);
    if (got < 0)
        FAIL(d);
    if (nmt_state != self->operational || !got)
        FALLBACK(d);
    /* a latched target is applied in operation enabled (a Python float, as latched) */
    Retarget rt;
    if (pending != Py_None) {
        if (drive != self->enabled || !PyFloat_CheckExact(pending))
            FALLBACK(d);
        got = retarget_prepare(self, d, &rt);
        if (got <= 0) {
            if (got < 0)
                FAIL(d);
            FALLBACK(d);
        }
    }
    PyObject *stats = PyDict_GetItemWithError(d, s_stats);
    if (stats == NULL) {
        if (!PyErr_Occurred())
            PyErr_SetString(PyExc_AttributeError, "stats");
        FAIL(d);
    }
    if (attr_add(stats, s_rx, 1) < 0 || (watchdog > 0 && set_float(d, s_watchdog_deadline,
                                                                   PyFloat_AS_DOUBLE(now_obj) + watchdog) < 0))
        FAIL(d);
    if (pending != Py_None) {
        Py_INCREF(pending);
        int rc = retarget_apply(self, node, d, &rt, now_obj, PyFloat_AS_DOUBLE(now_obj), pending,
                                PyFloat_AS_DOUBLE(pending));
        if (rc == 0)
            rc = PyDict_SetItem(d, s_pending, Py_None);
        Py_DECREF(pending);
        if (rc < 0)
            FAIL(d);
    }
    Py_DECREF(d);
    return PyList_New(0);
}

static PyObject *s_master_hb_id, *s_nmt_id;

/* the master's heartbeat (on_frame: decoded, then _feed_watchdog): [], or None (nothing changed) where
 * the identifier is also another role's, the frame is not a data frame of the layout's length, or
 * the node's numbers are not as the path needs them */
static PyObject *master_hb_frame(Fast *self, PyObject *node, PyObject *now_obj, PyObject *frame, long fid)
{
    PyObject *d;
    int mine = node_dict(self, node, &d);
    if (mine <= 0)
        return mine < 0 ? NULL : Py_NewRef(Py_None);
    PyObject *own = PyDict_GetItemWithError(d, s_master_hb_id), *nmt_id = PyDict_GetItemWithError(d, s_nmt_id);
    PyObject *sync_id = PyDict_GetItemWithError(d, s_sync_id), *rpdos = PyDict_GetItemWithError(d, s_rpdos);
    if (own == NULL || nmt_id == NULL || sync_id == NULL || rpdos == NULL || !PyLong_CheckExact(own)
        || !PyLong_CheckExact(nmt_id) || !PyLong_CheckExact(sync_id) || !PyDict_CheckExact(rpdos)) {
        if (PyErr_Occurred())
            FAIL(d);
        FALLBACK(d);
    }
    long own_id = PyLong_AsLong(own), nmt = PyLong_AsLong(nmt_id), sync = PyLong_AsLong(sync_id);
    if ((own_id == -1 || nmt == -1 || sync == -1) && PyErr_Occurred())
        FAIL(d);
    PyObject *key = PyLong_FromLong(fid);
    int is_rpdo = key == NULL ? -1 : PyDict_Contains(rpdos, key);
    Py_XDECREF(key);
    if (is_rpdo < 0)
        FAIL(d);
    if (fid != own_id || fid == nmt || fid == sync || is_rpdo || (fid & ~0x7FL) == 0x600) /* (0x600: an SDO's) */
        FALLBACK(d);
    int ok, ext = frame_flag(frame, s_is_extended_id), remote = frame_flag(frame, s_is_remote_frame);
    int error = frame_flag(frame, s_is_error_frame);
    long dlc = frame_long(frame, s_dlc, &ok);
    if (ext < 0 || remote < 0 || error < 0 || ok < 0)
        FAIL(d);
    if (ext || remote || error || !ok || dlc != self->master_hb_len)
        FALLBACK(d);
    PyObject *data = frame_attr(frame, s_data);
    PyObject *bytes = data == NULL ? NULL : PyBytes_FromObject(data);
    Py_XDECREF(data);
    if (bytes == NULL)
        FAIL(d);
    if (PyBytes_GET_SIZE(bytes) != self->master_hb_len) {
        Py_DECREF(bytes);
        FALLBACK(d);
    }
    PyObject *call[] = {self->master_hb_layout, bytes};
    PyObject *values = PyObject_VectorcallMethod(s_decode, call, 2 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
    Py_DECREF(bytes);
    if (values == NULL)
        FAIL(d);
    int decoded = PyDict_Check(values);
    Py_DECREF(values);
    if (!decoded)
        FALLBACK(d);
    PyObject *nmt_state = PyDict_GetItemWithError(d, s_nmt_state), *stats = PyDict_GetItemWithError(d, s_stats);
    double watchdog;
    int got = dict_number(d, s_watchdog_timeout, &watchdog);
    if (got < 0 || (nmt_state == NULL && PyErr_Occurred()) || (stats == NULL && PyErr_Occurred()))
        FAIL(d);
    if (!got || nmt_state == NULL || stats == NULL || !PyLong_CheckExact(nmt_state))
        FALLBACK(d);
    long state = PyLong_AsLong(nmt_state);
    if (state == -1 && PyErr_Occurred())
        FAIL(d);
    if (attr_add(stats, s_rx, 1) < 0)
        FAIL(d);
    if (watchdog > 0 && state == self->operational
        && set_float(d, s_watchdog_deadline, PyFloat_AS_DOUBLE(now_obj) + watchdog) < 0)
        FAIL(d);
    Py_DECREF(d);
    return PyList_New(0);
}

static PyObject *Fast_command(Fast *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "command(node, now, frame)");
        return NULL;
    }
    PyObject *node = args[0], *now_obj = args[1], *frame = args[2];
    if (!PyFloat_CheckExact(now_obj))
        Py_RETURN_NONE;
    int ok;
    long fid = frame_long(frame, s_arbitration_id, &ok);
    if (ok < 0)
        return NULL;
    if (!ok)
        Py_RETURN_NONE;
    if (fid != self->rpdo_id && fid == self->master_hb_id && self->master_hb_layout != Py_None)
        return master_hb_frame(self, node, now_obj, frame, fid);
    if (fid != self->rpdo_id)
        return sync_frame(self, node, now_obj, frame, fid);
    int ext = frame_flag(frame, s_is_extended_id), remote = frame_flag(frame, s_is_remote_frame);
    if (ext < 0 || remote < 0)
        return NULL;
    long dlc = frame_long(frame, s_dlc, &ok);
    if (ok < 0)
        return NULL;
    if (ext || remote || !ok || dlc != self->rpdo_len)
        Py_RETURN_NONE;
    double now = PyFloat_AS_DOUBLE(now_obj);

    PyObject *d;
    int mine = node_dict(self, node, &d);
    if (mine <= 0)
        return mine < 0 ? NULL : Py_NewRef(Py_None);
    /* the node's state: NMT operational, operation enabled */
    PyObject *nmt = PyDict_GetItemWithError(d, s_nmt_state);
    if (nmt == NULL || !PyLong_CheckExact(nmt)) {
        if (PyErr_Occurred())
            FAIL(d);
        FALLBACK(d);
    }
    long nmt_state = PyLong_AsLong(nmt);
    if (nmt_state == -1 && PyErr_Occurred())
        FAIL(d);
    PyObject *drive = PyDict_GetItemWithError(d, s_drive);
    if (drive == NULL && PyErr_Occurred())
        FAIL(d);
    if (nmt_state != self->operational || drive != self->enabled)
        FALLBACK(d);

    /* the frame's values, as the layout decodes them */
    PyObject *data = frame_attr(frame, s_data);
    if (data == NULL)
        FAIL(d);
    Py_ssize_t length = PyObject_Length(data);
    if (length < 0) {
        Py_DECREF(data);
        FAIL(d);
    }
    if (length != self->rpdo_len) {
        Py_DECREF(data);
        FALLBACK(d);
    }
    long cw;
    double velocity;
    if (Py_IS_TYPE(self->rpdo_layout, codec_api->layout_type) && codec_api->length(self->rpdo_layout) == length
        && (PyByteArray_CheckExact(data) || PyBytes_CheckExact(data))) {
        /* decoded into C arrays (hil/_ccapi.h): the values the dict below would hold */
        long long raw[64];
        double value[64];
        int is_int[64];
        codec_api->decode(self->rpdo_layout,
                          (const unsigned char *)(PyBytes_Check(data) ? PyBytes_AS_STRING(data) : PyByteArray_AS_STRING(data)),
                          raw, value, is_int);
        Py_DECREF(data);
        int kc = codec_api->index_of(self->rpdo_layout, self->cw_name);
        int kt = codec_api->index_of(self->rpdo_layout, self->tv_name);
        if (kc < 0 || kt < 0 || !is_int[kc])
            FALLBACK(d);
        cw = (long)raw[kc];
        velocity = value[kt]; /* float(values[target]) */
    } else {
        PyObject *bytes = PyBytes_FromObject(data);
        Py_DECREF(data);
        if (bytes == NULL)
            FAIL(d);
        PyObject *call[] = {self->rpdo_layout, bytes};
        PyObject *values = PyObject_VectorcallMethod(s_decode, call, 2 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
        Py_DECREF(bytes);
        if (values == NULL)
            FAIL(d);
        if (!PyDict_Check(values)) {
            Py_DECREF(values);
            FALLBACK(d);
        }
        PyObject *cw_obj = PyDict_GetItemWithError(values, self->cw_name);
        PyObject *tv_obj = PyDict_GetItemWithError(values, self->tv_name);
        if (cw_obj == NULL || tv_obj == NULL || !PyLong_CheckExact(cw_obj)
            || !(PyFloat_CheckExact(tv_obj) || PyLong_CheckExact(tv_obj))) {
            Py_DECREF(values);
            if (PyErr_Occurred())
                FAIL(d);
            FALLBACK(d);
        }
        cw = PyLong_AsLong(cw_obj);
        velocity = PyFloat_AsDouble(tv_obj); /* float(values[target]) */
        Py_DECREF(values);
        if ((cw == -1 || velocity == -1.0) && PyErr_Occurred()) {
            PyErr_Clear();
            FALLBACK(d);
        }
    }
    /* the controlword: the last one, and one that keeps operation enabled (cia402.next_state) */
    PyObject *last = PyDict_GetItemWithError(d, s_last_cw);
    if (last == NULL || !PyLong_CheckExact(last)) {
        if (PyErr_Occurred())
            FAIL(d);
        FALLBACK(d);
    }
    long last_cw = PyLong_AsLong(last);
    if (last_cw == -1 && PyErr_Occurred()) {
        PyErr_Clear();
        FALLBACK(d);
    }
    long command = cw & 0x0F;
    int stays = (cw & 0x80) || ((cw & 0x06) == 0x06 && command != 0x06 && command != 0x0E && command != 0x07);
    if (cw != last_cw || !stays || !isfinite(velocity))
        FALLBACK(d);
    /* the velocity limit */
    double max_velocity;
    int got = dict_number(d, s_max_velocity, &max_velocity);
    if (got <= 0) {
        if (got < 0)
            FAIL(d);
        FALLBACK(d);
    }
    int clamped = fabs(velocity) > max_velocity;
    if (clamped && self->reject)
        FALLBACK(d);
    if (clamped)
        velocity = copysign(max_velocity, velocity);
    int sync_mode = is_true(d, s_sync_mode);
    if (sync_mode < 0)
        FAIL(d);
    double watchdog;
    got = dict_number(d, s_watchdog_timeout, &watchdog);
    if (got <= 0) {
        if (got < 0)
            FAIL(d);
        FALLBACK(d);
    }
    /* _set_target's numbers, unless the target is latched for the next SYNC */
    Retarget rt;
    if (!sync_mode) {
        got = retarget_prepare(self, d, &rt);
        if (got <= 0) {
            if (got < 0)
                FAIL(d);
            FALLBACK(d);
        }
    }

    /* on the steady path: the changes, in JointNode's order */
    PyObject *stats = PyDict_GetItemWithError(d, s_stats);
    if (stats == NULL) {
        if (!PyErr_Occurred())
            PyErr_SetString(PyExc_AttributeError, "stats");
        FAIL(d);
    }
    if (attr_add(stats, s_rx, 1) < 0 || PyDict_SetItem(d, s_now, now_obj) < 0)
        FAIL(d);
    if (watchdog > 0 && set_float(d, s_watchdog_deadline, now + watchdog) < 0)
        FAIL(d);
    PyObject *velocity_obj = PyFloat_FromDouble(velocity);
    if (velocity_obj == NULL)
        FAIL(d);
    if (PyDict_SetItem(d, s_target, velocity_obj) < 0 || PyDict_SetItem(d, s_warning, Py_False) < 0
        || PyDict_SetItem(d, s_clamped, clamped ? Py_True : Py_False) < 0) {
        Py_DECREF(velocity_obj);
        FAIL(d);
    }
    if (sync_mode) {
        if (PyDict_SetItem(d, s_pending, velocity_obj) < 0) {
            Py_DECREF(velocity_obj);
            FAIL(d);
        }
    } else {
        if (retarget_apply(self, node, d, &rt, now_obj, now, velocity_obj, velocity) < 0) {
            Py_DECREF(velocity_obj);
            FAIL(d);
        }
    }
    Py_DECREF(velocity_obj);
    if (self->respond) {
        if (self->answers) {
            PyObject *responses = PyDict_GetItemWithError(d, s_responses);
            if (responses == NULL) {
                if (!PyErr_Occurred())
                    PyErr_SetString(PyExc_AttributeError, "responses");
                FAIL(d);
            }
            PyObject *due = PyFloat_FromDouble(now + self->turnaround);
            if (due == NULL)
                FAIL(d);
            PyObject *call2[] = {responses, due};
            PyObject *r = PyObject_VectorcallMethod(s_append, call2, 2 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
            Py_DECREF(due);
            if (r == NULL)
                FAIL(d);
            Py_DECREF(r);
        }
        if (PyDict_SetItem(d, s_acyclic_due, Py_True) < 0)
            FAIL(d);
    }
    Py_DECREF(d);
    return PyList_New(0);
}

/* 1 where now >= d[key] (the deadline is due), 0 where not; -1 on error; 2 where it is no number */
static int due(PyObject *d, PyObject *key, double now)
{
    double value;
    int got = dict_number(d, key, &value);
    if (got <= 0)
        return got < 0 ? -1 : 2;
    return now >= value;
}

/* the TPDO answer's data (bytes, new reference) for the node's state at now; Py_None (new reference)
 * where it is off the steady path, NULL on error */
static PyObject *answer_data(Fast *self, PyObject *d, double now)
{
    PyObject *drive = PyDict_GetItemWithError(d, s_drive);
    if (drive == NULL && PyErr_Occurred())
        return NULL;
    if (drive != self->enabled)
        Py_RETURN_NONE;
    int warning = is_true(d, s_warning), clamped = is_true(d, s_clamped);
    if (warning < 0 || clamped < 0)
        return NULL;
    PyObject *seg = PyDict_GetItemWithError(d, s_segment);
    if (seg == NULL || Py_TYPE(seg) != (PyTypeObject *)self->segment_type || !self->seg_slots) {
        if (PyErr_Occurred())
            return NULL;
        Py_RETURN_NONE;
    }
    const Py_ssize_t *at = self->seg_offset;
    double t0, q0, v0, target, accel;
    if (!exact_number(slot_of(seg, at[0]), &t0) || !exact_number(slot_of(seg, at[1]), &q0)
        || !exact_number(slot_of(seg, at[2]), &v0) || !exact_number(slot_of(seg, at[3]), &target)
        || !exact_number(slot_of(seg, at[4]), &accel))
        Py_RETURN_NONE;
    if (accel == 0.0)
        Py_RETURN_NONE;
    /* _tpdo: statusword, position and velocity clamped to what their signals carry, encoded */
    double q, v;
    motion_at(t0, q0, v0, target, accel, now, &q, &v);
    long status = 0x0027 | 0x0200 | (warning ? 0x80 : 0) | (v == target ? 0x400 : 0) | (clamped ? 0x800 : 0);
    double pos = self->pos_lo > q ? self->pos_lo : q, vel = self->vel_lo > v ? self->vel_lo : v;
    pos = self->pos_hi < pos ? self->pos_hi : pos;
    vel = self->vel_hi < vel ? self->vel_hi : vel;
    PyObject *sw = PyLong_FromLong(status), *po = PyFloat_FromDouble(pos), *vo = PyFloat_FromDouble(vel);
    PyObject *names[] = {self->status_name, self->pos_name, self->vel_name}, *given[] = {sw, po, vo};
    PyObject *encoded = sw == NULL || po == NULL || vo == NULL ? NULL
        : layout_encode(codec_api, self->tpdo_layout, s_encode, names, given, 3, 0);
    Py_XDECREF(sw);
    Py_XDECREF(po);
    Py_XDECREF(vo);
    return encoded;
}

/* the heartbeat due at now: its data (bytes, new reference) and the next heartbeat time as on_timer
 * advances it; Py_None (new reference) where it is off the steady path, NULL on error */
static PyObject *heartbeat_data(Fast *self, PyObject *d, double now, double *next)
{
    double nh, period;
    int g1 = dict_exact_float(d, s_next_heartbeat, &nh), g2 = dict_number(d, s_heartbeat_period, &period);
    if (g1 < 0 || g2 < 0)
        return NULL;
    PyObject *nmt = PyDict_GetItemWithError(d, s_nmt_state);
    if (nmt == NULL && PyErr_Occurred())
        return NULL;
    if (!g1 || !g2 || !isfinite(nh) || !(period > 0.0) || !isfinite(period) || nmt == NULL || !PyLong_CheckExact(nmt))
        Py_RETURN_NONE;
    /* next_heartbeat += period * max(1, floor((now - next_heartbeat) / period) + 1) */
    double k = floor((now - nh) / period) + 1.0;
    if (!(fabs(k) < 9007199254740992.0)) /* (Python's int: exact; a double only below 2^53) */
        Py_RETURN_NONE;
    *next = nh + period * (k > 1.0 ? k : 1.0);
    return layout_encode(codec_api, self->hb_layout, s_encode, &self->hb_name, &nmt, 1, 1);
}

/* answer(node, now) -> the frames on_timer sends where the answers due (the event-driven TPDO, one
 * per answer) and the heartbeat, if due, are all that is due; None (nothing changed) otherwise */
static PyObject *Fast_answer(Fast *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "answer(node, now)");
        return NULL;
    }
    PyObject *node = args[0], *now_obj = args[1];
    if ((self->tpdo_id < 0 && self->hb_layout == Py_None) || !PyFloat_CheckExact(now_obj))
        Py_RETURN_NONE;
    double now = PyFloat_AS_DOUBLE(now_obj);
    PyObject *d;
    int mine = node_dict(self, node, &d);
    if (mine <= 0)
        return mine < 0 ? NULL : Py_NewRef(Py_None);
    PyObject *responses = PyDict_GetItemWithError(d, s_responses);
    if (responses == NULL) {
        if (PyErr_Occurred())
            FAIL(d);
        FALLBACK(d);
    }
    Py_ssize_t pending = PyObject_Length(responses);
    if (pending < 0)
        FAIL(d);
    /* the answers due, in order (the deque is in time order: answers are appended as commands come) */
    Py_ssize_t count = 0;
    for (; count < pending; count++) {
        PyObject *t = PySequence_GetItem(responses, count);
        if (t == NULL)
            FAIL(d);
        int is_float = PyFloat_CheckExact(t);
        double when = is_float ? PyFloat_AS_DOUBLE(t) : 0.0;
        Py_DECREF(t);
        if (!is_float)
            FALLBACK(d);
        if (!(when <= now))
            break;
    }
    int heartbeat = due(d, s_next_heartbeat, now);
    if (heartbeat < 0)
        FAIL(d);
    if ((count == 0 && heartbeat == 0) || (count > 0 && self->tpdo_id < 0) || (heartbeat && self->hb_layout == Py_None))
        FALLBACK(d);
    /* nothing else due */
    PyObject *keys[] = {s_watchdog_deadline, s_limit_deadline, s_stop_deadline, s_event_deadline};
    for (int k = 0; k < 4; k++) {
        int is_due = due(d, keys[k], now);
        if (is_due < 0)
            FAIL(d);
        if (is_due)
            FALLBACK(d);
    }
    PyObject *encoded = NULL, *hb = NULL;
    double next_hb = 0.0;
    if (count > 0 && (encoded = answer_data(self, d, now)) == NULL)
        FAIL(d);
    if (encoded == Py_None) {
        Py_DECREF(encoded);
        FALLBACK(d);
    }
    if (heartbeat && (hb = heartbeat_data(self, d, now, &next_hb)) == NULL) {
        Py_XDECREF(encoded);
        FAIL(d);
    }
    if (hb == Py_None) {
        Py_DECREF(hb);
        Py_XDECREF(encoded);
        FALLBACK(d);
    }
    /* on the steady path: the answers popped, one frame each, then the heartbeat */
    PyObject *out = PyList_New(count + (heartbeat ? 1 : 0));
    PyObject *fid = PyLong_FromLong(self->tpdo_id);
    PyObject *stats = PyDict_GetItemWithError(d, s_stats);
    if (out == NULL || fid == NULL || stats == NULL || PyDict_SetItem(d, s_now, now_obj) < 0)
        goto fail;
    for (Py_ssize_t k = 0; k < count; k++) {
        PyObject *call2[] = {responses};
        PyObject *r = PyObject_VectorcallMethod(s_popleft, call2, 1 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
        PyObject *frame = r == NULL ? NULL : new_message(&self->message, self->message_type, fid, encoded, Py_False, self->channel);
        Py_XDECREF(r);
        if (frame == NULL)
            goto fail;
        PyList_SET_ITEM(out, k, frame);
    }
    if (heartbeat) {
        PyObject *frame = new_message(&self->message, self->message_type, self->hb_id, hb, Py_False, self->channel);
        if (frame == NULL)
            goto fail;
        PyList_SET_ITEM(out, count, frame);
        if (set_float(d, s_next_heartbeat, next_hb) < 0)
            goto fail;
    }
    if (attr_add(stats, s_tx, (long)PyList_GET_SIZE(out)) < 0)
        goto fail;
    Py_DECREF(fid);
    Py_XDECREF(encoded);
    Py_XDECREF(hb);
    Py_DECREF(d);
    return out;
fail:
    if (stats == NULL && !PyErr_Occurred())
        PyErr_SetString(PyExc_AttributeError, "stats");
    Py_XDECREF(out);
    Py_XDECREF(fid);
    Py_XDECREF(encoded);
    Py_XDECREF(hb);
    Py_DECREF(d);
    return NULL;
}

/* wakeup(node) -> JointNode.next_wakeup(): the first answer's time, the heartbeat, watchdog, limit,
 * stop and event deadlines, the earliest; None where one is not a number (the Python method's) */
static PyObject *Fast_wakeup(Fast *self, PyObject *node)
{
    (void)self;
    PyObject *d = PyObject_GenericGetDict(node, NULL);
    if (d == NULL)
        return NULL;
    PyObject *out = NULL;
    PyObject *responses = PyDict_GetItemWithError(d, s_responses);
    if (responses == NULL && PyErr_Occurred())
        goto end;
    Py_ssize_t n = responses == NULL ? -1 : PyObject_Size(responses);
    double first = INFINITY;
    if (n < 0) { /* missing, or not a sequence: the Python method says */
        PyErr_Clear();
        out = Py_NewRef(Py_None);
        goto end;
    }
    if (n > 0) {
        PyObject *head = PySequence_GetItem(responses, 0);
        if (head == NULL)
            goto end;
        int ok = PyFloat_CheckExact(head) || PyLong_CheckExact(head);
        first = ok ? PyFloat_AsDouble(head) : 0.0;
        Py_DECREF(head);
        if (!ok || (first == -1.0 && PyErr_Occurred())) {
            PyErr_Clear();
            out = Py_NewRef(Py_None);
            goto end;
        }
    }
    PyObject *keys[] = {s_next_heartbeat, s_watchdog_deadline, s_limit_deadline, s_stop_deadline, s_event_deadline};
    out = dict_min(d, keys, 5, &first);
    if (out == NULL && !PyErr_Occurred())
        out = Py_NewRef(Py_None);
end:
    Py_DECREF(d);
    return out;
}

static PyMethodDef Fast_methods[] = {
    {"frame", (PyCFunction)(void (*)(void))Fast_command, METH_FASTCALL,
     "frame(node, now, frame): `command`, by the name a runtime calls (hil.core.node.Node.steady)"},
    {"timer", (PyCFunction)(void (*)(void))Fast_answer, METH_FASTCALL,
     "timer(node, now): `answer`, by the name a runtime calls (hil.core.node.Node.steady)"},
    {"wakeup", (PyCFunction)Fast_wakeup, METH_O,
     "wakeup(node) -> node.next_wakeup(), or None where the Python method must answer"},
    {"command", (PyCFunction)(void (*)(void))Fast_command, METH_FASTCALL,
     "command(node, now, frame) -> the frames on_frame sends for a steady command, or None (nothing changed)"},
    {"answer", (PyCFunction)(void (*)(void))Fast_answer, METH_FASTCALL,
     "answer(node, now) -> the frames on_timer sends when only answers are due, or None (nothing changed)"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject FastType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "firmware_emu._cjoint.Fast",
    .tp_basicsize = sizeof(Fast),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_doc = "An emulated joint's steady command and answer, compiled (see the module's source).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Fast_init,
    .tp_dealloc = (destructor)Fast_dealloc,
    .tp_traverse = (traverseproc)Fast_traverse,
    .tp_clear = (inquiry)Fast_clear,
    .tp_methods = Fast_methods,
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "firmware_emu._cjoint", "An emulated joint's steady state, compiled.", -1,
    NULL, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__cjoint(void)
{
    static const Interned names[] = {
        {&s_arbitration_id, "arbitration_id"}, {&s_is_extended_id, "is_extended_id"},
        {&s_is_remote_frame, "is_remote_frame"}, {&s_dlc, "dlc"}, {&s_data, "data"}, {&s_channel, "channel"},
        {&s_nmt_state, "nmt_state"}, {&s_drive, "drive"}, {&s_last_cw, "_last_cw"},
        {&s_watchdog_timeout, "watchdog_timeout"}, {&s_watchdog_deadline, "watchdog_deadline"},
        {&s_max_velocity, "max_velocity"}, {&s_sync_mode, "sync_mode"}, {&s_accel_up, "accel_up"},
        {&s_accel_down, "accel_down"}, {&s_segment, "segment"}, {&s_lower, "lower"}, {&s_upper, "upper"},
        {&s_limit_deadline, "limit_deadline"}, {&s_responses, "responses"}, {&s_stats, "stats"}, {&s_rx, "rx"},
        {&s_tx, "tx"}, {&s_now, "_now"}, {&s_target, "target"}, {&s_warning, "warning"}, {&s_clamped, "clamped"},
        {&s_pending, "pending"}, {&s_commands_applied, "commands_applied"}, {&s_acyclic_due, "_acyclic_due"},
        {&s_next_heartbeat, "next_heartbeat"}, {&s_stop_deadline, "stop_deadline"},
        {&s_event_deadline, "event_deadline"}, {&s_t0, "t0"}, {&s_q0, "q0"}, {&s_v0, "v0"}, {&s_accel, "accel"},
        {&s_master_hb_id, "_master_hb_id"}, {&s_nmt_id, "_nmt_id"}, {&s_heartbeat_period, "heartbeat_period"},
        {&s_is_error_frame, "is_error_frame"},
        {&s_decode, "decode"}, {&s_encode, "encode"}, {&s_set, "set"}, {&s_publish, "publish"},
        {&s_append, "append"}, {&s_popleft, "popleft"}, {&s_sync_id, "sync_id"}, {&s_rpdos, "rpdos"},
        {&s_config, "config"}, {&s_codec, "codec"}, {&s_plant, "plant"},
    };
    if (intern_all(names, sizeof(names) / sizeof(names[0])) < 0)
        return NULL;
    empty_tuple = PyTuple_New(0);
    if (empty_tuple == NULL || PyType_Ready(&FastType) < 0 || (codec_api = hil_capi_import(HIL_CODEC_CAPI)) == NULL
        || message_fields_init() < 0)
        return NULL;
    static SteadyCAPI steady_capi = {
        NULL, (PyObject * (*)(PyObject *, PyObject *const *, Py_ssize_t)) Fast_command,
        (PyObject * (*)(PyObject *, PyObject *const *, Py_ssize_t)) Fast_answer, (PyObject * (*)(PyObject *, PyObject *)) Fast_wakeup};
    if (steady_capi_attach(&FastType, &steady_capi) < 0)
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
