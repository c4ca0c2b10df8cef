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

import math
import re
import struct
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import can
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER as MCAP_LIBRARY
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_ros2.decoder import DecoderFactory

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


class McapLog:
    """Writes frames, decoded signals, master state and events to an MCAP file."""

    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None, databases: dict | None = None,
                 flush_interval: float = 1.0, chunk_size: int = 256 * 1024) -> None:
        self.path = Path(path)
        self._file = open(self.path, "wb")
        self._w = McapWriter(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile="ros2", library=f"canarm-hil; {MCAP_LIBRARY}")
        self._frame_schema = self._schema(FRAME_TYPE, FRAME_MSGDEF)
        self._state_channel = self._channel("/master/state", self._schema(STATE_TYPE, STATE_MSGDEF))
        self._event_channel = self._channel("/master/events", self._schema(EVENT_TYPE, EVENT_MSGDEF))
        self._bus_channels: dict[str, tuple[int, bytes]] = {}  # bus -> channel id, encoded frame_id
        self._databases = databases or {}  # bus name -> cantools database
        self._decoded: dict[tuple[str, int, bool], tuple | None] = {}
        self.flush_interval = flush_interval
        self._last_flush = time.monotonic()
        self.frames = 0
        self.closed = False
        if metadata:
            self._w.add_metadata(METADATA_NAME, {k: str(v) for k, v in metadata.items()})

    def _schema(self, name: str, msgdef: str) -> int:
        return self._w.register_schema(name, SchemaEncoding.ROS2, msgdef.encode())

    def _channel(self, topic: str, schema_id: int) -> int:
        return self._w.register_channel(topic, MessageEncoding.CDR, schema_id)

    # -- writing ------------------------------------------------------------------------------
    def frame(self, msg: can.Message, bus: str, log_time_ns: int | None = None) -> None:
        ns = int(round(msg.timestamp * 1e9)) if log_time_ns is None else log_time_ns
        channel = self._bus_channels.get(bus)
        if channel is None:
            channel = (self._channel(f"/can/{bus}", self._frame_schema), _cdr_string_at(bus, 8))
            self._bus_channels[bus] = channel
        data = bytes(msg.data) if not msg.is_remote_frame else b""
        self._w.add_message(channel[0], log_time=ns, publish_time=ns, data=cdr_frame(
            ns, channel[1], msg.arbitration_id, bool(msg.is_remote_frame), bool(msg.is_extended_id),
            bool(msg.is_error_frame), msg.dlc, data.ljust(8, b"\0")[:8]))
        self.frames += 1
        self._write_decoded(msg, bus, ns, data)
        self.maybe_flush()

    def _write_decoded(self, msg: can.Message, bus: str, ns: int, data: bytes) -> None:
        db = self._databases.get(bus)
        if db is None or msg.is_remote_frame or msg.is_error_frame:
            return
        key = (bus, msg.arbitration_id, bool(msg.is_extended_id))
        entry = self._decoded.get(key, ())
        if entry == ():
            entry = None
            try:
                dbc_msg = db.get_message_by_frame_id(msg.arbitration_id)
            except KeyError:
                dbc_msg = None
            if dbc_msg is not None and dbc_msg.is_extended_frame == bool(msg.is_extended_id):
                names = [sig.name for sig in dbc_msg.signals]
                msgdef = ("builtin_interfaces/Time stamp\n" + "".join(f"float64 {snake(n)}\n" for n in names)
                          + _SEP + _TIME_MSGDEF)
                schema = self._schema(f"canarm_hil/msg/{type_name(dbc_msg.name)}", msgdef)
                channel = self._channel(f"/can/{bus}/{dbc_msg.name}", schema)
                entry = (dbc_msg, names, channel, struct.Struct("<iI" + "d" * len(names)))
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
        self._w.add_message(channel, log_time=ns, publish_time=ns, data=payload)

    def master_state(self, ns: int, task_time: float, joint: int, command: float, force: float,
                     task_error: float) -> None:
        payload = _CDR_LE + _STATE.pack(ns // 1_000_000_000, ns % 1_000_000_000, task_time, joint, command, force,
                                        task_error)
        self._w.add_message(self._state_channel, log_time=ns, publish_time=ns, data=payload)

    def event(self, ns: int, task_time: float, text: str) -> None:
        raw = text.encode() + b"\0"
        payload = _CDR_LE + _EVENT_HEAD.pack(ns // 1_000_000_000, ns % 1_000_000_000, task_time, len(raw)) + raw
        self._w.add_message(self._event_channel, log_time=ns, publish_time=ns, data=payload)

    def maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= self.flush_interval:
            self._w.flush()
            self._last_flush = now

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._w.finish()
            self._file.close()


# -- reading ----------------------------------------------------------------------------------

@dataclass
class LogContents:
    frames: list[tuple[str, can.Message]] = field(default_factory=list)  # (bus, frame) in log-time order
    states: list[dict] = field(default_factory=list)
    events: list[tuple[float, str]] = field(default_factory=list)
    metadata: dict[str, str] = field(default_factory=dict)
    complete: bool = True  # False: the writer did not finish (killed); contents are what was recovered
    warning: str | None = None


def _check_magic(path: Path) -> None:
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
    except OSError as exc:
        raise LogError(f"{path}: cannot read: {exc.strerror}") from exc
    if head != b"\x89MCAP0\r\n":
        raise LogError(f"{path}: not an MCAP file")


def _frame_of(bus: str, ros_msg) -> can.Message:
    stamp = ros_msg.header.stamp
    dlc = int(ros_msg.dlc)
    return can.Message(timestamp=stamp.sec + stamp.nanosec * 1e-9, arbitration_id=int(ros_msg.id),
                       is_extended_id=bool(ros_msg.is_extended), is_remote_frame=bool(ros_msg.is_rtr),
                       is_error_frame=bool(ros_msg.is_error), dlc=dlc,
                       data=None if ros_msg.is_rtr else bytes(ros_msg.data)[:dlc], channel=bus, check=False)


def read_log(path: str | Path, topics_prefix: str = "/") -> LogContents:
    """Everything in a log. A log whose writer was killed is read up to its last complete chunk."""
    path = Path(path)
    _check_magic(path)
    out = LogContents()
    try:
        _read_into(path, out, seeking=True)
        return out
    except Exception:  # no footer or summary (killed writer), or damage: read it as a stream
        out = LogContents(complete=False)
    try:
        _read_into(path, out, seeking=False)
    except Exception as exc:  # the stream ends inside a record: keep what came before
        out.warning = f"{path}: the writer did not finish the log (it ends with {type(exc).__name__})"
    if not out.frames and not out.states:
        raise LogError(f"{path}: no readable messages (damaged MCAP file)")
    out.frames.sort(key=lambda item: item[1].timestamp)
    last = out.frames[-1][1].timestamp if out.frames else None
    out.warning = ((out.warning or f"{path}: the writer did not finish the log") +
                   f"; recovered {len(out.frames)} frames" +
                   (f" up to t = {last:.3f} s (log time)" if last is not None else ""))
    return out


def _read_into(path: Path, out: LogContents, seeking: bool) -> None:
    fh = open(path, "rb")
    try:
        reader = (make_reader(fh, decoder_factories=[DecoderFactory()]) if seeking
                  else NonSeekingReader(fh, decoder_factories=[DecoderFactory()]))
        if seeking:
            for record in reader.iter_metadata():
                if record.name == METADATA_NAME:
                    out.metadata = dict(record.metadata)
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=seeking):
            topic = channel.topic
            if schema is not None and schema.name == FRAME_TYPE:
                out.frames.append((topic.split("/")[2], _frame_of(topic.split("/")[2], decoded)))
            elif topic == "/master/state":
                out.states.append({"t": decoded.task_time, "joint": decoded.joint, "command": decoded.command,
                                   "force": decoded.force, "task_error": decoded.task_error})
            elif topic == "/master/events":
                out.events.append((decoded.task_time, decoded.text))
        if not seeking:
            fh.seek(0)
            for record in NonSeekingReader(fh).iter_metadata():
                if record.name == METADATA_NAME:
                    out.metadata = dict(record.metadata)
    except McapError:
        raise
    finally:
        fh.close()


