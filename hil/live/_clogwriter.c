/* The live log writer's frames, compiled (hil.live.logwriter's pipe into hil.logs.mcaplog.McapLog):
 * each frame record on the pipe becomes the MCAP Message records McapLog._frame writes for it, the
 * raw frame on /can/<bus> and, for a frame its bus's DBC knows, the decoded signals on
 * /can/<bus>/<Message>: the same bytes, the same message index entries, without the Python calls,
 * structs and bytes objects of each (most of the writer's CPU, which the live master pays for on a
 * 2-core machine).
 *
 * FrameEncoder(): what McapLog tells it as the log learns its channels:
 *   bus(index, channel_id, frame_id_part): the pipe's bus `index` is logged on MCAP channel
 *     `channel_id`, its frames' CDR header.frame_id being `frame_id_part` (McapLog._bus_channels);
 *   decoded(index, ident, extended, entry): what McapLog._write_decoded does for such a frame: entry
 *     None (nothing), or (channel_id, layout, names, length): a compiled Layout (hil/_ccapi.h), the
 *     schema's fields' signal names (a name the layout's values lack: NaN), the DBC length. A frame
 *     whose decoding is not so (another decoder) is not told: the encoder leaves it to Python.
 *   state(channel_id): the master's state records (b"S") go to /master/state on that channel, as
 *     McapLog.master_state writes them.
 * feed(data, pos, end, half, base, chunk_size, indices, index_type) ->
 *     (pos, half, payload, frames, messages, start, end_time, counts, full)
 *   From pos, each whole b"S" record once told, and each whole b"F" record of a told bus (and,
 *   unless remote or error, a told decoding):
 *   its messages appended to `payload` as McapLog._add writes them, each entered in the chunk's
 *   message indices (`indices`: channel id -> index_type(channel_id=..., records=[]), made where
 *   missing) at offset base + its offset in payload. Stops at anything else (pos at it: Python's path),
 *   or after a message that takes the chunk past chunk_size (full: the caller writes payload and
 *   finishes the chunk; half 1 if the record's decoded message is still to come: feed again with
 *   half=1 and the same pos). frames: records taken; messages, start, end_time: their count and
 *   smallest and largest log time; counts: channel id -> messages.
 * tests/test_logwriter.py writes the same pipe records both ways and compares the files.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "../_ccapi.h"

#define RECORD_SIZE 24
#define FRAME_BYTES (2 + RECORD_SIZE)
#define FLAG_EXTENDED 1
#define FLAG_REMOTE 2
#define FLAG_ERROR 4
#define MAX_BUSES 256
#define MAX_SIGNALS 64
#define STATE_BYTES 45 /* b"S", int64 ns, float64 task time, int32 joint, float64 command, force, task error */
#define MESSAGE_HEAD 31 /* opcode, length, channel, sequence, log time, publish time */

static CodecCAPI *codec_api;
static PyObject *s_channel_id, *s_records;

typedef struct {
    PyObject_HEAD
    long channel[MAX_BUSES];    /* -1: not told */
    PyObject *frame_id[MAX_BUSES]; /* bytes */
    PyObject *decoded;          /* (index, ident, extended) -> entry or None */
    long state_channel;         /* /master/state's channel id, -1: not told */
} FrameEncoder;

static int FrameEncoder_init(FrameEncoder *self, PyObject *args, PyObject *kwds)
{
    if (!PyArg_ParseTuple(args, ""))
        return -1;
    if (kwds != NULL && PyDict_GET_SIZE(kwds)) {
        PyErr_SetString(PyExc_TypeError, "FrameEncoder() takes no arguments");
        return -1;
    }
    for (int k = 0; k < MAX_BUSES; k++) {
        self->channel[k] = -1;
        Py_CLEAR(self->frame_id[k]);
    }
    Py_XSETREF(self->decoded, PyDict_New());
    self->state_channel = -1;
    return self->decoded == NULL ? -1 : 0;
}

static int FrameEncoder_traverse(FrameEncoder *self, visitproc visit, void *arg)
{
    for (int k = 0; k < MAX_BUSES; k++)
        Py_VISIT(self->frame_id[k]);
    Py_VISIT(self->decoded);
    return 0;
}

static int FrameEncoder_clear(FrameEncoder *self)
{
    for (int k = 0; k < MAX_BUSES; k++)
        Py_CLEAR(self->frame_id[k]);
    Py_CLEAR(self->decoded);
    return 0;
}

