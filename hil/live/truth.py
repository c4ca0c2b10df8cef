"""`hil up`'s recorder of the plant truth: every joint's motion segments, copied from shared memory.

The joints' motion is exact piecewise segments, so the recorder needs every segment, not samples:
a thread copies the new ones from each joint's ring every `interval` s (20 wake-ups a second
instead of the thousand a 1 kHz sampler needs), and the true positions at the sample times are
evaluated after the run, as the simulator does (`hil.plant.positions_from_history`).
"""

from __future__ import annotations

import threading

import numpy as np

from hil.live.shmplant import HistoryLost, SharedPlant
from hil.plant import positions_from_history


class TruthRecorder:
    def __init__(self, plant: SharedPlant, interval: float = 0.05) -> None:
        self.plant = plant
        self.interval = interval
        self.error: str | None = None
        self.segments = 0
        self._chunks: list[list[np.ndarray]] = [[] for _ in range(plant.n)]
        self._next = [0] * plant.n
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="truth-recorder", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread and copy what is left."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()
        self._read_safely()

    def _run(self) -> None:
        while not self._stop.wait(self.interval) and self.error is None:
            self._read_safely()

    def _read_safely(self) -> None:
        if self.error is not None:
            return
        try:
            for i in range(self.plant.n):
                rows, self._next[i] = self.plant.history(i, self._next[i])
                if len(rows):
                    self._chunks[i].append(rows)
                    self.segments += len(rows)
        except HistoryLost as exc:
            self.error = f"truth recorder: {exc}"

    def positions(self, times: np.ndarray) -> np.ndarray | None:
        """(len(times), n) true positions; None if a joint never published its state."""
        if not all(self._chunks):
            return None
        return positions_from_history([np.concatenate(chunks) for chunks in self._chunks], times)