# -- python-can plugins ------------------------------------------------------------------------

class McapCanWriter(can.io.generic.MessageWriter):
    """python-can writer for ``.mcap`` files (entry point ``can.io.message_writer``):
    ``python -m can.logger -i hil -c arm -f run.mcap``. Frames go to ``/can/<channel>``."""

    def __init__(self, file, **kwargs) -> None:
        self.log = McapLog(file, metadata={"writer": "python-can logger"})
        self.default_bus = str(kwargs.get("channel") or "can0")

    def on_message_received(self, msg: can.Message) -> None:
        self.log.frame(msg, str(msg.channel) if msg.channel is not None else self.default_bus)

    def stop(self) -> None:
        self.log.close()

    def file_size(self) -> int:
        return self.log.path.stat().st_size


class McapCanReader(can.io.generic.MessageReader):
    """python-can reader for ``.mcap`` files (entry point ``can.io.message_reader``):
    ``python -m can.player run.mcap``, ``python -m can.logconvert run.mcap run.blf``."""

    def __init__(self, file, **kwargs) -> None:
        try:
            self.contents = read_log(file)
        except LogError as exc:
            raise ValueError(str(exc)) from exc
        if self.contents.warning:
            warnings.warn(self.contents.warning, stacklevel=2)

    def __iter__(self) -> Iterator[can.Message]:
        for _, msg in self.contents.frames:
            yield msg

    def stop(self) -> None:
        pass
