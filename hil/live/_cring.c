/* The client's end of a bus's delivery ring (hil/_cring.h): hil.live.canbus reads its records here
 * instead of from its socket.
 *
 *   Reader(memfd, eventfd)  maps the ring (the memfd may be closed afterwards; the eventfd is the
 *                           reader's from then on, closed by close())
 *   take() -> bytes         every record in the ring, in order (b"" if none); it leaves the reader
 *                           armed: the eventfd becomes readable when the next record comes
 *   eventfd                 the descriptor to wait on
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <fcntl.h>
#include <sys/mman.h>
#include <sys/stat.h>

#include "../_cring.h"

typedef struct {
    PyObject_HEAD
    RingHeader *h;
    size_t size;
    int eventfd;
    uint32_t capacity; /* (own copies: the shared header is the bus's to spoil) */
    uint64_t read;
} ReaderObject;

static int
Reader_init(ReaderObject *self, PyObject *args, PyObject *kwds)
{
    static char *kwlist[] = {"memfd", "eventfd", NULL};
    int memfd, efd;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "ii", kwlist, &memfd, &efd)) return -1;
    if (self->h != NULL) {
        PyErr_SetString(PyExc_RuntimeError, "Reader: already initialised");
        return -1;
    }
    struct stat st;
    int seals = fcntl(memfd, F_GET_SEALS), flags = fcntl(efd, F_GETFL);
    if (fstat(memfd, &st) < 0 || flags < 0 || fcntl(efd, F_SETFL, flags | O_NONBLOCK) < 0) {
        PyErr_SetFromErrno(PyExc_OSError);
        return -1;
    }
    if (seals < 0 || !(seals & F_SEAL_SHRINK)) { /* (a ring that can shrink under us would be SIGBUS) */
        PyErr_SetString(PyExc_ValueError, "delivery ring: its memfd is not sealed against shrinking");
        return -1;
    }
    if ((size_t)st.st_size < RING_HEADER) {
        PyErr_Format(PyExc_ValueError, "delivery ring: %lld bytes, smaller than its header", (long long)st.st_size);
        return -1;
    }
    void *map = mmap(NULL, (size_t)st.st_size, PROT_READ | PROT_WRITE, MAP_SHARED, memfd, 0);
    if (map == MAP_FAILED) {
        PyErr_SetFromErrno(PyExc_OSError);
        return -1;
    }
    RingHeader *h = map;
    uint32_t cap = h->capacity;
    if (h->magic != RING_MAGIC || h->version != RING_VERSION || h->record_size != RING_RECORD || cap == 0 ||
        (cap & (cap - 1)) != 0 || ring_bytes(cap) > (size_t)st.st_size) {
        munmap(map, (size_t)st.st_size);
        PyErr_SetString(PyExc_ValueError, "delivery ring: not a ring of this version (magic, version, record "
                                          "size or capacity)");
        return -1;
    }
    self->h = h;
    self->size = (size_t)st.st_size;
    self->eventfd = efd;
    self->capacity = cap;
    self->read = __atomic_load_n(&h->read, __ATOMIC_ACQUIRE);
    return 0;
}

static void
Reader_release(ReaderObject *self)
{
    if (self->h != NULL) munmap(self->h, self->size);
    self->h = NULL;
    if (self->eventfd >= 0) close(self->eventfd);
    self->eventfd = -1;
}

static PyObject *
Reader_new(PyTypeObject *type, PyObject *args, PyObject *kwds)
{
    (void)args;
    (void)kwds;
    ReaderObject *self = (ReaderObject *)type->tp_alloc(type, 0);
    if (self != NULL) self->eventfd = -1;
    return (PyObject *)self;
}

