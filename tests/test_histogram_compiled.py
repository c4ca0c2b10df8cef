"""The compiled histogram (hil/results/_chist.c) against percentiles.py's definition of its bins,
and the bus loop's statistics: the timing errors added in C where the histogram's add is the
compiled one, through Python otherwise; the wake-ups' lateness handed to the wake advance in
batches, its value read again after each."""

from __future__ import annotations

import math
import socket
import time

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hil.core.medium import Medium
from hil.results import _chist
from hil.results.percentiles import _BINS, LINEAR_US, TOP_US, Histogram, bin_of

seconds = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                    st.floats(-1e-3, 2e-3), st.floats(0.0, 1e4),
                    st.sampled_from([0.0, -0.0, 1e-6, LINEAR_US * 1e-6, math.nextafter(LINEAR_US * 1e-6, 0.0),
                                     TOP_US * 1e-6, math.nextafter(TOP_US * 1e-6, 0.0), 5e-324]))


def test_the_compiled_bins_are_as_many_as_the_definition_has():
    assert _chist.BINS == _BINS and len(Histogram().counts) == _BINS


@given(seconds)
def test_a_sample_goes_in_the_bin_the_definition_says(x):
    assert _chist.bin_of(x) == bin_of(x)


@given(st.lists(seconds, max_size=50))
def test_the_histogram_keeps_what_adding_one_by_one_in_python_keeps(xs):
    h = Histogram()
    counts, total, low, high = [0] * _BINS, 0.0, math.inf, -math.inf
    for x in xs:
        h.add(x)
        counts[bin_of(x)] += 1
        total += x
        low = x if x < low else low
        high = x if x > high else high
    assert h.counts == counts and h.n == len(h) == len(xs)
    assert (h.total == total or (math.isnan(h.total) and math.isnan(total))) and h.min == low and h.max == high


class Replaced(Histogram):
    __slots__ = ("seen",)

    def __init__(self):
        self.seen = []

    def add(self, seconds):
        self.seen.append(seconds)
        super().add(seconds)


class Server:
    window = None


class Advance:
    value = 0.0

    def __init__(self):
        self.late = []

    def record_many(self, late):
        self.late += late


def test_the_bus_loop_adds_in_c_to_a_histogram_and_through_python_to_one_whose_add_is_replaced():
    """A frame delivered by serve: its timing error goes in either way; a subclass that replaces
    add sees it."""
    for errors in (Histogram(), Replaced()):
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        medium = Medium("arm", 1e6)
        medium.submit(0.0, can.Message(arbitration_id=0x100, data=b"x"), "other")
        medium.try_start(time.monotonic() - 1.0)  # on the wire, ended a second ago
        medium.serve(Server(), math.inf, listener.fileno(), [], [], {}, 1 << 16, 64, 1e-3, Advance(), errors, 0.0, 0.01)
        listener.close()
        assert errors.n == 1 and 0.9 < errors.max < 60.0
        if isinstance(errors, Replaced):
            assert errors.seen == [errors.max]


class Recording:
    """A wake advance with record() only: serve calls it once a wake-up."""
    value = 0.0

    def __init__(self):
        self.late = []

    def record(self, late):
        self.late.append(late)


class Poisoning(Advance):
    """Its value turns NaN once it has been handed lateness: serve reads it again and refuses it."""

    def record_many(self, late):
        super().record_many(late)
        self.value = math.nan


def serve_one_frame_end(advance, slice=0.05):
    """serve while a frame is on the wire for the next 2-3 ms (20 kbit/s): the loop sleeps to its
    end (one wake-up measured)."""
    listener, peer = socket.socketpair()  # (never readable: no client to accept)
    medium = Medium("arm", 20e3)
    medium.submit(0.0, can.Message(arbitration_id=0x100, data=b"x"), "other")
    medium.try_start(time.monotonic())
    try:
        return medium.serve(Server(), math.inf, listener.fileno(), [], [], {}, 1 << 16, 64, 1e-3, advance,
                            Histogram(), 0.0, slice)
    finally:
        listener.close()
        peer.close()


@pytest.mark.parametrize("kind", [Advance, Recording])
def test_the_wake_up_before_a_frame_end_is_handed_to_the_wake_advance(kind):
    advance = kind()
    serve_one_frame_end(advance)
    assert len(advance.late) == 1 and all(isinstance(x, float) for x in advance.late)


def test_the_wake_advance_is_read_again_after_it_was_handed_lateness():
    advance = Poisoning()
    with pytest.raises(ValueError, match="wake_advance.value must be finite, got nan"):
        serve_one_frame_end(advance)
    assert len(advance.late) == 1


def test_with_events_to_hand_back_the_wake_advance_s_error_comes_last_among_them(listener):
    """A client waiting to be accepted (an event) and a wake advance that refuses what it was handed:
    serve returns the event and then the error, so that nothing taken from the clients is lost."""
    medium = Medium("arm", 20e3)
    medium.submit(0.0, can.Message(arbitration_id=0x100, data=b"x"), "other")
    medium.try_start(time.monotonic())
    events, *_ = medium.serve(Server(), math.inf, listener.fileno(), [], [], {}, 1 << 16, 64, 1e-3,
                              Poisoning(), Histogram(), 0.0, 0.05)
    assert [kind for kind, _, _ in events] == ["accept", "error"]
    assert isinstance(events[-1][2], ValueError) and "must be finite" in str(events[-1][2])
