/* The bus's end of a client's delivery ring (hil/_cring.h), part of hil.core._cmedium: the type
 * whose objects a client's `ring` holds, which Medium.deliver writes to (hil/core/_cring_writer.c). */
#ifndef HIL_CRING_WRITER_H
#define HIL_CRING_WRITER_H

#include <Python.h>

#include "../_cring.h"

typedef struct {
    PyObject_HEAD
    RingHeader *h;
    size_t size;
    int eventfd;
    uint32_t capacity; /* (own copies: the shared header is the client's to spoil) */
    uint64_t write;
} RingObject;

extern PyTypeObject RingType;

#endif
