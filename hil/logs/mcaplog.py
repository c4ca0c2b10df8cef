"""MCAP logs of CAN traffic: writing, reading (also of a log whose writer was killed), python-can plugins.

Layout of a log (profile ros2, CDR messages, zstd chunks):
- ``/can/<bus>``: every frame on that bus, as ROS 2 ``can_msgs/msg/Frame`` (the message ROS 2 CAN
  drivers publish, so Foxglove and ROS tooling show it); header.stamp is the bus timestamp and
  header.frame_id the bus name;
- ``/can/<bus>/<Message>``: the DBC-decoded signals of each known message, one channel per DBC
  message, with a schema generated from the DBC (field names are the signal names in snake_case);
- ``/master/state``: every scheduler decision (joint, command), the measured force and the master's
  estimate of the task error;
- ``/master/events``: faults, EMCY reports and other master events;
- a metadata record ``canarm-hil`` with the software version, the scenario (name, file and text),
  the run's parameters, the buses' bitrates and the time base.

Log times are nanoseconds: live, UNIX time (the bus timestamps); in simulation, nanoseconds since
the start of the simulation (metadata ``task_time_zero_ns`` says where task time 0 is). The writer
finishes a chunk at least every `flush_interval` seconds, so a killed writer loses at most about
that much.
"""

from __future__ import annotations

import heapq
import json
import math
import re
import struct
import tempfile
import time
import warnings
import weakref
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path

import can
import zstandard
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, ChunkIndex, Header, Message, MessageIndex, Metadata, Schema
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER as MCAP_LIBRARY
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_ros2.decoder import DecoderFactory

from hil.core.protocol import FastMessage, fast_message
from hil.logs.rotation import allow_mcap_rotation

FRAME_TYPE = "can_msgs/msg/Frame"
_TIME_MSGDEF = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
_SEP = "=" * 80 + "\n"
FRAME_MSGDEF = ("std_msgs/Header header\nuint32 id\nbool is_rtr\nbool is_extended\nbool is_error\nuint8 dlc\n"
                "uint8[8] data\n" + _SEP + "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
                + _SEP + _TIME_MSGDEF)
STATE_TYPE = "canarm_hil/msg/MasterState"
STATE_MSGDEF = ("builtin_interfaces/Time stamp\nfloat64 task_time\nint32 joint\nfloat64 command\nfloat64 force\n"
                "float64 task_error\n" + _SEP + _TIME_MSGDEF)
EVENT_TYPE = "canarm_hil/msg/Event"
EVENT_MSGDEF = "builtin_interfaces/Time stamp\nfloat64 task_time\nstring text\n" + _SEP + _TIME_MSGDEF
METADATA_NAME = "canarm-hil"


class LogError(ValueError):
    """A file that is not a readable MCAP log."""


def snake(name: str) -> str:
    s = re.sub(r"(?<=[a-z0-9])([A-Z])", r"_\1", name)
    s = re.sub(r"[^0-9a-zA-Z_]", "_", s).lower()
    return s if s and s[0].isalpha() else f"s_{s}"


def type_name(name: str) -> str:
    """A ROS 2 message type name ([A-Z][A-Za-z0-9]*) for a DBC message name: RPDO1_J3 -> RPDO1J3."""
    out = "".join(p[:1].upper() + p[1:] for p in re.split(r"[^0-9A-Za-z]+", name) if p)
    return out if out[:1].isalpha() else f"M{out}"



# -- CDR encoding ------------------------------------------------------------------------------
# The messages written here have fixed layouts, so they are packed with precompiled structs: about
# 10x faster than the generic encoder of mcap-ros2-support, which matters in the live master's
# process. tests/test_mcap.py checks the bytes against that encoder; reading uses its decoder.
_CDR_LE = b"\x00\x01\x00\x00"  # encapsulation header: plain CDR, little endian
_TIME = struct.Struct("<iI")
_FRAME_TAIL = struct.Struct("<I???B8s")  # id, is_rtr, is_extended, is_error, dlc, data[8]
_STATE = struct.Struct("<iIdi4xddd")  # stamp, task_time, joint, (pad to 8), command, force, task_error
_EVENT_HEAD = struct.Struct("<iIdI")  # stamp, task_time, text length
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # an MCAP Message record: opcode, length, channel, sequence, log, publish


