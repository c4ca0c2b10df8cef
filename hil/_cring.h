/* A bus's delivery ring: the records a bus process delivers to one client, in shared memory.
 *
 * One producer (the bus process, hil/core/_cmedium.c) and one consumer (the client, hil/live/_cring.c)
 * share a memfd that the bus made and handed to the client with an eventfd (hil.live.wire, OP_RING).
 * The bus writes a record into the ring instead of to the client's socket: no socket buffer to
 * allocate per record, and a system call only where the client waits for one. The client is woken
 * through the eventfd only when it has said that it waits (`armed`), once for all the records that
 * come before it reads them.
 *
 * The producer:  put the record at write % capacity; publish write + 1 (release); full fence;
 *                if armed: exchange it to 0 and write 1 to the eventfd.
 * The consumer:  copy the records from read to write (acquire); publish read; if armed is 0 (it was
 *                woken, or never waited), clear the eventfd, set armed, full fence, and look at
 *                write again: what came meanwhile is read now, with no wake-up of its own.
 * The two full fences make sure that of "the bus saw armed" and "the client saw the new write" at
 * least one happens (Dekker), so a record is never left in the ring with the client asleep.
 *
 * A full ring (the client `capacity` records behind) takes no more: the bus counts the record dropped
 * for that client, as a CAN controller's full receive FIFO does. Records are RING_RECORD bytes, the
 * wire's records (hil/live/wire.py).
 *
 * Neither end trusts what the other can write: each keeps the capacity and its own index in its
 * process, and the memfd is sealed against shrinking and growing (a peer's ftruncate would
 * otherwise kill the other with SIGBUS).
 */
#ifndef HIL_CRING_H
#define HIL_CRING_H

#include <errno.h>
#include <stdint.h>
#include <string.h>
#include <unistd.h>

#define RING_MAGIC 0x676e6972u /* "ring" */
#define RING_VERSION 1u
#define RING_RECORD 24u
#define RING_HEADER 256u

typedef struct {
    uint32_t magic, version, capacity, record_size; /* capacity: a power of two */
    char pad0[48];
    uint64_t write; /* offset 64: records written (the producer's) */
    char pad1[56];
    uint64_t read;   /* offset 128: records read (the consumer's) */
    uint32_t armed;  /* offset 136: 1 while the consumer waits for a wake-up */
    char pad2[116];
} RingHeader;

_Static_assert(sizeof(RingHeader) == RING_HEADER, "the ring's header is 256 bytes");

static inline size_t
ring_bytes(uint32_t capacity)
{
    return RING_HEADER + (size_t)capacity * RING_RECORD;
}

static inline char *
ring_records(RingHeader *h)
{
    return (char *)h + RING_HEADER;
}

/* The producer: 0 if the record is in the ring, 1 if the ring is full (nothing written). `capacity`
 * and `*write` are the producer's own copies, never read back from the shared header (the
 * consumer could have changed it): a consumer's read index that makes no sense makes the ring look
 * full, and nothing is written outside it. */
static inline int
ring_put(RingHeader *h, uint32_t capacity, uint64_t *write_, int eventfd, const char *record)
{
    uint64_t w = *write_;
    uint64_t r = __atomic_load_n(&h->read, __ATOMIC_ACQUIRE);
    if (w - r >= capacity) return 1;
    memcpy(ring_records(h) + (size_t)(w & (capacity - 1)) * RING_RECORD, record, RING_RECORD);
    *write_ = w + 1;
    __atomic_store_n(&h->write, w + 1, __ATOMIC_RELEASE);
    __atomic_thread_fence(__ATOMIC_SEQ_CST);
    if (__atomic_load_n(&h->armed, __ATOMIC_RELAXED) && __atomic_exchange_n(&h->armed, 0, __ATOMIC_ACQ_REL)) {
        uint64_t one = 1;
        ssize_t n;
        do {
            n = write(eventfd, &one, sizeof one);
        } while (n < 0 && errno == EINTR);
    }
    return 0;
}

/* The consumer: the records from *read_ to `w` (w - *read_ <= capacity, the caller checked) copied
 * to out; the number copied. `capacity` and `*read_` are the consumer's own copies. */
static inline uint64_t
ring_copy(RingHeader *h, uint32_t capacity, uint64_t *read_, uint64_t w, char *out)
{
    uint64_t r = *read_, n = w - r, mask = capacity - 1;
    uint64_t first = capacity - (r & mask); /* records before the ring wraps */
    if (first > n) first = n;
    memcpy(out, ring_records(h) + (size_t)(r & mask) * RING_RECORD, (size_t)first * RING_RECORD);
    if (n > first) memcpy(out + first * RING_RECORD, ring_records(h), (size_t)(n - first) * RING_RECORD);
    *read_ = w;
    __atomic_store_n(&h->read, w, __ATOMIC_RELEASE);
    return n;
}

#endif
