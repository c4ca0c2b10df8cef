"""Discrete-event runtime: all nodes in one process, a virtual clock, the timing model as the bus.

Each step advances the clock to the earliest of: a frame ending on a medium, a node's wake-up. At
one instant, frames are delivered first (in medium order), then due timers fire (in node order),
then every idle medium starts its arbitration winner. Nothing depends on the wall clock or on hash
order, so a scenario and seed give bit-identical results.

A node is handed only the frames its acceptance filters pass (`Node.acceptance_filters`, as the live
runtime programs them into its bus): the joints ignore the other joints' traffic, most of the arm
bus. A node with filters is asked for them again after each frame it is handed (an SDO write that
remaps a PDO, or an NMT reset, changes them; a timer does not).
"""

from __future__ import annotations

import gc
import math
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import can

from hil.core.medium import Medium
from hil.core.node import Node

try:
    from hil.sim import _cengine
except ImportError:  # not built (a source tree without `pip install -e .`): the Python loop
    _cengine = None  # type: ignore[assignment]

_ANY = object()  # a filter without "extended": standard and extended frames alike


class _Filter:
    """A node's acceptance filters on one bus, as python-can matches them: a frame passes if for some
    filter (id & can_mask) == (can_id & can_mask) and, where the filter says, the id is extended or
    not. The usual case (exact 11-bit identifiers) is a set look-up."""

    __slots__ = ("given", "filters", "exact")

    def __init__(self, filters: list[dict]) -> None:
        self.given = filters
        self.filters = [(f["can_id"], f["can_mask"], f["extended"] if "extended" in f else _ANY) for f in filters]
        exact = all(mask == 0x7FF and ext is False for _, mask, ext in self.filters)
        self.exact = frozenset(cid & 0x7FF for cid, _, _ in self.filters) if exact else None

    def passes(self, frame: can.Message) -> bool:
        if self.exact is not None:
            return not frame.is_extended_id and frame.arbitration_id in self.exact
        fid, ext = frame.arbitration_id, frame.is_extended_id
        return any((cid ^ fid) & mask == 0 and (want is _ANY or want == ext) for cid, mask, want in self.filters)


class _Clock:
    """A simulation's now and events (the compiled loop's Clock where it is built)."""

    __slots__ = ("now", "events")


def _filter_of(node: Node, channel: str) -> _Filter | None:
    filters = node.acceptance_filters(channel)
    return None if filters is None else _Filter(filters)