def _cdr_string_at(text: str, offset: int) -> bytes:
    """A CDR string at `offset` (from the start of the payload), padded so the next field is 4-aligned."""
    raw = text.encode() + b"\0"
    body = struct.pack("<I", len(raw)) + raw
    end = offset + len(body)
    return body + b"\0" * (-end % 4)


def cdr_frame(ns: int, frame_id_part: bytes, ident: int, rtr: bool, ext: bool, err: bool, dlc: int,
              data: bytes) -> bytes:
    return (_CDR_LE + _TIME.pack(ns // 1_000_000_000, ns % 1_000_000_000) + frame_id_part
            + _FRAME_TAIL.pack(ident, rtr, ext, err, dlc, data))


class _ChunkIndexSpool(list):
    """Where mcap's Writer keeps its chunk indexes until it writes them into the summary at the end:
    each kept as the record it will be there (about 350 bytes), in a temporary file next to the log
    once past 1 MB, instead of as a Python object with a dict per chunk (about 5 KB of memory each:
    tens of MB over an hour of a live log, which finishes a chunk every second or 256 KB). The
    Writer only appends to its list and iterates it in finish(); the summary is byte for byte the
    same (tests/test_mcap.py)."""

    MEMORY_BYTES = 1 << 20  # kept in memory up to this much, then in the file

    def __init__(self, directory: Path) -> None:
        super().__init__()
        self._directory = directory
        self._memory = bytearray()
        self._file = None  # tempfile.TemporaryFile once past MEMORY_BYTES
        self._count = 0

    def append(self, index: ChunkIndex) -> None:
        record = RecordBuilder()
        index.write(record)
        if self._file is None:
            self._memory += record.end()
            if len(self._memory) > self.MEMORY_BYTES:
                # an OS-level file object (no Python finalizer: tempfile.SpooledTemporaryFile has one,
                # and a Ctrl-C that lands while a finalizer runs is reported as ignored, and lost)
                self._file = tempfile.TemporaryFile(dir=self._directory)
                self._file.write(self._memory)
                self._memory = bytearray()
        else:
            self._file.write(record.end())
        self._count += 1

    def __len__(self) -> int:
        return self._count

    def __iter__(self):
        if self._count:
            if self._file is None:
                yield _WrittenRecords(bytes(self._memory))
            else:
                self._file.seek(0)
                yield _WrittenRecords(self._file.read())

    def close(self) -> None:
        if self._file is not None:
            self._file.close()


class _WrittenRecords:
    """Records already serialised, written as they are (what the Writer calls on an index)."""

    def __init__(self, data: bytes) -> None:
        self.data = data

    def write(self, stream: RecordBuilder) -> None:
        stream.write(self.data)


class McapLog:
    """Writes frames, decoded signals, master state and events to an MCAP file."""

    spool_chunk_indexes = True  # keep the summary's chunk indexes in a spool file (_ChunkIndexSpool)
    fast_messages = True  # add messages to the chunk directly (_fast_path), not through Writer.add_message

    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None, databases: dict | None = None,
                 flush_interval: float = 1.0, chunk_size: int = 256 * 1024) -> None:
        self.path = Path(path)
        self._file = open(self.path, "wb")
        self._index_spool = None
        self.closed = False
        started = with_metadata = False
        try:
            self._w = McapWriter(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
            if self.spool_chunk_indexes and type(getattr(self._w, "_Writer__chunk_indices", None)) is list:  # mcap 1.x
                self._index_spool = self._w._Writer__chunk_indices = _ChunkIndexSpool(self.path.parent)
            self._w.start(profile="ros2", library=f"canarm-hil; {MCAP_LIBRARY}")
            started = True
            self._fast = self._fast_path() if self.fast_messages else None
            self._frame_schema = self._schema(FRAME_TYPE, FRAME_MSGDEF)
            self._state_channel = self._channel("/master/state", self._schema(STATE_TYPE, STATE_MSGDEF))
            self._event_channel = self._channel("/master/events", self._schema(EVENT_TYPE, EVENT_MSGDEF))
            self._bus_channels: dict[str, tuple[int, bytes]] = {}  # bus -> channel id, encoded frame_id
            self._databases = databases or {}  # bus name -> cantools database
            self._decoded: dict[tuple[str, int, bool], tuple | None] = {}
            self.flush_interval = flush_interval
            self._last_flush = time.monotonic()
            self.frames = 0
            if metadata:
                self._w.add_metadata(METADATA_NAME, {k: str(v) for k, v in metadata.items()})
            with_metadata = True
            # a log dropped without close() (its owner interrupted between making it and keeping it)
            # is still finished when it is collected, so that what it holds stays readable. A
            # finalizer detached by close(), not a __del__: a closed log then runs no Python when it
            # is collected (python-can's logger drops one at every rotation), and so no Ctrl-C can
            # land in it and be lost ("Exception ignored in ...")
            self._finalizer = weakref.finalize(self, _finish_dropped, self._w, self._file, self._index_spool)
        except BaseException:
            # interrupted (Ctrl-C while python-can's logger starts its next file) or failed half way:
            # leave a finished, empty log with its metadata, not a file that ends after its header
            self._abandon(started, None if with_metadata else metadata)
            raise

    def _abandon(self, started: bool, metadata: dict[str, str] | None) -> None:
        self.closed = True
        try:
            if started:
                if metadata:
                    self._w.add_metadata(METADATA_NAME, {k: str(v) for k, v in metadata.items()})
                self._w.finish()
        finally:
            self._file.close()
            if self._index_spool is not None:
                self._index_spool.close()

    def _fast_path(self):
        """What `_add` needs to do Writer.add_message's work itself (mcap 1.x, chunked): the writer's
        statistics, its chunk builder, the chunk size and the method that finishes a chunk; None
        where the Writer is not laid out so (`_add` then calls add_message). The file is byte for byte
        the same either way (tests/test_mcap.py); this saves the Message object and the seven
        stream writes of each record, about half the live log writer's time per message."""
        w = self._w
        try:
            stats, builder = w._Writer__statistics, w._Writer__chunk_builder
            chunk_size, finish = w._Writer__chunk_size, w._Writer__finalize_chunk
            builder.record_writer._buffer.tell  # noqa: B018 - the attributes _add uses
            builder.message_indices, builder.num_messages, stats.channel_message_counts  # noqa: B018
        except AttributeError:
            return None
        if builder is None:
            return None
        return stats, builder, chunk_size, finish

    def _add(self, channel: int, ns: int, payload: bytes) -> None:
        """Writer.add_message(channel, log_time=ns, publish_time=ns, data=payload), sequence 0."""
        fast = self._fast
        if fast is None:
            self._w.add_message(channel, log_time=ns, data=payload, publish_time=ns)
            return
        stats, builder, chunk_size, finish = fast
        # the statistics and the chunk's times and message index, as Writer and ChunkBuilder keep them
        if stats.message_count == 0 or ns < stats.message_start_time:
            stats.message_start_time = ns
        if ns > stats.message_end_time:
            stats.message_end_time = ns
        stats.channel_message_counts[channel] += 1
        stats.message_count += 1
        if builder.num_messages == 0 or ns < builder.message_start_time:
            builder.message_start_time = ns
        if ns > builder.message_end_time:
            builder.message_end_time = ns
        index = builder.message_indices.get(channel)
        if not index:
            index = builder.message_indices[channel] = MessageIndex(channel_id=channel, records=[])
        buffer = builder.record_writer._buffer  # (a new one after every chunk)
        index.records.append((ns, buffer.tell()))
        builder.num_messages += 1
        buffer.write(_MESSAGE_HEAD.pack(Opcode.MESSAGE, 22 + len(payload), channel, 0, ns, ns))
        buffer.write(payload)
        if buffer.tell() > chunk_size:
            finish()

    def _schema(self, name: str, msgdef: str) -> int:
        return self._w.register_schema(name, SchemaEncoding.ROS2, msgdef.encode())

    def _channel(self, topic: str, schema_id: int) -> int:
        return self._w.register_channel(topic, MessageEncoding.CDR, schema_id)

    # -- writing ------------------------------------------------------------------------------
    def frame(self, msg: can.Message, bus: str, log_time_ns: int | None = None) -> None:
        ns = int(round(msg.timestamp * 1e9)) if log_time_ns is None else log_time_ns
        remote = bool(msg.is_remote_frame)
        self._frame(ns, bus, msg.arbitration_id, remote, bool(msg.is_extended_id), bool(msg.is_error_frame),
                    msg.dlc, bytes(msg.data) if not remote else b"")

    def frame_fields(self, timestamp: float, bus: str, ident: int, extended: bool, remote: bool, error: bool,
                     dlc: int, data: bytes) -> None:
        """`frame` of the frame these fields make (as hil.live.wire.unpack makes it: dlc at most 8,
        data the first dlc bytes, none for a remote frame), without making a can.Message: the live
        log writer's path, one call per frame."""
        dlc = min(dlc, 8)
        self._frame(int(round(timestamp * 1e9)), bus, ident, remote, extended, error, dlc,
                    b"" if remote else data[:dlc])

    def bus_channel(self, bus: str) -> tuple[int, bytes]:
        """The MCAP channel of `bus`'s frames (registered if new) and their CDR header.frame_id."""
        channel = self._bus_channels.get(bus)
        if channel is None:
            channel = (self._channel(f"/can/{bus}", self._frame_schema), _cdr_string_at(bus, 8))
            self._bus_channels[bus] = channel
        return channel

    def compiled_decoding(self, bus: str, ident: int, extended: bool):
        """How a frame logged already is decoded, for a compiled encoder of frames
        (hil/live/_clogwriter.c): None (no decoded channel), (channel id, the compiled Layout, the
        schema's signal names, the DBC length), or False where it is decoded otherwise (cantools
        itself) or not yet known."""
        if bus not in self._databases:
            return None  # (no DBC: raw frames only)
        entry = self._decoded.get((bus, ident, extended), False)
        if entry is None or entry is False:
            return entry
        dbc_msg, names, channel, _ = entry
        layout = getattr(dbc_msg, "_compiled", None) if type(dbc_msg) is FastMessage else None
        return False if layout is None else (channel, layout, tuple(names), dbc_msg.length)

    def add_encoded(self, feed, data: bytes, pos: int, end: int) -> int:
        """Frames a compiled encoder makes into messages (hil/live/_clogwriter.c's feed): each batch
        written into the chunk with its statistics as `_add` keeps them, the chunk finished where a
        message took it past its size, as `_add` finishes it. Where the encoder stopped (a record
        it leaves to Python); nothing is done where the log has no fast path (`_fast`)."""
        if self._fast is None:
            return pos
        stats, builder, chunk_size, finish = self._fast
        half = 0
        while True:
            buffer = builder.record_writer._buffer  # (a new one after every chunk)
            pos, half, payload, frames, count, start, end_time, counts, full = feed(
                data, pos, end, half, buffer.tell(), chunk_size, builder.message_indices, MessageIndex)
            if count:
                if stats.message_count == 0 or start < stats.message_start_time:
                    stats.message_start_time = start
                if end_time > stats.message_end_time:
                    stats.message_end_time = end_time
                for channel, n in counts.items():
                    stats.channel_message_counts[channel] += n
                stats.message_count += count
                if builder.num_messages == 0 or start < builder.message_start_time:
                    builder.message_start_time = start
                if end_time > builder.message_end_time:
                    builder.message_end_time = end_time
                builder.num_messages += count
                buffer.write(payload)
            self.frames += frames
            if not full:
                return pos
            finish()

    def _frame(self, ns: int, bus: str, ident: int, remote: bool, extended: bool, error: bool, dlc: int,
               data: bytes) -> None:
        channel = self.bus_channel(bus)
        self._add(channel[0], ns, cdr_frame(ns, channel[1], ident, remote, extended, error, dlc,
                                            data.ljust(8, b"\0")[:8]))
        self.frames += 1
        if not remote and not error:
            self._write_decoded(bus, ident, extended, ns, data)
        self.maybe_flush()

    def _write_decoded(self, bus: str, ident: int, extended: bool, ns: int, data: bytes) -> None:
        db = self._databases.get(bus)
        if db is None:
            return
        key = (bus, ident, extended)
        entry = self._decoded.get(key, ())
        if entry == ():
            entry = None
            try:
                dbc_msg = db.get_message_by_frame_id(ident)
            except KeyError:
                dbc_msg = None
            if dbc_msg is not None and dbc_msg.is_extended_frame == extended:
                names = [sig.name for sig in dbc_msg.signals]
                msgdef = ("builtin_interfaces/Time stamp\n" + "".join(f"float64 {snake(n)}\n" for n in names)
                          + _SEP + _TIME_MSGDEF)
                schema = self._schema(f"canarm_hil/msg/{type_name(dbc_msg.name)}", msgdef)
                channel = self._channel(f"/can/{bus}/{dbc_msg.name}", schema)
                # FastMessage's decode where the layout allows it: cantools' values, a fraction of its cost
                entry = (fast_message(dbc_msg), names, channel, struct.Struct("<iI" + "d" * len(names)))
            self._decoded[key] = entry
        if entry is None:
            return
        dbc_msg, names, channel, packer = entry
        if len(data) != dbc_msg.length:
            return  # malformed: the raw frame is logged, nothing to decode
        try:
            values = dbc_msg.decode(data, decode_choices=False)
        except Exception:
            return
        payload = _CDR_LE + packer.pack(ns // 1_000_000_000, ns % 1_000_000_000,
                                        *(float(values.get(n, math.nan)) for n in names))
        self._add(channel, ns, payload)

    @property
    def state_channel(self) -> int:
        """The MCAP channel id of /master/state."""
        return self._state_channel

    def master_state(self, ns: int, task_time: float, joint: int, command: float, force: float,
                     task_error: float) -> None:
        payload = _CDR_LE + _STATE.pack(ns // 1_000_000_000, ns % 1_000_000_000, task_time, joint, command, force,
                                        task_error)
        self._add(self._state_channel, ns, payload)

    def event(self, ns: int, task_time: float, text: str) -> None:
        raw = text.encode() + b"\0"
        payload = _CDR_LE + _EVENT_HEAD.pack(ns // 1_000_000_000, ns % 1_000_000_000, task_time, len(raw)) + raw
        self._add(self._event_channel, ns, payload)

    def maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= self.flush_interval:
            self._w.flush()
            self._last_flush = now

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._finalizer.detach()
            try:
                self._w.finish()
            finally:
                self._file.close()
                if self._index_spool is not None:
                    self._index_spool.close()


def _finish_dropped(writer: McapWriter, file, index_spool: _ChunkIndexSpool | None) -> None:
    """McapLog.close for a log collected unclosed (its finalizer)."""
    try:
        writer.finish()
    except Exception:  # (at interpreter exit the modules it needs may be gone)
        pass
    finally:
        file.close()
        if index_spool is not None:
            index_spool.close()


# -- reading ----------------------------------------------------------------------------------
# Logs are read as a stream of records, in one pass, whether the writer finished them or not: the
# metadata (the file's second record) and every chunk up to where a killed writer stopped are
# recovered, a damaged record is skipped (chunks carry a CRC of their contents) and reading goes on
# with the next one. Only the channels this project reads are decoded.

MAGIC = b"\x89MCAP0\r\n"
MAX_CHUNK_BYTES = 1 << 30  # a chunk that claims more is damaged (this project writes 256 KB chunks)
REORDER_FRAMES = 10_000  # frames a streaming reader holds back to hand them out in log-time order


@dataclass
class LogContents:
    frames: list[tuple[str, can.Message]] = field(default_factory=list)  # (bus, frame) in log-time order
    states: list[dict] = field(default_factory=list)
    events: list[tuple[float, str]] = field(default_factory=list)
    metadata: dict[str, str] = field(default_factory=dict)
    complete: bool = True  # False: the writer did not finish (killed); contents are what was recovered
    warnings: list[str] = field(default_factory=list)  # what was damaged, skipped or not finished
    buses: list[str] = field(default_factory=list)  # every bus with a frame channel, frames or not

    @property
    def warning(self) -> str | None:
        return "; ".join(self.warnings) if self.warnings else None


def _check_magic(path: Path) -> None:
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
    except OSError as exc:
        raise LogError(f"{path}: cannot read: {exc.strerror}") from exc
    if head != MAGIC:
        raise LogError(f"{path}: not an MCAP file")


class _Damaged(ValueError):
    pass


def _record_stream(body: bytes) -> ReadDataStream:
    return ReadDataStream(BytesIO(body))


def _chunk_data(chunk) -> bytes:
    """A chunk's records, decompressed and checked against the chunk's size and CRC."""
    if chunk.uncompressed_size > MAX_CHUNK_BYTES:
        raise _Damaged(f"claims {chunk.uncompressed_size} bytes")
    if chunk.compression == "zstd":
        size = zstandard.frame_content_size(chunk.data)
        if size not in (-1, chunk.uncompressed_size):
            raise _Damaged(f"its zstd frame holds {size} bytes, the chunk says {chunk.uncompressed_size}")
        data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        try:
            import lz4.frame
        except ImportError:
            raise _Damaged("lz4-compressed, and the lz4 package is not installed") from None
        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise _Damaged(f"unknown compression {chunk.compression!r}")
    if len(data) != chunk.uncompressed_size:
        raise _Damaged(f"{len(data)} bytes, the chunk says {chunk.uncompressed_size}")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise _Damaged("its CRC does not match its contents")
    return data


def _describe(msg: can.Message) -> str:
    return f"id 0x{msg.arbitration_id:X}, dlc {msg.dlc}"


class LogStream:
    """One pass over a log's records in file order. Iterating yields ``("frame", (bus, msg))``,
    ``("state", dict)`` and ``("event", (task_time, text))``; `metadata` is set as soon as its record
    is read (before any message), `complete`, `buses` and `warnings()` are final once iteration ends.

    Raises LogError at once for a file that cannot be read or is not MCAP; damage later in the file
    ends or skips part of the reading, and `warnings()` says what."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        _check_magic(self.path)
        self.metadata: dict[str, str] = {}
        self.complete = False
        self.buses: list[str] = []
        self.frames = 0
        self.last_time: float | None = None
        self.stopped: str | None = None  # why reading ended before the footer
        self._schemas: dict[int, object] = {}
        self._channels: dict[int, object] = {}
        self._kinds: dict[int, tuple | None] = {}  # channel id -> what it carries, None: not read
        self._decoders: dict[int, object] = {}
        self._skipped: dict[str, list] = {}  # what -> [count, the first one's description]

    def _skip(self, what: str, first: str) -> None:
        entry = self._skipped.setdefault(what, [0, first])
        entry[0] += 1

    def __iter__(self):
        size = self.path.stat().st_size
        with open(self.path, "rb") as fh:
            fh.seek(len(MAGIC))
            pos = len(MAGIC)
            while True:
                head = fh.read(9)
                if len(head) < 9:
                    self.stopped = f"it ends at byte {pos + len(head)}" + (", inside a record" if head else "")
                    return
                opcode, length = struct.unpack("<BQ", head)
                if length > size - pos - 9:
                    self.stopped = f"it ends inside the record at byte {pos}"
                    return
                body = fh.read(length)
                start, pos = pos, pos + 9 + length
                if opcode == 0x02:  # footer: the writer finished the file
                    if fh.read(8) == MAGIC:
                        self.complete = True
                    else:
                        self.stopped = "no MCAP magic after its footer"
                    return
                try:
                    items = self._record(opcode, body)
                except Exception as exc:  # noqa: BLE001 - a damaged record: skip it, read on
                    self._skip("damaged record(s)", f"opcode 0x{opcode:02X} at byte {start}: "
                               f"{exc or type(exc).__name__}")
                    continue
                yield from items

    def _record(self, opcode: int, body: bytes) -> list:
        if opcode == 0x05:
            return self._message(Message.read(_record_stream(body), len(body)))
        if opcode == 0x06:
            data = _chunk_data(Chunk.read(_record_stream(body)))
            items, pos = [], 0
            while pos < len(data):
                if len(data) - pos < 9:
                    raise _Damaged("a record cut off at its end")
                inner, length = struct.unpack_from("<BQ", data, pos)
                if length > len(data) - pos - 9:
                    raise _Damaged("a record longer than the chunk")
                if inner in (0x03, 0x04, 0x05):  # schema, channel, message; nothing else goes in a chunk
                    items += self._record(inner, data[pos + 9:pos + 9 + length])
                pos += 9 + length
            return items
        if opcode == 0x03:
            schema = Schema.read(_record_stream(body))
            self._schemas[schema.id] = schema
        elif opcode == 0x04:
            channel = Channel.read(_record_stream(body))
            self._channels[channel.id] = channel
            self._kinds.pop(channel.id, None)
        elif opcode == 0x0C:
            record = Metadata.read(_record_stream(body))
            if record.name == METADATA_NAME:
                self.metadata = dict(record.metadata)
        elif opcode == 0x01:
            Header.read(_record_stream(body))
        return []

    def _kind(self, channel_id: int):
        if channel_id in self._kinds:
            return self._kinds[channel_id]
        channel = self._channels.get(channel_id)
        schema = self._schemas.get(channel.schema_id) if channel is not None else None
        kind = None
        if schema is not None:
            topic = channel.topic
            if schema.name == FRAME_TYPE:
                match = re.fullmatch(r"/can/([^/]+)", topic)
                bus = match.group(1) if match else (topic.strip("/") or "can")
                kind = ("frame", bus)
                if bus not in self.buses:
                    self.buses.append(bus)
            elif topic == "/master/state" and schema.name == STATE_TYPE:
                kind = ("state",)
            elif topic == "/master/events" and schema.name == EVENT_TYPE:
                kind = ("event",)
        if kind is not None:
            try:
                decoder = DecoderFactory().decoder_for(channel.message_encoding, schema)
            except Exception as exc:  # noqa: BLE001 - a schema its decoder cannot parse
                self._skip("channel(s) whose schema does not parse", f"{channel.topic}: {exc}")
                decoder = None
            if decoder is None:
                kind = None
            else:
                self._decoders[channel_id] = decoder
        if channel is not None:
            self._kinds[channel_id] = kind
        return kind

    def _message(self, message) -> list:
        kind = self._kind(message.channel_id)
        if kind is None:
            if message.channel_id not in self._channels:
                self._skip("message(s) of no known channel", f"channel id {message.channel_id}")
            return []
        try:
            decoded = self._decoders[message.channel_id](message.data)
            if kind[0] == "frame":
                msg = _frame_of(kind[1], decoded)
            elif kind[0] == "state":
                item = {"t": float(decoded.task_time), "joint": int(decoded.joint), "command": float(decoded.command),
                        "force": float(decoded.force), "task_error": float(decoded.task_error)}
                return [("state", item)]
            else:
                return [("event", (float(decoded.task_time), str(decoded.text)))]
        except Exception as exc:  # noqa: BLE001 - does not decode as its schema says
            self._skip("message(s) that do not decode as their schema",
                       f"{self._channels[message.channel_id].topic}: {exc or type(exc).__name__}")
            return []
        if msg.dlc > 8 or msg.arbitration_id > (0x1FFFFFFF if msg.is_extended_id or msg.is_error_frame else 0x7FF):
            self._skip("frame(s) that are not classical CAN frames",
                       f"/can/{kind[1]} at t = {msg.timestamp:.6f} s: {_describe(msg)}")
            return []
        self.frames += 1
        self.last_time = msg.timestamp if self.last_time is None else max(self.last_time, msg.timestamp)
        return [("frame", (kind[1], msg))]

    def warnings(self) -> list[str]:
        out = []
        if not self.complete:
            out.append(f"{self.path}: the writer did not finish the log ({self.stopped}); recovered "
                       f"{self.frames} frames" + (f" up to t = {self.last_time:.3f} s (log time)"
                                                  if self.last_time is not None else ""))
        for what, (count, first) in self._skipped.items():
            out.append(f"{self.path}: skipped {count} {what} (the first: {first})")
        return out


def _frame_of(bus: str, ros_msg) -> can.Message:
    stamp = ros_msg.header.stamp
    dlc = int(ros_msg.dlc)
    return can.Message(timestamp=stamp.sec + stamp.nanosec * 1e-9, arbitration_id=int(ros_msg.id),
                       is_extended_id=bool(ros_msg.is_extended), is_remote_frame=bool(ros_msg.is_rtr),
                       is_error_frame=bool(ros_msg.is_error), dlc=dlc,
                       data=None if ros_msg.is_rtr else bytes(ros_msg.data)[:dlc], channel=bus, check=False)


def read_log(path: str | Path) -> LogContents:
    """Everything in a log, frames in log-time order. A log whose writer was killed is read up to its
    last complete chunk; damaged records are skipped (`warnings` says so)."""
    stream = LogStream(path)
    out = LogContents()
    for kind, item in stream:
        if kind == "frame":
            out.frames.append(item)
        elif kind == "state":
            out.states.append(item)
        else:
            out.events.append(item)
    out.metadata, out.complete, out.buses, out.warnings = stream.metadata, stream.complete, stream.buses, stream.warnings()
    if not out.frames and not out.states and not stream.complete:
        raise LogError(f"{stream.path}: no readable messages (damaged MCAP file: {stream.stopped})")
    out.frames.sort(key=lambda item: item[1].timestamp)
    return out


def iter_frames(stream: LogStream, hold: int = REORDER_FRAMES) -> Iterator[tuple[str, can.Message]]:
    """The frames of a log as it is read, (bus, frame), in log-time order wherever no frame is more
    than `hold` frames out of place in the file (those of this project's writers are not): memory
    stays bounded whatever the log's length."""
    held: list = []
    for seq, (kind, item) in enumerate(stream):
        if kind != "frame":
            continue
        heapq.heappush(held, (item[1].timestamp, seq, item))
        if len(held) > hold:
            yield heapq.heappop(held)[2]
    while held:
        yield heapq.heappop(held)[2]


# -- the run's parameters, from the metadata ------------------------------------------------------

def _finite(text: str) -> float:
    x = float(text)
    if not math.isfinite(x):
        raise ValueError(text)
    return x


def _positive(text: str) -> float:
    x = _finite(text)
    if x <= 0:
        raise ValueError(text)
    return x


def _bitrate(text: str) -> int:
    x = int(text)
    if not 1_000 <= x <= 1_000_000:
        raise ValueError(text)
    return x


def _node_ids(text: str) -> list[int]:
    ids = [int(x) for x in text.split(",")]
    if not ids or not all(1 <= i <= 127 for i in ids):
        raise ValueError(text)
    return ids


def _rules(text: str) -> list[str]:
    rules = json.loads(text)
    if not isinstance(rules, list) or not all(isinstance(r, str) for r in rules):
        raise ValueError(text)
    return rules


# metadata key (or prefix_*) -> (parser, what a value must be)
METADATA_VALUES = {
    "rate": (_positive, "a rate > 0 (msg/s)"),
    "duration": (_positive, "a duration > 0 (s)"),
    "force_target": (_finite, "a finite number (N)"),
    "task_time_zero_ns": (int, "an integer (ns)"),
    "seed": (int, "an integer"),
    "joint_ids": (_node_ids, "a comma-separated list of node ids 1..127"),
    "bitrate_*": (_bitrate, "a bit rate of 1000..1000000 bit/s"),
    "faults_*": (_rules, "a JSON list of fault rules"),
}


def run_values(contents: LogContents, path: str | Path) -> tuple[dict, list[str]]:
    """The run's parameters from a log's metadata: the values of METADATA_VALUES parsed (bitrate_arm
    -> int, ...), the others as text. A value that does not parse is left out, with a warning that
    names the key and the value (the log is still read: nothing in it is lost)."""
    values, warned = {}, []
    for key, text in contents.metadata.items():
        spec = METADATA_VALUES.get(key) or METADATA_VALUES.get(key.split("_")[0] + "_*")
        if spec is None:
            values[key] = text
            continue
        parse, what = spec
        try:
            values[key] = parse(text)
        except (ValueError, TypeError, OverflowError):
            shown = text if len(text) <= 60 else text[:57] + "..."
            warned.append(f"{path}: metadata {key}={shown!r} is not {what}: ignored")
    return values, warned


# -- python-can plugins ------------------------------------------------------------------------

allow_mcap_rotation()


class McapCanWriter(can.io.generic.SizedMessageWriter):
    """python-can writer for ``.mcap`` files (entry point ``can.io.message_writer``):
    ``python -m can.logger -i hil -c arm -f run.mcap``. Frames go to ``/can/<channel>``.

    A `SizedMessageWriter`: ``python -m can.logger --file-size N`` starts a new file once `file_size()`
    (the bytes written, whole chunks) reaches N; each file is a finished MCAP log."""

    CHUNK_BYTES = 64 * 1024  # frames are written in chunks of about this much (uncompressed)

    def __init__(self, file, **kwargs) -> None:
        if kwargs.get("append"):
            raise ValueError(f"{file}: appending to an MCAP file is not supported")
        if not isinstance(file, (str, Path)):
            raise TypeError(f"McapCanWriter writes to a file name, not to {type(file).__name__}")
        super().__init__(file, **kwargs)
        self.log = McapLog(file, metadata={"writer": "python-can logger"}, chunk_size=self.CHUNK_BYTES)
        self.default_bus = str(kwargs.get("channel") or "can0")

    def on_message_received(self, msg: can.Message) -> None:
        self.log.frame(msg, str(msg.channel) if msg.channel is not None else self.default_bus)

    def stop(self) -> None:
        self.log.close()

    def file_size(self) -> int:
        return self.log._file.tell() if not self.log.closed else self.log.path.stat().st_size


class McapCanReader(can.io.generic.MessageReader):
    """python-can reader for ``.mcap`` files (entry point ``can.io.message_reader``):
    ``python -m can.player run.mcap``, ``python -m can.logconvert run.mcap run.blf``.

    Streams: frames are decoded as they are read, a chunk at a time (see `iter_frames`). What a
    damaged or unfinished file lacks is told, as a warning, when the iteration ends."""

    def __init__(self, file, **kwargs) -> None:
        name = getattr(file, "name", file)
        try:
            self._stream = LogStream(name)
        except LogError as exc:
            raise ValueError(str(exc)) from exc

    def __iter__(self) -> Iterator[can.Message]:
        for _, msg in iter_frames(self._stream):
            yield msg
        for text in self._stream.warnings():
            warnings.warn(text, stacklevel=2)

    def stop(self) -> None:
        pass
