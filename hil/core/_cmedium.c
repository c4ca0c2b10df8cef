/* The CAN medium's hot path in C: exact frame length (bit stuffing over the real bits), arbitration
 * among the pending frames, the statistics, and, for the live bus process, reading clients' records
 * into the medium and delivering a frame to every client whose acceptance filters pass it.
 *
 * One timing model: hil.core.medium.Medium (the simulator's and the live bus's medium) is this type;
 * hil.core.medium.ReferenceMedium is the Python reference it is tested against frame by frame
 * (tests/test_medium_compiled.py). Every time is computed with the same double-precision operations
 * in the same order as the reference (built with -ffp-contract=off: no fused multiply-add).
 *
 * Sans-IO except `deliver`, which writes records to the clients' delivery rings (hil/_cring.h) or
 * their non-blocking sockets for the bus process (hil.live.busserver); the simulator never calls it.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>

#include <errno.h>
#include <limits.h>
#include <math.h>
#include <poll.h>
#include <time.h>
#include <stdint.h>
#include <string.h>
#include <sys/socket.h>

#include "../_ccapi.h"
#include "../_cmessage.h"
#include "_cring_writer.h"

#define CRC15_POLY 0x4599
#define TAIL_BITS 13 /* CRC delimiter, ACK slot, ACK delimiter, EOF (7), interframe space (3) */
#define RECORD_SIZE 24
#define TIMED_AHEAD 10.0 /* s: a start time further ahead than this is not trusted (the frame goes at once) */
#define FLAG_EXTENDED 1
#define FLAG_REMOTE 2
#define FLAG_ERROR 4
#define FLAG_OWN 8
#define FLAG_CONTROL 16
#define FLAG_AT 32 /* client to bus: start the frame at its stamp, not before (hil.live.wire) */

/* ---- exact frame length --------------------------------------------------------------------- */

/* Bit stuffing as a state machine: the state is the current run's bit and length (1-4: a run of 5
 * ends in a stuff bit, which starts a new run of the complement). stuff_table[state][byte] holds the
 * stuff bits that the byte's 8 bits (most significant first) add and the state after them; CRC-15
 * over a whole byte is crc_table's. Both are filled at module init from the bit-by-bit definitions
 * below (stuff_bit, crc_bit), so the frame's length is theirs to the bit. */
#define STUFF_STATE(bit, len) ((bit) * 4 + (len) - 1)
static uint8_t stuff_count[8][256], stuff_next[8][256];
static uint16_t crc_table[256];

static inline int
stuff_bit(int *run_bit, int *run_len, int bit)
{
    if (bit == *run_bit) {
        (*run_len)++;
    } else {
        *run_bit = bit;
        *run_len = 1;
    }
    if (*run_len == 5) {
        *run_bit = 1 - bit;
        *run_len = 1;
        return 1;
    }
    return 0;
}

static inline uint32_t
crc_bit(uint32_t crc, int bit)
{
    uint32_t nxt = (uint32_t)bit ^ ((crc >> 14) & 1);
    crc = (crc << 1) & 0x7FFF;
    return nxt ? crc ^ CRC15_POLY : crc;
}

static void
fill_tables(void)
{
    for (int byte = 0; byte < 256; byte++) {
        uint32_t c = 0; /* the byte's bits into a register of zero (crc_table's use: frame_length) */
        for (int i = 7; i >= 0; i--) c = crc_bit(c, (byte >> i) & 1);
        crc_table[byte] = (uint16_t)c;
        for (int bit = 0; bit < 2; bit++)
            for (int len = 1; len <= 4; len++) {
                int run_bit = bit, run_len = len, count = 0;
                for (int i = 7; i >= 0; i--) count += stuff_bit(&run_bit, &run_len, (byte >> i) & 1);
                stuff_count[STUFF_STATE(bit, len)][byte] = (uint8_t)count;
                stuff_next[STUFF_STATE(bit, len)][byte] = (uint8_t)STUFF_STATE(run_bit, run_len);
            }
    }
}

/* Bit times of a classical CAN frame, SOF to the end of the interframe space: the bits of the
 * stuffed region (SOF .. CRC sequence, the CRC-15 computed over them), one stuff bit after every
 * run of 5 equal bits (the stuff bit, the run's complement, starts the next run), then the tail.
 * `len` data bytes are sent (0 for a remote frame); the caller checked the identifier and dlc.
 * The header's bits go one by one, the data bytes through the tables, the CRC bit by bit. */
static int
frame_length(uint32_t ident, int extended, int remote, int dlc, const uint8_t *data, int len)
{
    uint8_t bits[1 + 11 + 2 + 18 + 3 + 4];
    int n = 0, i, k;
#define PUT(value, width) \
    for (i = (width) - 1; i >= 0; i--) bits[n++] = (uint8_t)(((value) >> i) & 1)
    bits[n++] = 0; /* SOF */
    if (extended) {
        PUT(ident >> 18, 11);
        bits[n++] = 1; /* SRR */
        bits[n++] = 1; /* IDE */
        PUT(ident & 0x3FFFFu, 18);
        bits[n++] = remote ? 1 : 0;
        bits[n++] = 0; /* r1 */
        bits[n++] = 0; /* r0 */
    } else {
        PUT(ident, 11);
        bits[n++] = remote ? 1 : 0;
        bits[n++] = 0; /* IDE */
        bits[n++] = 0; /* r0 */
    }
    PUT((uint32_t)dlc, 4);
#undef PUT
    uint32_t crc = 0;
    int stuffed = 0, run_bit = bits[0], run_len = 1;
    crc = crc_bit(crc, bits[0]);
    for (k = 1; k < n; k++) {
        crc = crc_bit(crc, bits[k]);
        stuffed += stuff_bit(&run_bit, &run_len, bits[k]);
    }
    int nbits = n;
    if (!remote) {
        int state = STUFF_STATE(run_bit, run_len);
        for (k = 0; k < len; k++) {
            uint8_t byte = data[k];
            crc = ((crc << 8) & 0x7FFF) ^ crc_table[((crc >> 7) ^ byte) & 0xFF];
            stuffed += stuff_count[state][byte];
            state = stuff_next[state][byte];
        }
        run_bit = state / 4;
        run_len = state % 4 + 1;
        nbits += 8 * len;
    }
    for (i = 14; i >= 0; i--) stuffed += stuff_bit(&run_bit, &run_len, (int)((crc >> i) & 1));
    return nbits + 15 + stuffed + TAIL_BITS;
}

static PyObject *
py_frame_bits(PyObject *Py_UNUSED(module), PyObject *args)
{
    PyObject *ident_obj;
    int extended, remote, dlc;
    Py_buffer data;
    if (!PyArg_ParseTuple(args, "O!ppiy*", &PyLong_Type, &ident_obj, &extended, &remote, &dlc, &data)) return NULL;
    /* (not "K", which takes the identifier modulo 2**64: 2**64 + 5 would be frame 5) */
    unsigned long long ident = PyLong_AsUnsignedLongLong(ident_obj);
    if (ident == (unsigned long long)-1 && PyErr_Occurred()) {
        if (!PyErr_ExceptionMatches(PyExc_OverflowError)) {
            PyBuffer_Release(&data);
            return NULL;
        }
        PyErr_Clear(); /* negative or beyond 64 bits: out of range, below */
        ident = ULLONG_MAX;
    }
    int bad = dlc < 0 || dlc > 8 || ident >= (extended ? (1ull << 29) : (1ull << 11));
    int len = remote ? 0 : (int)(data.len < dlc ? data.len : dlc);
    int bits = bad ? 0 : frame_length((uint32_t)ident, extended, remote, dlc, (const uint8_t *)data.buf, len);
    PyBuffer_Release(&data);
    if (bad) {
        PyErr_SetString(PyExc_ValueError, "frame_bits: identifier or dlc out of range");
        return NULL;
    }
    return PyLong_FromLong(bits);
}

/* ---- the medium ------------------------------------------------------------------------------ */

typedef struct {
    uint64_t prio; /* arbitration: lower wins (the 11-bit base identifier first) */
    uint64_t seq;  /* submission order among equal priorities */
    double ready;  /* when it was submitted */
    PyObject *frame;  /* the can.Message submitted, or NULL (a record read by the bus process) */
    PyObject *sender; /* owned reference (None if none) */
    uint32_t ident;
    uint8_t flags; /* FLAG_EXTENDED | FLAG_REMOTE */
    uint8_t dlc;
    uint8_t len;     /* data bytes on the wire: min(dlc, len(data)), 0 for a remote frame */
    uint8_t raw_len; /* data bytes carried in the record (as the frame had them, at most 8) */
    uint8_t data[8];
    uint8_t timed; /* handed with its start time (FLAG_AT): kept in its sender's order (start_next) */
} Entry;

typedef struct {
    PyObject_HEAD
    PyObject *name;
    double bitrate;
    PyObject *faults;     /* hil.core.faults.FaultInjector or None */
    PyObject *counters;   /* hil.core.faults.ErrorCounters or None (with faults) */
    PyObject *make_frame; /* callable(ident, flags, dlc, data) -> can.Message, for record entries */
    Entry *pending;
    Py_ssize_t npending, cap;
    uint64_t seq;
    int has_current;
    Entry cur;
    double cur_start, cur_end;
    PyObject *current; /* (start, end, frame, sender) of the frame on the wire, made when first asked; or NULL */
    int failing;
    int in_callback; /* inside a fault injector's, error counters' or make_frame's call: no re-entry */
    int has_retry;
    Entry retry;
    double last_end;
    /* statistics */
    unsigned long long frames, bits, error_frames, bus_off, rejected;
    unsigned long long timed_late; /* FLAG_AT records read after their start time */
    double busy_time, max_wait;
    unsigned long long per_std[2048];
    PyObject *per_ext, *errors_per_id, *dropped_per_id, *lost_bus_off_per_id; /* dicts */
} MediumObject;

static void
entry_clear(Entry *e)
{
    Py_CLEAR(e->frame);
    Py_CLEAR(e->sender);
}

/* The methods that change the medium refuse a call from inside the Python it calls (the fault
 * injector, the error counters, make_frame: start_next holds the winner's index across them) and a
 * medium whose __init__ has not run. 0, or -1 with RuntimeError. */
static int
check_init(MediumObject *self)
{
    if (self->per_ext != NULL) return 0;
    PyErr_SetString(PyExc_RuntimeError, "Medium.__init__ has not been called");
    return -1;
}

static int
check_usable(MediumObject *self)
{
    if (check_init(self) < 0) return -1;
    if (self->in_callback) {
        PyErr_SetString(PyExc_RuntimeError,
                        "the medium cannot be driven from inside its fault injector, error counters or make_frame");
        return -1;
    }
    return 0;
}

static uint64_t
priority_of(uint32_t ident, int extended)
{
    if (extended) return ((uint64_t)(ident >> 18) << 19) | (1u << 18) | (ident & 0x3FFFFu);
    return (uint64_t)ident << 19;
}

/* One more frame of `ident` in a per-identifier count: 0, or -1 with the exception (a MemoryError:
 * the dicts are the medium's own, _counts hands out copies, so every value is an int this made). */
