"""The emulated medium's wire format and where its sockets live.

Nodes reach a bus process over a Unix stream socket (no root, no kernel module, no network). Every
frame, in both directions, is one 24-byte record:

    float64 timestamp (s): bus to client, the frame's end-of-frame time on the bus (time.time()
            clock, as python-can timestamps are); client to bus, when the client sent it, on
            CLOCK_MONOTONIC (time.monotonic(), which no clock adjustment moves; the frame's
            arrival, see BusServer); with flag 32, when the frame is to start (below)
    uint32  arbitration id
    uint8   flags: 1 extended id, 2 remote frame, 4 error frame, 8 own (an echo of the client's frame),
            16 control (client to bus only, see below), 32 timed (client to bus only, see below)
    uint8   dlc
    8 bytes data
    2 bytes padding

Control records (flag 16) configure the client's connection: dlc is the operation, 1 clear the
acceptance filters, 2 add a filter (data = can_id, can_mask as two little-endian uint32; flag 1:
extended frames only, arbitration id bit 0 set: the extended flag must match), 3 echo own frames
(data[0] = 0 or 1), 5 deliver through a ring (below). With no filter a client receives every frame,
as python-can does.

The bus greets every client with one control record before any frame: operation 4 (bus info),
data = its bitrate as a little-endian uint32, so that a client opened at another bitrate can be
refused (hil.live.canbus), then a byte of features: bit 0, the bus takes timed frames; bit 1, it
delivers through rings.

A delivery ring (hil/_cring.h) carries the bus's records to one client in shared memory instead of
its socket: the bus writes each record once into it and wakes the client through an eventfd only
where the client waits, instead of a socket write per record (most of a busy bus's CPU). A client
whose greeting offers rings asks with operation 5; the bus answers on the socket with operation 5 too: data = the ring's
capacity in records (little-endian uint32) with the ring's memfd and eventfd attached
(SCM_RIGHTS), after which every record for that client goes to the ring, none to the socket; or
capacity 0 and nothing attached, and the socket carries on. A full ring takes no record: it is
dropped and counted for that client, as by a full receive FIFO.

A timed frame (flag 32, `EmulatedBus.send_at`; what `hil replay` sends) is handed to the bus ahead
of its time: its timestamp is when it is to start on the wire (CLOCK_MONOTONIC). The bus enters it
into arbitration at that time, not before, so that its timing is the bus's own and not the
sender's wake-up's; one whose time has passed when the bus reads it goes at once (counted late in
the bus statistics, `timed_late`). A sender's frames keep the order it sent them in.
"""

from __future__ import annotations

import os
import struct
import tempfile
from pathlib import Path

import can

RECORD = struct.Struct("<dIBB8s2x")
FLAG_EXTENDED, FLAG_REMOTE, FLAG_ERROR, FLAG_OWN, FLAG_CONTROL, FLAG_AT = 1, 2, 4, 8, 16, 32
OP_CLEAR_FILTERS, OP_ADD_FILTER, OP_ECHO, OP_BUS_INFO, OP_RING = 1, 2, 3, 4, 5
FILTER = struct.Struct("<II")
BUS_INFO = struct.Struct("<I")
FEATURE_TIMED = 1  # bus info's features byte (data[4]): the bus takes timed frames (FLAG_AT)
FEATURE_RING = 2  # ... and delivers through rings (OP_RING)
RING = struct.Struct("<I")  # an OP_RING answer's data: the ring's capacity in records (0: none)


def control(op: int, data: bytes = b"", flags: int = 0, ident: int = 0) -> bytes:
    return RECORD.pack(0.0, ident, FLAG_CONTROL | flags, op, data.ljust(8, b"\0"))


def bus_info(bitrate: float) -> bytes:
    """The greeting a bus sends each client: its bitrate and features."""
    return control(OP_BUS_INFO, BUS_INFO.pack(int(round(bitrate))) + bytes((FEATURE_TIMED | FEATURE_RING,)))