static void FrameEncoder_dealloc(FrameEncoder *self)
{
    PyObject_GC_UnTrack(self);
    FrameEncoder_clear(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* a FrameEncoder made without __init__ (its table not set up): -1 with an exception */
static int ready(FrameEncoder *self)
{
    if (self->decoded != NULL)
        return 0;
    PyErr_SetString(PyExc_RuntimeError, "FrameEncoder not initialised");
    return -1;
}

static PyObject *FrameEncoder_bus(FrameEncoder *self, PyObject *args)
{
    if (ready(self) < 0)
        return NULL;
    int index;
    long channel;
    PyObject *frame_id;
    if (!PyArg_ParseTuple(args, "ilO!", &index, &channel, &PyBytes_Type, &frame_id))
        return NULL;
    if (index < 0 || index >= MAX_BUSES || channel < 0 || channel > 0xFFFF) {
        PyErr_SetString(PyExc_ValueError, "bus(index, channel_id, frame_id_part): out of range");
        return NULL;
    }
    self->channel[index] = channel;
    Py_INCREF(frame_id);
    Py_XSETREF(self->frame_id[index], frame_id);
    Py_RETURN_NONE;
}

static PyObject *FrameEncoder_state(FrameEncoder *self, PyObject *channel)
{
    long id = PyLong_AsLong(channel);
    if (id == -1 && PyErr_Occurred())
        return NULL;
    if (id < 0 || id > 0xFFFF) {
        PyErr_SetString(PyExc_ValueError, "state(channel_id): out of range");
        return NULL;
    }
    self->state_channel = id;
    Py_RETURN_NONE;
}

static PyObject *FrameEncoder_decoded(FrameEncoder *self, PyObject *args)
{
    int index, extended;
    unsigned long ident;
    PyObject *given, *entry = NULL;
    if (ready(self) < 0 || !PyArg_ParseTuple(args, "ikpO", &index, &ident, &extended, &given))
        return NULL;
    if (given == Py_None) {
        entry = Py_NewRef(Py_None);
    } else {
        long channel;
        PyObject *layout, *names;
        Py_ssize_t length;
        if (!PyTuple_Check(given)) {
            PyErr_SetString(PyExc_TypeError, "decoded: entry None or a tuple (channel_id, layout, names, length)");
            return NULL;
        }
        if (!PyArg_ParseTuple(given, "lOO!n", &channel, &layout, &PyTuple_Type, &names, &length))
            return NULL;
        if (!Py_IS_TYPE(layout, codec_api->layout_type) || codec_api->length(layout) != length
            || PyTuple_GET_SIZE(names) > MAX_SIGNALS || channel < 0 || channel > 0xFFFF) {
            PyErr_SetString(PyExc_ValueError, "decoded: entry (channel_id, compiled layout, names, length) expected");
            return NULL;
        }
        PyObject *indices = PyTuple_New(PyTuple_GET_SIZE(names));
        for (Py_ssize_t k = 0; indices != NULL && k < PyTuple_GET_SIZE(names); k++) {
            PyObject *at = PyLong_FromLong(codec_api->index_of(layout, PyTuple_GET_ITEM(names, k)));
            if (at == NULL)
                Py_CLEAR(indices);
            else
                PyTuple_SET_ITEM(indices, k, at);
        }
        if (indices == NULL)
            return NULL;
        entry = Py_BuildValue("(lONn)", channel, layout, indices, length);
        if (entry == NULL)
            return NULL;
    }
    PyObject *key = Py_BuildValue("(ikO)", index, ident, extended ? Py_True : Py_False);
    int rc = key == NULL ? -1 : PyDict_SetItem(self->decoded, key, entry);
    Py_XDECREF(key);
    Py_DECREF(entry);
    if (rc < 0)
        return NULL;
    Py_RETURN_NONE;
}

/* growing output */
typedef struct {
    char *buf;
    Py_ssize_t len, cap;
} Out;

static unsigned char *grow(Out *o, Py_ssize_t n)
{
    if (o->len + n > o->cap) {
        Py_ssize_t cap = o->cap ? o->cap * 2 : 8192;
        while (cap < o->len + n)
            cap *= 2;
        char *b = PyMem_Realloc(o->buf, (size_t)cap);
        if (b == NULL) {
            PyErr_NoMemory();
            return NULL;
        }
        o->buf = b;
        o->cap = cap;
    }
    unsigned char *at = (unsigned char *)o->buf + o->len;
    o->len += n;
    return at;
}

static void put_u16(unsigned char *p, uint16_t v) { memcpy(p, &v, 2); }
static void put_u32(unsigned char *p, uint32_t v) { memcpy(p, &v, 4); }
static void put_u64(unsigned char *p, uint64_t v) { memcpy(p, &v, 8); }

typedef struct {
    PyObject *indices, *index_type, *counts;
    long long base, start, end;
    Py_ssize_t messages;
} Book;

/* one message's index entry and counts; -1 on error */
static int enter(Book *bk, long channel, long long ns, long long offset)
{
    PyObject *ch = PyLong_FromLong(channel);
    if (ch == NULL)
        return -1;
    PyObject *index = PyDict_GetItemWithError(bk->indices, ch); /* (builder.message_indices.get) */
    int rc = -1;
    if (index == NULL) {
        if (PyErr_Occurred())
            goto done;
        PyObject *kw = Py_BuildValue("{s:O,s:N}", "channel_id", ch, "records", PyList_New(0));
        PyObject *empty = PyTuple_New(0);
        index = kw == NULL || empty == NULL ? NULL : PyObject_Call(bk->index_type, empty, kw);
        Py_XDECREF(kw);
        Py_XDECREF(empty);
        if (index == NULL || PyDict_SetItem(bk->indices, ch, index) < 0) {
            Py_XDECREF(index);
            goto done;
        }
        Py_DECREF(index); /* (the dict holds it) */
    }
    PyObject *records = PyObject_GetAttr(index, s_records);
    if (records == NULL)
        goto done;
    PyObject *pair = Py_BuildValue("(LL)", ns, offset);
    int bad = pair == NULL || PyList_Append(records, pair) < 0;
    Py_XDECREF(pair);
    Py_DECREF(records);
    if (bad)
        goto done;
    PyObject *count = PyDict_GetItemWithError(bk->counts, ch);
    if (count == NULL && PyErr_Occurred())
        goto done;
    long n = count == NULL ? 0 : PyLong_AsLong(count);
    PyObject *next = PyLong_FromLong(n + 1);
    if (next == NULL || PyDict_SetItem(bk->counts, ch, next) < 0) {
        Py_XDECREF(next);
        goto done;
    }
    Py_DECREF(next);
    if (bk->messages == 0 || ns < bk->start)
        bk->start = ns;
    if (bk->messages == 0 || ns > bk->end)
        bk->end = ns;
    bk->messages++;
    rc = 0;
done:
    Py_DECREF(ch);
    return rc;
}

/* a Message record: head and payload of `size` bytes whose space is returned to fill; NULL on error */
static unsigned char *message(Out *o, Book *bk, long channel, long long ns, Py_ssize_t size)
{
    long long offset = bk->base + o->len;
    unsigned char *p = grow(o, MESSAGE_HEAD + size);
    if (p == NULL || enter(bk, channel, ns, offset) < 0)
        return NULL;
    p[0] = 0x05; /* Opcode.MESSAGE */
    put_u64(p + 1, (uint64_t)(22 + size));
    put_u16(p + 9, (uint16_t)channel);
    put_u32(p + 11, 0);
    put_u64(p + 15, (uint64_t)ns);
    put_u64(p + 23, (uint64_t)ns);
    return p + MESSAGE_HEAD;
}

/* the CDR time (int32 sec, uint32 nanosec) of ns, with Python's floor division: 0, or -1 where
 * struct would refuse it (Python's path raises) */
static int cdr_time(unsigned char *p, long long ns)
{
    long long sec = ns / 1000000000LL, nsec = ns % 1000000000LL;
    if (nsec < 0) {
        nsec += 1000000000LL;
        sec -= 1;
    }
    if (sec < INT32_MIN || sec > INT32_MAX)
        return -1;
    int32_t s = (int32_t)sec;
    memcpy(p, &s, 4);
    put_u32(p + 4, (uint32_t)nsec);
    return 0;
}

static const unsigned char CDR_LE[4] = {0, 1, 0, 0};

static PyObject *FrameEncoder_feed(FrameEncoder *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 8) {
        PyErr_SetString(PyExc_TypeError, "feed(data, pos, end, half, base, chunk_size, indices, index_type)");
        return NULL;
    }
    PyObject *data = args[0];
    if (ready(self) < 0)
        return NULL;
    if (!PyBytes_Check(data) || !PyDict_Check(args[6])) {
        PyErr_SetString(PyExc_TypeError, "feed: data bytes, indices a dict");
        return NULL;
    }
    Py_ssize_t pos = PyLong_AsSsize_t(args[1]), end = PyLong_AsSsize_t(args[2]);
    int half = PyObject_IsTrue(args[3]);
    long long base = PyLong_AsLongLong(args[4]), chunk_size = PyLong_AsLongLong(args[5]);
    if (PyErr_Occurred())
        return NULL;
    if (end > PyBytes_GET_SIZE(data))
        end = PyBytes_GET_SIZE(data);
    const unsigned char *buf = (const unsigned char *)PyBytes_AS_STRING(data);
    Out out = {NULL, 0, 0};
    Book bk = {args[6], args[7], PyDict_New(), base, 0, 0, 0};
    if (bk.counts == NULL)
        return NULL;
    long frames = 0;
    int full = 0;
    while (!full && pos < end) {
        if (buf[pos] == 'S') { /* the master's state: McapLog.master_state */
            if (self->state_channel < 0 || pos + STATE_BYTES > end)
                break;
            const unsigned char *rec = buf + pos + 1;
            long long ns;
            int32_t joint;
            memcpy(&ns, rec, 8);
            memcpy(&joint, rec + 16, 4);
            unsigned char time[8];
            if (ns < 0 || cdr_time(time, ns) < 0)
                break; /* (Python's path raises) */
            unsigned char *p = message(&out, &bk, self->state_channel, ns, 4 + 48);
            if (p == NULL)
                goto fail;
            memcpy(p, CDR_LE, 4);
            memcpy(p + 4, time, 8);
            memcpy(p + 12, rec + 8, 8);  /* task time */
            memcpy(p + 20, &joint, 4);
            memset(p + 24, 0, 4);
            memcpy(p + 28, rec + 20, 24); /* command, force, task error */
            pos += STATE_BYTES;
            if (bk.base + out.len > chunk_size)
                full = 1;
            continue;
        }
        if (buf[pos] != 'F' || pos + FRAME_BYTES > end)
            break;
        int bus = buf[pos + 1];
        const unsigned char *rec = buf + pos + 2;
        if (self->channel[bus] < 0)
            break;
        double stamp;
        uint32_t ident;
        memcpy(&stamp, rec, 8);
        memcpy(&ident, rec + 8, 4);
        int flags = rec[12], dlc = rec[13] < 8 ? rec[13] : 8;
        int extended = (flags & FLAG_EXTENDED) != 0, remote = (flags & FLAG_REMOTE) != 0, error = (flags & FLAG_ERROR) != 0;
        double scaled = stamp * 1e9;
        if (!isfinite(scaled) || fabs(scaled) >= 9.2e18)
            break; /* Python's int(round(...)) raises */
        long long ns = (long long)nearbyint(scaled); /* round(): half to even, the default rounding */
        if (ns < 0)
            break; /* (struct refuses it: Python's path raises) */
        PyObject *entry = NULL;
        if (!remote && !error) {
            PyObject *key = Py_BuildValue("(ikO)", bus, (unsigned long)ident, extended ? Py_True : Py_False);
            if (key == NULL)
                goto fail;
            entry = PyDict_GetItemWithError(self->decoded, key);
            Py_DECREF(key);
            if (entry == NULL) {
                if (PyErr_Occurred())
                    goto fail;
                break; /* not told: Python's path (which tells it) */
            }
        }
        unsigned char time[8];
        if (cdr_time(time, ns) < 0)
            break;
        if (!half) {
            PyObject *frame_id = self->frame_id[bus];
            Py_ssize_t fid = PyBytes_GET_SIZE(frame_id), size = 4 + 8 + fid + 4 + 4 + 8;
            unsigned char *p = message(&out, &bk, self->channel[bus], ns, size);
            if (p == NULL)
                goto fail;
            memcpy(p, CDR_LE, 4);
            memcpy(p + 4, time, 8);
            memcpy(p + 12, PyBytes_AS_STRING(frame_id), (size_t)fid);
            p += 12 + fid;
            put_u32(p, ident);
            p[4] = (unsigned char)remote;
            p[5] = (unsigned char)extended;
            p[6] = (unsigned char)error;
            p[7] = (unsigned char)dlc;
            memset(p + 8, 0, 8);
            if (!remote)
                memcpy(p + 8, rec + 14, (size_t)dlc);
            if (bk.base + out.len > chunk_size) {
                full = 1;
                half = entry != NULL && entry != Py_None && PyLong_AsSsize_t(PyTuple_GET_ITEM(entry, 3)) == dlc;
                if (half)
                    break; /* its decoded message goes into the next chunk */
            }
        }
        half = 0;
        if (entry != NULL && entry != Py_None) {
            long channel = PyLong_AsLong(PyTuple_GET_ITEM(entry, 0));
            PyObject *layout = PyTuple_GET_ITEM(entry, 1), *indices = PyTuple_GET_ITEM(entry, 2);
            Py_ssize_t length = PyLong_AsSsize_t(PyTuple_GET_ITEM(entry, 3)), k = PyTuple_GET_SIZE(indices);
            if (length == dlc) { /* else malformed: the raw frame only */
                long long raw[MAX_SIGNALS];
                double value[MAX_SIGNALS];
                int is_int[MAX_SIGNALS];
                codec_api->decode(layout, rec + 14, raw, value, is_int);
                unsigned char *p = message(&out, &bk, channel, ns, 4 + 8 + 8 * k);
                if (p == NULL)
                    goto fail;
                memcpy(p, CDR_LE, 4);
                memcpy(p + 4, time, 8);
                for (Py_ssize_t j = 0; j < k; j++) {
                    long at = PyLong_AsLong(PyTuple_GET_ITEM(indices, j));
                    double v = at < 0 ? NAN : value[at];
                    memcpy(p + 12 + 8 * j, &v, 8);
                }
                if (bk.base + out.len > chunk_size)
                    full = 1;
            }
        }
        pos += FRAME_BYTES;
        frames++;
    }
    PyObject *payload = PyBytes_FromStringAndSize(out.buf ? out.buf : "", out.len);
    PyMem_Free(out.buf);
    if (payload == NULL) {
        Py_DECREF(bk.counts);
        return NULL;
    }
    return Py_BuildValue("(niNlnLLNi)", pos, half, payload, frames, bk.messages, bk.start, bk.end, bk.counts, full);
fail:
    PyMem_Free(out.buf);
    Py_DECREF(bk.counts);
    return NULL;
}

static PyMethodDef FrameEncoder_methods[] = {
    {"bus", (PyCFunction)FrameEncoder_bus, METH_VARARGS, "bus(index, channel_id, frame_id_part)"},
    {"decoded", (PyCFunction)FrameEncoder_decoded, METH_VARARGS, "decoded(index, ident, extended, entry)"},
    {"state", (PyCFunction)FrameEncoder_state, METH_O, "state(channel_id): /master/state's records go there"},
    {"feed", (PyCFunction)(void (*)(void))FrameEncoder_feed, METH_FASTCALL,
     "feed(data, pos, end, half, base, chunk_size, indices, index_type) -> "
     "(pos, half, payload, frames, messages, start, end_time, counts, full)"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject FrameEncoderType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "hil.live._clogwriter.FrameEncoder",
    .tp_basicsize = sizeof(FrameEncoder),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_doc = "The live log writer's frames as MCAP messages, compiled (see the module's source).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)FrameEncoder_init,
    .tp_dealloc = (destructor)FrameEncoder_dealloc,
    .tp_traverse = (traverseproc)FrameEncoder_traverse,
    .tp_clear = (inquiry)FrameEncoder_clear,
    .tp_methods = FrameEncoder_methods,
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "hil.live._clogwriter", "The live log writer's frames as MCAP messages, compiled.", -1, NULL,
};

PyMODINIT_FUNC PyInit__clogwriter(void)
{
    if ((s_channel_id = PyUnicode_InternFromString("channel_id")) == NULL
        || (s_records = PyUnicode_InternFromString("records")) == NULL)
        return NULL;
    if ((codec_api = hil_capi_import(HIL_CODEC_CAPI)) == NULL)
        return NULL;
    if (PyType_Ready(&FrameEncoderType) < 0)
        return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL)
        return NULL;
    if (PyModule_AddObjectRef(m, "FrameEncoder", (PyObject *)&FrameEncoderType) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
