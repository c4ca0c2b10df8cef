"""The live master's MCAP log, written by a child process so that the control loop never encodes,
compresses or writes a chunk.

`ProcessLog` has the writing interface of `McapLog` (`frame`, `master_state`, `event`,
`maybe_flush`, `close`). The master packs each record into a few bytes and hands them over a pipe in
batches; a forked child turns them into the same `McapLog` as an in-process log would write (raw
frames, DBC-decoded channels, the master's state and events). Measured at 1200 msg/s: logging cost
the master's loop about 10% of a core and, at every 256 KB chunk, a stall of milliseconds (zstd and
the chunk's message indexes); see docs/benchmarks.md.

The child ignores SIGINT and SIGTERM (Ctrl-C reaches the whole process group): it ends when the
pipe does, so it finishes the file even when the master is killed. If the child fails, `error`
says why and the master runs on without a log (its run is reported as failed at the end).

Records on the pipe (little-endian): a tag byte, then
    b"C" channel:  uint8 index, uint16 length, name (utf-8)        -- a bus name, before its frames
    b"F" frame:    uint8 channel index, one 24-byte wire record (hil.live.wire)
    b"S" state:    int64 ns, float64 task time, int32 joint, float64 command, force, task error
    b"E" event:    int64 ns, float64 task time, uint16 length, text (utf-8)
"""

from __future__ import annotations

import ctypes
import fcntl
import os
import select
import signal
import struct
import time
import traceback
from pathlib import Path

import can

try:
    from hil.live._clogwriter import FrameEncoder
except ImportError:  # not built: Python's
    FrameEncoder = None  # type: ignore[assignment,misc]

from hil.live.wire import FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE, RECORD, pack

_CHANNEL = struct.Struct("<BH")
_STATE = struct.Struct("<qdiddd")
_EVENT = struct.Struct("<qdH")
FRAME_BYTES = 2 + RECORD.size  # a frame on the pipe: b"F", the channel index, the record
PIPE_BYTES = 1 << 20  # Linux's default pipe-max-size: about 7 s of a busy master's records
PROCESS_NAME = "mcap-log"  # the child's name in ps and in `hil up`'s CPU figures ("master-mcap-log")


