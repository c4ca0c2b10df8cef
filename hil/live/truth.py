"""`hil up`'s recorder of the plant truth: every joint's motion segments, copied from shared memory.

The joints' motion is exact piecewise segments, so the recorder needs every segment, not samples:
a thread copies the new ones from each joint's ring every `interval` s (20 wake-ups a second
instead of the thousand a 1 kHz sampler needs), and the true positions at the sample times are
evaluated from them as the simulator does (`hil.core.plant.positions_from_history`).

Given `on_samples` (what `hil up` does), the recorder evaluates the truth as the run goes and keeps
only the segments it still needs: the sample times older than `margin` s (a joint may publish a
segment that starts up to a second in the past: the bus time of a frame it read late) are final;
they go to `on_samples(times, positions)` (a `TruthAccumulator`, which keeps the RMSD's sums), and
the segments before the one in force at the last of them are dropped. A run of any length so takes
the same memory: at 1200 msg/s the segments alone are 48 KB/s, 170 MB an hour. Without it, every
segment is kept and `positions(times)` evaluates them after the run.
"""

from __future__ import annotations

import math
import threading

import numpy as np

from hil.core.plant import positions_from_history, segment_positions
from hil.live.shmplant import HistoryLost, SharedPlant
from hil.results.metrics import rmsd, truth_series


class TruthRecorder:
    def __init__(self, plant: SharedPlant, interval: float = 0.05, sample_period: float | None = None,
                 on_samples=None, clock=None, margin: float = 1.5, batch: float = 0.5) -> None:
        """Streaming (see the module's doc) with `on_samples`, `sample_period` and `clock` (the run's
        time now, the joints' clock); samples are handed over `batch` s at a time."""
        self.plant = plant
        self.interval = interval
        self.error: str | None = None
        self.segments = 0
        self._chunks: list[list[np.ndarray]] = [[] for _ in range(plant.n)]
        self._next = [0] * plant.n
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="truth-recorder", daemon=True)
        self.sample_period = sample_period
        self.on_samples = on_samples
        self.clock = clock
        self.margin = margin
        self.batch = batch
        self.samples = 0  # sample times handed to on_samples so far
        self._carry = [-math.inf] * plant.n  # running maximum of the start times of dropped segments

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
            if self.on_samples is not None:
                final = self.clock() - self.margin
                if final - self.samples * self.sample_period >= self.batch:
                    self._evaluate_safely(final)

    def finish(self, end: float) -> None:
        """After `stop()`: hand over the samples up to `end` (the grid `hil.results.metrics.sample_times(end)`)."""
        if self.on_samples is not None and self.error is None:
            self._evaluate_safely(end)

    def _evaluate_safely(self, until: float) -> None:
        """`_evaluate`, its failure kept as the recorder's named error (the run's metrics say it), not
        a traceback from a thread."""
        try:
            self._evaluate(until)
        except Exception as exc:  # noqa: BLE001 - any failure of the truth must reach the metrics
            self.error = f"truth recorder: evaluating the true state failed: {exc!r}"

    def _evaluate(self, until: float) -> None:
        """The sample times k * period < `until` not yet handed over, with the true positions there;
        then drop the segments no later sample needs."""
        period = self.sample_period
        k1 = max(0, math.ceil(until / period - 1e-9))
        if k1 <= self.samples or not all(self._chunks):
            return  # nothing new, or a joint has published nothing yet
        times = period * np.arange(self.samples, k1)
        positions = np.empty((len(times), self.plant.n))
        for i, chunks in enumerate(self._chunks):
            rows = np.concatenate(chunks) if len(chunks) > 1 else chunks[0]
            t0, q0, v0, target, accel = rows.T
            # as positions_from_history: the last segment started by then, on the running maximum of t0
            # (with that of the segments already dropped)
            runmax = np.maximum.accumulate(np.concatenate(([self._carry[i]], t0)))[1:]
            k = np.maximum(np.searchsorted(runmax, times, side="right") - 1, 0)
            positions[:, i] = segment_positions(times - t0[k], q0[k], v0[k], target[k], accel[k])
            keep = int(k[-1])  # the segment in force at the last time: later times need it and what follows
            if keep > 0:
                self._carry[i] = float(runmax[keep - 1])
            self._chunks[i] = [rows[keep:]]
        self.samples = k1
        self.on_samples(times, positions)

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
        """(len(times), n) true positions; None if a joint never published its state (not streaming)."""
        if not all(self._chunks):
            return None
        return positions_from_history([np.concatenate(chunks) for chunks in self._chunks], times)


class TruthAccumulator:
    """The RMSDs of `hil.results.metrics.rmsd` from the truth handed over in parts (`add(times, positions)`),
    without keeping the series, so that a run of any length takes the same memory: each part's
    RMSDs (hil.results.metrics.rmsd itself) are kept as sums of squares weighted by their samples, each over
    all the part's samples except `rmsd_settled`, over those at or after `settle`."""

    def __init__(self, arm, task, world, settle: float = 0.0) -> None:
        self.arm, self.task, self.world, self.settle = arm, task, world, settle
        self.n = 0
        self._sums: dict[str, list] = {}  # key -> [sum of value^2 * samples, samples]
        self._fixed: dict = {}  # the unit, settled_from_s

    def add(self, times: np.ndarray, positions: np.ndarray) -> None:
        rec = truth_series(self.arm, self.task, self.world, times, positions)
        n, settled = len(times), int(np.sum(rec["t"] >= self.settle))
        self.n += n
        for key, value in rmsd(self.task, rec, self.settle).items():
            if isinstance(value, str) or key == "settled_from_s":
                self._fixed[key] = value
                continue
            total = self._sums.setdefault(key, [0.0, 0])
            weight = settled if key == "rmsd_settled" else n
            if weight:  # (a part whose RMSD is NaN or infinite makes the whole one so, as over the series)
                total[0] += value * value * weight
                total[1] += weight

    def rmsd(self) -> dict:
        """What `hil.results.metrics.rmsd(task, series, settle)` gives for the whole series."""
        if not self.n:  # no truth: what the empty series gives
            empty = truth_series(self.arm, self.task, self.world, np.zeros(0), np.zeros((0, self.arm.n)))
            return rmsd(self.task, empty, self.settle)
        out = dict(self._fixed)
        for key, (total, weight) in self._sums.items():
            out[key] = math.sqrt(total / weight) if weight else math.nan
        return out
