"""Percentiles of durations, {"p50", "p99", "max"} in us, as every runtime reports them (the bus's
timing error, the runners' lateness and CPU per wake-up, a replay's send lateness).

The bus process times every frame it delivers and the runners every wake-up and frame: kept as
lists, those grow by thousands of numbers a second (an hour at 1200 msg/s is tens of millions), and
their percentiles, recomputed over the whole list at every `hil bus --report`, take longer as the
run goes on. A `Histogram` takes a sample in constant time and memory: 1 us bins up to 1 ms, then
bins 1 % wide up to 1000 s (about 2 400 counters in all); the minimum, maximum, count and mean are
exact, the percentiles exact to a bin (1 us below 1 ms, 1 % above). `percentiles_us` gives the
same summary, exact, of a list that stays short (a replay's).
"""

from __future__ import annotations

import math

import numpy as np

from hil.results import _chist

LINEAR_US = _chist.LINEAR_US  # 1 us bins below this (1000)
STEP = _chist.STEP  # then each bin 1 % wider than the last (1.01)
_LOG_STEP = math.log(STEP)
TOP_US = _chist.TOP_US  # 1000 s: everything above goes in the last bin
_BINS = LINEAR_US + int(math.log(TOP_US / LINEAR_US) / _LOG_STEP) + 2


class Histogram(_chist.Histogram):
    """Durations in seconds (negative ones are counted in the first bin; `min` keeps their value).

    `add` (also `append`, where a list of samples was), `counts`, `n`, `total`, `min`, `max` and
    `len()` are the compiled base's (hil/results/_chist.c): the bus process's compiled loop adds a
    sample per frame without a Python call; the bins are `bin_of`'s."""

    __slots__ = ()

    def percentile_us(self, q: float) -> float:
        """The `q` th percentile (0-100) in us: the middle of its bin, within [min, max]."""
        if not self.n:
            return 0.0
        rank = q / 100.0 * self.n
        seen = 0
        for index, count in enumerate(self.counts):  # noqa: B007 - index is read after the loop
            seen += count
            if count and seen >= rank:
                break
        if index < LINEAR_US:
            value = index + 0.5
        else:
            low = LINEAR_US * STEP ** (index - LINEAR_US)
            value = low * math.sqrt(STEP)
        return min(max(value, self.min * 1e6), self.max * 1e6)

    def summary_us(self) -> dict[str, float]:
        """{"p50", "p99", "max"} in us, as the runtimes report them (zeros when empty)."""
        if not self.n:
            return {"p50": 0.0, "p99": 0.0, "max": 0.0}
        return {"p50": self.percentile_us(50), "p99": self.percentile_us(99), "max": self.max * 1e6}


def bin_of(seconds: float) -> int:
    """The bin a sample goes in, as defined here (the compiled histogram's: tests/test_histogram_compiled.py)."""
    us = seconds * 1e6
    if us < LINEAR_US:
        return int(us) if us > 0.0 else 0
    if us < TOP_US:
        return LINEAR_US + int(math.log(us / LINEAR_US) / _LOG_STEP)
    return _BINS - 1


def percentiles_us(values_s: list[float]) -> dict[str, float | None]:
    """{"p50", "p99", "max"} in us of the absolute values of `values_s` (s), exact (None when empty)."""
    if not values_s:
        return {"p50": None, "p99": None, "max": None}
    us = np.abs(np.array(values_s)) * 1e6
    return {"p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99)), "max": float(us.max())}
