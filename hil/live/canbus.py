"""python-can interface ``hil``: attach any python-can program to a running emulated bus.

    bus = can.Bus(interface="hil", channel="arm")
    python -m can.logger -i hil -c arm
    python -m can.viewer -i hil -c arm

Registered through the ``can.interface`` entry point. The channel is a bus name (its socket lives in
the per-user socket directory, see hil.live.wire) or a socket path.

As python-can's interfaces do:
- The constructor returns once the bus process has taken the client in (its greeting has arrived), so
  every frame sent on the bus after `can.Bus(...)` returns reaches it, as on a real bus a controller
  hears every frame once it is on. A bus that does not greet in 5 s raises `CanInitializationError`.
- `bitrate`, if given, must be the bus's (every bus tells its clients its bitrate when they connect).
  A real controller at the wrong bitrate would see only error frames and send nothing; here the bus
  is refused at once, `CanInitializationError` naming both bitrates. Without `bitrate`, any bus goes.
- `send(msg, timeout)` waits at most `timeout` s for the bus process to take the frame (its socket
  full: the process stalled, stopped or overloaded), then raises `CanOperationError`; with no timeout
  it waits as long as it takes. A send that raised sent nothing: Linux's Unix stream sockets take a
  send of one record (24 bytes) whole or not at all (tests/test_canbus.py checks it), so a caller may
  send the frame again without its going twice. (Where a kernel took part of a record, the rest would
  go with the next send, the error saying so.)
- `_detect_available_configs()` (`can.detect_available_configs("hil")`) lists the buses that answer,
  not the socket files a dead bus left behind.
"""

from __future__ import annotations

import os
import select
import socket
import time

import can

from hil.live._cring import Reader
from hil.live.wire import (
    BUS_INFO,
    FEATURE_RING,
    FEATURE_TIMED,
    FLAG_CONTROL,
    OP_BUS_INFO,
    OP_ECHO,
    OP_RING,
    RECORD,
    RING,
    bus_running,
    control,
    filter_records,
    is_control,
    pack,
    socket_path,
    unpack,
    unpack_control,
)
from hil.logs.rotation import allow_mcap_rotation

_NOT_CONTROL = bytes(flags for flags in range(256) if not flags & FLAG_CONTROL)  # (bytes.translate's deletions)
# ready_records reads the socket beside a ring at most this often when the ring is empty: a lost
# bus is seen that much later at most (a batching master reads its buses twice a slot)
SOCKET_EVERY = 0.001
GREETING_TIMEOUT = 5.0  # s to wait for a bus to take a new client in and say its bitrate

