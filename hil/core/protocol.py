"""Roles to DBC messages: every frame of the arm and sensor buses is encoded and decoded here, by cantools.

A scenario maps roles (command, state, heartbeat, ...) to message and signal names of a DBC file, so
an arm with another protocol is a new DBC plus a new mapping, not new code. Message names may contain
``{id}``, replaced by the node id.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from functools import lru_cache
from pathlib import Path
from typing import cast

import can
import cantools
from cantools.database.conversion import (
    IdentityConversion,
    LinearConversion,
    LinearIntegerConversion,
    NamedSignalConversion,
)

from dbc import path as dbc_path
from hil.core._ccodec import Layout

# CANopen NMT commands and states, CiA 402 controlwords
NMT_START, NMT_STOP, NMT_PREOP, NMT_RESET_NODE, NMT_RESET_COMM = 0x01, 0x02, 0x80, 0x81, 0x82
HB_BOOTUP, HB_STOPPED, HB_OPERATIONAL, HB_PREOPERATIONAL = 0x00, 0x04, 0x05, 0x7F
CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OPERATION, CW_DISABLE_VOLTAGE, CW_FAULT_RESET = 0x06, 0x07, 0x0F, 0x00, 0x80


class ProtocolError(ValueError):
    """A DBC file or role mapping that does not fit."""


class FrameError(ValueError):
    """A frame with a known identifier that cannot be decoded (wrong length, bad content)."""


@dataclass(frozen=True)
class ArmMapping:
    dbc: str = "arm.dbc"
    command_message: str = "RPDO1_J{id}"
    command_control: str = "Controlword"
    command_velocity: str = "TargetVelocity"
    state_message: str = "TPDO1_J{id}"
    state_status: str = "Statusword"
    state_position: str = "PositionActual"
    state_velocity: str = "VelocityActual"
    emcy_message: str = "EMCY_J{id}"
    heartbeat_message: str = "HB_J{id}"
    heartbeat_state: str = "NMTState"
    master_heartbeat_message: str = "HB_Master"
    sync_message: str = "SYNC"
    nmt_message: str = "NMT"

    @classmethod
    def from_dict(cls, data: dict) -> ArmMapping:
        names = {f.name for f in fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ProtocolError(f"unknown protocol key(s): {', '.join(sorted(unknown))}")
        return cls(**data)


@dataclass(frozen=True)
class SensorMapping:
    dbc: str = "sensor.dbc"
    force_message: str = "FT_Force"
    force_signals: tuple[str, str, str] = ("Fx", "Fy", "Fz")
    counter_signal: str = "Counter"
    heartbeat_message: str = "HB_FT"


def load_dbc(name: str, base: Path | None = None) -> cantools.database.can.Database:
    """Load a DBC by path, relative to `base`, or by the name of a shipped file."""
    candidates = [Path(name)] if Path(name).is_absolute() else (
        ([base / name] if base else []) + [Path(name), dbc_path(name)])
    for candidate in candidates:
        if candidate.is_file():
            stat = candidate.stat()
            return _parse_dbc(str(candidate.resolve()), stat.st_mtime_ns, stat.st_size)
    raise ProtocolError(f"DBC file {name!r} not found")


@lru_cache(maxsize=32)
def _parse_dbc(path: str, mtime_ns: int, size: int) -> cantools.database.can.Database:
    """One parse per file version and process (a sweep builds an arm per run; the codecs only read
    the database)."""
    try:
        # (a DBC file loads as a CAN database: cantools's return type also names its diagnostics one)
        db = cast(cantools.database.can.Database, cantools.database.load_file(path, database_format="dbc"))
    except Exception as exc:  # cantools raises several types for bad files
        raise ProtocolError(f"{path}: not a valid DBC file: {exc}") from exc
    seen: dict[tuple[int, bool], str] = {}
    for msg in db.messages:
        if msg.length > 8:
            raise ProtocolError(f"{path}: message {msg.name!r} has {msg.length} data bytes: classical CAN "
                                "carries at most 8")
        key = (msg.frame_id, msg.is_extended_frame)
        if key in seen:
            raise ProtocolError(f"{path}: messages {seen[key]!r} and {msg.name!r} have the same identifier "
                                f"0x{msg.frame_id:X}")
        seen[key] = msg.name
    return db


def _message(db, template: str, node_id: int | None = None):
    try:
        name = template.format(id=node_id) if node_id is not None else template
    except (KeyError, IndexError, ValueError) as exc:
        raise ProtocolError(f"message name {template!r}: the only placeholder is {{id}} ({exc!r})") from None
    try:
        return db.get_message_by_name(name)
    except KeyError:
        raise ProtocolError(f"DBC has no message {name!r}") from None


def _check_signals(message, *names: str) -> None:
    have = {s.name for s in message.signals}
    for name in names:
        if name not in have:
            raise ProtocolError(f"DBC message {message.name!r} has no signal {name!r}")


def encodable_range(signal) -> tuple[float, float]:
    """The physical values a DBC signal can carry: its declared minimum and maximum, within what its
    raw bits hold (scaled and offset)."""
    if signal.is_float:
        lo, hi = -math.inf, math.inf
    else:
        raw_lo, raw_hi = ((-(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1) if signal.is_signed
                          else (0, (1 << signal.length) - 1))
        ends = (raw_lo * signal.scale + signal.offset, raw_hi * signal.scale + signal.offset)
        lo, hi = min(ends), max(ends)
    if signal.minimum is not None:
        lo = max(lo, signal.minimum)
    if signal.maximum is not None:
        hi = min(hi, signal.maximum)
    return lo, hi


class FastMessage:
    """A cantools message's `encode` and `decode` for the plain layouts the shipped DBC files and
    PDO mappings use (little-endian integer signals, linear scaling, no multiplexing), with the
    bit positions and scalings worked out once: the same bytes and values as cantools, a fraction
    of its per-call cost (every frame of a run is encoded and decoded). Anything off that path
    (a missing or unknown signal, a value out of range or not a number, a wrong length, value-table
    names asked for) is handed to cantools itself, so errors are cantools' own. Other attributes are
    the message's.

    `fast_message(msg)` gives one where the layout allows it, else the cantools message.

    The loop over the signals runs compiled (hil/core/_ccodec.c, the same operations) where every
    signal has identity or linear scaling and at most 63 bits; the Python loop below is the path
    for the rest."""

    def __init__(self, msg) -> None:
        self.message = msg
        self.length = msg.length
        self.name, self.frame_id, self.is_extended_frame = msg.name, msg.frame_id, msg.is_extended_frame
        self.names = frozenset(sig.name for sig in msg.signals)
        self._signals = []
        self._choices = any(sig.conversion.choices for sig in msg.signals)
        for sig in msg.signals:
            conv = _plain(sig.conversion)
            mask = (1 << sig.length) - 1
            lo, hi = ((-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1) if sig.is_signed else (0, mask))
            tol = abs(conv.scale) * 1e-6  # cantools' tolerance of its range check
            # how cantools scales: 0 identity (round), 1 linear ((v - offset) / scale, rounded), 2 its own method
            kind = 0 if type(conv) is IdentityConversion else 1 if type(conv) is LinearConversion else 2
            self._signals.append((sig.name, sig.start, mask, sig.is_signed, 1 << (sig.length - 1),
                                  conv.numeric_scaled_to_raw, lo, hi,
                                  -math.inf if sig.minimum is None else sig.minimum - tol,
                                  math.inf if sig.maximum is None else sig.maximum + tol,
                                  kind, conv.scale, conv.offset))
        self._order = tuple(sig.name for sig in msg.signals)
        self._compiled = self._layout()

    def _layout(self) -> Layout | None:
        # (beyond 52 bits an int scale's product is exact in Python and rounded in C: the Python loop)
        if any(kind == 2 or mask.bit_length() > 52 for _, _, mask, *_, kind, _, _ in self._signals):
            return None
        try:
            return Layout(self.length, [(name, start, mask.bit_length(), signed, kind, float(scale), float(offset),
                                         lo, hi, float(vmin), float(vmax))
                                        for name, start, mask, signed, _, _, lo, hi, vmin, vmax, kind, scale, offset
                                        in self._signals])
        except (ValueError, OverflowError, TypeError):  # a 64-bit signal: the Python loop
            return None

    @staticmethod
    def supports(msg) -> bool:
        return (not msg.is_container and not msg.is_multiplexed() and msg.length <= 8
                and all(sig.byte_order == "little_endian" and not sig.is_float
                        and type(_plain(sig.conversion)) in (IdentityConversion, LinearConversion,
                                                             LinearIntegerConversion)
                        and not sig.is_multiplexer and sig.multiplexer_ids is None
                        for sig in msg.signals))

    def __getattr__(self, name):
        return getattr(self.message, name)

    def encode(self, data, scaling: bool = True, padding: bool = False, strict: bool = True) -> bytes:
        if not scaling or padding or type(data) is not dict or (strict and data.keys() != self.names):
            return self.message.encode(data, scaling=scaling, padding=padding, strict=strict)
        if self._compiled is not None:
            out = self._compiled.encode(data, strict)
            return self.message.encode(data, scaling=scaling, padding=padding, strict=strict) if out is None else out
        acc = 0
        for name, start, mask, _, _, to_raw, lo, hi, vmin, vmax, kind, scale, offset in self._signals:
            value = data.get(name)
            if not isinstance(value, (int, float)) or (strict and not vmin <= value <= vmax):
                return self.message.encode(data, scaling=scaling, padding=padding, strict=strict)
            # cantools' conversions, inlined (the same operations; see cantools.database.conversion)
            raw = round(value) if kind == 0 else round((value - offset) / scale) if kind == 1 else to_raw(value)
            if not lo <= raw <= hi:
                return self.message.encode(data, scaling=scaling, padding=padding, strict=strict)
            acc |= (raw & mask) << start
        return acc.to_bytes(self.length, "little")

    def encode_values(self, values) -> bytes:
        """`encode` with strict=False of the signals' values in the message's signal order (no dict)."""
        if self._compiled is not None:
            out = self._compiled.encode_values(values)
            return self.encode(dict(zip(self._order, values)), strict=False) if out is None else out
        acc = 0
        for value, (_, start, mask, _, _, to_raw, lo, hi, _, _, kind, scale, offset) in zip(values, self._signals):
            if not isinstance(value, (int, float)):
                return self.encode(dict(zip(self._order, values)), strict=False)
            raw = round(value) if kind == 0 else round((value - offset) / scale) if kind == 1 else to_raw(value)
            if not lo <= raw <= hi:
                return self.encode(dict(zip(self._order, values)), strict=False)
            acc |= (raw & mask) << start
        return acc.to_bytes(self.length, "little")

    def decode(self, data: bytes, decode_choices: bool = True, scaling: bool = True,
               decode_containers: bool = False, allow_truncated: bool = False, allow_excess: bool = True):
        if len(data) != self.length or not scaling or (decode_choices and self._choices):
            return self.message.decode(data, decode_choices=decode_choices, scaling=scaling,
                                       decode_containers=decode_containers, allow_truncated=allow_truncated,
                                       allow_excess=allow_excess)
        if self._compiled is not None:
            return self._compiled.decode(data)
        bits = int.from_bytes(data, "little")
        out = {}
        for name, start, mask, signed, sign, _, _, _, _, _, kind, scale, offset in self._signals:
            raw = (bits >> start) & mask
            if signed and raw & sign:
                raw -= mask + 1
            out[name] = raw if kind == 0 else raw * scale + offset
        return out


def _plain(conversion):
    """The numeric conversion of a signal (a value table's scaling without the table)."""
    return conversion._conversion if type(conversion) is NamedSignalConversion else conversion


def fast_message(msg):
    """`FastMessage(msg)` where its layout allows, else `msg` (see FastMessage)."""
    if isinstance(msg, FastMessage):
        return msg
    return FastMessage(msg) if FastMessage.supports(msg) else msg


class ArmCodec:
    """Encode and decode the arm bus frames for joints with the given node ids (index 0..n-1)."""

    def __init__(self, joint_ids, mapping: ArmMapping | None = None, channel: str = "arm",
                 db=None, base: Path | None = None) -> None:
        self.mapping = m = mapping or ArmMapping()
        self.db = db if db is not None else load_dbc(m.dbc, base)
        self.joint_ids = list(joint_ids)
        self.channel = channel
        # FastMessage where the layout allows: the same bytes as cantools' encode, faster (hot path)
        self._command = [fast_message(_message(self.db, m.command_message, i)) for i in self.joint_ids]
        self._state = [fast_message(_message(self.db, m.state_message, i)) for i in self.joint_ids]
        self._emcy = [fast_message(_message(self.db, m.emcy_message, i)) for i in self.joint_ids]
        self._heartbeat = [fast_message(_message(self.db, m.heartbeat_message, i)) for i in self.joint_ids]
        self._master_hb = fast_message(_message(self.db, m.master_heartbeat_message))
        self._sync = fast_message(_message(self.db, m.sync_message))
        self._nmt = fast_message(_message(self.db, m.nmt_message))
        for msg in self._command:
            _check_signals(msg, m.command_control, m.command_velocity)
        for msg in self._state:
            _check_signals(msg, m.state_status, m.state_position, m.state_velocity)
        for msg in [*self._heartbeat, self._master_hb]:
            _check_signals(msg, m.heartbeat_state)
        # identifier -> (kind, joint index, cantools message)
        self._by_id: dict[int, tuple[str, int, cantools.database.can.Message]] = {}
        roles = [(kind, index, msg) for kind, msgs in (("command", self._command), ("state", self._state),
                                                      ("emcy", self._emcy), ("heartbeat", self._heartbeat))
                 for index, msg in enumerate(msgs)]
        roles += [("master_heartbeat", -1, self._master_hb), ("sync", -1, self._sync), ("nmt", -1, self._nmt)]
        for kind, index, msg in roles:
            if msg.frame_id in self._by_id:
                other = self._by_id[msg.frame_id]
                raise ProtocolError(f"message {msg.name!r} (0x{msg.frame_id:X}) serves two roles: {other[0]} "
                                    f"{other[1] + 1 if other[1] >= 0 else ''} and {kind} "
                                    f"{index + 1 if index >= 0 else ''} (a message name without {{id}}?)")
            self._by_id[msg.frame_id] = (kind, index, msg)
        # (position range, velocity range) of each joint's state frame
        self._state_ranges = [(encodable_range(msg.get_signal_by_name(m.state_position)),
                               encodable_range(msg.get_signal_by_name(m.state_velocity))) for msg in self._state]

    def _frame(self, msg, values: dict, strict: bool = True) -> can.Message:
        return can.Message(arbitration_id=msg.frame_id, data=msg.encode(values, strict=strict),
                           is_extended_id=msg.is_extended_frame, channel=self.channel)

    def command(self, index: int, controlword: int, velocity: float) -> can.Message:
        m = self.mapping
        return self._frame(self._command[index], {m.command_control: controlword, m.command_velocity: velocity})

    def state(self, index: int, status: int, position: float, velocity: float) -> can.Message:
        """A joint's state frame. Position and velocity saturate at what their signals can carry, as a
        drive's actual-value objects do (and so cantools' range check can be skipped: hot path)."""
        m = self.mapping
        (p_lo, p_hi), (v_lo, v_hi) = self._state_ranges[index]
        return self._frame(self._state[index], {m.state_status: status,
                                                m.state_position: min(max(position, p_lo), p_hi),
                                                m.state_velocity: min(max(velocity, v_lo), v_hi)}, strict=False)

    def emcy(self, index: int, error_code: int, reason: int, detail: float = 0.0) -> can.Message:
        msg = self._emcy[index]
        values = {"ErrorCode": error_code, "ErrorRegister": 0x01 if error_code else 0, "Reason": reason,
                  "Detail": detail}
        encoded = {}
        for sig in msg.signals:
            value = values.get(sig.name, 0)
            if sig.minimum is not None and sig.maximum is not None:
                value = min(max(value, sig.minimum), sig.maximum)
            encoded[sig.name] = value
        return self._frame(msg, encoded)

    def frame_id(self, kind: str, index: int = -1) -> int:
        """The identifier of a role ("command", "state", "sync", "nmt", "master_heartbeat", ...)."""
        for ident, (k, i, _) in self._by_id.items():
            if k == kind and i == index:
                return ident
        raise KeyError((kind, index))

    def kind_of(self, frame_id: int) -> tuple[str, int] | None:
        """(kind, joint index) of an identifier, None if unknown."""
        entry = self._by_id.get(frame_id)
        return None if entry is None else (entry[0], entry[1])

    def heartbeat(self, index: int, state: int) -> can.Message:
        return self._frame(self._heartbeat[index], {self.mapping.heartbeat_state: state})

    def master_heartbeat(self, state: int) -> can.Message:
        return self._frame(self._master_hb, {self.mapping.heartbeat_state: state})

    def sync(self) -> can.Message:
        return self._frame(self._sync, {})

    def nmt(self, command: int, node_id: int = 0) -> can.Message:
        sigs = self._nmt.signals
        return self._frame(self._nmt, {sigs[0].name: command, sigs[1].name: node_id})

    def decode(self, frame: can.Message):
        """(kind, joint index, values) of a frame; None for an identifier this codec does not know.

        Raises FrameError for a known identifier whose frame cannot be decoded."""
        entry = self._by_id.get(frame.arbitration_id)
        if entry is None or frame.is_extended_id != entry[2].is_extended_frame:
            return None
        kind, index, msg = entry
        if frame.is_remote_frame or frame.is_error_frame or frame.dlc != msg.length:
            raise FrameError(f"0x{frame.arbitration_id:03X}: expected {msg.length} data bytes, got {frame.dlc}")
        try:
            values = msg.decode(bytes(frame.data), decode_choices=False)
        except Exception as exc:
            raise FrameError(f"0x{frame.arbitration_id:03X}: {exc}") from exc
        return kind, index, values

    def command_fields(self, values: dict) -> tuple[int, float]:
        m = self.mapping
        return int(values[m.command_control]), float(values[m.command_velocity])

    def state_fields(self, values: dict) -> tuple[int, float, float]:
        m = self.mapping
        return int(values[m.state_status]), float(values[m.state_position]), float(values[m.state_velocity])

    def nmt_fields(self, values: dict) -> tuple[int, int]:
        sigs = self._nmt.signals
        return int(values[sigs[0].name]), int(values[sigs[1].name])

    def heartbeat_state(self, values: dict) -> int:
        return int(values[self.mapping.heartbeat_state])

    def command_velocity_range(self) -> tuple[float, float]:
        """The velocities (rad/s) the command frames' velocity signal can carry (every joint's)."""
        ranges = [encodable_range(msg.get_signal_by_name(self.mapping.command_velocity)) for msg in self._command]
        return max(r[0] for r in ranges), min(r[1] for r in ranges)

    def heartbeat_ids(self) -> set[int]:
        """Identifiers of the heartbeats on this bus: the joints' and the master's."""
        return {msg.frame_id for msg in [*self._heartbeat, self._master_hb]}

    def frame_lengths(self) -> dict[str, int]:
        """Data lengths of the command, state and sync frames (for bus capacity planning)."""
        return {"command": self._command[0].length, "state": self._state[0].length, "sync": self._sync.length}


class SensorCodec:
    """Encode and decode the F/T sensor bus frames."""

    def __init__(self, mapping: SensorMapping | None = None, channel: str = "sensor", base: Path | None = None):
        self.mapping = m = mapping or SensorMapping()
        self.db = load_dbc(m.dbc, base)
        self.channel = channel
        self._force = fast_message(_message(self.db, m.force_message))
        _check_signals(self._force, *m.force_signals)
        self._hb = fast_message(_message(self.db, m.heartbeat_message))
        self._force_defaults = {sig.name: 0 for sig in self._force.signals}
        self._force_ranges = {sig.name: (sig.minimum, sig.maximum) for sig in self._force.signals}
        self._force_slots = self._force_fields = None
        order = [sig.name for sig in self._force.signals]
        if isinstance(self._force, FastMessage) and m.counter_signal in order:
            self._force_zeros = [0] * len(order)
            self._force_slots = [order.index(name) for name in m.force_signals]
            self._force_clamps = [self._force_ranges[name] for name in m.force_signals]
            self._counter_slot = order.index(m.counter_signal)
        self._force_names = tuple(m.force_signals) if isinstance(self._force, FastMessage) and \
            self._force._compiled is not None and len(m.force_signals) == 3 else None
        if isinstance(self._force, FastMessage):
            by_name = {sig[0]: sig for sig in self._force._signals}
            self._force_fields = [(start, mask, signed, sign, kind, scale, offset)
                                  for _, start, mask, signed, sign, _, _, _, _, _, kind, scale, offset
                                  in (by_name[name] for name in m.force_signals)]

    def force(self, fx: float, fy: float, fz: float, counter: int) -> can.Message:
        if self._force_slots is not None:  # FastMessage: the values in signal order, no dict
            ordered: list[float] = list(self._force_zeros)
            for i, value, (lo, hi) in zip(self._force_slots, (fx, fy, fz), self._force_clamps):
                ordered[i] = min(max(value, lo), hi)
            ordered[self._counter_slot] = counter & 0xFF
            return can.Message(arbitration_id=self._force.frame_id, data=self._force.encode_values(ordered),
                               is_extended_id=False, channel=self.channel)
        values = dict(self._force_defaults)
        for name, value in zip(self.mapping.force_signals, (fx, fy, fz)):
            lo, hi = self._force_ranges[name]
            values[name] = min(max(value, lo), hi)
        values[self.mapping.counter_signal] = counter & 0xFF
        # every value is clamped to its signal's range: skip cantools' range check (hot path)
        return can.Message(arbitration_id=self._force.frame_id, data=self._force.encode(values, strict=False),
                           is_extended_id=False, channel=self.channel)

    def force_encoding(self):
        """What a compiled sampler needs to encode force frames as `force` does: (compiled layout,
        FastMessage.encode_values, signal count, slots of Fx/Fy/Fz, their (min, max), counter slot);
        None where `force` takes cantools' path."""
        if self._force_slots is None or self._force._compiled is None:
            return None
        return (self._force._compiled, self._force.encode_values, len(self._force_zeros), tuple(self._force_slots),
                tuple(self._force_clamps), self._counter_slot)

    def force_frame(self, data: bytes) -> can.Message:
        """The force frame of encoded `data`."""
        return can.Message(arbitration_id=self._force.frame_id, data=data, is_extended_id=False, channel=self.channel)

    def heartbeat_ids(self) -> set[int]:
        """Identifiers of the heartbeats on this bus: the sensor's."""
        return {self._hb.frame_id}

    def force_length(self) -> int:
        return self._force.length

    def heartbeat(self, state: int) -> can.Message:
        return can.Message(arbitration_id=self._hb.frame_id, data=self._hb.encode({self._hb.signals[0].name: state}),
                           is_extended_id=False, channel=self.channel)

    def decode_force(self, frame: can.Message) -> tuple[float, ...] | None:
        """Force (N) of a force frame, one value per signal of `mapping.force_signals` (Fx, Fy, Fz);
        None for other frames. Raises FrameError for a malformed one."""
        if frame.arbitration_id != self._force.frame_id or frame.is_extended_id:
            return None
        if frame.is_remote_frame or frame.dlc != self._force.length:
            raise FrameError(f"0x{frame.arbitration_id:03X}: expected {self._force.length} data bytes")
        data = bytes(frame.data)
        if self._force_names is not None and len(data) == self._force.length:  # compiled: FastMessage.decode's
            values = self._force._compiled.decode(data)
            x, y, z = self._force_names
            return float(values[x]), float(values[y]), float(values[z])
        if self._force_fields is not None and len(data) == self._force.length:
            # FastMessage.decode of the three force signals alone (the master reads one per sample)
            bits = int.from_bytes(data, "little")
            out = []
            for start, mask, signed, sign, kind, scale, offset in self._force_fields:
                raw = (bits >> start) & mask
                if signed and raw & sign:
                    raw -= mask + 1
                out.append(float(raw if kind == 0 else raw * scale + offset))
            return tuple(out)  # type: ignore[return-value]
        values = self._force.decode(data, decode_choices=False)
        return tuple(float(values[s]) for s in self.mapping.force_signals)
