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
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import can
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer as Ros2Writer

FRAME_TYPE = "can_msgs/msg/Frame"
_TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
_SEP = "=" * 80 + "\n"
FRAME_MSGDEF = ("std_msgs/Header header\nuint32 id\nbool is_rtr\nbool is_extended\nbool is_error\nuint8 dlc\n"
                "uint8[8] data\n" + _SEP + "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
                + _SEP + _TIME)
STATE_TYPE = "canarm_hil/msg/MasterState"
STATE_MSGDEF = ("builtin_interfaces/Time stamp\nfloat64 task_time\nint32 joint\nfloat64 command\nfloat64 force\n"
                "float64 task_error\n" + _SEP + _TIME)
EVENT_TYPE = "canarm_hil/msg/Event"
EVENT_MSGDEF = "builtin_interfaces/Time stamp\nfloat64 task_time\nstring text\n" + _SEP + _TIME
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


def _stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


class _Writer(Ros2Writer):
    def flush(self) -> None:
        """Finish the chunk in progress and flush the file (mcap's Writer.flush)."""
        self._writer.flush()


class McapLog:
    """Writes frames, decoded signals, master state and events to an MCAP file."""

    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None, databases: dict | None = None,
                 flush_interval: float = 1.0, chunk_size: int = 256 * 1024) -> None:
        self.path = Path(path)
        self._file = open(self.path, "wb")
        self._w = _Writer(self._file, chunk_size=chunk_size)
        self._frame_schema = self._w.register_msgdef(FRAME_TYPE, FRAME_MSGDEF)
        self._state_schema = self._w.register_msgdef(STATE_TYPE, STATE_MSGDEF)
        self._event_schema = self._w.register_msgdef(EVENT_TYPE, EVENT_MSGDEF)
        self._databases = databases or {}  # bus name -> cantools database
        self._decoded: dict[tuple[str, int, bool], tuple | None] = {}
        self.flush_interval = flush_interval
        self._last_flush = time.monotonic()
        self.frames = 0
        self.closed = False
        if metadata:
            self._w.add_metadata(METADATA_NAME, {k: str(v) for k, v in metadata.items()})

    # -- writing ------------------------------------------------------------------------------
    def frame(self, msg: can.Message, bus: str, log_time_ns: int | None = None) -> None:
        ns = int(round(msg.timestamp * 1e9)) if log_time_ns is None else log_time_ns
        data = bytes(msg.data) if not msg.is_remote_frame else b""
        self._w.write_message(f"/can/{bus}", self._frame_schema, {
            "header": {"stamp": _stamp(ns), "frame_id": bus}, "id": msg.arbitration_id,
            "is_rtr": bool(msg.is_remote_frame), "is_extended": bool(msg.is_extended_id),
            "is_error": bool(msg.is_error_frame), "dlc": msg.dlc, "data": list(data.ljust(8, b"\0"))},
            log_time=ns, publish_time=ns)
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
                fields = [(s.name, snake(s.name)) for s in dbc_msg.signals]
                msgdef = "builtin_interfaces/Time stamp\n" + "".join(f"float64 {f}\n" for _, f in fields) + _SEP + _TIME
                schema = self._w.register_msgdef(f"canarm_hil/msg/{type_name(dbc_msg.name)}", msgdef)
                entry = (dbc_msg, fields, schema, f"/can/{bus}/{dbc_msg.name}")
            self._decoded[key] = entry
        if entry is None:
            return
        dbc_msg, fields, schema, topic = entry
        if len(data) != dbc_msg.length:
            return  # malformed: the raw frame is logged, nothing to decode
        try:
            values = dbc_msg.decode(data, decode_choices=False)
        except Exception:
            return
        out = {"stamp": _stamp(ns)}
        for name, f in fields:
            out[f] = float(values.get(name, math.nan))
        self._w.write_message(topic, schema, out, log_time=ns, publish_time=ns)

    def master_state(self, ns: int, task_time: float, joint: int, command: float, force: float,
                     task_error: float) -> None:
        self._w.write_message("/master/state", self._state_schema, {
            "stamp": _stamp(ns), "task_time": task_time, "joint": joint, "command": command, "force": force,
            "task_error": task_error}, log_time=ns, publish_time=ns)

    def event(self, ns: int, task_time: float, text: str) -> None:
        self._w.write_message("/master/events", self._event_schema,
                              {"stamp": _stamp(ns), "task_time": task_time, "text": text},
                              log_time=ns, publish_time=ns)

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