static void
Reader_dealloc(ReaderObject *self)
{
    Reader_release(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyObject *
Reader_take(ReaderObject *self, PyObject *Py_UNUSED(ignored))
{
    RingHeader *h = self->h;
    if (h == NULL) {
        PyErr_SetString(PyExc_ValueError, "delivery ring: closed");
        return NULL;
    }
    char *buf = NULL;
    size_t used = 0, room = 0;
    for (;;) {
        uint64_t w = __atomic_load_n(&h->write, __ATOMIC_ACQUIRE);
        uint64_t n = w - self->read;
        if (n > self->capacity) {
            PyMem_Free(buf);
            PyErr_SetString(PyExc_ValueError, "delivery ring: more records than it holds (corrupt)");
            return NULL;
        }
        if (n) {
            size_t need = used + (size_t)n * RING_RECORD;
            if (need > room) {
                room = need > 2 * room ? need : 2 * room;
                char *grown = PyMem_Realloc(buf, room);
                if (grown == NULL) {
                    PyMem_Free(buf);
                    return PyErr_NoMemory();
                }
                buf = grown;
            }
            used += (size_t)ring_copy(h, self->capacity, &self->read, w, buf + used) * RING_RECORD;
        }
        /* woken (or never waited): wait again. Also when nothing came: a wake-up whose eventfd
         * write landed after the last take had armed again would leave the descriptor readable
         * with nothing to read (a caller's select would spin); any record it was for is seen by
         * the look after arming */
        if (used == 0 || __atomic_load_n(&h->armed, __ATOMIC_ACQUIRE) == 0) {
            uint64_t count;
            ssize_t got;
            do {
                got = read(self->eventfd, &count, sizeof count); /* (non-blocking: EAGAIN if not written) */
            } while (got < 0 && errno == EINTR);
            __atomic_store_n(&h->armed, 1, __ATOMIC_SEQ_CST);
            __atomic_thread_fence(__ATOMIC_SEQ_CST);
            if (__atomic_load_n(&h->write, __ATOMIC_ACQUIRE) != self->read) continue; /* came meanwhile */
        }
        break;
    }
    PyObject *out = PyBytes_FromStringAndSize(buf, (Py_ssize_t)used);
    PyMem_Free(buf);
    return out;
}

static PyObject *
Reader_close(ReaderObject *self, PyObject *Py_UNUSED(ignored))
{
    Reader_release(self);
    Py_RETURN_NONE;
}

static PyObject *
Reader_get_eventfd(ReaderObject *self, void *closure)
{
    (void)closure;
    return PyLong_FromLong(self->eventfd);
}

static PyMethodDef Reader_methods[] = {
    {"take", (PyCFunction)Reader_take, METH_NOARGS, "take() -> bytes: every record in the ring, in order"},
    {"close", (PyCFunction)Reader_close, METH_NOARGS, "close(): unmap the ring, close the eventfd"},
    {NULL, NULL, 0, NULL},
};

static PyGetSetDef Reader_getset[] = {
    {"eventfd", (getter)Reader_get_eventfd, NULL, "the descriptor that becomes readable when records come", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyTypeObject ReaderType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "hil.live._cring.Reader",
    .tp_basicsize = sizeof(ReaderObject),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Reader(memfd, eventfd): the client's end of a bus's delivery ring (hil/_cring.h)",
    .tp_new = Reader_new,
    .tp_init = (initproc)Reader_init,
    .tp_dealloc = (destructor)Reader_dealloc,
    .tp_methods = Reader_methods,
    .tp_getset = Reader_getset,
};

static struct PyModuleDef cring_module = {
    PyModuleDef_HEAD_INIT, "hil.live._cring", "The client's end of a bus's delivery ring.", -1, NULL,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC
PyInit__cring(void)
{
    if (PyType_Ready(&ReaderType) < 0) return NULL;
    PyObject *m = PyModule_Create(&cring_module);
    if (m == NULL) return NULL;
    if (PyModule_AddObjectRef(m, "Reader", (PyObject *)&ReaderType) < 0 ||
        PyModule_AddIntConstant(m, "RECORD", RING_RECORD) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
