/* A live node's batched frames taken from the emulated bus's records, compiled (hil.live.runner):
 * each record that is a frame for the node goes to its steady state's record path
 * (SteadyRecordCAPI, hil/_ccapi.h) without a can.Message being made, and every record taken, the
 * echoes of the node's own frames included, goes to the log as the record hil.live.wire.pack makes
 * of its message (the MCAP log writer's pipe, hil.live.logwriter). In Python, the same frames cost
 * a message, a few attribute writes, the runner's delivery and a pack each: most of a busy
 * master's frame CPU.
 *
 * intake(records, pos, node, channel, now, epoch, wall_offset, log, prefix) -> (pos, taken, echoes, answer)
 *   records: whole records (bytes) as the bus delivered them, with FLAG_OWN on the echoes; pos: the
 *   first to take. Each frame's time is the runner's frame_time: its timestamp on the node's clock
 *   ((timestamp - wall_offset) - epoch) if that lies in the second before `now` (the node's time of
 *   the read), at most now, else now. log: a bytearray the log records (`prefix` + the 24-byte record) are appended to, or None.
 *   Stops at the end, at a record the caller must hand over itself (a control record, or a frame the
 *   steady state does not take: nothing was done with it, pos is its offset), or after a frame whose
 *   answer is frames to send (answer: that list; pos is past it). taken: the frames the steady state
 *   took; echoes: the node's own frames passed over. Raises on an error of the steady state (the
 *   records before it are counted in nothing: the caller fails the run).
 * tests/test_intake.py compares it with the runner's Python path frame by frame.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <string.h>

#include "../_ccapi.h"

#define RECORD_SIZE 24
#define FLAG_EXTENDED 1
#define FLAG_REMOTE 2
#define FLAG_ERROR 4
#define FLAG_OWN 8
#define FLAG_CONTROL 16

static PyObject *s_steady, *s_record_capi;

/* node.steady's record path, or NULL (none: the caller's path) with *steady set; -1 on error */
static int steady_api(PyObject *node, PyObject **steady, SteadyRecordCAPI **api)
{
    *api = NULL;
    *steady = PyObject_GetAttr(node, s_steady);
    if (*steady == NULL)
        return -1;
    if (*steady == Py_None)
        return 0;
    PyObject *capsule = PyObject_GetAttr((PyObject *)Py_TYPE(*steady), s_record_capi);
    if (capsule == NULL) {
        if (!PyErr_ExceptionMatches(PyExc_AttributeError)) {
            Py_CLEAR(*steady);
            return -1;
        }
        PyErr_Clear();
        return 0;
    }
    *api = PyCapsule_IsValid(capsule, HIL_STEADY_RECORD_CAPI) ? PyCapsule_GetPointer(capsule, HIL_STEADY_RECORD_CAPI)
                                                                : NULL;
    Py_DECREF(capsule);
    return 0;
}

/* the record as hil.live.wire.pack makes it of the message hil.live.wire.unpack makes of it:
 * the timestamp and identifier kept, the flags' extended, remote and error bits, dlc at most 8,
 * the data's first dlc bytes (none for a remote frame) and zeros after them */
static void log_record(const unsigned char *in, unsigned char *out)
{
    int dlc = in[13] < 8 ? in[13] : 8;
    int kept = in[12] & FLAG_REMOTE ? 0 : dlc;
    double stamp;
    memcpy(&stamp, in, 8);
    if (stamp == 0.0)
        stamp = 0.0; /* (pack's `timestamp or 0.0`: -0.0 written as 0.0) */
    memcpy(out, &stamp, 8);
    memcpy(out + 8, in + 8, 4);
    out[12] = in[12] & (FLAG_EXTENDED | FLAG_REMOTE | FLAG_ERROR);
    out[13] = (unsigned char)dlc;
    memset(out + 14, 0, RECORD_SIZE - 14);
    memcpy(out + 14, in + 14, (size_t)kept);
}

static int append_log(PyObject *log, const char *prefix, Py_ssize_t prefix_len, const unsigned char *record)
{
    Py_ssize_t at = PyByteArray_GET_SIZE(log);
    if (PyByteArray_Resize(log, at + prefix_len + RECORD_SIZE) < 0)
        return -1;
    unsigned char *out = (unsigned char *)PyByteArray_AS_STRING(log) + at;
    memcpy(out, prefix, (size_t)prefix_len);
    log_record(record, out + prefix_len);
    return 0;
}