static int
count_id(PyObject *dict, uint32_t ident)
{
    PyObject *key = PyLong_FromUnsignedLong(ident);
    if (key == NULL) return -1;
    int rc = -1;
    PyObject *value = NULL, *old = PyDict_GetItemWithError(dict, key);
    if (old == NULL && PyErr_Occurred()) goto out;
    unsigned long long n = old == NULL ? 0 : PyLong_AsUnsignedLongLong(old);
    if (n == (unsigned long long)-1 && PyErr_Occurred()) goto out;
    if (n == ULLONG_MAX) {
        PyErr_SetString(PyExc_OverflowError, "a per-identifier count overflowed");
        goto out;
    }
    if ((value = PyLong_FromUnsignedLongLong(n + 1)) == NULL) goto out;
    rc = PyDict_SetItem(dict, key, value);
out:
    Py_XDECREF(value);
    Py_DECREF(key);
    return rc;
}

static int
Medium_traverse(MediumObject *self, visitproc visit, void *arg)
{
    Py_VISIT(self->name);
    Py_VISIT(self->current);
    Py_VISIT(self->faults);
    Py_VISIT(self->counters);
    Py_VISIT(self->make_frame);
    for (Py_ssize_t i = 0; i < self->npending; i++) {
        Py_VISIT(self->pending[i].frame);
        Py_VISIT(self->pending[i].sender);
    }
    if (self->has_current) {
        Py_VISIT(self->cur.frame);
        Py_VISIT(self->cur.sender);
    }
    if (self->has_retry) {
        Py_VISIT(self->retry.frame);
        Py_VISIT(self->retry.sender);
    }
    Py_VISIT(self->per_ext);
    Py_VISIT(self->errors_per_id);
    Py_VISIT(self->dropped_per_id);
    Py_VISIT(self->lost_bus_off_per_id);
    return 0;
}

static int
Medium_clear(MediumObject *self)
{
    Py_CLEAR(self->name);
    Py_CLEAR(self->current);
    Py_CLEAR(self->faults);
    Py_CLEAR(self->counters);
    Py_CLEAR(self->make_frame);
    for (Py_ssize_t i = 0; i < self->npending; i++) entry_clear(&self->pending[i]);
    self->npending = 0;
    if (self->has_current) entry_clear(&self->cur);
    self->has_current = 0;
    if (self->has_retry) entry_clear(&self->retry);
    self->has_retry = 0;
    Py_CLEAR(self->per_ext);
    Py_CLEAR(self->errors_per_id);
    Py_CLEAR(self->dropped_per_id);
    Py_CLEAR(self->lost_bus_off_per_id);
    return 0;
}

static void
Medium_dealloc(MediumObject *self)
{
    PyObject_GC_UnTrack(self);
    Medium_clear(self);
    PyMem_Free(self->pending);
    self->pending = NULL;
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int
Medium_init(MediumObject *self, PyObject *args, PyObject *kwds)
{
    static char *kwlist[] = {"name", "bitrate", "faults", "counters", "make_frame", NULL};
    PyObject *name, *faults = Py_None, *counters = Py_None, *make_frame = Py_None;
    double bitrate;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "Od|OOO", kwlist, &name, &bitrate, &faults, &counters,
                                     &make_frame))
        return -1;
    if (!(bitrate > 0)) {
        PyErr_SetString(PyExc_ValueError, "bitrate must be positive");
        return -1;
    }
    if ((faults == Py_None) != (counters == Py_None)) { /* (the fault rules count what they do) */
        PyErr_SetString(PyExc_ValueError, "faults and counters: both or neither");
        return -1;
    }
    if (self->in_callback) { /* (start_next holds an entry of the queue this would free) */
        PyErr_SetString(PyExc_RuntimeError, "the medium cannot be reset from inside its own callbacks");
        return -1;
    }
    Medium_clear(self);
    Py_INCREF(name);
    self->name = name;
    self->bitrate = bitrate;
    Py_INCREF(faults);
    self->faults = faults;
    Py_INCREF(counters);
    self->counters = counters;
    Py_INCREF(make_frame);
    self->make_frame = make_frame;
    self->seq = 0;
    self->failing = 0;
    self->last_end = -INFINITY;
    self->frames = self->bits = self->error_frames = self->bus_off = self->rejected = 0;
    self->busy_time = self->max_wait = 0.0;
    memset(self->per_std, 0, sizeof self->per_std);
    self->per_ext = PyDict_New();
    self->errors_per_id = PyDict_New();
    self->dropped_per_id = PyDict_New();
    self->lost_bus_off_per_id = PyDict_New();
    if (!self->per_ext || !self->errors_per_id || !self->dropped_per_id || !self->lost_bus_off_per_id) {
        /* none, or a count would be made into a NULL dict later: the medium is not initialised */
        Py_CLEAR(self->per_ext);
        Py_CLEAR(self->errors_per_id);
        Py_CLEAR(self->dropped_per_id);
        Py_CLEAR(self->lost_bus_off_per_id);
        return -1;
    }
    return 0;
}

/* A time argument: NaN is refused (every comparison with it is false: a NaN `now` would end the
 * frame on the wire at once, start one at NaN, and poison last_end). 0, or -1 with ValueError. */
static int
check_time(const char *method, const char *arg, double t)
{
    if (!isnan(t)) return 0;
    PyErr_Format(PyExc_ValueError, "%s: %s must be a number, got nan", method, arg);
    return -1;
}

/* The can.Message of an entry (made for a record entry by make_frame): new reference. */
static PyObject *
entry_frame(MediumObject *self, Entry *e)
{
    if (e->frame != NULL) {
        Py_INCREF(e->frame);
        return e->frame;
    }
    if (self->make_frame == Py_None) Py_RETURN_NONE;
    self->in_callback++;
    PyObject *frame = PyObject_CallFunction(self->make_frame, "kiiy#", (unsigned long)e->ident, (int)e->flags,
                                            (int)e->dlc, (const char *)e->data, (Py_ssize_t)e->len);
    self->in_callback--;
    if (frame == NULL) return NULL;
    Py_INCREF(frame);
    e->frame = frame; /* kept: the fault rules see the same frame every time */
    return frame;
}

static int
call_bool(MediumObject *self, PyObject *obj, const char *method, PyObject *a, double t)
{
    self->in_callback++;
    PyObject *r = PyObject_CallMethod(obj, method, "Od", a, t);
    self->in_callback--;
    if (r == NULL) return -1;
    int truth = PyObject_IsTrue(r);
    Py_DECREF(r);
    return truth;
}

