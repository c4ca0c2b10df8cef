"""The clocks a run's records are stamped with, in one place for both runtimes.

A log's time is in ns: since the start of the simulation in the simulator, UNIX time in the live
runtime (python-can's frame timestamps are on the wall clock, the processes' own time is
CLOCK_MONOTONIC). Both write task time 0 in the log's time (its metadata's `task_time_zero_ns`)."""

from __future__ import annotations

import time
from collections.abc import Callable


def wall_clock_offset() -> float:
    """UNIX time minus CLOCK_MONOTONIC, now, in s: add it to a monotonic time to get the wall-clock
    time python-can stamps frames with."""
    return time.time() - time.monotonic()


def task_time_to_ns(zero_s: float) -> Callable[[float], int]:
    """Task time (s) to a log's time in integer ns, task time 0 being `zero_s` s on the log's clock."""

    def to_ns(t: float) -> int:
        return int(round((zero_s + t) * 1e9))

    return to_ns