def filter_records(filters) -> bytes:
    """Control records that set python-can style filters ({"can_id", "can_mask", "extended"?})."""
    out = [control(OP_CLEAR_FILTERS)]
    for f in filters or []:
        has_ext = "extended" in f
        out.append(control(OP_ADD_FILTER, FILTER.pack(f["can_id"] & 0x1FFFFFFF, f["can_mask"] & 0x1FFFFFFF),
                           FLAG_EXTENDED if f.get("extended") else 0, 1 if has_ext else 0))
    return b"".join(out)


def matches(filters, ident: int, extended: bool) -> bool:
    if not filters:
        return True
    for can_id, mask, check_ext, ext in filters:
        if (ident & mask) == (can_id & mask) and (not check_ext or ext == extended):
            return True
    return False


def socket_dir() -> Path:
    """Directory of the bus sockets: $CANARM_HIL_DIR, else a per-user directory under the temp dir."""
    from hil.config.outputs import OutputError

    env = os.environ.get("CANARM_HIL_DIR")
    path = Path(env) if env else Path(tempfile.gettempdir()) / f"canarm-hil-{os.getuid()}"
    try:
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as exc:
        where = "$CANARM_HIL_DIR" if env else "the emulated buses' socket directory"
        raise OutputError(f"{where} {path}: cannot be made ({exc.strerror or exc})") from None
    if not path.is_dir():
        raise OutputError(f"{'$CANARM_HIL_DIR ' if env else ''}{path}: not a directory (the emulated buses' sockets go there)")
    return path


def socket_path(channel: str) -> Path:
    """A channel is a bus name ("arm") or a path to a socket."""
    if "/" in channel:
        return Path(channel)
    return socket_dir() / f"{channel}.sock"


def pack(msg: can.Message, timestamp: float | None = None, at: bool = False) -> bytes:
    """The record of a frame, with `timestamp` (default: the frame's own); `at`: a timed frame, to
    start at `timestamp` (CLOCK_MONOTONIC)."""
    flags = ((FLAG_EXTENDED if msg.is_extended_id else 0) | (FLAG_REMOTE if msg.is_remote_frame else 0)
             | (FLAG_ERROR if msg.is_error_frame else 0) | (FLAG_AT if at else 0))
    stamp = (msg.timestamp or 0.0) if timestamp is None else timestamp
    return RECORD.pack(stamp, msg.arbitration_id, flags, msg.dlc, bytes(msg.data).ljust(8, b"\0"))


def own_record(record: bytes) -> bytes:
    """The same record marked as the echo of the receiving client's own frame."""
    return record[:12] + bytes((record[12] | FLAG_OWN,)) + record[13:]


def unpack_control(record: bytes) -> tuple[int, int, int, bytes]:
    """(operation, flags, arbitration id, data) of a control record."""
    _, ident, flags, op, data = RECORD.unpack(record)
    return op, flags, ident, data


def is_control(record: bytes) -> bool:
    return bool(record[12] & FLAG_CONTROL)


def unpack(record: bytes, channel: str | None = None) -> tuple[can.Message, bool]:
    timestamp, ident, flags, dlc, data = RECORD.unpack(record)
    remote = bool(flags & FLAG_REMOTE)
    msg = can.Message(timestamp=timestamp, arbitration_id=ident, is_extended_id=bool(flags & FLAG_EXTENDED),
                      is_remote_frame=remote, is_error_frame=bool(flags & FLAG_ERROR), dlc=min(dlc, 8),
                      data=None if remote else data[:min(dlc, 8)], channel=channel, check=False)
    return msg, bool(flags & FLAG_OWN)


def bus_running(channel: str) -> bool:
    """True if a bus process answers on the channel's socket (a socket file alone may be stale)."""
    import socket

    path = socket_path(channel)
    if not path.exists():
        return False
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.connect(str(path))
        return True
    except OSError:
        return False
    finally:
        probe.close()