/* Room for one more entry in the queue: 0, or -1 with MemoryError (the queue unchanged). */
static int
reserve(MediumObject *self)
{
    if (self->npending < self->cap) return 0;
    Py_ssize_t cap = self->cap ? 2 * self->cap : 64;
    Entry *grown = cap > PY_SSIZE_T_MAX / (Py_ssize_t)sizeof(Entry) ? NULL
                                                                   : PyMem_Realloc(self->pending, (size_t)cap * sizeof(Entry));
    if (grown == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    self->pending = grown;
    self->cap = cap;
    return 0;
}

/* Queue an entry at `now` (its references are taken over, or released if the frame is lost): 1 if
 * it was queued, 0 if a fault dropped it or its sender is bus-off, -1 on error (it is not queued:
 * the room for it is made before the fault rules are asked, so an error after their answer is
 * only a count of a lost frame that could not be made). */
static int
push_entry(MediumObject *self, Entry *e, double now)
{
    if (reserve(self) < 0) goto fail;
    if (self->faults != Py_None && self->counters != Py_None) {
        int off = call_bool(self, self->counters, "off", e->sender, now);
        if (off < 0) goto fail;
        if (off) {
            if (count_id(self->lost_bus_off_per_id, e->ident) < 0) goto fail;
            entry_clear(e);
            return 0;
        }
        PyObject *frame = entry_frame(self, e);
        if (frame == NULL) goto fail;
        int drop = call_bool(self, self->faults, "drops", frame, now);
        Py_DECREF(frame);
        if (drop < 0) goto fail;
        if (drop) {
            if (count_id(self->dropped_per_id, e->ident) < 0) goto fail;
            entry_clear(e);
            return 0;
        }
    }
    e->ready = now;
    e->seq = self->seq++;
    self->pending[self->npending++] = *e;
    return 1;
fail:
    entry_clear(e);
    return -1;
}

/* the can.Message attributes read at every submit (interned once: a name made from a C string at
 * every call was a measurable share of a simulated run) */
static PyObject *attr_is_fd, *attr_dlc, *attr_is_extended_id, *attr_arbitration_id, *attr_is_remote_frame, *attr_data,
    *attr_timestamp;

static PyObject *
submit_frame(MediumObject *self, double now, PyObject *frame, PyObject *sender)
{
    if (check_usable(self) < 0 || check_time("submit", "now", now) < 0) return NULL;
    Entry e;
    memset(&e, 0, sizeof e);
    PyObject *v;
    long long ident;
    int extended, remote, fd;
    long dlc;
    if ((v = frame_attr(frame, attr_is_fd)) == NULL) return NULL;
    fd = PyObject_IsTrue(v);
    Py_DECREF(v);
    if (fd) {
        if (fd > 0) PyErr_SetString(PyExc_ValueError, "CAN FD frames are not modelled");
        return NULL;
    }
    if ((v = frame_attr(frame, attr_dlc)) == NULL) return NULL;
    dlc = PyLong_AsLong(v);
    Py_DECREF(v);
    if (dlc == -1 && PyErr_Occurred()) return NULL;
    if (dlc < 0 || dlc > 8) return PyErr_Format(PyExc_ValueError, "classical CAN DLC must be 0..8, got %ld", dlc);
    if ((v = frame_attr(frame, attr_is_extended_id)) == NULL) return NULL;
    extended = PyObject_IsTrue(v);
    Py_DECREF(v);
    if (extended < 0) return NULL;
    if ((v = frame_attr(frame, attr_arbitration_id)) == NULL) return NULL;
    ident = PyLong_AsLongLong(v);
    Py_DECREF(v);
    if (ident == -1 && PyErr_Occurred()) return NULL;
    if (ident < 0 || ident >= (extended ? (1ll << 29) : (1ll << 11)))
        return PyErr_Format(PyExc_ValueError, "identifier 0x%llX does not fit %s bits", ident,
                            extended ? "29" : "11");
    if ((v = frame_attr(frame, attr_is_remote_frame)) == NULL) return NULL;
    remote = PyObject_IsTrue(v);
    Py_DECREF(v);
    if (remote < 0) return NULL;
    if ((v = frame_attr(frame, attr_data)) == NULL) return NULL;
    if (v != Py_None) {
        Py_buffer buf;
        if (PyObject_GetBuffer(v, &buf, PyBUF_SIMPLE) < 0) {
            Py_DECREF(v);
            return NULL;
        }
        e.raw_len = (uint8_t)(buf.len < 8 ? buf.len : 8);
        memcpy(e.data, buf.buf, e.raw_len);
        PyBuffer_Release(&buf);
    }
    Py_DECREF(v);
    e.ident = (uint32_t)ident;
    e.flags = (uint8_t)((extended ? FLAG_EXTENDED : 0) | (remote ? FLAG_REMOTE : 0));
    e.dlc = (uint8_t)dlc;
    e.len = remote ? 0 : (e.raw_len < dlc ? e.raw_len : (uint8_t)dlc);
    e.prio = priority_of(e.ident, extended);
    Py_INCREF(frame);
    e.frame = frame;
    Py_INCREF(sender);
    e.sender = sender;
    if (push_entry(self, &e, now) < 0) return NULL;
    Py_RETURN_NONE;
}

/* the keyword form of a vectorcall, as PyArg_ParseTupleAndKeywords takes it: new references */
static int
as_tuple_and_dict(PyObject *const *args, Py_ssize_t nargs, PyObject *kwnames, PyObject **tuple, PyObject **dict)
{
    *dict = NULL;
    *tuple = PyTuple_New(nargs);
    if (*tuple == NULL) return -1;
    for (Py_ssize_t k = 0; k < nargs; k++) PyTuple_SET_ITEM(*tuple, k, Py_NewRef(args[k]));
    if (kwnames == NULL) return 0;
    if ((*dict = PyDict_New()) == NULL) goto fail;
    for (Py_ssize_t k = 0; k < PyTuple_GET_SIZE(kwnames); k++)
        if (PyDict_SetItem(*dict, PyTuple_GET_ITEM(kwnames, k), args[nargs + k]) < 0) goto fail;
    return 0;
fail:
    Py_CLEAR(*tuple);
    Py_CLEAR(*dict);
    return -1;
}

/* submit(now, frame, sender=None): positional arguments without a tuple (every frame of a run) */
static PyObject *
Medium_submit(MediumObject *self, PyObject *const *args, size_t nargsf, PyObject *kwnames)
{
    Py_ssize_t nargs = PyVectorcall_NARGS(nargsf);
    if (kwnames == NULL && (nargs == 2 || nargs == 3) && PyFloat_CheckExact(args[0]))
        return submit_frame(self, PyFloat_AS_DOUBLE(args[0]), args[1], nargs == 3 ? args[2] : Py_None);
    static char *kwlist[] = {"now", "frame", "sender", NULL};
    double now;
    PyObject *frame, *sender = Py_None, *tuple, *dict;
    if (as_tuple_and_dict(args, nargs, kwnames, &tuple, &dict) < 0) return NULL;
    int ok = PyArg_ParseTupleAndKeywords(tuple, dict, "dO|O", kwlist, &now, &frame, &sender);
    PyObject *r = ok ? submit_frame(self, now, frame, sender) : NULL;
    Py_DECREF(tuple);
    Py_XDECREF(dict);
    return r;
}

static int
entry_less(const Entry *a, const Entry *b)
{
    return a->prio < b->prio || (a->prio == b->prio && a->seq < b->seq);
}

/* A frame handed with its start time (FLAG_AT) waits for its sender's earlier such frames: a timed
 * sender (hil replay) keeps its order even when its frames come late and wait together. */
static int
timed_behind(MediumObject *self, const Entry *e)
{
    if (!e->timed) return 0;
    for (Py_ssize_t j = 0; j < self->npending; j++) {
        const Entry *o = &self->pending[j];
        if (o->timed && o->sender == e->sender && o->seq < e->seq) return 1;
    }
    return 0;
}

/* The earliest time a waiting frame may start (INFINITY if none waits): a frame handed with a start
 * time in the future waits for it (the serve loop sets its timer for it). */
static double
earliest_ready(MediumObject *self)
{
    double t = INFINITY;
    for (Py_ssize_t i = 0; i < self->npending; i++)
        if (self->pending[i].ready < t) t = self->pending[i].ready;
    return t;
}

/* Start the arbitration winner at `now`: 1 if started, 0 if busy or nothing waits (or nothing before
 * its start time, FLAG_AT), -1 on error.
 *
 * Exceptions (docs/compiled-core.md, "Review findings"): every call that can fail or that runs Python
 * (the frame made for a record, the fault injector's error_bits, the error counters' failed or
 * succeeded) comes before the medium changes. If one raises, the exception
 * propagates and the medium is as it was: the frame still waits in the queue with its arrival and
 * order, nothing is counted, the bus is idle, and a later try_start arbitrates again (calling the
 * injector again: what its own draws and the counters' state are is up to them). Once the winner
 * has left the queue only the per-identifier counts can fail (a MemoryError growing their dicts):
 * then the frame is on the wire (or lost to bus-off) as it would be, every frame is in one place,
 * the exception propagates, and the failed count is one short. */
static int
start_next(MediumObject *self, double now, int back_to_back)
{
    if (self->has_current || self->npending == 0) return 0;
    Py_ssize_t best = -1, i;
    if (back_to_back) {
        /* the bus was free from max(last end, first arrival): arbitration among the frames waiting
         * then (Python's min and max: the first argument unless the second is strictly beyond) */
        double first = self->pending[0].ready;
        for (i = 1; i < self->npending; i++)
            if (self->pending[i].ready < first) first = self->pending[i].ready;
        double free_from = first > self->last_end ? first : self->last_end;
        if (free_from < now) now = free_from;
        for (i = 0; i < self->npending; i++)
            if (self->pending[i].ready <= now && (best < 0 || entry_less(&self->pending[i], &self->pending[best]))
                && !timed_behind(self, &self->pending[i]))
                best = i;
        if (best < 0) return 0; /* every frame waits for its start time (FLAG_AT) */
    } else {
        best = 0;
        for (i = 1; i < self->npending; i++)
            if (entry_less(&self->pending[i], &self->pending[best])) best = i;
    }
    /* (the callbacks below cannot change the queue: the medium refuses calls from inside them) */
    Entry *win = &self->pending[best];
    int bits = frame_length(win->ident, win->flags & FLAG_EXTENDED, win->flags & FLAG_REMOTE, win->dlc, win->data,
                            win->len);
    int failing = 0, off = 0;
    double end = now + (double)bits / self->bitrate;
    if (self->faults != Py_None) {
        PyObject *frame = entry_frame(self, win); /* (kept in the entry, which stays queued if we fail) */
        if (frame == NULL) return -1;
        self->in_callback++;
        PyObject *failed = PyObject_CallMethod(self->faults, "error_bits", "Oid", frame, bits, now);
        self->in_callback--;
        Py_DECREF(frame);
        if (failed == NULL) return -1;
        if (failed != Py_None) { /* on the wire until the error and its error frame, then retried */
            long nbits = PyLong_AsLong(failed);
            Py_DECREF(failed);
            if (nbits == -1 && PyErr_Occurred()) return -1;
            if (nbits <= 0) {
                PyErr_Format(PyExc_ValueError, "error_bits must return None or a positive number of bits, got %ld",
                             nbits);
                return -1;
            }
            end = now + (double)nbits / self->bitrate;
            failing = 1;
        } else {
            Py_DECREF(failed);
        }
    }
    if (failing) {
        off = call_bool(self, self->counters, "failed", win->sender, end);
        if (off < 0) return -1;
    } else if (self->counters != Py_None) {
        self->in_callback++;
        PyObject *r = PyObject_CallMethod(self->counters, "succeeded", "O", win->sender);
        self->in_callback--;
        if (r == NULL) return -1;
        Py_DECREF(r);
    }
    /* the medium changes from here: nothing below leaves a frame in two places or in none */
    Entry entry = *win;
    self->pending[best] = self->pending[--self->npending];
    self->cur = entry; /* the references move to the frame on the wire */
    self->has_current = 1;
    Py_CLEAR(self->current);
    self->cur_start = now;
    self->cur_end = end;
    int rc = 1;
    if (failing) {
        self->failing = 1;
        self->error_frames++;
        self->busy_time += end - now;
        if (count_id(self->errors_per_id, entry.ident) < 0) rc = -1;
        if (off) { /* bus-off: this frame and the sender's waiting ones are lost */
            self->bus_off++;
            if (rc == 1 && count_id(self->lost_bus_off_per_id, entry.ident) < 0) rc = -1;
            /* every entry is either kept or released, whatever the counts do (a count that fails
             * stops the counting, not the compaction: one entry in two places would be released
             * twice) */
            Py_ssize_t kept = 0;
            for (i = 0; i < self->npending; i++) {
                Entry *e = &self->pending[i];
                if (e->sender == self->cur.sender) {
                    if (rc == 1 && count_id(self->lost_bus_off_per_id, e->ident) < 0) rc = -1;
                    entry_clear(e);
                } else {
                    self->pending[kept++] = *e;
                }
            }
            self->npending = kept;
        } else {
            self->retry = self->cur;
            Py_XINCREF(self->retry.frame);
            Py_XINCREF(self->retry.sender);
            self->has_retry = 1;
        }
        return rc;
    }
    double wait = now - entry.ready;
    self->frames++;
    self->bits += (unsigned long long)bits;
    self->busy_time += end - now;
    if (wait > self->max_wait) self->max_wait = wait;
    if (entry.flags & FLAG_EXTENDED) {
        if (count_id(self->per_ext, entry.ident) < 0) rc = -1;
    } else {
        self->per_std[entry.ident]++;
    }
    return rc;
}

static PyObject *
Medium_try_start(MediumObject *self, PyObject *const *args, size_t nargsf, PyObject *kwnames)
{
    Py_ssize_t nargs = PyVectorcall_NARGS(nargsf);
    double now;
    int back_to_back = 0;
    if (kwnames == NULL && nargs == 1 && PyFloat_CheckExact(args[0])) {
        now = PyFloat_AS_DOUBLE(args[0]); /* try_start(now): after every event of a run */
    } else {
        static char *kwlist[] = {"now", "back_to_back", NULL};
        PyObject *tuple, *dict;
        if (as_tuple_and_dict(args, nargs, kwnames, &tuple, &dict) < 0) return NULL;
        int ok = PyArg_ParseTupleAndKeywords(tuple, dict, "d|p", kwlist, &now, &back_to_back);
        Py_DECREF(tuple);
        Py_XDECREF(dict);
        if (!ok) return NULL;
    }
    if (check_usable(self) < 0 || check_time("try_start", "now", now) < 0) return NULL;
    int r = start_next(self, now, back_to_back);
    if (r < 0) return NULL;
    return PyBool_FromLong(r);
}

/* End the frame on the wire if it has ended by `now`: 1 if a frame was carried (its entry moved to
 * *out, references owned by the caller), 0 if none ended or the attempt failed (it waits again), -1
 * with MemoryError if the failed attempt's frame found no room back in the queue: then nothing
 * changed (it is still on the wire, and a later call ends it). */
static int
end_current(MediumObject *self, double now, Entry *out)
{
    if (!self->has_current || self->cur_end > now) return 0;
    /* (frames submitted during the failed attempt may have filled the queue it left) */
    if (self->failing && self->has_retry && reserve(self) < 0) return -1;
    self->has_current = 0;
    self->last_end = self->cur_end;
    Py_CLEAR(self->current);
    if (self->failing) {
        self->failing = 0;
        entry_clear(&self->cur);
        if (self->has_retry) {
            self->has_retry = 0;
            self->pending[self->npending++] = self->retry; /* same priority, order and arrival as before */
        }
        return 0;
    }
    *out = self->cur;
    return 1;
}

/* The frame on the wire if it has ended by `now`: 1 with *frame and *sender (new references; the
 * frame's timestamp set to its end), 0 if none ended or the attempt failed, -1 with an exception.
 * What can fail (the frame made for a record, its timestamp) is done before the frame leaves the
 * wire, so an exception leaves it there for a later call. */
static int
finish_into(MediumObject *self, double now, PyObject **frame_out, PyObject **sender_out)
{
    if (check_usable(self) < 0 || check_time("finish", "now", now) < 0) return -1;
    Entry e;
    double end = self->cur_end;
    PyObject *frame = NULL;
    if (self->has_current && !(self->cur_end > now) && !self->failing) {
        frame = entry_frame(self, &self->cur);
        if (frame == NULL) return -1;
        if (frame != Py_None) {
            PyObject *stamp = PyFloat_FromDouble(end);
            int rc = stamp == NULL ? -1 : PyObject_SetAttr(frame, attr_timestamp, stamp);
            Py_XDECREF(stamp);
            if (rc < 0) {
                Py_DECREF(frame);
                return -1;
            }
        }
    }
    int r = end_current(self, now, &e);
    if (r <= 0) {
        Py_XDECREF(frame); /* (r < 0: a failed attempt, so no frame was made) */
        return r;
    }
    *frame_out = frame;
    *sender_out = Py_NewRef(e.sender);
    entry_clear(&e);
    return 1;
}

/* finish(now) -> (frame, sender) or None */
static PyObject *
Medium_finish(MediumObject *self, PyObject *arg)
{
    double now = PyFloat_AsDouble(arg);
    if (now == -1.0 && PyErr_Occurred()) return NULL;
    PyObject *frame, *sender, *result = PyTuple_New(2); /* (made first: nothing fails once the frame has left) */
    if (result == NULL) return NULL;
    int r = finish_into(self, now, &frame, &sender);
    if (r <= 0) {
        Py_DECREF(result);
        if (r < 0) return NULL;
        Py_RETURN_NONE;
    }
    PyTuple_SET_ITEM(result, 0, frame);
    PyTuple_SET_ITEM(result, 1, sender);
    return result;
}

static PyObject *
Medium_next_event(MediumObject *self, PyObject *Py_UNUSED(ignored))
{
    return PyFloat_FromDouble(self->has_current ? self->cur_end : INFINITY);
}

static PyObject *
Medium_next_ready(MediumObject *self, PyObject *Py_UNUSED(ignored))
{
    return PyFloat_FromDouble(earliest_ready(self));
}

/* ---- the bus process: records in, records out ------------------------------------------------ */

/* The whole records of p[0:len], up to `limit` frames (negative: no limit), into the queue (see
 * read_records); control records appended to *controls (made when first needed). 0, or -1 on error;
 * *used: the bytes read, on error up to the record that failed (it is not taken: the caller keeps
 * it unread, with the rest). */
static int
read_into(MediumObject *self, const uint8_t *p, Py_ssize_t len, PyObject *sender, double now, double earliest,
          double *last_arrival, Py_ssize_t limit, PyObject **controls, Py_ssize_t *taken, Py_ssize_t *used)
{
    Py_ssize_t usable = len - len % RECORD_SIZE, off;
    for (off = 0; off < usable && (limit < 0 || *taken < limit); off += RECORD_SIZE) {
        *used = off;
        const uint8_t *rec = p + off;
        uint8_t flags = rec[12];
        if (flags & FLAG_CONTROL) {
            if (*controls == NULL && (*controls = PyList_New(0)) == NULL) return -1;
            PyObject *b = PyBytes_FromStringAndSize((const char *)rec, RECORD_SIZE);
            if (b == NULL || PyList_Append(*controls, b) < 0) {
                Py_XDECREF(b);
                return -1;
            }
            Py_DECREF(b);
            continue;
        }
        if (flags & FLAG_ERROR) continue; /* error frames are not injected by clients (yet) */
        double sent;
        uint32_t ident;
        memcpy(&sent, rec, 8);
        memcpy(&ident, rec + 8, 4);
        int extended = flags & FLAG_EXTENDED, remote = flags & FLAG_REMOTE;
        if (ident >= (extended ? (1u << 29) : (1u << 11))) {
            self->rejected++; /* never crash on input */
            continue;
        }
        Entry e;
        memset(&e, 0, sizeof e);
        e.ident = ident;
        e.flags = (uint8_t)(extended | remote);
        e.dlc = rec[13] < 8 ? rec[13] : 8;
        e.len = remote ? 0 : e.dlc;
        e.raw_len = e.len;
        memcpy(e.data, rec + 14, e.len);
        e.prio = priority_of(ident, extended);
        Py_INCREF(sender);
        e.sender = sender;
        double arrival = (earliest <= sent && sent <= now) ? sent : now;
        if (flags & FLAG_AT) { /* to start at `sent`: then if it is to come, else at once (late if it has passed:
                                * not at `sent`, when the bus had not got it) */
            e.timed = 1;
            arrival = sent > now && sent - now <= TIMED_AHEAD ? sent : now;
            self->timed_late += sent <= now;
            if (*last_arrival >= arrival) arrival = nextafter(*last_arrival, INFINITY); /* after the previous one */
        }
        if (*last_arrival > arrival) arrival = *last_arrival;
        int queued = push_entry(self, &e, arrival);
        if (queued < 0) return -1;
        *last_arrival = arrival;
        *taken += queued; /* a frame a fault dropped, or lost to its sender's bus-off, takes no room */
    }
    *used = off;
    return 0;
}

/* read_records(data, sender, now, earliest, last_arrival, limit) -> (used, last_arrival, controls, taken)
 * The whole 24-byte records of `data` (hil.live.wire), up to `limit` frames (negative: no limit):
 * control records are returned (in order, or None if there were none) for the caller; frames are
 * queued, arriving when the client sent them if that stamp lies in [earliest, now], else now, and
 * never before `last_arrival` (the client's previous frame, or when its queue had room). Error frames
 * and identifiers too wide for their format are not carried (counted as rejected). `used`: the bytes
 * read, `taken`: the frames queued. */
static PyObject *
Medium_read_records(MediumObject *self, PyObject *args)
{
    Py_buffer buf;
    PyObject *sender, *controls = NULL;
    double now, earliest, last_arrival;
    Py_ssize_t limit = -1, taken = 0;
    if (!PyArg_ParseTuple(args, "y*Oddd|n", &buf, &sender, &now, &earliest, &last_arrival, &limit)) return NULL;
    if (check_usable(self) < 0 || check_time("read_records", "now", now) < 0 ||
        check_time("read_records", "earliest", earliest) < 0 ||
        check_time("read_records", "last_arrival", last_arrival) < 0) {
        PyBuffer_Release(&buf);
        return NULL;
    }
    Py_ssize_t used = 0;
    int rc = read_into(self, (const uint8_t *)buf.buf, buf.len, sender, now, earliest, &last_arrival, limit,
                       &controls, &taken, &used);
    PyBuffer_Release(&buf);
    if (rc < 0) {
        Py_XDECREF(controls);
        return NULL;
    }
    return Py_BuildValue("(ndNn)", used, last_arrival, controls != NULL ? controls : Py_NewRef(Py_None), taken);
}

static int
passes(PyObject *filters, uint32_t ident, int extended)
{
    if (!PyList_Check(filters)) return -1;
    Py_ssize_t n = PyList_GET_SIZE(filters);
    if (n == 0) return 1;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *f = PyList_GET_ITEM(filters, i); /* (can_id, mask, check extended, extended) */
        if (!PyTuple_Check(f) || PyTuple_GET_SIZE(f) != 4) return -1;
        unsigned long long can_id = PyLong_AsUnsignedLongLongMask(PyTuple_GET_ITEM(f, 0));
        unsigned long long mask = PyLong_AsUnsignedLongLongMask(PyTuple_GET_ITEM(f, 1));
        int check = PyObject_IsTrue(PyTuple_GET_ITEM(f, 2));
        int ext = PyObject_IsTrue(PyTuple_GET_ITEM(f, 3));
        if (PyErr_Occurred()) return -1;
        if ((ident & mask) == (can_id & mask) && (!check || (ext != 0) == (extended != 0))) return 1;
    }
    return 0;
}

