/* The bus's end of a client's delivery ring (hil/_cring.h): hil.core._cmedium.Ring.
 *
 *   Ring(memfd, eventfd, capacity)  sizes the memfd for `capacity` records (a power of two), maps it,
 *                                   writes the ring's header and seals the memfd's size (it must be
 *                                   made with MFD_ALLOW_SEALING); the eventfd is the ring's from then
 *                                   on (closed with it); the memfd may be closed once it is handed on
 *   put(record) -> bool             the record written (False: the ring is full); what deliver does
 *   capacity, eventfd, queued       records it holds, the descriptor it wakes, records not yet read
 */
#define PY_SSIZE_T_CLEAN
#include "_cring_writer.h"

#include <fcntl.h>
#include <sys/mman.h>

static PyObject *
Ring_new(PyTypeObject *type, PyObject *args, PyObject *kwds)
{
    (void)args;
    (void)kwds;
    RingObject *self = (RingObject *)type->tp_alloc(type, 0);
    if (self != NULL) self->eventfd = -1;
    return (PyObject *)self;
}

static int
Ring_init(RingObject *self, PyObject *args, PyObject *kwds)
{
    static char *kwlist[] = {"memfd", "eventfd", "capacity", NULL};
    int memfd, efd;
    unsigned long capacity;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "iik", kwlist, &memfd, &efd, &capacity)) return -1;
    if (self->h != NULL) {
        PyErr_SetString(PyExc_RuntimeError, "Ring: already initialised");
        return -1;
    }
    if (capacity == 0 || capacity > (1ul << 24) || (capacity & (capacity - 1)) != 0) {
        PyErr_Format(PyExc_ValueError, "Ring: capacity must be a power of two from 1 to 2**24, got %lu", capacity);
        return -1;
    }
    size_t size = ring_bytes((uint32_t)capacity);
    if (ftruncate(memfd, (off_t)size) < 0 || fcntl(memfd, F_ADD_SEALS, F_SEAL_SHRINK | F_SEAL_GROW | F_SEAL_SEAL) < 0) {
        PyErr_SetFromErrno(PyExc_OSError);
        return -1;
    }
    void *map = mmap(NULL, size, PROT_READ | PROT_WRITE, MAP_SHARED, memfd, 0);
    if (map == MAP_FAILED) {
        PyErr_SetFromErrno(PyExc_OSError);
        return -1;
    }
    RingHeader *h = map;
    memset(h, 0, RING_HEADER);
    h->magic = RING_MAGIC;
    h->version = RING_VERSION;
    h->capacity = (uint32_t)capacity;
    h->record_size = RING_RECORD;
    h->armed = 1; /* the client waits from the start */
    self->h = h;
    self->size = size;
    self->eventfd = efd;
    self->capacity = (uint32_t)capacity;
    self->write = 0;
    return 0;
}

static void
Ring_dealloc(RingObject *self)
{
    if (self->h != NULL) munmap(self->h, self->size);
    if (self->eventfd >= 0) close(self->eventfd);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyObject *
Ring_put(RingObject *self, PyObject *arg)
{
    if (self->h == NULL) {
        PyErr_SetString(PyExc_ValueError, "Ring: not initialised");
        return NULL;
    }
    if (!PyBytes_Check(arg) || PyBytes_GET_SIZE(arg) != RING_RECORD) {
        PyErr_Format(PyExc_ValueError, "Ring.put: a record is %u bytes", RING_RECORD);
        return NULL;
    }
    return PyBool_FromLong(ring_put(self->h, self->capacity, &self->write, self->eventfd, PyBytes_AS_STRING(arg)) == 0);
}

static PyObject *
Ring_get_capacity(RingObject *self, void *closure)
{
    (void)closure;
    return PyLong_FromUnsignedLong(self->h == NULL ? 0 : self->capacity);
}

static PyObject *
Ring_get_eventfd(RingObject *self, void *closure)
{
    (void)closure;
    return PyLong_FromLong(self->eventfd);
}

static PyObject *
Ring_get_queued(RingObject *self, void *closure)
{
    (void)closure;
    if (self->h == NULL) return PyLong_FromLong(0);
    return PyLong_FromUnsignedLongLong(self->write - __atomic_load_n(&self->h->read, __ATOMIC_ACQUIRE));
}

static PyMethodDef Ring_methods[] = {
    {"put", (PyCFunction)Ring_put, METH_O, "put(record) -> bool: the record written (False: the ring is full)"},
    {NULL, NULL, 0, NULL},
};

static PyGetSetDef Ring_getset[] = {
    {"capacity", (getter)Ring_get_capacity, NULL, "records the ring holds", NULL},
    {"eventfd", (getter)Ring_get_eventfd, NULL, "the descriptor the ring wakes its client by", NULL},
    {"queued", (getter)Ring_get_queued, NULL, "records written and not yet read", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

PyTypeObject RingType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "hil.core._cmedium.Ring",
    .tp_basicsize = sizeof(RingObject),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Ring(memfd, eventfd, capacity): the bus's end of a client's delivery ring (hil/_cring.h)",
    .tp_new = Ring_new,
    .tp_init = (initproc)Ring_init,
    .tp_dealloc = (destructor)Ring_dealloc,
    .tp_methods = Ring_methods,
    .tp_getset = Ring_getset,
};
