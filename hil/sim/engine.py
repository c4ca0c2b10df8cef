"""Discrete-event runtime: all nodes in one process, a virtual clock, the timing model as the bus.

Each step advances the clock to the earliest of: a frame ending on a medium, a node's wake-up. At
one instant, frames are delivered first (in medium order), then due timers fire (in node order),
then every idle medium starts its arbitration winner. Nothing depends on the wall clock or on hash
order, so a scenario and seed give bit-identical results.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import can

from hil.core.medium import Medium
from hil.core.node import Node


class Simulation:
    def __init__(self, nodes: list[Node], media: list[Medium], t_start: float = 0.0,
                 t_end: float = math.inf, frame_hook: Callable[[can.Message, object], None] | None = None,
                 done: Callable[[], bool] | None = None):
        self.nodes = list(nodes)
        self.media = {m.name: m for m in media}
        self.now = t_start
        self.t_end = t_end
        self.frame_hook = frame_hook
        self.done = done
        self.subscribers: dict[str, list[Node]] = {name: [] for name in self.media}
        for node in self.nodes:
            for channel in node.channels:
                if channel not in self.media:
                    raise ValueError(f"node {node.name} is on bus {channel!r}, which does not exist")
                self.subscribers[channel].append(node)
        self.events = 0

    def _submit(self, node: Node, frames: list[can.Message]) -> None:
        for frame in frames:
            channel = frame.channel or node.channels[0]
            frame.channel = channel
            self.media[channel].submit(self.now, frame, node)

    def run(self, until: float | None = None) -> None:
        """Run until `done()` holds and the buses are drained, or until `until` / t_end."""
        t_stop = self.t_end if until is None else min(until, self.t_end)
        media = list(self.media.values())
        nodes = self.nodes
        if self.events == 0:
            for node in nodes:
                self._submit(node, node.start(self.now))
            for medium in media:
                medium.try_start(self.now)
        # a node's wake-up time changes only when the node itself handles something
        wake = {node: node.next_wakeup() for node in nodes}
        while True:
            t_bus = min(m.next_event() for m in media)
            t_node = min(wake.values()) if wake else math.inf
            t = min(t_bus, t_node)
            if t == math.inf or t > t_stop:
                if t_stop != math.inf:
                    self.now = t_stop
                return
            if self.done is not None and self.done() and all(m.idle and m.queued == 0 for m in media):
                return
            self.now = t
            self.events += 1
            if t_bus <= t:
                for medium in media:
                    delivered = medium.finish(t)
                    if delivered is None:
                        continue
                    frame, sender = delivered
                    if self.frame_hook is not None:
                        self.frame_hook(frame, sender)
                    for node in self.subscribers[medium.name]:
                        if node is not sender and node in wake:
                            self._submit(node, node.on_frame(t, frame))
                            wake[node] = node.next_wakeup()
            if t_node <= t:
                for node in nodes:
                    if wake[node] <= t:
                        self._submit(node, node.on_timer(t))
                        wake[node] = node.next_wakeup()
            for medium in media:
                medium.try_start(t)