class ProcessLog:
    def __init__(self, path: Path, metadata: dict[str, str], databases: dict, flush_interval: float = 1.0,
                 batch_bytes: int = 8192, batch_age: float = 0.05, start_timeout: float = 30.0) -> None:
        """Fork the writer; raises OSError with the child's reason if it cannot open `path`."""
        self.path = Path(path)
        self.error: str | None = None
        self.frames = 0
        self._buffer = bytearray()
        self._channels: dict[str, int] = {}
        self._batch_bytes = batch_bytes
        self._batch_age = batch_age
        self._last_write = time.monotonic()
        read_fd, self._fd = os.pipe()
        status_r, status_w = os.pipe()
        try:
            fcntl.fcntl(self._fd, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
        except (OSError, AttributeError):
            pass  # the default 64 KB: half a second of records
        self.pid = os.fork()
        if self.pid == 0:  # the child: never returns
            code = 1
            try:
                code = _child(read_fd, status_w, self.path, metadata, databases, flush_interval)
            except BaseException:  # noqa: BLE001 - say why on the master's stderr, then exit
                traceback.print_exc()
            finally:
                os._exit(code)
        os.close(read_fd)
        os.close(status_w)
        try:
            ready, _, _ = select.select([status_r], [], [], start_timeout)
            status = os.read(status_r, 4096).decode(errors="replace") if ready else "did not start"
        finally:
            os.close(status_r)
        if status != "ok":
            self._fd_close()
            try:
                os.kill(self.pid, signal.SIGKILL)  # if it hangs
            except ProcessLookupError:
                pass
            self._reap()
            raise OSError(f"MCAP log writer for {self.path}: {status}")

    # -- the McapLog interface ----------------------------------------------------------------
    def frame(self, msg: can.Message, bus: str) -> None:
        self._buffer += self.frame_record(msg, bus)
        self.frames += 1

    # -- for a writer of records (hil.live.runner's batches) --------------------------------------
    def prefix(self, bus: str) -> bytes:
        """What goes before a frame's record (hil.live.wire.pack's) on the pipe for a frame on `bus`
        (the bus is named on the pipe first if it is new here)."""
        index = self._channels.get(bus)
        if index is None:
            index = self._channels[bus] = len(self._channels)
            name = bus.encode()
            self._buffer += b"C" + _CHANNEL.pack(index, len(name)) + name
        return b"F" + bytes((index,))

    def frame_record(self, msg: can.Message, bus: str) -> bytes:
        """What `frame` adds for the message: `prefix` and its record."""
        return self.prefix(bus) + pack(msg)

    def records(self, data: bytes) -> None:
        """Frames, each as `prefix` and its record: what `frame` would add for their messages."""
        self._buffer += data
        self.frames += len(data) // FRAME_BYTES

    def master_state(self, ns: int, task_time: float, joint: int, command: float, force: float,
                     task_error: float) -> None:
        self._buffer += b"S" + _STATE.pack(ns, task_time, joint, command, force, task_error)

    def event(self, ns: int, task_time: float, text: str) -> None:
        raw = text.encode()[:65535]
        self._buffer += b"E" + _EVENT.pack(ns, task_time, len(raw)) + raw

    def maybe_flush(self) -> None:
        """Hand the records over once there are `batch_bytes` of them or the oldest is `batch_age` old."""
        if self._buffer and (len(self._buffer) >= self._batch_bytes
                             or time.monotonic() - self._last_write >= self._batch_age):
            self._write()

    def close(self) -> None:
        """Hand over the rest and wait for the child to finish the file."""
        if self._fd is None:
            return
        self._write()
        self._fd_close()
        code = self._reap()
        if code != 0 and self.error is None:
            self.error = f"the MCAP log writer exited with code {code}; {self.path} may be incomplete"

    # -- internals ----------------------------------------------------------------------------
    def _write(self) -> None:
        self._last_write = time.monotonic()
        data = bytes(self._buffer)
        self._buffer.clear()
        try:
            while data and self.error is None:
                data = data[os.write(self._fd, data):]
        except OSError as exc:  # the child died (EPIPE): run on without a log
            self.error = f"the MCAP log writer stopped ({exc.strerror}); {self.path} is incomplete"

    def _fd_close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def _reap(self) -> int:
        _, status = os.waitpid(self.pid, 0)
        return os.waitstatus_to_exitcode(status)


def _child(read_fd: int, status_fd: int, path: Path, metadata: dict, databases: dict,
           flush_interval: float) -> int:
    """The writer: opens the log, says "ok" (or why not), writes records until the pipe ends."""
    set_process_name(PROCESS_NAME)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # the master's other descriptors (its CAN buses) stay with the master: a copy here would keep
    # a bus connection open after the master closes it
    keep = {0, 1, 2, read_fd, status_fd}
    for fd in _open_fds():
        if fd not in keep:
            try:
                os.close(fd)
            except OSError:
                pass
    try:
        os.nice(10)  # below the master and the emulated hardware; it only has to keep up on average
    except OSError:
        pass
    from hil.logs.mcaplog import McapLog

    try:
        log = McapLog(path, metadata, databases, flush_interval=flush_interval)
    except Exception as exc:  # noqa: BLE001 - any reason the file cannot be written goes to the parent
        os.write(status_fd, str(exc).encode() or type(exc).__name__.encode())
        return 1
    os.write(status_fd, b"ok")
    os.close(status_fd)
    reader = _RecordReader(log)
    try:
        while chunk := os.read(read_fd, PIPE_BYTES):
            reader.feed(chunk)
            log.maybe_flush()
    finally:
        log.close()
    return 0


def set_process_name(name: str) -> None:
    """The name ps, top and /proc/PID/comm show (Linux; elsewhere nothing happens)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(15, name.encode()[:15], 0, 0, 0)  # PR_SET_NAME
    except (OSError, AttributeError):
        pass


def _open_fds() -> list[int]:
    try:
        return [int(name) for name in os.listdir("/proc/self/fd")]
    except OSError:
        return list(range(3, 256))


class _RecordReader:
    """Parses the pipe's records (possibly split across reads) into the McapLog. Runs of frame
    records go to the compiled encoder (hil/live/_clogwriter.c) where the log takes its messages
    (`compiled`); a frame it does not know yet is logged by Python, which tells it the frame's bus
    and decoding for the next ones."""

    def __init__(self, log, compiled: bool = True) -> None:
        self.log = log
        self.channels: dict[int, str] = {}
        self.pending = b""
        fast = getattr(log, "_fast", None) is not None  # (the log takes messages into its chunks itself)
        self.encoder = FrameEncoder() if compiled and FrameEncoder is not None and fast else None
        self._told: set[int] = set()  # the buses told to the encoder
        if self.encoder is not None:
            self.encoder.state(log.state_channel)

    def feed(self, chunk: bytes) -> None:
        data = self.pending + chunk if self.pending else chunk
        pos, end = 0, len(data)
        frame_size = FRAME_BYTES
        record, frame = RECORD.unpack_from, self.log.frame_fields
        encoder = self.encoder
        taken_to = -1  # where the encoder last stopped: the record there is Python's
        while pos < end:
            tag = data[pos]
            if encoder is not None and (tag == 0x46 or tag == 0x53) and taken_to != pos:
                taken_to = pos = self.log.add_encoded(encoder.feed, data, pos, end)  # (F and S records)
                continue
            if tag == 0x46:  # F
                if end - pos < frame_size:
                    break
                # the fields of the wire record (hil.live.wire.unpack's frame, without a can.Message)
                timestamp, ident, flags, dlc, payload = record(data, pos + 2)
                index = data[pos + 1]
                bus, extended = self.channels[index], bool(flags & FLAG_EXTENDED)
                remote, error = bool(flags & FLAG_REMOTE), bool(flags & FLAG_ERROR)
                frame(timestamp, bus, ident, extended, remote, error, dlc, payload)
                if encoder is not None:
                    self._tell(encoder, index, bus, ident, extended, remote or error)
                pos += frame_size
            elif tag == 0x53:  # S
                if end - pos < 1 + _STATE.size:
                    break
                self.log.master_state(*_STATE.unpack_from(data, pos + 1))
                pos += 1 + _STATE.size
            elif tag == 0x45:  # E
                if end - pos < 1 + _EVENT.size:
                    break
                ns, t, length = _EVENT.unpack_from(data, pos + 1)
                start = pos + 1 + _EVENT.size
                if end - start < length:
                    break
                self.log.event(ns, t, data[start:start + length].decode(errors="replace"))
                pos = start + length
            elif tag == 0x43:  # C
                if end - pos < 1 + _CHANNEL.size:
                    break
                index, length = _CHANNEL.unpack_from(data, pos + 1)
                start = pos + 1 + _CHANNEL.size
                if end - start < length:
                    break
                self.channels[index] = data[start:start + length].decode()
                pos = start + length
            else:
                raise ValueError(f"MCAP log pipe: unknown record tag {tag!r} at byte {pos}")
        self.pending = data[pos:]

    def _tell(self, encoder, index: int, bus: str, ident: int, extended: bool, undecoded: bool) -> None:
        """What the log has learnt from a frame it logged, for the encoder's next ones."""
        if index not in self._told:
            encoder.bus(index, *self.log.bus_channel(bus))
            self._told.add(index)
        if not undecoded:
            decoding = self.log.compiled_decoding(bus, ident, extended)
            if decoding is not False:
                encoder.decoded(index, ident, extended, decoding)
