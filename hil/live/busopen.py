"""Open a python-can bus, with the echo of the process's own frames where the interface gives it.

The master logs every frame on its buses. Where the interface echoes the frames the process sends
(`receive_own_messages`: the emulated bus, SocketCAN, most hardware interfaces), the log takes them
from the echo, with the bus's timestamp. An interface that refuses the option (python-can raises
`CanInterfaceNotImplementedError`, as `udp_multicast` does) is opened without it; the caller is told,
and logs its frames when it sends them instead.

`udp_multicast` also hands a process its own frames back as received ones (multicast loops back
to every socket of the group on the host). `Loopbacks` recognises them: a frame received within
LOOPBACK_WINDOW that equals the oldest frame sent and not yet seen (or one of the few after it, where
a copy was lost). On a valid CAN bus no other node sends a frame with the same identifier, so
nothing else matches.

The same matcher tells an echo from a received frame on every interface but the emulated bus
(whose records say which frames are the client's own): python-can's `is_rx` means different things
on different interfaces. On SocketCAN it is `not MSG_DONTROUTE`, and the kernel sets MSG_DONTROUTE
on every frame created on the host, not only on the socket's own echoes (those carry MSG_CONFIRM;
python-can issue #1274), so frames from another process on the same machine (vcan0, or can0 with
the master and an emulated joint on one host) arrive marked not is_rx. An echo comes back in order
and soon, but a process may read it late: ECHO_WINDOW is long. A socket opened without
`receive_own_messages` gets no echo at all (SocketCAN: CAN_RAW_RECV_OWN_MSGS off, python-can's
default; the kernel still gives the frames to every other socket of the host, CAN_RAW_LOOPBACK).
"""

from __future__ import annotations

from collections import deque
from typing import NamedTuple

import can

LOOPBACK_WINDOW = 0.1  # s: a frame sent that comes back later than this is not taken for its loopback
ECHO_WINDOW = 2.0  # s: an echo (receive_own_messages) read later than this is taken for a received frame
LOOKAHEAD = 8  # copies come back in order; a match this far in means the ones before were lost


class OpenedBus(NamedTuple):
    bus: can.BusABC
    echoes: bool  # the interface hands back the frames this process sends (told by Loopbacks, not is_rx)


def open_bus(kwargs: dict, receive_own: bool) -> OpenedBus:
    """`can.Bus(**kwargs)`, with `receive_own_messages=True` if `receive_own` and the interface has it.

    Raises what `can.Bus` raises for a bus that cannot be opened."""
    if not receive_own:
        return OpenedBus(can.Bus(**kwargs), False)
    try:
        return OpenedBus(can.Bus(**kwargs, receive_own_messages=True), True)
    except can.CanInterfaceNotImplementedError:
        # refused the option, or cannot be opened at all: then the retry raises that
        return OpenedBus(can.Bus(**kwargs), False)


def _frame_key(msg: can.Message) -> tuple:
    return msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.dlc, bytes(msg.data)


def marks_own_frames(bus: can.BusABC) -> bool:
    """Whether the bus's `is_rx` tells its own frames exactly: only the emulated bus (interface
    `hil`), whose bus process marks the echo of a client's own frame in the record."""
    from hil.live.canbus import EmulatedBus

    return isinstance(bus, EmulatedBus)


class Loopbacks:
    """The frames sent on a bus, to recognise their copies when it hands them back: the echoes of a
    bus opened with receive_own_messages (window ECHO_WINDOW), or the loopbacks of a bus that does
    not echo but loops frames back (udp_multicast; LOOPBACK_WINDOW).

    Times are the caller's monotonic clock, in s."""

    def __init__(self, window: float = LOOPBACK_WINDOW) -> None:
        self.window = window
        self._pending: deque = deque()  # (frame key, time after which it is no longer expected back)

    def sent(self, msg: can.Message, now: float) -> None:
        self._expire(now)  # (on an interface that loops nothing back, nothing else would)
        self._pending.append((_frame_key(msg), now + self.window))

    def is_loopback(self, msg: can.Message, now: float) -> bool:
        """Whether a received `msg` is the copy of a frame sent and not yet seen back: the oldest, or
        one of the next few if the copies of those before it were lost (they are forgotten then)."""
        self._expire(now)
        pending = self._pending
        key = _frame_key(msg)
        for i in range(min(len(pending), LOOKAHEAD)):
            if pending[i][0] == key:
                for _ in range(i + 1):
                    pending.popleft()
                return True
        return False

    def _expire(self, now: float) -> None:
        """Forget the frames that did not come back in time (an interface that does not loop back,
        or a lost copy)."""
        pending = self._pending
        while pending and pending[0][1] < now:
            pending.popleft()

    def __len__(self) -> int:
        return len(self._pending)
