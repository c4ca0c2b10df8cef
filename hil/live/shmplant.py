"""The plant-state store in shared memory: the live counterpart of hil.plant.PlantState.

Each joint process writes its own joint's motion segment (t0, q0, v0, target, accel) whenever it
changes; the sensor process and the supervisor's recorder read all of them. One writer per row, so a
sequence counter per row (a seqlock) is enough: the writer makes it odd, writes, makes it even; a
reader retries until it sees the same even value before and after its copy.
Times are seconds since the run's epoch, the same clock as the nodes'.
"""

from __future__ import annotations

from multiprocessing import resource_tracker, shared_memory

import numpy as np

from hil.plant import Segment

COLS = 6  # seq, t0, q0, v0, target, accel


def _attach(name: str) -> shared_memory.SharedMemory:
    """Open an existing block without registering it with a resource tracker: the creator owns (and
    unlinks) it, and registering would start a tracker process in every joint and the sensor."""
    try:
        return shared_memory.SharedMemory(name=name, track=False)  # Python 3.13+
    except TypeError:
        pass
    register = resource_tracker.register
    resource_tracker.register = lambda *args, **kwargs: None  # Python 3.11, 3.12: no `track` argument
    try:
        return shared_memory.SharedMemory(name=name)
    finally:
        resource_tracker.register = register


class SharedPlant:
    def __init__(self, name: str, n: int = 7, create: bool = False) -> None:
        self.n = n
        size = n * COLS * 8
        self.shm = shared_memory.SharedMemory(name=name, create=True, size=size) if create else _attach(name)
        self.rows = np.ndarray((n, COLS), dtype=np.float64, buffer=self.shm.buf)
        if create:
            self.rows[:] = 0.0
            self.rows[:, 5] = 1.0
        self.creator = create

    def publish(self, index: int, segment: Segment) -> None:
        row = self.rows[index]
        row[0] += 1.0  # odd: writing
        row[1:6] = (segment.t0, segment.q0, segment.v0, segment.target, segment.accel)
        row[0] += 1.0  # even: consistent

    def segment(self, index: int) -> Segment:
        row = self.rows[index]
        while True:
            seq = row[0]
            values = row[1:6].copy()
            if seq == row[0] and int(seq) % 2 == 0:
                return Segment(*values)

    def snapshot(self) -> np.ndarray:
        """(n, 5) copy of every row's segment (t0, q0, v0, target, accel), each row consistent: the
        cheap way to record the truth (evaluate it later with hil.plant.segment_positions)."""
        while True:
            rows = self.rows.copy()
            seq = rows[:, 0]
            if np.array_equal(seq, self.rows[:, 0]) and not np.any(seq % 2):
                return rows[:, 1:]

    @property
    def segments(self) -> list[Segment]:
        return [self.segment(i) for i in range(self.n)]

    def published(self) -> bool:
        """True once every joint has written its row at least once."""
        return bool(np.all(self.rows[:, 0] >= 2))

    def state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        q = np.empty(self.n)
        v = np.empty(self.n)
        for i in range(self.n):
            seg = self.segment(i)
            q[i], v[i] = seg.at(max(t, seg.t0))
        return q, v

    def positions(self, t: float) -> np.ndarray:
        return self.state(t)[0]

    def close(self) -> None:
        del self.rows
        self.shm.close()
        if self.creator:
            self.shm.unlink()
