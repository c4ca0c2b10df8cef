"""Open a python-can bus, with the echo of the process's own frames where the interface gives it.

The master logs every frame on its buses. Where the interface echoes the frames the process sends
(`receive_own_messages`: the emulated bus, SocketCAN, most hardware interfaces), the log takes them
from the echo, with the bus's timestamp. An interface that refuses the option (python-can raises
`CanInterfaceNotImplementedError`, as `udp_multicast` does) is opened without it; the caller is told,
and logs its frames when it sends them instead.
"""

from __future__ import annotations

from typing import NamedTuple

import can


class OpenedBus(NamedTuple):
    bus: can.BusABC
    echoes: bool  # the interface hands back the frames this process sends, marked not is_rx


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
