"""The plant-state store in shared memory: the live counterpart of hil.core.plant.PlantState.

Each joint process appends its joint's motion segments (t0, q0, v0, target, accel) to its own ring
in the block whenever they change. The sensor process reads every joint's latest segment; `hil up`'s
recorder copies the new ones every few tens of milliseconds, so that the true positions at every
sample time are evaluated after the run from the whole history, exactly as in the simulator
(`positions_from_history`), instead of sampling the block a thousand times a second.

One writer per ring: an entry is written before the ring's count is raised, and a reader that copied
an entry checks, by reading the count again, that the writer has not come round to it meanwhile.
This relies on another process seeing the writer's stores in program order, as x86 guarantees.
Times are seconds since the run's epoch, the same clock as the nodes'.
"""

from __future__ import annotations

from multiprocessing import resource_tracker, shared_memory

import numpy as np

from hil.core.plant import Segment, motion_at

RING = 4096  # segments per joint: a joint changes at most once per command it gets (1200/s at most)
COLS = 5  # t0, q0, v0, target, accel


class HistoryLost(RuntimeError):
    """The recorder fell more than a ring behind a joint: segments were overwritten unread."""


def _attach(name: str) -> shared_memory.SharedMemory:
    """Open an existing block without registering it with a resource tracker: the creator owns (and
    unlinks) it, and registering would start a tracker process in every joint and the sensor."""
    try:
        return shared_memory.SharedMemory(name=name, track=False)  # Python 3.13+
    except TypeError:
        pass
    register = resource_tracker.register
    resource_tracker.register = lambda *args, **kwargs: None  # Python 3.10-3.12: no `track` argument
    try:
        return shared_memory.SharedMemory(name=name)
    finally:
        resource_tracker.register = register


class SharedPlant:
    def __init__(self, name: str, n: int = 7, create: bool = False) -> None:
        self.n = n
        size = (n + n * RING * COLS) * 8
        self.shm = shared_memory.SharedMemory(name=name, create=True, size=size) if create else _attach(name)
        block = np.ndarray((n + n * RING * COLS,), dtype=np.float64, buffer=self.shm.buf)
        self.counts = block[:n]  # segments each joint has published (float64: exact up to 2**53)
        self.ring = block[n:].reshape(n, RING, COLS)
        if create:
            block[:] = 0.0
        self.creator = create

    def publish(self, index: int, segment: Segment) -> None:
        count = int(self.counts[index])
        self.ring[index, count % RING] = (segment.t0, segment.q0, segment.v0, segment.target, segment.accel)
        self.counts[index] = count + 1

    def published(self) -> bool:
        """True once every joint has written its first segment."""
        return bool(np.all(self.counts >= 1))

    def latest(self) -> list[list[float]]:
        """Every joint's current segment, as [t0, q0, v0, target, accel] (plain floats: the sensor
        reads them at every sample)."""
        while True:
            counts = self.counts.tolist()
            if 0.0 in counts:
                missing = ", ".join(str(i + 1) for i, c in enumerate(counts) if c == 0.0)
                raise RuntimeError(f"joint(s) {missing} have published no state")
            rows = [self.ring[i, (int(c) - 1) % RING].tolist() for i, c in enumerate(counts)]
            if all(now - c < RING - 1 for c, now in zip(counts, self.counts.tolist())):
                return rows

    @property
    def segments(self) -> list[Segment]:
        return [Segment(*row) for row in self.latest()]

    def positions(self, t: float) -> np.ndarray:
        """True joint positions at t (each joint's current segment; at its start if it began after t)."""
        return np.array([motion_at(*row, max(t, row[0]))[0] for row in self.latest()])

    def history(self, index: int, start: int) -> tuple[np.ndarray, int]:
        """(segments `start` up to now, the count to start from next time) of one joint."""
        count = int(self.counts[index])
        if count - start > RING - 1:
            raise HistoryLost(f"joint {index + 1}: {count - start} segments since the last read, "
                              f"more than the {RING - 1} the ring keeps")
        rows = self.ring[index, np.arange(start, count) % RING]
        if int(self.counts[index]) - start > RING - 1:
            raise HistoryLost(f"joint {index + 1}: segments overwritten while they were read")
        return rows, count

    def close(self) -> None:
        del self.counts, self.ring
        self.shm.close()
        if self.creator:
            self.shm.unlink()
