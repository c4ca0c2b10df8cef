"""The simulator hands a node only the frames its acceptance filters pass, as a CAN controller (and
the live runtime) would, and asks it again after each frame it is handed."""

from __future__ import annotations

import math

import can
import pytest

from hil.core.medium import Medium
from hil.core.node import Node
from hil.sim.engine import Simulation


class Talker(Node):
    """Sends the given (time, id, extended) frames on bus "a"."""

    name = "talker"
    channels = ("a",)

    def __init__(self, frames):
        super().__init__()
        self.frames = sorted(frames)

    def next_wakeup(self) -> float:
        return self.frames[0][0] if self.frames else math.inf

    def on_timer(self, now):
        out = []
        while self.frames and self.frames[0][0] <= now:
            _, fid, ext = self.frames.pop(0)
            out.append(can.Message(arbitration_id=fid, is_extended_id=ext, data=b"\x01", channel="a"))
        return out


class Listener(Node):
    """Records what it is handed; its filters are `filters` (None: everything); on frame 0x100 it
    switches them to `then`."""

    channels = ("a",)

    def __init__(self, name, filters, then=None):
        super().__init__()
        self.name, self.filters, self.then, self.seen = name, filters, then, []

    def acceptance_filters(self, channel):
        return self.filters

    def on_frame(self, now, frame):
        self.seen.append((frame.arbitration_id, frame.is_extended_id))
        if frame.arbitration_id == 0x100 and self.then is not None:
            self.filters = self.then
        return []


def _run(frames, *listeners):
    sim = Simulation([Talker(frames), *listeners], [Medium("a", 1e6)])
    sim.run()
    return [x.seen for x in listeners]


def test_exact_filters_pass_only_their_identifiers_and_standard_frames():
    frames = [(0.001 * k, fid, ext) for k, (fid, ext) in enumerate(
        [(0x181, False), (0x100, False), (0x181, True), (0x182, False), (0x181, False)])]
    exact, everything = _run(frames, Listener("exact", [{"can_id": 0x181, "can_mask": 0x7FF, "extended": False}]),
                             Listener("all", None))
    assert exact == [(0x181, False), (0x181, False)]
    assert everything == [(fid, ext) for _, fid, ext in frames]


@pytest.mark.parametrize("filters", [
    [{"can_id": 0x700, "can_mask": 0x780}],
    [{"can_id": 0x700, "can_mask": 0x780, "extended": False}],
    [{"can_id": 0x705, "can_mask": 0x1FFFFFFF, "extended": True}, {"can_id": 0x080, "can_mask": 0x7FF}],
    [{"can_id": 0x181, "can_mask": 0x7FF, "extended": False}, {"can_id": 0x0, "can_mask": 0x0, "extended": True}],
])
def test_filters_match_as_python_cans_own(filters):
    ids = [(0x701, False), (0x77F, False), (0x7FF, False), (0x601, False), (0x705, True), (0x080, False),
           (0x080, True), (0x181, False), (0x181, True), (0x100, False)]
    frames = [(0.001 * k, fid, ext) for k, (fid, ext) in enumerate(ids)]
    (seen,) = _run(frames, Listener("masked", filters))
    with can.Bus(interface="virtual", channel="test-engine-filters") as bus:  # in-process, no socket
        bus.set_filters(filters)
        want = [(fid, ext) for fid, ext in ids
                if bus._matches_filters(can.Message(arbitration_id=fid, is_extended_id=ext))]
    assert seen == want and 0 < len(want) < len(ids)


def test_filters_are_asked_again_after_a_frame():
    frames = [(0.001 * k, fid, False) for k, fid in enumerate([0x200, 0x100, 0x200, 0x100])]
    (seen,) = _run(frames, Listener("switch", [{"can_id": 0x100, "can_mask": 0x7FF, "extended": False}],
                                    then=[{"can_id": 0x200, "can_mask": 0x7FF, "extended": False}]))
    assert seen == [(0x100, False), (0x200, False)]


def test_an_equal_new_filter_list_keeps_the_identity_check():
    """A node that makes its (unchanged) filters anew, as a joint does after an NMT reset, is asked,
    compared once, and from then on recognised by its list alone."""

    class Remaker(Listener):
        def acceptance_filters(self, channel):
            return [dict(f) for f in self.filters] if self.remake else self.filters

    node = Remaker("r", [{"can_id": 0x100, "can_mask": 0x7FF, "extended": False}])
    node.remake = False
    sim = Simulation([Talker([(0.0, 0x100, False)]), node], [Medium("a", 1e6)])
    sim.run()
    entry = sim._entries[1][0]
    first = entry[2]
    node.remake = True
    fresh = node.acceptance_filters("a")
    node.acceptance_filters = lambda channel: fresh
    sim._refilter(1)
    assert entry[2] is first and first.given is fresh