static PyObject *str_record_many, *str_ring, *str_outbox, *str_fd, *str_dropped, *str_filters, *str_echo, *str_held, *str_buffer,
    *str_last_arrival, *str_value, *str_record, *str_add, *str_window;

/* Send one record to a client, or queue it behind what its socket could not take yet (up to
 * `limit` bytes, then it is dropped and counted): 0, 1 if it now has a backlog, -1 if its socket
 * failed (the caller drops it), -2 on a Python error. */
static int
count_dropped(PyObject *client)
{
    PyObject *d = PyObject_GetAttr(client, str_dropped);
    long n = d == NULL ? -1 : PyLong_AsLong(d);
    PyObject *d1 = n < 0 && PyErr_Occurred() ? NULL : PyLong_FromLong(n + 1);
    int rc = d1 == NULL || PyObject_SetAttr(client, str_dropped, d1) < 0 ? -2 : 0;
    Py_XDECREF(d);
    Py_XDECREF(d1);
    return rc;
}

static int
send_record(PyObject *client, const char *record, Py_ssize_t limit)
{
    PyObject *ring = PyObject_GetAttr(client, str_ring);
    if (ring == NULL) return -2;
    if (ring != Py_None) { /* its delivery ring: full, the record is dropped and counted */
        if (!Py_IS_TYPE(ring, &RingType) || ((RingObject *)ring)->h == NULL) {
            Py_DECREF(ring);
            PyErr_SetString(PyExc_TypeError, "client.ring must be None or a hil.core._cmedium.Ring");
            return -2;
        }
        RingObject *r = (RingObject *)ring;
        int full = ring_put(r->h, r->capacity, &r->write, r->eventfd, record);
        Py_DECREF(ring);
        return full ? count_dropped(client) : 0;
    }
    PyObject *outbox = PyObject_GetAttr(client, str_outbox);
    if (outbox == NULL) return -2;
    if (!PyByteArray_Check(outbox)) {
        Py_DECREF(outbox);
        PyErr_SetString(PyExc_TypeError, "client.outbox must be a bytearray");
        return -2;
    }
    Py_ssize_t queued = PyByteArray_GET_SIZE(outbox);
    int rc = 0;
    if (queued) {
        if (queued >= limit) {
            rc = count_dropped(client);
        } else {
            rc = PyByteArray_Resize(outbox, queued + RECORD_SIZE) < 0 ? -2 : 1;
            if (rc == 1) memcpy(PyByteArray_AS_STRING(outbox) + queued, record, RECORD_SIZE);
        }
        Py_DECREF(outbox);
        return rc;
    }
    PyObject *fdobj = PyObject_GetAttr(client, str_fd);
    long fd = fdobj == NULL ? -1 : PyLong_AsLong(fdobj);
    Py_XDECREF(fdobj);
    if (fd < 0 || fd > INT_MAX) {
        Py_DECREF(outbox);
        if (fd > INT_MAX) PyErr_Format(PyExc_ValueError, "client.fd must be a file descriptor, got %ld", fd);
        return PyErr_Occurred() ? -2 : -1;
    }
    ssize_t sent;
    do {
        sent = send((int)fd, record, RECORD_SIZE, MSG_DONTWAIT | MSG_NOSIGNAL);
    } while (sent < 0 && errno == EINTR);
    if (sent < 0) {
        if (errno != EAGAIN && errno != EWOULDBLOCK) {
            Py_DECREF(outbox);
            return -1;
        }
        sent = 0;
    }
    if (sent < RECORD_SIZE) {
        Py_ssize_t rest = RECORD_SIZE - sent;
        if (PyByteArray_Resize(outbox, rest) < 0) rc = -2;
        else {
            memcpy(PyByteArray_AS_STRING(outbox), record + sent, (size_t)rest);
            rc = 1;
        }
    }
    Py_DECREF(outbox);
    return rc;
}