static PyObject *intake(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    (void)module;
    if (nargs != 9) {
        PyErr_SetString(PyExc_TypeError, "intake(records, pos, node, channel, now, epoch, wall_offset, log, prefix)");
        return NULL;
    }
    PyObject *records = args[0], *node = args[2], *channel = args[3], *log = args[7], *prefix = args[8];
    if (!PyBytes_CheckExact(records)) {
        PyErr_SetString(PyExc_TypeError, "intake: records must be bytes");
        return NULL;
    }
    Py_ssize_t pos = PyLong_AsSsize_t(args[1]);
    if (pos == -1 && PyErr_Occurred())
        return NULL;
    double times[3]; /* now, epoch, wall_offset */
    for (int k = 0; k < 3; k++)
        if ((times[k] = PyFloat_AsDouble(args[4 + k])) == -1.0 && PyErr_Occurred())
            return NULL;
    double now = times[0], epoch = times[1], wall_offset = times[2];
    if (log != Py_None && (!PyByteArray_CheckExact(log) || !PyBytes_CheckExact(prefix))) {
        PyErr_SetString(PyExc_TypeError, "intake: log must be a bytearray (or None) and prefix bytes");
        return NULL;
    }
    const unsigned char *buf = (const unsigned char *)PyBytes_AS_STRING(records);
    Py_ssize_t size = PyBytes_GET_SIZE(records);
    const char *prefix_bytes = log != Py_None ? PyBytes_AS_STRING(prefix) : NULL;
    Py_ssize_t prefix_len = log != Py_None ? PyBytes_GET_SIZE(prefix) : 0;
    if (pos < 0)
        pos = size;
    long taken = 0, echoes = 0;
    PyObject *answer = NULL;
    while (pos + RECORD_SIZE <= size) {
        const unsigned char *rec = buf + pos;
        unsigned char flags = rec[12];
        if (flags & FLAG_CONTROL)
            break;
        if (!(flags & FLAG_OWN)) {
            PyObject *steady;
            SteadyRecordCAPI *api;
            if (steady_api(node, &steady, &api) < 0)
                return NULL;
            if (api == NULL) {
                Py_DECREF(steady);
                break;
            }
            double stamp;
            memcpy(&stamp, rec, 8);
            double t = (stamp - wall_offset) - epoch;
            double at = now - 1.0 < t ? (now < t ? now : t) : now; /* min(t, now) if now - 1.0 < t else now */
            uint32_t ident;
            memcpy(&ident, rec + 8, 4);
            RecordFrame frame = {ident, (flags & FLAG_EXTENDED) != 0, (flags & FLAG_REMOTE) != 0,
                                 (flags & FLAG_ERROR) != 0, rec[13] < 8 ? rec[13] : 8, rec + 14};
            PyObject *at_obj = PyFloat_FromDouble(at);
            PyObject *out = at_obj == NULL ? NULL : api->frame(steady, node, at_obj, channel, &frame);
            Py_XDECREF(at_obj);
            Py_DECREF(steady);
            if (out == NULL)
                return NULL;
            if (out == Py_None) {
                Py_DECREF(out);
                break;
            }
            taken++;
            if (PyList_Check(out) && PyList_GET_SIZE(out) == 0)
                Py_DECREF(out);
            else
                answer = out;
        } else {
            echoes++;
        }
        if (log != Py_None && append_log(log, prefix_bytes, prefix_len, rec) < 0) {
            Py_XDECREF(answer);
            return NULL;
        }
        pos += RECORD_SIZE;
        if (answer != NULL)
            break;
    }
    if (answer == NULL)
        answer = Py_NewRef(Py_None);
    return Py_BuildValue("(nllN)", pos, taken, echoes, answer);
}

static PyObject *py_log_record(PyObject *module, PyObject *record)
{
    (void)module;
    if (!PyBytes_Check(record) || PyBytes_GET_SIZE(record) != RECORD_SIZE) {
        PyErr_SetString(PyExc_ValueError, "log_record: a 24-byte record");
        return NULL;
    }
    unsigned char out[RECORD_SIZE];
    log_record((const unsigned char *)PyBytes_AS_STRING(record), out);
    return PyBytes_FromStringAndSize((const char *)out, RECORD_SIZE);
}

static PyMethodDef methods[] = {
    {"intake", (PyCFunction)(void (*)(void))intake, METH_FASTCALL,
     "intake(records, pos, node, channel, now, epoch, wall_offset, log, prefix) -> (pos, taken, echoes, answer)"},
    {"log_record", py_log_record, METH_O, "log_record(record) -> the record the log gets for it (for the tests)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "hil.live._cintake", "A live node's batched frames from records, compiled.", -1, methods,
};

PyMODINIT_FUNC PyInit__cintake(void)
{
    if ((s_steady = PyUnicode_InternFromString("steady")) == NULL
        || (s_record_capi = PyUnicode_InternFromString("_record_capi")) == NULL)
        return NULL;
    return PyModule_Create(&module);
}
