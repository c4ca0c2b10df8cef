"""python-can interface ``hil``: attach any python-can program to a running emulated bus.

    bus = can.Bus(interface="hil", channel="arm")
    python -m can.logger -i hil -c arm
    python -m can.viewer -i hil -c arm

Registered through the ``can.interface`` entry point. The channel is a bus name (its socket lives in
the per-user socket directory, see hil.live.wire) or a socket path. `bitrate` is accepted for
python-can compatibility and must match the bus process's, if given.
"""

from __future__ import annotations

import select
import socket
import time

import can

from hil.live.wire import OP_ECHO, RECORD, control, filter_records, pack, socket_path, unpack


class EmulatedBus(can.BusABC):
    def __init__(self, channel: str = "arm", receive_own_messages: bool = False, bitrate: int | None = None,
                 **kwargs) -> None:
        channel = str(channel)
        self._path = socket_path(channel)
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            self._sock.connect(str(self._path))
        except OSError as exc:
            self._sock.close()
            raise can.CanInitializationError(
                f"no emulated CAN bus on {self._path} ({exc.strerror}); start one with "
                f"`hil bus --channel {channel}` or `hil up`") from exc
        self._buffer = b""
        self._pos = 0  # start of the first record in _buffer not yet returned
        self._own = receive_own_messages
        self.channel_info = f"canarm-hil emulated bus {channel!r} ({self._path})"
        self._channel = channel
        super().__init__(channel=channel, **kwargs)
        if not receive_own_messages:
            self._sock.sendall(control(OP_ECHO, b"\0"))

    def _apply_filters(self, filters) -> None:
        """Acceptance filters run in the bus process, like a CAN controller's hardware filters."""
        self._hw_filters = bool(filters)
        if getattr(self, "_sock", None) is not None:
            self._sock.sendall(filter_records(filters))

    def fileno(self) -> int:
        return self._sock.fileno()

    def pending(self) -> bool:
        """Whole records already read from the socket and not yet returned by recv()."""
        return len(self._buffer) - self._pos >= RECORD.size

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        try:
            self._sock.sendall(pack(msg, time.monotonic()))  # stamped: the bus times the frame from now
        except OSError as exc:
            raise can.CanOperationError(f"emulated bus {self._channel!r}: {exc}") from exc

    def _next_buffered(self) -> tuple[can.Message | None, bool]:
        """The next frame for this client from the records already read, and whether the bus
        process has filtered it; (None, False) when no whole record is left."""
        size = RECORD.size
        while len(self._buffer) - self._pos >= size:
            record = self._buffer[self._pos:self._pos + size]
            self._pos += size
            msg, own = unpack(record, self._channel)
            if own and not self._own:
                continue
            msg.is_rx = not own
            return msg, getattr(self, "_hw_filters", False) and not own
        return None, False

    def _read(self, chunk: bytes) -> None:
        if not chunk:
            raise can.CanOperationError(f"emulated bus {self._channel!r} closed")
        self._buffer = self._buffer[self._pos:] + chunk
        self._pos = 0

    def _read_nowait(self) -> bool:
        """One non-blocking read of the socket into the buffer; False if nothing had arrived."""
        try:
            self._read(self._sock.recv(65536, socket.MSG_DONTWAIT))
            return True
        except BlockingIOError:
            return False
        except (OSError, ValueError) as exc:  # reset by the bus process, or socket closed
            raise can.CanOperationError(f"emulated bus {self._channel!r}: {exc}") from exc

    def recv_ready(self) -> list[can.Message]:
        """Every frame that has arrived, in order, without waiting: the frames recv() gives, filters
        included, from one read of the socket instead of a recv(0) per frame and one more that finds
        nothing (the hot path of hil.live.runner). recv(0) also returns None at the first echo of
        the client's own frame that its software filter drops, with more frames behind it."""
        while self._read_nowait() and len(self._buffer) - self._pos >= 65536:
            pass  # a full read: more may be waiting
        ready = []
        while True:
            msg, filtered = self._next_buffered()
            if msg is None:
                return ready
            if filtered or self._matches_filters(msg):
                ready.append(msg)

    def _recv_internal(self, timeout: float | None):
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            msg, filtered = self._next_buffered()
            if msg is not None:
                return msg, filtered
            if timeout == 0:  # a poll: one non-blocking read, no select
                if not self._read_nowait():
                    return None, False
                continue
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                readable, _, _ = select.select([self._sock], [], [], remaining)
                if not readable:
                    return None, False
                chunk = self._sock.recv(65536)
            except (OSError, ValueError) as exc:  # reset by the bus process, or socket closed
                raise can.CanOperationError(f"emulated bus {self._channel!r}: {exc}") from exc
            self._read(chunk)

    def shutdown(self) -> None:
        super().shutdown()
        self._sock.close()

    @staticmethod
    def _detect_available_configs():
        from hil.live.wire import socket_dir

        return [{"interface": "hil", "channel": p.stem} for p in sorted(socket_dir().glob("*.sock"))]