static int
contains_identical(PyObject *list, PyObject *item)
{
    Py_ssize_t n = PyList_GET_SIZE(list);
    for (Py_ssize_t i = 0; i < n; i++)
        if (PyList_GET_ITEM(list, i) == item) return 1;
    return 0;
}

static int
add_drop(PyObject **drops, PyObject *client)
{
    if (*drops == NULL && (*drops = PyList_New(0)) == NULL) return -1;
    if (contains_identical(*drops, client)) return 0;
    return PyList_Append(*drops, client);
}

/* The frame on the wire, if it has ended by `now`, to the clients (see Medium_deliver): 1 if one was
 * delivered (*sender: new reference, *end, record[24]), 0 if none, -1 on error. *backlog set if a
 * client now has an outbox, failed clients appended to *drops. */
static int
deliver_one(MediumObject *self, double now, double wall_offset, PyObject *cache, PyObject *clients, Py_ssize_t limit,
            PyObject **sender, double *end_out, char *record, int *backlog, PyObject **drops)
{
    Entry e;
    memset(&e, 0, sizeof e); /* (released at `done`: nothing until the frame has left the wire) */
    double end = self->cur_end;
    if (!self->has_current || self->cur_end > now) return 0;
    if (self->failing) return end_current(self, now, &e); /* a failed attempt: 0 (it waits again) or -1 */
    /* who gets it is worked out while it is still on the wire: if reading a client's filters fails,
     * the frame stays there for a later call */
    int extended = self->cur.flags & FLAG_EXTENDED, rc, result = -1;
    PyObject *key = NULL, *recipients = NULL;
    key = PyLong_FromUnsignedLongLong((unsigned long long)self->cur.ident * 2 + (extended ? 1 : 0));
    if (key == NULL) goto done;
    recipients = PyDict_GetItemWithError(cache, key);
    if (recipients != NULL) {
        Py_INCREF(recipients);
    } else {
        if (PyErr_Occurred() || (recipients = PyList_New(0)) == NULL) goto done;
        for (Py_ssize_t i = 0; i < PyList_GET_SIZE(clients); i++) {
            PyObject *c = PyList_GET_ITEM(clients, i);
            PyObject *filters = PyObject_GetAttr(c, str_filters);
            if (filters == NULL) goto done;
            int ok = passes(filters, self->cur.ident, extended);
            Py_DECREF(filters);
            if (ok < 0) {
                if (!PyErr_Occurred()) PyErr_SetString(PyExc_TypeError, "client.filters: a list of 4-tuples");
                goto done;
            }
            if (ok && PyList_Append(recipients, c) < 0) goto done;
        }
        /* one entry per identifier seen: bounded, or random extended identifiers would grow it */
        if (PyDict_GET_SIZE(cache) >= 4096) PyDict_Clear(cache);
        if (PyDict_SetItem(cache, key, recipients) < 0) goto done;
    }
    if (end_current(self, now, &e) != 1) { /* (cannot happen: it has ended and did not fail) */
        PyErr_SetString(PyExc_SystemError, "deliver: the frame on the wire did not end");
        goto done;
    }
    double stamp = end + wall_offset;
    memset(record, 0, RECORD_SIZE);
    memcpy(record, &stamp, 8);
    memcpy(record + 8, &e.ident, 4);
    record[12] = (char)e.flags;
    record[13] = (char)e.dlc;
    memcpy(record + 14, e.data, e.raw_len);
    for (Py_ssize_t i = 0; i < PyList_GET_SIZE(recipients); i++) {
        PyObject *c = PyList_GET_ITEM(recipients, i);
        if (c == e.sender) continue;
        rc = send_record(c, record, limit);
        if (rc == -2 || (rc == -1 && add_drop(drops, c) < 0)) goto done;
        if (rc == 1) *backlog = 1;
    }
    if (e.sender != Py_None && contains_identical(clients, e.sender) &&
        (*drops == NULL || !contains_identical(*drops, e.sender))) {
        PyObject *echo = PyObject_GetAttr(e.sender, str_echo);
        int wants = echo == NULL ? -1 : PyObject_IsTrue(echo);
        Py_XDECREF(echo);
        if (wants < 0) goto done;
        if (wants) {
            char own[RECORD_SIZE];
            memcpy(own, record, RECORD_SIZE);
            own[12] = (char)(own[12] | FLAG_OWN);
            rc = send_record(e.sender, own, limit);
            if (rc == -2 || (rc == -1 && add_drop(drops, e.sender) < 0)) goto done;
            if (rc == 1) *backlog = 1;
        }
    }
    *sender = Py_NewRef(e.sender);
    *end_out = end;
    result = 1;
done:
    Py_XDECREF(key);
    Py_XDECREF(recipients);
    entry_clear(&e);
    return result;
}

/* deliver(now, wall_offset, recipients, clients, limit) -> None or (sender, end, record, backlog, drops)
 * If the frame on the wire has ended by `now`: its record (timestamp: end + wall_offset) to every
 * client of `clients` whose filters pass it (`recipients`: a cache {ident * 2 + extended: [clients]}
 * the caller clears when clients or filters change), except its sender, who gets it marked own if it
 * asked for echoes. `backlog`: some client now has records waiting in its outbox; `drops`: the
 * clients whose sockets failed (None if none), for the caller to drop. */
static PyObject *
Medium_deliver(MediumObject *self, PyObject *args)
{
    double now, wall_offset, end = 0.0;
    PyObject *cache, *clients, *sender = NULL, *drops = NULL;
    Py_ssize_t limit;
    char record[RECORD_SIZE];
    int backlog = 0;
    if (!PyArg_ParseTuple(args, "ddO!O!n", &now, &wall_offset, &PyDict_Type, &cache, &PyList_Type, &clients, &limit))
        return NULL;
    if (check_usable(self) < 0 || check_time("deliver", "now", now) < 0) return NULL;
    if (!isfinite(wall_offset)) return PyErr_Format(PyExc_ValueError, "deliver: wall_offset must be finite");
    int r = deliver_one(self, now, wall_offset, cache, clients, limit, &sender, &end, record, &backlog, &drops);
    if (r <= 0) {
        Py_XDECREF(drops);
        if (r < 0) return NULL;
        Py_RETURN_NONE;
    }
    PyObject *result = Py_BuildValue("(Ndy#ON)", sender, end, record, (Py_ssize_t)RECORD_SIZE,
                                     backlog ? Py_True : Py_False, drops != NULL ? drops : Py_NewRef(Py_None));
    return result;
}

/* ---- the bus process's loop, compiled ---------------------------------------------------------- */