allow_mcap_rotation()  # python -m can.logger -i hil -s N -f x.mcap (hil.logs.rotation)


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
        # the bus's records come through a delivery ring once it has answered OP_RING (hil.live.wire);
        # fileno() is then an epoll descriptor over the ring's eventfd and the socket (its end)
        self._ring: Reader | None = None
        self._ring_answer: bool | None = None  # None: not asked; False: asked, no answer yet
        self._ring_fds: list[int] = []
        self._poller: select.epoll | None = None
        self._ring_features = False  # the bus's greeting says it delivers through rings
        self._unsent = b""  # the rest of a record a send that timed out had begun
        self._socket_read = 0.0  # when ready_records last read the socket (SOCKET_EVERY)
        self._gone: can.CanOperationError | None = None  # the bus's end, raised once the records before it are read
        self._own = receive_own_messages
        self.bus_bitrate: int | None = None  # as the bus said when we connected
        self.timed_sends = False  # the bus takes frames to start at a given time (send_at)
        self.channel_info = f"canarm-hil emulated bus {channel!r} ({self._path})"
        self._channel = channel
        try:
            self._greeted(None if bitrate is None else int(bitrate))
            self._take_ring()
        except BaseException:
            self._close_ring()
            self._sock.close()
            raise
        super().__init__(channel=channel, **kwargs)
        if not receive_own_messages:
            self._sock.sendall(control(OP_ECHO, b"\0"))

    def _greeted(self, bitrate: int | None) -> None:
        """Wait for the bus's greeting (its first record: the client is on the bus from then on) and
        refuse a bus at another bitrate than `bitrate` (None: any)."""
        deadline = time.monotonic() + GREETING_TIMEOUT
        while self.bus_bitrate is None and len(self._buffer) - self._pos < RECORD.size:
            remaining = deadline - time.monotonic()
            readable = select.select([self._sock], [], [], max(0.0, remaining))[0] if remaining > 0 else []
            if not readable:
                raise can.CanInitializationError(
                    f"emulated bus {self._channel!r} ({self._path}) did not answer in {GREETING_TIMEOUT:g} s "
                    f"(stopped or stalled?)")
            self._read_greeting()
        record = self._buffer[self._pos:self._pos + RECORD.size]
        if is_control(record):  # the greeting; a bus without one (none here) is not checked
            self._pos += RECORD.size
            self._control(record)
        if bitrate is not None and self.bus_bitrate is not None and self.bus_bitrate != bitrate:
            raise can.CanInitializationError(
                f"emulated bus {self._channel!r} runs at {self.bus_bitrate} bit/s, not {bitrate} bit/s as asked "
                f"(a controller at the wrong bitrate sees only errors); open it with bitrate={self.bus_bitrate} "
                f"or none")

    def _read_greeting(self) -> None:
        """One read of the socket while the bus has not answered OP_RING: the answer's descriptors
        come with its bytes."""
        try:
            chunk, fds, _, _ = socket.recv_fds(self._sock, 65536, 2, socket.MSG_CMSG_CLOEXEC)
        except OSError as exc:
            raise can.CanInitializationError(f"emulated bus {self._channel!r}: {exc}") from None
        self._ring_fds += fds
        try:
            self._read(chunk)
        except can.CanOperationError as exc:
            raise can.CanInitializationError(str(exc)) from None

    def _take_ring(self) -> None:
        """Ask for a ring where the bus's greeting offers rings (OP_RING) and wait for the answer:
        with a ring, the records come from there from now on; the frames that came on the socket
        before the answer are kept, in order, ahead of them."""
        if not self._ring_features:
            return  # (an older bus: no rings, nothing to ask)
        self._sock.sendall(control(OP_RING))
        self._ring_answer = False
        deadline = time.monotonic() + GREETING_TIMEOUT
        while not self._ring_answer:
            self._scan_for_ring_answer()
            if self._ring_answer:
                break
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not select.select([self._sock], [], [], remaining)[0]:
                raise can.CanInitializationError(
                    f"emulated bus {self._channel!r} ({self._path}) did not answer in {GREETING_TIMEOUT:g} s "
                    f"(stopped or stalled?)")
            self._read_greeting()

    def _scan_for_ring_answer(self) -> None:
        size = RECORD.size
        for start in range(self._pos, len(self._buffer) - size + 1, size):
            record = self._buffer[start:start + size]
            if is_control(record) and unpack_control(record)[0] == OP_RING:
                self._control(record)
                return

    def _close_ring(self) -> None:
        for fd in self._ring_fds:
            os.close(fd)
        self._ring_fds = []
        if self._ring is not None:
            self._ring.close()
            self._ring = None
        if self._poller is not None:
            self._poller.close()
            self._poller = None

    def _control(self, record: bytes) -> None:
        op, _, _, data = unpack_control(record)
        if op == OP_BUS_INFO:
            self.bus_bitrate = BUS_INFO.unpack_from(data)[0]
            self.timed_sends = bool(data[BUS_INFO.size] & FEATURE_TIMED)
            self._ring_features = bool(data[BUS_INFO.size] & FEATURE_RING)
        elif op == OP_RING and self._ring_answer is False:
            self._ring_answer = True
            capacity = RING.unpack_from(data)[0]
            fds, self._ring_fds = self._ring_fds, []
            if capacity and len(fds) == 2:
                try:
                    self._ring = Reader(fds[0], fds[1])
                except BaseException as exc:
                    os.close(fds[1])
                    if isinstance(exc, (OSError, ValueError)):
                        raise can.CanInitializationError(f"emulated bus {self._channel!r}: {exc}") from None
                    raise
                finally:
                    os.close(fds[0])  # (the ring stays mapped)
                try:
                    self._poller = select.epoll()
                    self._poller.register(self._ring.eventfd, select.EPOLLIN)
                    self._poller.register(self._sock.fileno(), select.EPOLLIN | select.EPOLLRDHUP)
                except OSError as exc:
                    raise can.CanInitializationError(f"emulated bus {self._channel!r}: {exc}") from None
            else:
                for fd in fds:
                    os.close(fd)
                if capacity:  # the bus delivers to a ring this end never got (descriptors refused?)
                    raise can.CanInitializationError(
                        f"emulated bus {self._channel!r}: its delivery ring came without its descriptors "
                        f"({len(fds)} of 2; out of file descriptors?)")

    def _apply_filters(self, filters) -> None:
        """Acceptance filters run in the bus process, like a CAN controller's hardware filters."""
        self._hw_filters = bool(filters)
        if getattr(self, "_sock", None) is not None:
            self._sock.sendall(filter_records(filters))

    def fileno(self) -> int:
        """Readable when frames have come (or the bus has gone): with a ring, an epoll descriptor
        over its eventfd and the socket."""
        return self._sock.fileno() if self._poller is None else self._poller.fileno()

    def pending(self) -> bool:
        """Whole records already read from the socket and not yet returned by recv()."""
        return len(self._buffer) - self._pos >= RECORD.size

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Hand the frame to the bus process; wait at most `timeout` s (None: as long as it takes) for
        room in its socket, then raise CanOperationError."""
        record = pack(msg, time.monotonic())  # stamped: the bus times the frame from now
        if not self._unsent:  # the usual case, one system call (the rest of _send_record's loop where it is full)
            try:
                sent = self._sock.send(record, socket.MSG_DONTWAIT)
            except BlockingIOError:
                sent = 0
            except OSError as exc:
                raise can.CanOperationError(f"emulated bus {self._channel!r}: {exc}") from exc
            if sent == len(record):
                return
            self._send_record(record, timeout, sent)
            return
        self._send_record(record, timeout)

    def send_at(self, msg: can.Message, start: float, timeout: float | None = None) -> None:
        """Hand the frame to the bus ahead of its time, to start on the wire at `start`
        (CLOCK_MONOTONIC), not before; if `start` has passed when the bus reads it, at once (counted
        late in the bus statistics). The frames of one client keep the order they were handed in.
        Only where the bus says it takes timed frames (`timed_sends`); `timeout` as for send()."""
        if not self.timed_sends:
            raise can.CanOperationError(f"emulated bus {self._channel!r} takes no timed frames (an older bus process)")
        self._send_record(pack(msg, start, at=True), timeout)

    def _send_record(self, record: bytes, timeout: float | None, sent: int = 0) -> None:
        """Send the rest of an earlier record that a send began, then `record` (of which `sent`
        bytes are sent already, where no earlier one is left)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        earlier = len(self._unsent)
        data = self._unsent + record
        self._unsent = b""
        while sent < len(data):
            try:
                sent += self._sock.send(data[sent:] if sent else data, socket.MSG_DONTWAIT)
                continue
            except BlockingIOError:
                pass
            except OSError as exc:
                raise can.CanOperationError(f"emulated bus {self._channel!r}: {exc}") from exc
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                break
            try:
                select.select([], [self._sock], [], remaining)
            except (OSError, ValueError) as exc:
                raise can.CanOperationError(f"emulated bus {self._channel!r}: {exc}") from exc
        if sent < len(data):
            if sent > earlier:  # a record is begun: the stream must go on with its rest
                self._unsent = data[sent:]
            else:
                self._unsent = data[sent:earlier]
            raise can.CanOperationError(
                f"emulated bus {self._channel!r}: send timed out after {timeout:g} s, the bus process takes no "
                f"frames (stopped or stalled?)" + ("; the frame goes with the next send" if sent > earlier else ""))

    def _next_buffered(self) -> tuple[can.Message | None, bool]:
        """The next frame for this client from the records already read, and whether the bus
        process has filtered it; (None, False) when no whole record is left."""
        size = RECORD.size
        while len(self._buffer) - self._pos >= size:
            record = self._buffer[self._pos:self._pos + size]
            self._pos += size
            if is_control(record):  # the bus's greeting
                self._control(record)
                continue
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

    def _read_nowait(self, socket_every: float = 0.0) -> bool:
        """One non-blocking read of the ring (or the socket) into the buffer; False if nothing had
        arrived. With a ring, the socket carries nothing but its end (the bus gone): where the ring
        is empty it is read at most every `socket_every` s (a system call and an exception each)."""
        if self._ring is not None:
            try:
                chunk = self._ring.take()
            except ValueError as exc:
                raise can.CanOperationError(f"emulated bus {self._channel!r}: {exc}") from exc
            if chunk:
                self._buffer = self._buffer[self._pos:] + chunk
                self._pos = 0
                return True
            # nothing in the ring: the socket says whether the bus has gone (it sends nothing more there)
            if socket_every:
                now = time.monotonic()
                if now < self._socket_read + socket_every:
                    return False
                self._socket_read = now
        try:
            chunk = self._sock.recv(65536, socket.MSG_DONTWAIT)
            if not chunk and self._ring is not None and (last := self._ring.take()):
                chunk = last  # the bus's last records, put in the ring just before it went: read first
            self._read(chunk)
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
        self._read_all()
        ready = []
        while True:
            msg, filtered = self._next_buffered()
            if msg is None:
                return ready
            if filtered or self._matches_filters(msg):
                ready.append(msg)

    def _read_all(self, socket_every: float = 0.0) -> None:
        """Read until a read is not full (more may be waiting after a full one). Where the bus has
        gone with records still unread, they come first: its end is raised at the next read."""
        if self._gone is not None:
            if len(self._buffer) - self._pos >= RECORD.size:
                return
            raise self._gone
        try:
            while self._read_nowait(socket_every) and len(self._buffer) - self._pos >= 65536:
                pass
        except can.CanOperationError as exc:
            if len(self._buffer) - self._pos < RECORD.size:
                raise
            self._gone = exc

    def ready_records(self) -> bytes | None:
        """Every whole record that has arrived (hil.live.wire), without waiting and without making a
        message: for a reader that takes records itself (hil.live.runner's batches, through
        hil.live._cintake). They are the frames recv_ready() would return, the echoes of the
        client's own frames marked FLAG_OWN; `message_of` makes one a message. Beside a ring the
        socket, where only the bus's end comes, is read at most every SOCKET_EVERY s. None where the
        records would not be those frames (a bus opened without its echoes, or with filters, which
        python-can applies to the echoes too; a control record among them): recv_ready() then
        reads them."""
        if not self._own or self._filters:
            return None
        ring = self._ring
        if ring is not None and self._pos == len(self._buffer) and self._gone is None:  # the ring's records as they are
            try:
                records = ring.take()
            except ValueError:
                records = None  # (the path below says why)
            if records == b"":
                if not self._read_nowait(SOCKET_EVERY):  # (the socket, where the bus's end comes)
                    return records
            elif records is not None:
                if len(records) < 65536 and not records[12::RECORD.size].translate(None, _NOT_CONTROL):
                    return records
                self._buffer, self._pos = records, 0
        self._read_all(SOCKET_EVERY)
        size = RECORD.size
        end = self._pos + (len(self._buffer) - self._pos) // size * size
        while self._pos < end and is_control(record := self._buffer[self._pos:self._pos + size]):
            self._pos += size  # (the answers to the client's requests when it connected)
            self._control(record)
        if self._buffer[self._pos + 12:end:size].translate(None, _NOT_CONTROL):
            return None  # (the flags of a control record)
        records = self._buffer[self._pos:end]
        self._pos = end
        return records

    def message_of(self, records: bytes, pos: int) -> tuple[can.Message, int]:
        """The frame recv() returns for the record at `pos` of `ready_records`'s, and the next's offset."""
        end = pos + RECORD.size
        msg, own = unpack(records[pos:end], self._channel)
        msg.is_rx = not own
        return msg, end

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
                readable, _, _ = select.select([self.fileno()], [], [], remaining)
            except (OSError, ValueError) as exc:  # socket closed
                raise can.CanOperationError(f"emulated bus {self._channel!r}: {exc}") from exc
            if not readable:
                return None, False
            self._read_nowait()  # (a wake-up for records read already reads nothing: wait again)

    def shutdown(self) -> None:
        super().shutdown()
        self._close_ring()
        self._sock.close()

    @staticmethod
    def _detect_available_configs():
        from hil.live.wire import socket_dir

        return [{"interface": "hil", "channel": p.stem} for p in sorted(socket_dir().glob("*.sock"))
                if bus_running(str(p))]  # a socket file nobody listens on is a dead bus's