class Simulation:
    def __init__(self, nodes: list[Node], media: list[Medium], t_start: float = 0.0,
                 t_end: float = math.inf, frame_hook: Callable[[can.Message, object], None] | None = None,
                 done: Callable[[], bool] | None = None, done_by: Node | None = None):
        self.nodes = list(nodes)
        self.media = {m.name: m for m in media}
        # now and events are kept in a clock that the compiled loop sets without an attribute store
        self._clock = _cengine.Clock() if _cengine is not None else _Clock()
        self.now = t_start
        self.t_end = t_end
        self.frame_hook = frame_hook
        self.done = done
        self.done_by = done_by  # a node whose next_wakeup() is inf whenever done() holds (None: none)
        self.compiled = True  # the compiled event loop where it is built; False: the Python one (its reference)
        self.subscribers: dict[str, list[Node]] = {name: [] for name in self.media}
        for node in self.nodes:
            for channel in node.channels:
                if channel not in self.media:
                    raise ValueError(f"node {node.name} is on bus {channel!r}, which does not exist")
                self.subscribers[channel].append(node)
        self.events = 0
        # per medium: [node index, node, its filter there, bus name] of each subscriber
        self._routes: list[list[list]] = []
        self._entries: list[list[list]] = []  # per node index: its entries in _routes

    @property
    def now(self) -> float:
        """The simulation's time: the step's while the loop runs."""
        return self._clock.now

    @now.setter
    def now(self, value: float) -> None:
        self._clock.now = value

    @property
    def events(self) -> int:
        """The steps taken so far."""
        return self._clock.events

    @events.setter
    def events(self, value: int) -> None:
        self._clock.events = value

    def _submit(self, node: Node, frames: list[can.Message]) -> None:
        for frame in frames:
            channel = frame.channel or node.channels[0]
            frame.channel = channel
            self.media[channel].submit(self.now, frame, node)

    def _refilter(self, index: int) -> None:
        """Ask node `index` again for its filters on each of its buses (after it handled something)."""
        node = self.nodes[index]
        for entry in self._entries[index]:
            filters = node.acceptance_filters(entry[3])
            accept = entry[2]
            if accept is not None and filters is accept.given:  # the node's same list: unchanged
                continue
            if filters is None or accept is None or filters != accept.given:
                entry[2] = None if filters is None else _Filter(filters)
            else:  # an equal new list: the same filter, and the node's list to compare with from now on
                accept.given = filters

    def run(self, until: float | None = None) -> None:
        """Run until `done()` holds and the buses are drained, or until `until` / t_end (`done`, a predicate
        without side effects, is asked only when the buses are drained; with `done_by`, a node whose
        next_wakeup() is inf whenever done() holds, the compiled loop asks it only when that node's
        next wake-up is inf too)."""
        t_stop = self.t_end if until is None else min(until, self.t_end)
        media = list(self.media.values())
        nodes = self.nodes
        if self.events == 0:
            for node in nodes:
                self._submit(node, node.start(self.now))
            for medium in media:
                medium.try_start(self.now)
        # built at every call: a caller may change nodes and subscribers between calls (a node leaves)
        index = {id(node): i for i, node in enumerate(nodes)}
        routes = self._routes = [[[index[id(node)], node, _filter_of(node, m.name), m.name]
                                  for node in self.subscribers[m.name] if id(node) in index] for m in media]
        self._entries = [[entry for route in routes for entry in route if entry[0] == i] for i in range(len(nodes))]
        wake = [node.next_wakeup() for node in nodes]  # a node's wake-up changes only when it handles something
        filtered = [any(entry[2] is not None for route in routes for entry in route if entry[0] == i)
                    for i in range(len(nodes))]
        with rare_collections():
            if _cengine is not None and self.compiled and type(self)._submit is Simulation._submit:
                # copies: a callback may change self.nodes or a route while the loop runs (as the Python
                # loop's snapshot and iterators allow); the entries themselves stay shared (_refilter)
                done_by = next((i for i, node in enumerate(nodes) if node is self.done_by), -1)
                _cengine.loop(self, media, [list(route) for route in routes], list(nodes), wake, filtered, t_stop,
                              self.done, self.frame_hook, done_by)
            else:
                self._loop_reference(media, routes, wake, filtered, t_stop)

    def _loop_reference(self, media: list[Medium], routes: list[list[list]], wake: list[float],
                        filtered: list[bool], t_stop: float) -> None:
        """The event loop in Python (hil/sim/_cengine.c is the same loop compiled)."""
        nodes = self.nodes
        refilter = self._refilter
        submit = self._submit
        hook = self.frame_hook
        done = self.done
        by_medium = list(zip(media, routes))
        timed = list(enumerate(nodes))
        t_node = min(wake) if wake else math.inf
        pair = media if len(media) == 2 else None  # the usual arm + sensor buses: no list per step
        while True:
            if pair is not None:
                t_bus, t_other = pair[0].next_event(), pair[1].next_event()
                if t_other < t_bus:
                    t_bus = t_other
            else:
                t_bus = min([m.next_event() for m in media]) if media else math.inf
            t = t_bus if t_bus < t_node else t_node
            if t == math.inf or t > t_stop:
                if t_stop != math.inf:
                    self.now = t_stop
                return
            if done is not None and all(m.idle and m.queued == 0 for m in media) and done():  # (done: a predicate)
                return
            self.now = t
            self.events += 1
            changed = False
            if t_bus <= t:
                for medium, route in by_medium:
                    delivered = medium.finish(t)
                    if delivered is None:
                        continue
                    frame, sender = delivered
                    if hook is not None:
                        hook(frame, sender)
                    fid = -1 if frame.is_extended_id else frame.arbitration_id  # for the exact filters
                    for entry in route:
                        i, node, accept = entry[0], entry[1], entry[2]
                        if node is sender:
                            continue
                        if accept is not None:
                            exact = accept.exact
                            if (fid not in exact) if exact is not None else not accept.passes(frame):
                                continue
                        out = node.on_frame(t, frame)
                        if out:
                            submit(node, out)
                        wake[i] = node.next_wakeup()
                        changed = True
                        if filtered[i]:
                            refilter(i)
            if t_node <= t:
                for i, node in timed:
                    if wake[i] <= t:
                        out = node.on_timer(t)
                        if out:
                            submit(node, out)
                        wake[i] = node.next_wakeup()
                changed = True
            if changed:
                t_node = min(wake)
            for medium in media:
                medium.try_start(t)


# the garbage collector's thresholds while a simulation loop runs (Python's: 700, 10, 10)
LOOP_GC_THRESHOLDS = (100_000, 50, 1000)


class _Loops:
    lock = threading.Lock()
    running = 0  # loops running in this process
    saved: tuple[int, ...] = (700, 10, 10)  # the thresholds before the first


@contextmanager
def rare_collections() -> Iterator[None]:
    """Collect garbage about 140 times less often while a loop runs. The loop's garbage (frames,
    tuples, floats) has no cycles: reference counting frees it. What the run keeps (the log's
    choices, the plant's segments), and what earlier runs' results kept in the process, were being
    traversed again at every collection of the older generations: with a sweep's results alive, a
    third to a half of a run's time (docs/simulation.md). Collections still happen (cycles a node
    makes are still freed), and the thresholds come back when the last loop in the process ends."""
    with _Loops.lock:
        if _Loops.running == 0:
            _Loops.saved = gc.get_threshold()
            gc.set_threshold(*LOOP_GC_THRESHOLDS)
        _Loops.running += 1
    try:
        yield
    finally:
        with _Loops.lock:
            _Loops.running -= 1
            if _Loops.running == 0:
                gc.set_threshold(*_Loops.saved)


def collect_leftovers() -> None:
    """Collect the youngest generation now, before a run builds its nodes: what the last run left
    in reference cycles (its nodes, media and engine refer to one another) is freed while little
    else is young. Left to the loop's threshold, it piled up over a few runs and was freed by a
    collection in the middle of one, which had to traverse every young object that run still held:
    180 runs one after the other took 5% more CPU (median of 10 paired runs, docs/simulation.md) and
    143 MiB at their peak instead of 114."""
    gc.collect(0)


def collect_rarely() -> None:
    """The loop's thresholds for the rest of this process: for a process that only runs simulations
    (a sweep's worker). Each run's loops leave them as they are, so no run ends with a collection
    of the young objects it left (at Python's threshold, the first allocation after a loop collected
    them: 4% of `hil paper`'s runs)."""
    with _Loops.lock:
        if _Loops.running == 0:
            gc.set_threshold(*LOOP_GC_THRESHOLDS)
        else:  # inside a loop: the thresholds it restores
            _Loops.saved = LOOP_GC_THRESHOLDS