static double
monotonic(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

static int
get_double_attr(PyObject *obj, PyObject *name, double *out)
{
    PyObject *v = PyObject_GetAttr(obj, name);
    if (v == NULL) return -1;
    *out = PyFloat_AsDouble(v);
    Py_DECREF(v);
    return *out == -1.0 && PyErr_Occurred() ? -1 : 0;
}

static int
get_bool_attr(PyObject *obj, PyObject *name)
{
    PyObject *v = PyObject_GetAttr(obj, name);
    if (v == NULL) return -1;
    int truth = PyObject_IsTrue(v);
    Py_DECREF(v);
    return truth;
}

/* A client's socket, `fd`: 0, or -1 with ValueError if it is no file descriptor (it was read as a
 * double and cast: a value beyond an int was undefined, and a negative one was silently not polled). */
static int
get_fd_attr(PyObject *client, int *out)
{
    PyObject *v = PyObject_GetAttr(client, str_fd);
    if (v == NULL) return -1;
    long fd = PyLong_AsLong(v);
    Py_DECREF(v);
    if (fd == -1 && PyErr_Occurred()) return -1;
    if (fd < 0 || fd > INT_MAX) {
        PyErr_Format(PyExc_ValueError, "client.fd must be a file descriptor, got %ld", fd);
        return -1;
    }
    *out = (int)fd;
    return 0;
}

static int
set_double_attr(PyObject *obj, PyObject *name, double value)
{
    PyObject *v = PyFloat_FromDouble(value);
    int rc = v == NULL ? -1 : PyObject_SetAttr(obj, name, v);
    Py_XDECREF(v);
    return rc;
}

static int
event(PyObject *events, const char *kind, PyObject *client, PyObject *data)
{
    PyObject *item = Py_BuildValue("(sOO)", kind, client, data != NULL ? data : Py_None);
    int rc = item == NULL ? -1 : PyList_Append(events, item);
    Py_XDECREF(item);
    return rc;
}

#define LATE_BATCH 256 /* wake-ups' lateness handed to wake_advance at a time */

typedef struct {
    PyObject *server, *clients, *readers, *cache, *events, *advance, *errors;
    double wall_offset, arrival_window;
    Py_ssize_t limit, tx_queue;
    double window_busy, end_wait;
    long window_frames;
    int backlog;
    /* read once a slice: the server's statistics window, the wake advance (again after each batch) */
    int has_window;
    double w0, w1, advance_value;
    HistogramCAPI *hist; /* errors' add in C where it is the compiled histogram's, else NULL */
    double late[LATE_BATCH]; /* wake-ups' lateness not yet handed to wake_advance */
    int nlate;
    int readers_dirty; /* a reader's transmit queue filled or got room: the poll set is built again */
} Loop;

/* A client's buffered and readable records into the queue, as far as its transmit queue has room
 * (`read`: also recv from its socket): BusServer._take and _read. 0, or -1 on error. */
static int
take(MediumObject *self, Loop *L, PyObject *client, double now, int read)
{
    Py_ssize_t queued = 0;
    for (Py_ssize_t i = 0; i < self->npending; i++) queued += self->pending[i].sender == client;
    if (self->has_current && self->cur.sender == client) queued++;
    Py_ssize_t room = L->tx_queue - queued;
    if (room < 0) room = 0;
    PyObject *buffer = PyObject_GetAttr(client, str_buffer);
    if (buffer == NULL) return -1;
    if (!PyBytes_Check(buffer)) {
        Py_DECREF(buffer);
        PyErr_SetString(PyExc_TypeError, "client.buffer must be bytes");
        return -1;
    }
    Py_ssize_t have = PyBytes_GET_SIZE(buffer), want = read ? RECORD_SIZE * (room > 0 ? room : 1) : 0;
    uint8_t stack[RECORD_SIZE * 80];
    uint8_t *data = have + want <= (Py_ssize_t)sizeof stack ? stack : PyMem_Malloc((size_t)(have + want));
    if (data == NULL) {
        Py_DECREF(buffer);
        PyErr_NoMemory();
        return -1;
    }
    memcpy(data, PyBytes_AS_STRING(buffer), (size_t)have);
    Py_DECREF(buffer);
    Py_ssize_t len = have;
    int rc = -1;
    PyObject *controls = NULL;
    if (read) {
        int fd;
        if (get_fd_attr(client, &fd) < 0) goto out;
        ssize_t got;
        do {
            got = recv(fd, data + have, (size_t)want, MSG_DONTWAIT);
        } while (got < 0 && errno == EINTR);
        if (got == 0 || (got < 0 && errno != EAGAIN && errno != EWOULDBLOCK)) { /* gone: the caller drops it */
            rc = event(L->events, "gone", client, NULL);
            goto out;
        }
        if (got > 0) len += got;
    }
    double last_arrival;
    if (get_double_attr(client, str_last_arrival, &last_arrival) < 0) goto out;
    Py_ssize_t taken = 0, used = 0;
    if (read_into(self, data, len, client, now, now - L->arrival_window, &last_arrival, room, &controls, &taken,
                  &used) < 0) {
        /* what was taken stays taken; the record that failed and the rest (what was received
         * included) stay in the client's buffer, the control records read meanwhile in front of
         * them (they act only once serve returns, so that is no reordering): nothing is lost or
         * taken twice, and serve raises */
        PyObject *type, *value, *tb;
        PyErr_Fetch(&type, &value, &tb);
        PyObject *rest = PyBytes_FromStringAndSize(NULL, (controls ? PyList_GET_SIZE(controls) : 0) * RECORD_SIZE +
                                                             len - used);
        if (rest != NULL) {
            char *q = PyBytes_AS_STRING(rest);
            for (Py_ssize_t i = 0; controls != NULL && i < PyList_GET_SIZE(controls); i++, q += RECORD_SIZE)
                memcpy(q, PyBytes_AS_STRING(PyList_GET_ITEM(controls, i)), RECORD_SIZE);
            memcpy(q, data + used, (size_t)(len - used));
            if (PyObject_SetAttr(client, str_buffer, rest) == 0) set_double_attr(client, str_last_arrival, last_arrival);
            Py_DECREF(rest);
        }
        PyErr_Clear(); /* (the first exception is the one to raise) */
        PyErr_Restore(type, value, tb);
        goto out;
    }
    PyObject *rest = PyBytes_FromStringAndSize((const char *)data + used, len - used);
    if (rest == NULL || PyObject_SetAttr(client, str_buffer, rest) < 0) {
        Py_XDECREF(rest);
        goto out;
    }
    Py_DECREF(rest);
    if (set_double_attr(client, str_last_arrival, last_arrival) < 0) goto out;
    if (controls != NULL && event(L->events, "control", client, controls) < 0) goto out;
    if (PyObject_SetAttr(client, str_held, taken >= room ? Py_True : Py_False) < 0) goto out;
    if (taken >= room) L->readers_dirty = 1; /* (not polled while held) */
    rc = 0;
out:
    Py_XDECREF(controls);
    if (data != stack) PyMem_Free(data);
    return rc;
}

/* Deliver what has ended by `now` (the error into the histogram, a held sender's queue refilled). */
static int
loop_deliver(MediumObject *self, Loop *L, double now)
{
    PyObject *sender = NULL, *drops = NULL;
    double end;
    char record[RECORD_SIZE];
    int r = deliver_one(self, now, L->wall_offset, L->cache, L->clients, L->limit, &sender, &end, record, &L->backlog,
                        &drops);
    if (r <= 0) return r;
    int rc = -1;
    if (L->hist != NULL) {
        L->hist->add(L->errors, now - end);
    } else {
        PyObject *x = PyFloat_FromDouble(now - end);
        if (x == NULL) goto out;
        PyObject *err = PyObject_CallMethodOneArg(L->errors, str_add, x);
        Py_DECREF(x);
        if (err == NULL) goto out;
        Py_DECREF(err);
    }
    if (drops != NULL) {
        for (Py_ssize_t i = 0; i < PyList_GET_SIZE(drops); i++)
            if (event(L->events, "deaf", PyList_GET_ITEM(drops, i), NULL) < 0) goto out;
    }
    if (sender != Py_None && contains_identical(L->readers, sender)) {
        int held = get_bool_attr(sender, str_held);
        if (held < 0) goto out;
        if (held) { /* its queue had room from the frame's end */
            L->readers_dirty = 1;
            double last;
            if (get_double_attr(sender, str_last_arrival, &last) < 0) goto out;
            if (end > last && set_double_attr(sender, str_last_arrival, end) < 0) goto out;
            if (take(self, L, sender, now, 0) < 0) goto out;
        }
    }
    rc = 1;
out:
    Py_XDECREF(sender);
    Py_XDECREF(drops);
    return rc;
}

/* BusServer._advance: deliver what has ended by `now`, start the next winners back to back. */
static int
loop_advance(MediumObject *self, Loop *L, double now)
{
    for (;;) {
        if (loop_deliver(self, L, now) < 0) return -1;
        int r = start_next(self, now, 1);
        if (r <= 0) return r;
        if (L->has_window && L->w0 <= self->cur_start && self->cur_start < L->w1) {
            L->window_busy += self->cur_end - self->cur_start;
            L->window_frames += !self->failing; /* frames carried, not failed attempts */
        }
        if (self->cur_end > now) return 0;
    }
}

/* serve(server, deadline, listener, clients, readers, recipients, limit, tx_queue, arrival_window, wake_advance,
 *       errors, wall_offset, slice) -> (events, window_busy, window_frames, end_wait, backlog)
 * BusServer.serve's loop for the common case (no bridge, no client with an outbox), compiled: it
 * returns to the caller when something needs it (a client to accept or drop, control records, a
 * backlog), at `deadline`, after `slice` s, or on a signal. events: [(kind, client, data)] with kind
 * "accept" (client None), "gone" (its socket ended), "deaf" (its socket failed for writing: deliver
 * nothing more to it, but read it until it ends), "control" (data: the records) or, last, "error"
 * (data: the exception that handing the wake-ups' lateness to wake_advance raised, to be raised
 * once the others are handled). Frames go to
 * `clients`; `readers` (the clients and the deaf ones) are read. */
/* The listener and every reader whose transmit queue has room, from fds[0]: how many, or -1. */
static int
add_readers(Loop *L, long listener, struct pollfd *fds, PyObject **owners)
{
    int n = 0;
    fds[n].fd = (int)listener;
    fds[n].events = POLLIN;
    owners[n++] = NULL;
    for (Py_ssize_t i = 0; i < PyList_GET_SIZE(L->readers) && n < 130; i++) {
        PyObject *c = PyList_GET_ITEM(L->readers, i);
        int held = get_bool_attr(c, str_held), fd;
        if (held < 0) return -1;
        if (held) continue;
        if (get_fd_attr(c, &fd) < 0) return -1;
        fds[n].fd = fd;
        fds[n].events = POLLIN;
        owners[n++] = c;
    }
    return n;
}

/* Every client with records in its outbox, from fds[n] (waiting for room in its socket). */
static int
add_writers(Loop *L, struct pollfd *fds, PyObject **owners, int n)
{
    int limit = n + 130;
    for (Py_ssize_t i = 0; i < PyList_GET_SIZE(L->clients) && n < limit; i++) {
        PyObject *c = PyList_GET_ITEM(L->clients, i);
        PyObject *outbox = PyObject_GetAttr(c, str_outbox);
        if (outbox == NULL) return -1;
        Py_ssize_t size = PyByteArray_Check(outbox) ? PyByteArray_GET_SIZE(outbox) : 0;
        Py_DECREF(outbox);
        if (!size) continue;
        int fd;
        if (get_fd_attr(c, &fd) < 0) return -1;
        fds[n].fd = fd;
        fds[n].events = POLLOUT;
        owners[n++] = c;
    }
    return n;
}

/* BusServer._flush: what of a client's outbox its socket takes now. */
static int
flush(Loop *L, PyObject *client)
{
    PyObject *outbox = PyObject_GetAttr(client, str_outbox);
    if (outbox == NULL) return -1;
    int rc = -1, fd;
    if (!PyByteArray_Check(outbox)) { /* (it returned -1 with no exception set: SystemError) */
        PyErr_SetString(PyExc_TypeError, "client.outbox must be a bytearray");
        goto out;
    }
    if (get_fd_attr(client, &fd) < 0) goto out;
    Py_ssize_t size = PyByteArray_GET_SIZE(outbox);
    ssize_t sent;
    do {
        sent = send(fd, PyByteArray_AS_STRING(outbox), (size_t)size, MSG_DONTWAIT | MSG_NOSIGNAL);
    } while (sent < 0 && errno == EINTR);
    if (sent < 0) {
        rc = errno == EAGAIN || errno == EWOULDBLOCK ? 0 : event(L->events, "deaf", client, NULL);
        goto out;
    }
    char *buf = PyByteArray_AS_STRING(outbox);
    memmove(buf, buf + sent, (size_t)(size - sent));
    rc = PyByteArray_Resize(outbox, size - sent);
out:
    Py_DECREF(outbox);
    return rc;
}

static HistogramCAPI *histogram_api; /* hil.results._chist's, imported at the first serve */

/* wake_advance.value, checked: 0, or -1 with ValueError */
static int
read_advance(Loop *L)
{
    double advance;
    if (get_double_attr(L->advance, str_value, &advance) < 0) return -1;
    if (!isfinite(advance)) { /* (NaN: never woken for a frame's end; inf: a spin to it) */
        PyObject *v = PyFloat_FromDouble(advance);
        if (v != NULL) {
            PyErr_Format(PyExc_ValueError, "serve: wake_advance.value must be finite, got %R", v);
            Py_DECREF(v);
        }
        return -1;
    }
    L->advance_value = advance;
    return 0;
}

/* The wake-ups' lateness kept so far to wake_advance: record_many(list) where it has it, else
 * record() each, in order; then its value again. 0, or -1 on error. */
static int
flush_late(Loop *L)
{
    if (!L->nlate) return 0;
    PyObject *late = PyList_New(L->nlate);
    if (late == NULL) return -1;
    for (int i = 0; i < L->nlate; i++) {
        PyObject *x = PyFloat_FromDouble(L->late[i]);
        if (x == NULL) {
            Py_DECREF(late);
            return -1;
        }
        PyList_SET_ITEM(late, i, x);
    }
    L->nlate = 0;
    PyObject *many = PyObject_GetAttr(L->advance, str_record_many);
    int rc = 0;
    if (many != NULL) {
        PyObject *r = PyObject_CallOneArg(many, late);
        rc = r == NULL ? -1 : 0;
        Py_XDECREF(r);
        Py_DECREF(many);
    } else if (PyErr_ExceptionMatches(PyExc_AttributeError)) {
        PyErr_Clear();
        for (Py_ssize_t i = 0; rc == 0 && i < PyList_GET_SIZE(late); i++) {
            PyObject *r = PyObject_CallMethodOneArg(L->advance, str_record, PyList_GET_ITEM(late, i));
            rc = r == NULL ? -1 : 0;
            Py_XDECREF(r);
        }
    } else {
        rc = -1;
    }
    Py_DECREF(late);
    return rc < 0 ? -1 : read_advance(L);
}

/* The poll set's readers (fds[0..], see add_readers) kept between the loop's rounds, with strong
 * references to their clients; built again when `readers` changes length or a reader's transmit
 * queue filled or got room (Loop.readers_dirty). */
typedef struct {
    struct pollfd fds[130];
    PyObject *owners[130];
    int n; /* -1: to build */
    Py_ssize_t listed;
} Readers;

static void
readers_clear(Readers *R)
{
    for (int i = 0; i < R->n; i++) Py_XDECREF(R->owners[i]);
    R->n = -1;
}

static int
readers_get(Loop *L, Readers *R, long listener, struct pollfd *fds, PyObject **owners)
{
    if (R->n < 0 || L->readers_dirty || R->listed != PyList_GET_SIZE(L->readers)) {
        readers_clear(R);
        int n = add_readers(L, listener, R->fds, R->owners);
        if (n < 0) return -1;
        for (int i = 0; i < n; i++) Py_XINCREF(R->owners[i]);
        R->n = n;
        R->listed = PyList_GET_SIZE(L->readers);
        L->readers_dirty = 0;
    }
    memcpy(fds, R->fds, (size_t)R->n * sizeof *fds);
    memcpy(owners, R->owners, (size_t)R->n * sizeof *owners);
    return R->n;
}

static PyObject *
Medium_serve(MediumObject *self, PyObject *args)
{
    Loop L;
    memset(&L, 0, sizeof L);
    double deadline, slice;
    long listener;
    if (!PyArg_ParseTuple(args, "OdlO!O!O!nndOOdd", &L.server, &deadline, &listener, &PyList_Type, &L.clients,
                          &PyList_Type, &L.readers, &PyDict_Type, &L.cache, &L.limit, &L.tx_queue, &L.arrival_window,
                          &L.advance, &L.errors, &L.wall_offset, &slice))
        return NULL;
    /* refused at the boundary: a NaN deadline or slice compares false with everything (the loop
     * would never end on time), -inf returns at once, and a transmit queue beyond any real one would
     * overflow the size of the read buffer */
    if (check_usable(self) < 0) return NULL;
    if (isnan(deadline) || deadline == -INFINITY)
        return PyErr_Format(PyExc_ValueError, "serve: deadline must be a time or +inf, got %R",
                            PyTuple_GET_ITEM(args, 1));
    if (!(slice >= 0) || !isfinite(slice))
        return PyErr_Format(PyExc_ValueError, "serve: slice must be a finite number of s >= 0, got %R",
                            PyTuple_GET_ITEM(args, 12));
    if (!isfinite(L.wall_offset) || isnan(L.arrival_window))
        return PyErr_Format(PyExc_ValueError, "serve: wall_offset and arrival_window must be numbers");
    if (L.tx_queue < 1 || L.tx_queue > 1 << 16)
        return PyErr_Format(PyExc_ValueError, "serve: tx_queue must be 1 .. 65536, got %zd", L.tx_queue);
    if (L.limit < 0) return PyErr_Format(PyExc_ValueError, "serve: limit must be >= 0, got %zd", L.limit);
    if (listener < 0 || listener > INT_MAX)
        return PyErr_Format(PyExc_ValueError, "serve: listener must be a file descriptor, got %ld", listener);
    if (histogram_api == NULL && (histogram_api = hil_capi_import(HIL_HISTOGRAM_CAPI)) == NULL) return NULL;
    int plain = histogram_api->plain(L.errors);
    if (plain < 0) return NULL;
    L.hist = plain ? histogram_api : NULL; /* else errors.add(x), a Python call a frame */
    PyObject *window = PyObject_GetAttr(L.server, str_window); /* (the server's: not changed while it serves) */
    if (window == NULL) return NULL;
    L.has_window = window != Py_None;
    int parsed = !L.has_window || PyArg_ParseTuple(window, "dd", &L.w0, &L.w1);
    Py_DECREF(window);
    if (!parsed || read_advance(&L) < 0) return NULL;
    if ((L.events = PyList_New(0)) == NULL) return NULL;
    enum { MAXFDS = 2 * 130 };
    struct pollfd fds[MAXFDS];
    PyObject *owners[MAXFDS];
    Readers R;
    R.n = -1;
    int writers = 1; /* look for clients with an outbox: in the first round, then while there are any */
    double until = monotonic() + slice;
    if (until < deadline) deadline = until;
    for (;;) {
        double now = monotonic();
        if (now >= deadline || PyList_GET_SIZE(L.events)) break;
        double end = self->has_current ? self->cur_end : INFINITY;
        double wake_at = end - L.advance_value;
        if (!self->has_current && self->npending) wake_at = earliest_ready(self); /* a frame's start time */
        double timeout = (wake_at < deadline ? wake_at : deadline) - now;
        int on_wire = self->has_current, n = 0, n_read = 0, ready = 0;
        /* idle: the listener and every client whose transmit queue has room; always: the clients
         * with records waiting in their outbox, for room in their socket */
        if (!on_wire && (n = readers_get(&L, &R, listener, fds, owners)) < 0) goto fail;
        n_read = n;
        if (writers || L.backlog) {
            if ((n = add_writers(&L, fds, owners, n)) < 0) goto fail;
            writers = n > n_read;
        }
        double wait = timeout < 0 ? 0 : (timeout > 0.2 ? 0.2 : timeout);
        struct timespec ts = {(time_t)wait, (long)((wait - (double)(time_t)wait) * 1e9)};
        Py_BEGIN_ALLOW_THREADS /* (hil up's start signal comes in a thread) */
        ready = ppoll(n ? fds : NULL, (nfds_t)n, &ts, NULL);
        Py_END_ALLOW_THREADS
        if (ready < 0) {
            if (errno != EINTR) {
                PyErr_SetFromErrno(PyExc_OSError);
                goto fail;
            }
            if (PyErr_CheckSignals() < 0) goto fail;
            break; /* a signal: the caller looks whether it is to stop */
        }
        now = monotonic();
        if (on_wire && ready == 0 && wake_at <= deadline && timeout <= 0.2) {
            /* the wake-up for the frame's end (set wake_advance before it): if early, wait for it */
            double woke = now;
            if (timeout > 0) {
                L.late[L.nlate++] = woke - wake_at;
                if (L.nlate == LATE_BATCH && flush_late(&L) < 0) goto fail;
            }
            while (now < end) now = monotonic();
            L.end_wait += now - woke;
        }
        if (loop_deliver(self, &L, now) < 0) goto fail; /* its delivery time is the timing error */
        for (int i = n_read; ready > 0 && i < n; i++) /* room in a backlogged client's socket */
            if (fds[i].revents && flush(&L, owners[i]) < 0) goto fail;
        if (on_wire && !self->has_current) { /* it has ended: what came meanwhile */
            if ((n = readers_get(&L, &R, listener, fds, owners)) < 0) goto fail;
            n_read = n;
            ready = poll(fds, (nfds_t)n, 0);
        } else if (on_wire) {
            ready = 0;
        }
        for (int i = 0; ready > 0 && i < n_read; i++) {
            if (!fds[i].revents) continue;
            if (owners[i] == NULL) {
                if (event(L.events, "accept", Py_None, NULL) < 0) goto fail;
            } else if (take(self, &L, owners[i], now, 1) < 0) {
                goto fail;
            }
        }
        if (loop_advance(self, &L, monotonic()) < 0) goto fail;
    }
    readers_clear(&R);
    if (flush_late(&L) < 0) {
        /* with events to hand back (control records already taken from the clients' buffers among
         * them), the exception goes last among them, for the caller to raise once it has acted on
         * the rest; with none, it is raised now */
        if (!PyList_GET_SIZE(L.events)) {
            Py_DECREF(L.events);
            return NULL;
        }
        PyObject *type, *value, *tb;
        PyErr_Fetch(&type, &value, &tb);
        PyErr_NormalizeException(&type, &value, &tb);
        if (tb != NULL) PyException_SetTraceback(value, tb);
        int rc = event(L.events, "error", Py_None, value);
        Py_XDECREF(type);
        Py_XDECREF(value);
        Py_XDECREF(tb);
        if (rc < 0) {
            Py_DECREF(L.events);
            return NULL;
        }
    }
    return Py_BuildValue("(NdldO)", L.events, L.window_busy, L.window_frames, L.end_wait,
                         L.backlog ? Py_True : Py_False);
fail:
    readers_clear(&R);
    if (L.nlate) { /* the lateness measured is still recorded; the first exception is the one raised */
        PyObject *type, *value, *tb;
        PyErr_Fetch(&type, &value, &tb);
        if (flush_late(&L) < 0) PyErr_Clear();
        PyErr_Restore(type, value, tb);
    }
    Py_DECREF(L.events);
    return NULL;
}

/* ---- statistics and state -------------------------------------------------------------------- */

/* The statistics' counters as a dict of new objects: the per-identifier dicts are copies (a caller
 * that changes them changes nothing here). */
static PyObject *
Medium_counts(MediumObject *self, PyObject *Py_UNUSED(ignored))
{
    if (check_init(self) < 0) return NULL;
    PyObject *per_id = PyDict_Copy(self->per_ext), *key = NULL, *value = NULL;
    if (per_id == NULL) return NULL;
    for (uint32_t ident = 0; ident < 2048; ident++) {
        if (!self->per_std[ident]) continue;
        if ((key = PyLong_FromUnsignedLong(ident)) == NULL) goto fail;
        PyObject *old = PyDict_GetItemWithError(per_id, key); /* (an extended frame of the same number) */
        if (old == NULL && PyErr_Occurred()) goto fail;
        unsigned long long n = old != NULL ? PyLong_AsUnsignedLongLong(old) : 0;
        if (n == (unsigned long long)-1 && PyErr_Occurred()) goto fail;
        if ((value = PyLong_FromUnsignedLongLong(self->per_std[ident] + n)) == NULL) goto fail;
        if (PyDict_SetItem(per_id, key, value) < 0) goto fail;
        Py_CLEAR(key);
        Py_CLEAR(value);
    }
    PyObject *errors = PyDict_Copy(self->errors_per_id);
    PyObject *dropped = errors == NULL ? NULL : PyDict_Copy(self->dropped_per_id);
    PyObject *lost = dropped == NULL ? NULL : PyDict_Copy(self->lost_bus_off_per_id);
    if (lost == NULL) {
        Py_XDECREF(errors);
        Py_XDECREF(dropped);
        goto fail;
    }
    return Py_BuildValue("{sKsKsdsdsKsKsKsNsNsNsN}", "frames", self->frames, "bits", self->bits, "busy_time",
                         self->busy_time, "max_wait", self->max_wait, "error_frames", self->error_frames, "bus_off",
                         self->bus_off, "rejected", self->rejected, "per_id", per_id, "errors_per_id", errors,
                         "dropped_per_id", dropped, "lost_bus_off_per_id", lost);
fail:
    Py_XDECREF(key);
    Py_XDECREF(value);
    Py_DECREF(per_id);
    return NULL;
}

/* queued_of(sender): how many of `sender`'s frames wait for the bus or are on the wire. */
static PyObject *
Medium_queued_of(MediumObject *self, PyObject *sender)
{
    Py_ssize_t n = self->has_current && self->cur.sender == sender ? 1 : 0;
    for (Py_ssize_t i = 0; i < self->npending; i++) n += self->pending[i].sender == sender;
    return PyLong_FromSsize_t(n);
}

/* The waiting frames as the reference keeps them: (priority, seq, ready, frame, sender), unordered. */
static PyObject *
Medium_pending(MediumObject *self, PyObject *Py_UNUSED(ignored))
{
    PyObject *list = PyList_New(0);
    if (list == NULL) return NULL;
    for (Py_ssize_t i = 0; i < self->npending; i++) {
        Entry *e = &self->pending[i];
        PyObject *frame = entry_frame(self, e);
        PyObject *item = frame == NULL ? NULL
                                       : Py_BuildValue("(KKdOO)", (unsigned long long)e->prio,
                                                       (unsigned long long)e->seq, e->ready, frame, e->sender);
        Py_XDECREF(frame);
        if (item == NULL || PyList_Append(list, item) < 0) {
            Py_XDECREF(item);
            Py_DECREF(list);
            return NULL;
        }
        Py_DECREF(item);
    }
    return list;
}

static PyObject *
Medium_get_current(MediumObject *self, void *Py_UNUSED(closure))
{
    if (!self->has_current) Py_RETURN_NONE;
    if (self->current == NULL) /* made when first asked (the simulator never asks), then the same tuple */
        self->current = Py_BuildValue("(ddOO)", self->cur_start, self->cur_end,
                                      self->cur.frame != NULL ? self->cur.frame : Py_None, self->cur.sender);
    return Py_XNewRef(self->current);
}

static PyObject *
Medium_get_idle(MediumObject *self, void *Py_UNUSED(closure))
{
    return PyBool_FromLong(!self->has_current);
}

static PyObject *
Medium_get_failing(MediumObject *self, void *Py_UNUSED(closure))
{
    return PyBool_FromLong(self->failing);
}

static PyObject *
Medium_get_queued(MediumObject *self, void *Py_UNUSED(closure))
{
    return PyLong_FromSsize_t(self->npending);
}

static PyMethodDef Medium_methods[] = {
    {"submit", (PyCFunction)(void (*)(void))Medium_submit, METH_FASTCALL | METH_KEYWORDS,
     "submit(now, frame, sender=None): queue a can.Message sent at `now`."},
    {"try_start", (PyCFunction)(void (*)(void))Medium_try_start, METH_FASTCALL | METH_KEYWORDS,
     "try_start(now, back_to_back=False): start the arbitration winner if the bus is idle."},
    {"finish", (PyCFunction)Medium_finish, METH_O,
     "finish(now): (frame, sender) of the frame that ends at or before `now`, else None."},
    {"next_event", (PyCFunction)Medium_next_event, METH_NOARGS, "End time of the frame on the wire, else inf."},
    {"next_ready", (PyCFunction)Medium_next_ready, METH_NOARGS,
     "The earliest time a waiting frame may start (inf if none waits; a timed frame's start time)."},
    {"read_records", (PyCFunction)Medium_read_records, METH_VARARGS,
     "read_records(data, sender, now, earliest, last_arrival, limit=-1) -> (used, last_arrival, controls, taken)"},
    {"serve", (PyCFunction)Medium_serve, METH_VARARGS,
     "serve(server, deadline, listener, clients, readers, recipients, limit, tx_queue, arrival_window, wake_advance, errors, "
     "wall_offset, slice) -> (events, window_busy, window_frames, end_wait, backlog): the bus process's loop"},
    {"queued_of", (PyCFunction)Medium_queued_of, METH_O,
     "queued_of(sender): the sender's frames waiting for the bus or on the wire."},
    {"deliver", (PyCFunction)Medium_deliver, METH_VARARGS,
     "deliver(now, wall_offset, recipients, clients, limit) -> None or (sender, end, record, backlog, drops)"},
    {"_counts", (PyCFunction)Medium_counts, METH_NOARGS, "The statistics' counters, as a dict."},
    {"pending", (PyCFunction)Medium_pending, METH_NOARGS,
     "The waiting frames, (priority, seq, ready, frame, sender) each, in no order (for tests)."},
    {NULL, NULL, 0, NULL},
};

static PyMemberDef Medium_members[] = {
    {"name", T_OBJECT, offsetof(MediumObject, name), READONLY, "the bus's name"},
    {"bitrate", T_DOUBLE, offsetof(MediumObject, bitrate), READONLY, "bit/s"},
    {"faults", T_OBJECT, offsetof(MediumObject, faults), READONLY, "the fault injector, or None"},
    {"last_end", T_DOUBLE, offsetof(MediumObject, last_end), READONLY, "end of the last frame or attempt"},
    {"timed_late", T_ULONGLONG, offsetof(MediumObject, timed_late), READONLY,
     "frames handed with a start time (FLAG_AT) that had passed when the bus read them"},
    {NULL, 0, 0, 0, NULL},
};

static PyGetSetDef Medium_getset[] = {
    {"current", (getter)Medium_get_current, NULL, "(start, end, frame, sender) on the wire, or None", NULL},
    {"idle", (getter)Medium_get_idle, NULL, "nothing on the wire", NULL},
    {"failing", (getter)Medium_get_failing, NULL, "the frame on the wire is hit by an injected error", NULL},
    {"queued", (getter)Medium_get_queued, NULL, "frames waiting for the bus", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyTypeObject MediumType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "hil.core._cmedium.Medium",
    .tp_basicsize = sizeof(MediumObject),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_BASETYPE | Py_TPFLAGS_HAVE_GC,
    .tp_doc = "A CAN bus as a medium (see hil.core.medium).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Medium_init,
    .tp_dealloc = (destructor)Medium_dealloc,
    .tp_traverse = (traverseproc)Medium_traverse,
    .tp_clear = (inquiry)Medium_clear,
    .tp_methods = Medium_methods,
    .tp_members = Medium_members,
    .tp_getset = Medium_getset,
};

/* ---- the medium's steps for the simulator's compiled loop (hil/_ccapi.h) --------------------- */

static PyObject *str_next_event, *str_finish, *str_try_start, *str_submit, *str_idle, *str_queued;

/* whether `name` on the object is the compiled method `fn` bound to it */
static int
is_own_method(PyObject *m, PyObject *name, PyCFunction fn)
{
    PyObject *bound = PyObject_GetAttr(m, name);
    if (bound == NULL) return -1;
    int own = PyCFunction_Check(bound) && PyCFunction_GET_SELF(bound) == m && PyCFunction_GET_FUNCTION(bound) == fn;
    Py_DECREF(bound);
    return own;
}

/* whether the class's `name` is the compiled type's own descriptor */
static int
is_own_descriptor(PyObject *m, PyObject *name)
{
    PyObject *mine = PyDict_GetItemWithError(MediumType.tp_dict, name);
    if (mine == NULL) return PyErr_Occurred() ? -1 : 0;
    PyObject *theirs = PyObject_GetAttr((PyObject *)Py_TYPE(m), name);
    if (theirs == NULL) return -1;
    int own = theirs == mine;
    Py_DECREF(theirs);
    return own;
}

static int
capi_plain(PyObject *m)
{
    if (!PyObject_TypeCheck(m, &MediumType) || check_init((MediumObject *)m) < 0) {
        PyErr_Clear();
        return 0;
    }
    int ok = is_own_method(m, str_next_event, (PyCFunction)Medium_next_event);
    if (ok == 1) ok = is_own_method(m, str_finish, (PyCFunction)Medium_finish);
    if (ok == 1) ok = is_own_method(m, str_try_start, (PyCFunction)(void (*)(void))Medium_try_start);
    if (ok == 1) ok = is_own_method(m, str_submit, (PyCFunction)(void (*)(void))Medium_submit);
    if (ok == 1) ok = is_own_descriptor(m, str_idle);
    if (ok == 1) ok = is_own_descriptor(m, str_queued);
    return ok;
}

static double
capi_next_event(PyObject *m)
{
    MediumObject *self = (MediumObject *)m;
    return self->has_current ? self->cur_end : INFINITY;
}

static int
capi_drained(PyObject *m)
{
    MediumObject *self = (MediumObject *)m;
    return !self->has_current && self->npending == 0;
}

static int
capi_finish(PyObject *m, double now, PyObject **frame, PyObject **sender)
{
    return finish_into((MediumObject *)m, now, frame, sender);
}

static int
capi_try_start(PyObject *m, double now)
{
    MediumObject *self = (MediumObject *)m;
    if (check_usable(self) < 0 || check_time("try_start", "now", now) < 0) return -1;
    return start_next(self, now, 0);
}

static int
capi_submit(PyObject *m, double now, PyObject *frame, PyObject *sender)
{
    PyObject *r = submit_frame((MediumObject *)m, now, frame, sender);
    if (r == NULL) return -1;
    Py_DECREF(r);
    return 0;
}

static MediumCAPI medium_api = {&MediumType, capi_plain, capi_next_event, capi_drained, capi_finish, capi_try_start,
                                capi_submit};

static PyMethodDef module_methods[] = {
    {"frame_bits", py_frame_bits, METH_VARARGS,
     "frame_bits(ident, extended, remote, dlc, data) -> exact bit times of a classical CAN frame."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef cmedium_module = {
    PyModuleDef_HEAD_INIT, "hil.core._cmedium", "The CAN medium's hot path, compiled (see hil.core.medium).", -1,
    module_methods,
};

PyMODINIT_FUNC
PyInit__cmedium(void)
{
    fill_tables();
    if (PyType_Ready(&MediumType) < 0 || PyType_Ready(&RingType) < 0) return NULL;
    if (message_fields_init() < 0) return NULL; /* (submit reads python-can's Message slots directly) */
    if (!(str_ring = PyUnicode_InternFromString("ring")) ||
        !(str_record_many = PyUnicode_InternFromString("record_many")) || !(str_outbox = PyUnicode_InternFromString("outbox")) || !(str_fd = PyUnicode_InternFromString("fd")) ||
        !(str_dropped = PyUnicode_InternFromString("dropped")) ||
        !(str_filters = PyUnicode_InternFromString("filters")) || !(str_echo = PyUnicode_InternFromString("echo")) ||
        !(str_held = PyUnicode_InternFromString("held")) || !(str_buffer = PyUnicode_InternFromString("buffer")) ||
        !(str_last_arrival = PyUnicode_InternFromString("last_arrival")) ||
        !(str_value = PyUnicode_InternFromString("value")) || !(str_record = PyUnicode_InternFromString("record")) ||
        !(str_add = PyUnicode_InternFromString("add")) || !(str_window = PyUnicode_InternFromString("window")) ||
        !(attr_is_fd = PyUnicode_InternFromString("is_fd")) || !(attr_dlc = PyUnicode_InternFromString("dlc")) ||
        !(attr_is_extended_id = PyUnicode_InternFromString("is_extended_id")) ||
        !(attr_arbitration_id = PyUnicode_InternFromString("arbitration_id")) ||
        !(attr_is_remote_frame = PyUnicode_InternFromString("is_remote_frame")) ||
        !(attr_data = PyUnicode_InternFromString("data")) || !(attr_timestamp = PyUnicode_InternFromString("timestamp")) ||
        !(str_next_event = PyUnicode_InternFromString("next_event")) ||
        !(str_finish = PyUnicode_InternFromString("finish")) ||
        !(str_try_start = PyUnicode_InternFromString("try_start")) ||
        !(str_submit = PyUnicode_InternFromString("submit")) || !(str_idle = PyUnicode_InternFromString("idle")) ||
        !(str_queued = PyUnicode_InternFromString("queued")))
        return NULL;
    PyObject *m = PyModule_Create(&cmedium_module);
    if (m == NULL) return NULL;
    Py_INCREF(&MediumType);
    if (PyModule_AddObject(m, "Medium", (PyObject *)&MediumType) < 0) {
        Py_DECREF(&MediumType);
        Py_DECREF(m);
        return NULL;
    }
    if (PyModule_AddObjectRef(m, "Ring", (PyObject *)&RingType) < 0 ||
        PyModule_AddIntConstant(m, "RECORD_SIZE", RECORD_SIZE) < 0 || hil_capi_export(m, HIL_MEDIUM_CAPI, &medium_api) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
