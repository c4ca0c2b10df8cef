"""The sans-IO node interface every emulated device and the master implement.

A node is given frames and the time, and returns the frames it wants to send (each tagged with the
bus it goes on, in ``can.Message.channel``) and when it next wants to be woken. It opens no socket
and reads no clock: a runtime owns both. The simulator drives nodes in virtual time; the live runtime
drives the same nodes from python-can buses and the wall clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import can


@dataclass(slots=True)  # (slots: the compiled steady paths count in them directly, hil/_cnode.h)
class NodeStats:
    rx: int = 0
    tx: int = 0
    unknown: int = 0  # frames with an identifier the node does not know
    malformed: int = 0  # frames with a known identifier that could not be decoded
    errors: list[str] = field(default_factory=list)  # first few malformed-frame messages

    def bad_frame(self, error: Exception) -> None:
        self.malformed += 1
        if len(self.errors) < 10:
            self.errors.append(str(error))


def own_methods(node: Node, cls: type) -> bool:
    """Whether `node`'s on_frame, on_timer and next_wakeup are `cls`'s own: only then may its steady
    state stand for them (a subclass that overrides one is called through its methods)."""
    kind = type(node)
    return all(getattr(kind, name) is getattr(cls, name) for name in ("on_frame", "on_timer", "next_wakeup"))


class Node:
    """Base class: override `start`, `on_frame`, `on_timer`, `next_wakeup`."""

    name: str = "node"
    channels: tuple[str, ...] = ()
    # The node's compiled steady state, or None: an object whose `frame(node, now, frame)`,
    # `timer(node, now)` and `wakeup(node)` return what `on_frame`, `on_timer` and `next_wakeup`
    # would, or None (having changed nothing) where the node's method must answer. A runtime may
    # call them first, without the Python method in between; the node's methods call them too.
    # A frame the steady state answers leaves the node's acceptance filters as they were (a runtime
    # need not ask for them again), and a frame or timer it answers leaves `steady` itself as it was
    # (a runtime may ask the same object for the wake-up that follows). Read it afresh at every other
    # call: a node may replace it from its own methods (a joint's new PDO mapping).
    steady: Any = None

    def __init__(self) -> None:
        self.stats = NodeStats()

    def start(self, now: float) -> list[can.Message]:
        return []

    def on_frame(self, now: float, frame: can.Message) -> list[can.Message]:
        """A frame received; `now` is its end-of-frame time on the bus (the time a runtime knows)."""
        return []

    def on_timer(self, now: float) -> list[can.Message]:
        return []

    def next_wakeup(self) -> float:
        return math.inf

    def acceptance_filters(self, channel: str) -> list[dict] | None:
        """python-can filters for the frames this node needs on `channel` (None: all frames).

        Plain data, no I/O: a runtime may program them into the controller (or the emulated bus)
        so that a node is not woken for traffic it ignores, as a CAN controller's filters do."""
        return None

    @property
    def batch_frames(self) -> bool:
        """True while frames only update state that the node's next timer reads: `on_frame` sends
        nothing and nothing needs it sooner. A runtime may then hand the node its frames in batches
        just before that timer, each with its bus time and in order, instead of waking for each one;
        the node decides the same as with every frame given at once (the master in its run phase)."""
        return False

    @property
    def finished(self) -> bool:
        """True when the node has nothing more to do (the master, at the end of its run)."""
        return False
