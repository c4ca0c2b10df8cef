"""Helpers the live and SocketCAN tests share: a frame, and the frames a bus receives."""

import time

import can


def frame(ident, data=b"\x01"):
    return can.Message(arbitration_id=ident, data=data, is_extended_id=False)


def recv_all(bus, count, timeout=2.0):
    """Up to `count` frames received on `bus` within `timeout` s."""
    got = []
    end = time.monotonic() + timeout
    while len(got) < count and time.monotonic() < end:
        msg = bus.recv(0.05)
        if msg is not None:
            got.append(msg)
    return got
