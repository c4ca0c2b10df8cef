"""Joint-local velocity controller firmware, as a sans-IO node: a CANopen slave (CiA 301 + CiA 402).

Behaviour (the paper's model plus what a real drive firmware has):
- keeps the last commanded target velocity and accelerates toward it with a constant acceleration;
- synchronous mode (a synchronous RPDO, transmission type 0-240): a target velocity is latched and
  applied on the next SYNC;
- rejects target velocities that are not finite or exceed its velocity limit: holds its target and
  sends EMCY (`over_velocity = "clamp"`: a target above the limit runs at the limit, statusword bit
  11 "internal limit active" set);
- answers every RPDO with its event-driven TPDOs (TPDO1: statusword, position, velocity) after its
  turnaround time; SYNC-cyclic TPDOs (transmission type 1-240) go out on every n-th SYNC;
- NMT with every command (reset node / reset communication end in a boot-up message) and the full
  CiA 402 state machine (firmware_emu.cia402): target velocities act only in operation enabled,
  leaving it ramps to zero; PDOs act only in NMT operational;
- software position limits 0x607D: the drive wakes up at the exact time its motion crosses a limit
  (moving outward), quick-stops, goes through fault reaction active to fault and sends EMCY 0x8612;
- an SDO server (firmware_emu.sdo) on the object dictionary (firmware_emu.od);
- watchdog: no frame from the master (RPDO, SYNC, master heartbeat) for the watchdog time (0x2000)
  while operational: ramp to zero, set the statusword warning bit and send EMCY;
- heartbeat every producer heartbeat time (0x1017).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any, NamedTuple

import can
import cantools
from canopen.objectdictionary import ODVariable
from canopen.objectdictionary import datatypes as dt

from firmware_emu import _climit, cia402
from firmware_emu import od as odmod
from firmware_emu.cia402 import DriveState
from firmware_emu.sdo import (
    ABORT_CANNOT_MAP,
    ABORT_DEVICE_STATE,
    ABORT_INVALID_VALUE,
    ABORT_LENGTH_HIGH,
    ABORT_LENGTH_LOW,
    ABORT_NO_OBJECT,
    ABORT_NO_SUBINDEX,
    ABORT_PDO_LENGTH,
    ABORT_UNSUPPORTED_ACCESS,
    ABORT_VALUE_HIGH,
    ABORT_VALUE_LOW,
    SdoAbort,
    SdoServer,
)
from hil.core.node import Node, own_methods
from hil.core.plant import PlantState, Segment
from hil.core.protocol import (
    HB_BOOTUP,
    HB_OPERATIONAL,
    HB_PREOPERATIONAL,
    HB_STOPPED,
    NMT_PREOP,
    NMT_RESET_COMM,
    NMT_RESET_NODE,
    NMT_START,
    NMT_STOP,
    ArmCodec,
    FrameError,
)

try:
    from firmware_emu import _cjoint
except ImportError:  # not built (a source tree without `pip install -e .`): the Python path alone
    _cjoint = None  # type: ignore[assignment]

# EMCY error codes (CiA 301/402) and our reason codes (the DBC's value table)
EMCY_NONE, EMCY_VELOCITY, EMCY_COMMUNICATION, EMCY_PROTOCOL = 0x0000, 0x8400, 0x8100, 0x8200
EMCY_PDO_LENGTH, EMCY_PDO_LENGTH_EXCEEDED, EMCY_POSITION_LIMIT = 0x8210, 0x8220, 0x8612
REASON_OUT_OF_RANGE, REASON_NOT_FINITE, REASON_WATCHDOG, REASON_MALFORMED, REASON_NOT_OPERATIONAL = 1, 2, 3, 4, 5
REASON_POSITION_LIMIT = 6
OVER_VELOCITY = ("reject", "clamp")
SDO_RX, SDO_TX = 0x600, 0x580
SIGNED = (dt.INTEGER8, dt.INTEGER16, dt.INTEGER32)


@dataclass(frozen=True)
class JointConfig:
    node_id: int
    index: int  # 0-based position in the arm
    accel: float  # rad/s^2
    max_velocity: float  # rad/s
    turnaround: float = 0.0003  # s from end of a command frame to the state frame being queued
    heartbeat_period: float = 0.1  # s (0 = no heartbeat)
    watchdog_timeout: float = 0.5  # s (0 = off)
    sync_mode: bool = False
    respond: bool = True  # answer every command with a state frame
    q0: float = 0.0  # initial position, rad
    lower: float = -math.inf  # software position limits, rad (or m)
    upper: float = math.inf
    over_velocity: str = "reject"  # a target above max_velocity: "reject" (EMCY, hold) or "clamp"


class _Pdo:
    """A PDO as configured: its cantools message and, for speed, the signal names of the objects the
    hot path reads or writes (None where not mapped) and the rest as `others`."""
    __slots__ = ("comm", "cob_id", "valid", "trans", "event", "msg", "fields", "count", "controlword", "target",
                 "status", "position", "velocity", "others")

    def __init__(self, comm, cob_id, valid, trans, event, msg, fields):
        self.comm, self.cob_id, self.valid, self.trans, self.event = comm, cob_id, valid, trans, event
        self.msg, self.fields, self.count = msg, fields, 0
        by_index = {index: (name, lo, hi) for name, index, sub, lo, hi in fields if sub == 0}
        self.controlword = by_index.get(0x6040, (None,))[0]
        self.target = by_index.get(0x60FF, (None,))[0]
        self.status = by_index.get(0x6041, (None,))[0]
        self.position = by_index.get(0x6064)
        self.velocity = by_index.get(0x606C)
        self.others = [(name, index, sub) for name, index, sub, _, _ in fields
                       if sub != 0 or index not in (0x6040, 0x60FF, 0x6041, 0x6064, 0x606C)]


def first_exceed(c0: float, c1: float, c2: float, limit: float, length: float) -> float | None:
    """The first tau in [0, length) at which q = c0 + c1 tau + c2 tau^2 is at or beyond `limit` while
    rising (dq/dtau > 0); None if there is none."""
    best = math.inf
    if c0 >= limit and c1 > 0:
        return 0.0
    if c2 == 0.0:
        if c1 > 0:
            best = max(0.0, (limit - c0) / c1)
    else:
        disc = c1 * c1 - 4.0 * c2 * (c0 - limit)
        if disc >= 0.0:
            root = math.sqrt(disc)
            for tau in ((-c1 + root) / (2.0 * c2), (-c1 - root) / (2.0 * c2)):
                if tau >= 0.0 and c1 + 2.0 * c2 * tau > 0.0:
                    best = min(best, tau)
        if c2 > 0.0:  # the velocity turns outward while beyond the limit
            tau_v = -c1 / (2.0 * c2)
            if tau_v >= 0.0 and c0 + c1 * tau_v + c2 * tau_v * tau_v >= limit:
                best = min(best, tau_v)
    return best if best < length else None


def limit_crossing(seg: Segment, now: float, lower: float, upper: float) -> float:
    """The first time >= now at which the segment is at or beyond a position limit and moving outward
    (inf if never), compiled (firmware_emu/_climit.c: `limit_crossing_reference`'s operations)."""
    return _climit.limit_crossing(seg.t0, seg.q0, seg.v0, seg.target, seg.accel, now, lower, upper)


def limit_crossing_reference(seg: Segment, now: float, lower: float, upper: float) -> float:
    """`limit_crossing` in Python: in the segment's constant-acceleration phase, then its
    constant-velocity phase, the first time each limit is reached moving outward."""
    t_ramp = seg.t_reach
    a = seg.accel if seg.target > seg.v0 else -seg.accel
    pieces = []
    if now < t_ramp:
        q, v = seg.at(now)
        pieces.append((now, q, v, 0.5 * a, t_ramp - now))
    start = max(now, t_ramp)
    q, v = seg.at(start)
    pieces.append((start, q, seg.target, 0.0, math.inf))
    for t0, q0, v0, c2, length in pieces:
        hits: list[float | None] = []
        if upper < math.inf:
            hits.append(first_exceed(q0, v0, c2, upper, length))
        if lower > -math.inf:
            hits.append(first_exceed(-q0, -v0, -c2, -lower, length))
        found = [h for h in hits if h is not None]
        if found:
            return t0 + min(found)
    return math.inf


class _Dictionary(NamedTuple):
    codec: ArmCodec
    od: Any  # canopen ObjectDictionary
    layout: odmod.Layout
    defaults: tuple[tuple[tuple[int, int], Any], ...]  # ((index, subindex), default) in the dictionary's order
    messages: dict  # _pdo_message's results for this dictionary


_DICTIONARIES: dict[tuple, _Dictionary] = {}


def _dictionary(config: JointConfig, codec: ArmCodec) -> _Dictionary:
    """The object dictionary of a joint with `config` on the bus `codec` describes, built once per
    process and shared by the joints with that configuration (a sweep's runs): a joint reads its
    dictionary and never changes it (the values are the joint's own `values`), and building it, its
    defaults and its PDOs' messages was a tenth of a short run."""
    key = (config, id(codec))
    entry = _DICTIONARIES.get(key)
    if entry is None or entry.codec is not codec:
        od, layout = odmod.build(config, codec)
        found = []
        for index in od:
            obj = od[index]
            for var in ([obj] if isinstance(obj, ODVariable) else obj.subindices.values()):
                found.append(((index, var.subindex), var.default))
        defaults = tuple(found)
        if len(_DICTIONARIES) >= 256:
            _DICTIONARIES.clear()
        entry = _DICTIONARIES[key] = _Dictionary(codec, od, layout, defaults, {})
    return entry


class JointNode(Node):
    values: dict[tuple[int, int], Any]  # (index, subindex) -> the object's value

    def __init__(self, config: JointConfig, codec: ArmCodec, plant: PlantState | None = None,
                 compiled: bool = True) -> None:
        """`compiled`: the steady command and its answer run compiled where built (firmware_emu/_cjoint.c;
        False: in Python alone, the reference the compiled path is tested against)."""
        super().__init__()
        self.compiled = compiled
        if config.over_velocity not in OVER_VELOCITY:
            raise ValueError(f"over_velocity must be one of {', '.join(OVER_VELOCITY)}, not {config.over_velocity!r}")
        self.config = config
        self.codec = codec
        self.plant = plant
        self.name = f"joint{config.node_id}"
        self.channels = (codec.channel,)
        self._dictionary = _dictionary(config, codec)
        self.od, self.layout = self._dictionary.od, self._dictionary.layout
        self.sdo = SdoServer(self)
        self._nmt_id, self._master_hb_id = codec.frame_id("nmt"), codec.frame_id("master_heartbeat")
        self._hb_frame_id = codec._heartbeat[config.index].frame_id
        self._own_ids = {codec._state[config.index].frame_id, codec._emcy[config.index].frame_id,
                         self._hb_frame_id, SDO_TX + config.node_id}
        self.nmt_state = HB_BOOTUP
        self.drive = DriveState.NOT_READY_TO_SWITCH_ON
        self.warning = False
        self.clamped = False
        self.segment = Segment(0.0, config.q0, 0.0, 0.0, config.accel)
        self.pending: float | None = None  # latched target in synchronous mode
        self.responses: deque[float] = deque()
        self.next_heartbeat = math.inf
        self.watchdog_deadline = math.inf
        self.limit_deadline = math.inf  # the motion crosses a position limit
        self.stop_deadline = math.inf  # a quick stop or fault reaction has stopped the joint
        self.event_deadline = math.inf  # the next event-timer TPDO
        self.emcy_sent = 0
        self.commands_applied = 0
        self.last_emcy: tuple[int, int] | None = None  # (error code, reason)
        self._now = 0.0
        self._pending_out: list[can.Message] = []  # frames an SDO write makes the drive send
        self._reset_values(everything=True)

    # -- object dictionary ---------------------------------------------------------------------
    def _reset_values(self, everything: bool) -> None:
        """Object values back to their defaults: all (reset node) or the communication area (reset
        communication); then what they configure."""
        if everything:
            values: dict[tuple[int, int], Any] = dict(self._dictionary.defaults)
        else:
            values = {k: v for k, v in self.values.items() if k[0] >= 0x2000}
            values.update((key, default) for key, default in self._dictionary.defaults if key[0] < 0x2000)
        self.values = values
        c = self.config
        if everything:
            self.accel_up = self.accel_down = self.accel_stop = c.accel
            self.max_velocity = c.max_velocity
            self.lower, self.upper = c.lower, c.upper
            self.watchdog_timeout = c.watchdog_timeout
            self.error_code = 0
            self._last_cw = 0
            self.target = 0.0
        self.heartbeat_period = c.heartbeat_period
        self._build_pdos()

    def _build_pdos(self) -> None:
        v = self.values
        self.sync_id = v[(0x1005, 0)] & 0x7FF
        self.emcy_id = v[(0x1014, 0)]
        self._filters: list[dict] | None = None  # made again from the identifiers below when asked
        self.rpdos: dict[int, _Pdo] = {}
        self.tpdos: list[_Pdo] = []
        for comm in [odmod.RPDO_COMM + k for k in range(odmod.N_PDO)] + [odmod.TPDO_COMM + k for k in range(odmod.N_PDO)]:
            cob = v[(comm, 1)]
            entries = tuple(v[(comm + 0x200, k)] for k in range(1, v[(comm + 0x200, 0)] + 1))
            rx = comm < odmod.TPDO_COMM
            pdo = _Pdo(comm, cob & 0x7FF, not cob & odmod.PDO_INVALID and bool(entries), v[(comm, 2)],
                       0 if rx else v[(comm, 5)], *self._pdo_message(comm, cob & 0x7FF, entries, rx))
            if rx:
                self.rpdos[pdo.cob_id] = pdo
            else:
                self.tpdos.append(pdo)
        self._event_tpdos = [p for p in self.tpdos if p.valid and p.trans >= 254]
        self._sync_tpdos = [p for p in self.tpdos if p.valid and p.trans <= 240]
        self._acyclic_due = False
        rpdo1 = self.rpdos.get(self.layout.rpdo1.frame_id)
        self.sync_mode = rpdo1 is not None and rpdo1.trans <= 240
        timers = [p.event for p in self._event_tpdos if p.event]
        self.event_period = min(timers) / 1000 if timers else 0.0
        self.event_deadline = (self._now + self.event_period if self.event_period and self.nmt_state == HB_OPERATIONAL
                               else math.inf)
        self._fast = self._compiled_fast()
        self.steady = self._fast if own_methods(self, JointNode) else None

    def _compiled_fast(self):
        """The compiled steady path for this PDO configuration (firmware_emu/_cjoint.c), or None: the
        command part where an RPDO maps the controlword and the target velocity alone, the answer part
        where the event-driven TPDOs are one that maps the statusword, position and velocity alone, each
        with a compiled layout; a SYNC where no TPDO is SYNC-cyclic; the heartbeat it sends and the
        master's it is fed by, where their layouts are compiled. Everything else, and every state off
        the steady path, stays in Python; so does everything once the node's config, codec or plant is
        not the one this was made for."""
        if _cjoint is None or not self.compiled:
            return None
        rpdo = next((p for p in self.rpdos.values() if p.valid and p.controlword is not None and p.target is not None
                     and not p.others and getattr(p.msg, "_compiled", None) is not None), None)
        tpdo = self._event_tpdos[0] if len(self._event_tpdos) == 1 else None
        if tpdo is not None and (tpdo.status is None or tpdo.position is None or tpdo.velocity is None or tpdo.others
                                 or getattr(tpdo.msg, "_compiled", None) is None):
            tpdo = None
        plant = self.plant
        kind = 0 if plant is None else 1 if type(plant) is PlantState else 2
        c = self.config
        return _cjoint.Fast(
            rpdo_id=rpdo.cob_id if rpdo else -1, rpdo_len=rpdo.msg.length if rpdo else 0,
            rpdo_layout=rpdo.msg._compiled if rpdo else None, cw_name=rpdo.controlword if rpdo else None,
            tv_name=rpdo.target if rpdo else None, tpdo_id=tpdo.cob_id if tpdo else -1,
            tpdo_layout=tpdo.msg._compiled if tpdo else None, status_name=tpdo.status if tpdo else None,
            pos_name=tpdo.position[0] if tpdo else None, pos_lo=tpdo.position[1] if tpdo else 0.0,
            pos_hi=tpdo.position[2] if tpdo else 0.0, vel_name=tpdo.velocity[0] if tpdo else None,
            vel_lo=tpdo.velocity[1] if tpdo else 0.0, vel_hi=tpdo.velocity[2] if tpdo else 0.0,
            enabled=DriveState.OPERATION_ENABLED, segment_type=Segment, message_type=can.Message,
            channel=self.codec.channel, index=c.index, operational=HB_OPERATIONAL, respond=c.respond,
            reject=c.over_velocity == "reject", answers=bool(self._event_tpdos), sync_answers=bool(self._sync_tpdos),
            turnaround=c.turnaround,
            plant_kind=kind, plant=plant, segments=plant.segments if kind == 1 else None,
            terms=plant._terms if kind == 1 else None, compiled_terms=plant._compiled if kind == 1 else None,
            history=plant.history if kind == 1 else None, config=c, codec=self.codec,
            heartbeat=self._compiled_heartbeat(), master_heartbeat=self._compiled_master_heartbeat())

    def _compiled_heartbeat(self) -> tuple | None:
        """(frame id, layout, signal) of the heartbeat this joint sends, where its layout is compiled
        and the state is its one signal (what codec.heartbeat encodes with it), else None."""
        msg, name = self.codec._heartbeat[self.config.index], self.codec.mapping.heartbeat_state
        if getattr(msg, "_compiled", None) is None or msg.is_extended_frame or set(msg.names) != {name}:
            return None
        return (msg.frame_id, msg._compiled, name)

    def _compiled_master_heartbeat(self) -> tuple | None:
        """(frame id, layout, length) of the master's heartbeat, where its layout is compiled, else None."""
        msg = self.codec._master_hb
        if getattr(msg, "_compiled", None) is None or msg.is_extended_frame:
            return None
        return (msg.frame_id, msg._compiled, msg.length)

    def _pdo_message(self, comm: int, cob_id: int, entries: tuple[int, ...], rx: bool):
        """The cantools message of a PDO with these mapping entries and its fields (signal name,
        index, subindex, lowest and highest value): the DBC's own message for the default mapping,
        else one built from the mapping (the DBC's signal, with its scaling, for the objects it has);
        made once per dictionary (cantools' messages are not changed by encoding and decoding)."""
        key = (comm, cob_id, entries, rx)
        made = self._dictionary.messages.get(key)
        if made is None:
            made = self._dictionary.messages[key] = self._make_pdo_message(comm, cob_id, entries, rx)
        return made

    def _make_pdo_message(self, comm: int, cob_id: int, entries: tuple[int, ...], rx: bool):
        lay = self.layout
        default = lay.rpdo1 if comm == odmod.RPDO_COMM else lay.tpdo1 if comm == odmod.TPDO_COMM else None
        default_entries = lay.rpdo1_entries if comm == odmod.RPDO_COMM else lay.tpdo1_entries
        placed, signals, bit = [], [], 0
        for entry in entries:
            index, sub, length = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
            var = self._object(index, sub)
            dbc_sig = lay.signal_of.get((index, sub))
            name = dbc_sig.name if dbc_sig is not None else var.name.title().replace(" ", "")
            signals.append(cantools.database.can.Signal(
                name, bit, length, "little_endian", var.data_type in SIGNED,
                conversion=dbc_sig.conversion if dbc_sig is not None else None))
            placed.append((index, sub, bit, var.data_type))
            bit += length
        if default is not None and entries == default_entries and cob_id == default.frame_id:
            msg = default
        else:
            msg = cantools.database.can.Message(cob_id, f"{'RPDO' if rx else 'TPDO'}{(comm & 0xFF) + 1}_"
                                                f"{self.config.node_id}", (bit + 7) // 8, signals, strict=False)
        by_start = {sig.start: sig for sig in msg.signals}
        fields = []
        for index, sub, start, data_type in placed:
            sig = by_start[start]
            lo, hi = odmod.INT_RANGES[data_type]
            fields.append((sig.name, index, sub, lo * sig.scale + sig.offset, hi * sig.scale + sig.offset))
        return msg, fields

    def _object(self, index: int, subindex: int):
        entry = self.od.get(index) if index in self.od else None
        if entry is None:
            raise SdoAbort(ABORT_NO_OBJECT)
        if isinstance(entry, ODVariable):
            if subindex != 0:
                raise SdoAbort(ABORT_NO_SUBINDEX)
            return entry
        var = entry.subindices.get(subindex)
        if var is None:
            raise SdoAbort(ABORT_NO_SUBINDEX)
        return var

    # the SDO server's object access
    def find(self, index: int, subindex: int):
        return self._object(index, subindex)

    def read(self, obj) -> bytes:
        return obj.encode_raw(self.value(obj.index, obj.subindex))

    def value(self, index: int, subindex: int = 0):
        """An object's current value (raw)."""
        if index == 0x6041:
            return self.statusword(self._now)
        if index == 0x6064 or index == 0x606C:
            q, v = self.segment.at(max(self._now, self.segment.t0))
            sig = self.layout.signal_of.get((index, 0))
            scale = sig.scale if sig is not None else self.layout.velocity_scale
            return odmod.to_raw(q if index == 0x6064 else v, scale, self._object(index, 0).data_type)
        if index == 0x6061:
            return self.values[(0x6060, 0)]
        if index == 0x603F:
            return self.error_code
        if index == 0x1001:
            return 0x01 if self.drive in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE) else 0x00
        return self.values[(index, subindex)]

    def write(self, obj, data: bytes) -> None:
        if obj.fixed_size:
            if len(data) * 8 > len(obj):
                raise SdoAbort(ABORT_LENGTH_HIGH)
            if len(data) * 8 < len(obj):
                raise SdoAbort(ABORT_LENGTH_LOW)
        value = obj.decode_raw(data)
        if obj.min is not None and value < obj.min:
            raise SdoAbort(ABORT_VALUE_LOW)
        if obj.max is not None and value > obj.max:
            raise SdoAbort(ABORT_VALUE_HIGH)
        self._on_write(obj.index, obj.subindex, value)

    def _on_write(self, index: int, sub: int, value) -> None:
        now, v = self._now, self.values
        if 0x1400 <= index <= 0x1BFF:
            self._pdo_parameter(index, sub, value)
            return
        if index == 0x1005 or index == 0x1014:
            if value & 0x20000000:  # 29-bit identifiers: not offered
                raise SdoAbort(ABORT_INVALID_VALUE)
        elif index == 0x1017:
            self.heartbeat_period = value / 1000
            self.next_heartbeat = now + self.heartbeat_period if value else math.inf
        elif index == odmod.WATCHDOG:
            self.watchdog_timeout = value / 1e6
            if not value:
                self.watchdog_deadline = math.inf
        elif index == 0x6040:
            v[(index, sub)] = value
            out = self._controlword(now, value)
            self._pending_out.extend(out)
            return
        elif index == 0x60FF:
            v[(index, sub)] = value
            self._pending_out.extend(self._target_velocity(now, value * self.layout.velocity_scale))
            return
        elif index == 0x6060:
            if value not in (odmod.MODE_PV, odmod.MODE_CSV):
                raise SdoAbort(ABORT_INVALID_VALUE)
        elif index == 0x605A:
            if value not in (1, 2, 5, 6):
                raise SdoAbort(ABORT_INVALID_VALUE)
        elif index == 0x607D:
            limit = value * self.layout.position_scale
            lo, hi = odmod.INT_RANGES[dt.INTEGER32]
            if sub == 1:
                self.lower = -math.inf if value == lo else limit
            else:
                self.upper = math.inf if value == hi else limit
            v[(index, sub)] = value
            self._update_limit_deadline(now)
            return
        elif index == 0x607F:
            self.max_velocity = value * self.layout.velocity_scale
        elif index in (0x6083, 0x6084, 0x6085):
            accel = value * self.layout.velocity_scale
            if index == 0x6083:
                self.accel_up = accel
            elif index == 0x6084:
                self.accel_down = accel
            else:
                self.accel_stop = accel
        v[(index, sub)] = value
        if index == 0x1005:
            self.sync_id = value & 0x7FF
            self._filters = None
        elif index == 0x1014:
            self.emcy_id = value

    def _pdo_parameter(self, index: int, sub: int, value: int) -> None:
        if self.nmt_state == HB_OPERATIONAL:
            raise SdoAbort(ABORT_DEVICE_STATE)  # PDO parameters are written in pre-operational
        v = self.values
        is_map = index >= 0x1600 and index < 0x1800 or index >= 0x1A00
        comm = index - 0x200 if is_map else index
        if comm not in (odmod.RPDO_COMM + k for k in range(odmod.N_PDO)) and \
                comm not in (odmod.TPDO_COMM + k for k in range(odmod.N_PDO)):
            raise SdoAbort(ABORT_NO_OBJECT)
        rx = comm < odmod.TPDO_COMM
        valid = not v[(comm, 1)] & odmod.PDO_INVALID
        if not is_map:
            if sub == 1:
                if value & 0x20000000 or (valid and not value & odmod.PDO_INVALID
                                          and value & 0x7FF != v[(comm, 1)] & 0x7FF):
                    raise SdoAbort(ABORT_INVALID_VALUE)
                first = odmod.RPDO_COMM if rx else odmod.TPDO_COMM
                if not value & odmod.PDO_INVALID and any(  # another valid PDO of this direction has that id
                        other != comm and not v[(other, 1)] & odmod.PDO_INVALID
                        and v[(other, 1)] & 0x7FF == value & 0x7FF for other in range(first, first + odmod.N_PDO)):
                    raise SdoAbort(ABORT_INVALID_VALUE)
            elif sub == 2 and 241 <= value <= 253:
                raise SdoAbort(ABORT_INVALID_VALUE)  # reserved, or RTR-only (not offered)
        else:
            if valid:
                raise SdoAbort(ABORT_UNSUPPORTED_ACCESS)  # mapping changes while the PDO is invalid
            if sub == 0:
                entries = [v[(index, k)] for k in range(1, value + 1)]
                for entry in entries:
                    self._check_entry(entry, rx)
                if sum(entry & 0xFF for entry in entries) > 64:
                    raise SdoAbort(ABORT_PDO_LENGTH)
            elif v[(index, 0)] != 0:
                raise SdoAbort(ABORT_UNSUPPORTED_ACCESS)  # entries change while sub-index 0 is 0
            elif value:
                self._check_entry(value, rx)
        v[(index, sub)] = value
        self._build_pdos()

    def _check_entry(self, entry: int, rx: bool) -> None:
        """A PDO mapping entry (index << 16 | subindex << 8 | bits) that can be mapped, or SdoAbort."""
        obj = self._object(entry >> 16, (entry >> 8) & 0xFF)
        if not obj.pdo_mappable or (rx and not obj.writable) or (not rx and not obj.readable) \
                or len(obj) != entry & 0xFF:
            raise SdoAbort(ABORT_CANNOT_MAP)

    # -- physics -----------------------------------------------------------------------------
    def _set_target(self, now: float, target: float, accel: float | None = None) -> None:
        """Retarget with `accel`, or 0x6083 when speeding up and 0x6084 when slowing down."""
        seg = self.segment
        if accel is None:
            if self.accel_up == self.accel_down:
                accel = self.accel_up
            else:
                v = seg.at(now)[1]
                accel = self.accel_up if abs(target) > abs(v) and target * v >= 0 else self.accel_down
        if accel == seg.accel:
            self.segment = seg.retarget(now, target)
        else:
            q, v = seg.at(now)
            self.segment = Segment(now, q, v, target, accel)
        if self.plant is not None:
            self.plant.publish(self.config.index, self.segment)
        if self.limit_deadline != math.inf or self.upper < math.inf or self.lower > -math.inf:
            self._update_limit_deadline(now)

    def _update_limit_deadline(self, now: float) -> None:
        if self.drive is DriveState.OPERATION_ENABLED and (self.upper < math.inf or self.lower > -math.inf):
            self.limit_deadline = limit_crossing(self.segment, now, self.lower, self.upper)
        else:
            self.limit_deadline = math.inf

    # -- node interface ----------------------------------------------------------------------
    def start(self, now: float) -> list[can.Message]:
        self.segment = Segment(now, self.config.q0, 0.0, 0.0, self.config.accel)
        if self.plant is not None:
            self.plant.publish(self.config.index, self.segment)
        return self._boot(now)

    def _boot(self, now: float) -> list[can.Message]:
        """Initialisation done: boot-up message, pre-operational; the drive leaves not ready to
        switch on by itself (transition 1)."""
        self.drive = DriveState.SWITCH_ON_DISABLED
        self.nmt_state = HB_PREOPERATIONAL
        self.next_heartbeat = now + self.heartbeat_period if self.heartbeat_period > 0 else math.inf
        return [self.codec.heartbeat(self.config.index, HB_BOOTUP)]

    def next_wakeup(self) -> float:
        first_response = self.responses[0] if self.responses else math.inf
        return min(first_response, self.next_heartbeat, self.watchdog_deadline, self.limit_deadline,
                   self.stop_deadline, self.event_deadline)

    def acceptance_filters(self, channel: str) -> list[dict] | None:
        """The same list while the identifiers it is made of stay (a runtime asks after every frame)."""
        if self._filters is None:
            ids = [self._nmt_id, self.sync_id, self._master_hb_id, SDO_RX + self.config.node_id, *self.rpdos]
            self._filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in dict.fromkeys(ids)]
        return self._filters

    def on_frame(self, now: float, frame: can.Message) -> list[can.Message]:
        if self._fast is not None:
            steady = self._fast.command(self, now, frame)
            if steady is not None:
                return steady
        self.stats.rx += 1
        fid = frame.arbitration_id
        if frame.is_extended_id:
            self.stats.unknown += 1
            return []
        pdo = self.rpdos.get(fid)
        if pdo is not None:
            if not pdo.valid:
                return []
            return self._rpdo(now, pdo, frame)
        if fid == self.sync_id:
            if frame.dlc > 1 or frame.is_remote_frame:
                self.stats.bad_frame(FrameError(f"0x{fid:03X}: SYNC with {frame.dlc} data bytes"))
                return []
            return self._sync(now)
        if fid == SDO_RX + self.config.node_id:
            return self._sdo(now, frame)
        if fid == self._nmt_id or fid == self._master_hb_id:
            try:
                decoded = self.codec.decode(frame)
            except FrameError as exc:
                self.stats.bad_frame(exc)
                return []
            if decoded[0] == "nmt":
                return self._nmt(now, *self.codec.nmt_fields(decoded[2]))
            self._feed_watchdog(now)
            return []
        if self.codec.kind_of(fid) is None and fid not in self._own_ids:
            self.stats.unknown += 1
        return []

    def on_timer(self, now: float) -> list[can.Message]:
        if self._fast is not None:
            answers = self._fast.answer(self, now)
            if answers is not None:
                return answers
        self._now = now
        out: list[can.Message] = []
        while self.responses and self.responses[0] <= now:
            self.responses.popleft()
            out.extend(self._tpdo(p, now) for p in self._event_tpdos)
        if now >= self.next_heartbeat:
            out.append(self.codec.heartbeat(self.config.index, self.nmt_state))
            period = self.heartbeat_period
            self.next_heartbeat += period * max(1, math.floor((now - self.next_heartbeat) / period) + 1)
        if now >= self.watchdog_deadline:
            self.watchdog_deadline = math.inf
            self.warning = True
            self.pending = None
            self._set_target(now, 0.0)
            out.extend(self._emcy(EMCY_COMMUNICATION, REASON_WATCHDOG))
        if now >= self.limit_deadline:
            # the quick stop starts when the limit was reached: a live runtime may wake the node late
            t_hit = max(self.limit_deadline, self.segment.t0)
            self.limit_deadline = math.inf
            q = self.segment.at(t_hit)[0]
            self.error_code = EMCY_POSITION_LIMIT
            self.pending = None
            self.drive = DriveState.FAULT_REACTION_ACTIVE
            self._set_target(t_hit, 0.0, self.accel_stop)
            self.stop_deadline = self.segment.t_reach
            out.extend(self._emcy(EMCY_POSITION_LIMIT, REASON_POSITION_LIMIT, q))
            out.extend(self._tpdo(p, now) for p in self._event_tpdos)
        if now >= self.stop_deadline:
            self.stop_deadline = math.inf
            if self.drive is DriveState.FAULT_REACTION_ACTIVE:
                self.drive = DriveState.FAULT  # transition 14
            elif self.drive is DriveState.QUICK_STOP_ACTIVE and self.values[(0x605A, 0)] in (1, 2):
                self.drive = DriveState.SWITCH_ON_DISABLED  # transition 12
            out.extend(self._tpdo(p, now) for p in self._event_tpdos)
        if now >= self.event_deadline:
            self.event_deadline = now + self.event_period if self.event_period else math.inf
            out.extend(self._tpdo(p, now) for p in self._event_tpdos if p.event)
        self.stats.tx += len(out)
        return out

    # -- handlers ----------------------------------------------------------------------------
    def _nmt(self, now: float, command: int, node_id: int) -> list[can.Message]:
        if node_id not in (0, self.config.node_id):
            return []
        if command == NMT_START:
            self.nmt_state = HB_OPERATIONAL
            if self.event_period:
                self.event_deadline = now + self.event_period
        elif command == NMT_STOP:
            self.nmt_state = HB_STOPPED
            self._stop_motion(now)
        elif command == NMT_PREOP:
            self.nmt_state = HB_PREOPERATIONAL
            self._stop_motion(now)
        elif command in (NMT_RESET_NODE, NMT_RESET_COMM):
            self._stop_motion(now)
            self.responses.clear()
            self.warning = self.clamped = False
            self.drive = DriveState.NOT_READY_TO_SWITCH_ON
            self.stop_deadline = self.limit_deadline = self.event_deadline = math.inf
            self._now = now
            self.nmt_state = HB_BOOTUP
            self._reset_values(everything=command == NMT_RESET_NODE)
            out = self._boot(now)
            self.stats.tx += len(out)
            return out
        if self.nmt_state != HB_OPERATIONAL:
            self.event_deadline = math.inf
        return []

    def _stop_motion(self, now: float) -> None:
        self.pending = None
        self.watchdog_deadline = math.inf
        if self.segment.target != 0.0:
            self._set_target(now, 0.0)

    def _feed_watchdog(self, now: float) -> None:
        if self.watchdog_timeout > 0 and self.nmt_state == HB_OPERATIONAL:
            self.watchdog_deadline = now + self.watchdog_timeout

    def _sync(self, now: float) -> list[can.Message]:
        self._feed_watchdog(now)
        if self.nmt_state != HB_OPERATIONAL:
            self.pending = None
            return []
        if self.pending is not None:
            if self.drive is DriveState.OPERATION_ENABLED:
                self._set_target(now, self.pending)
                self.commands_applied += 1
            self.pending = None
        if not self._sync_tpdos:
            return []
        self._now = now
        out = []
        acyclic, self._acyclic_due = self._acyclic_due, False
        for pdo in self._sync_tpdos:
            if pdo.trans == 0:
                if acyclic:
                    out.append(self._tpdo(pdo, now))
                continue
            pdo.count += 1
            if pdo.count >= pdo.trans:
                pdo.count = 0
                out.append(self._tpdo(pdo, now))
        self.stats.tx += len(out)
        return out

    def _sdo(self, now: float, frame: can.Message) -> list[can.Message]:
        if self.nmt_state not in (HB_PREOPERATIONAL, HB_OPERATIONAL):
            return []  # no SDO in stopped
        if frame.dlc != 8 or frame.is_remote_frame:
            self.stats.bad_frame(FrameError(f"0x{frame.arbitration_id:03X}: SDO request with {frame.dlc} data bytes"))
            return []  # CiA 301: an SDO frame has 8 data bytes; others are ignored
        self._now = now
        self._pending_out = []
        response = self.sdo.request(bytes(frame.data))
        out = [] if response is None else [can.Message(arbitration_id=SDO_TX + self.config.node_id, data=response,
                                                       is_extended_id=False, channel=self.codec.channel)]
        out += self._pending_out
        self.stats.tx += len(out)
        return out

    def _rpdo(self, now: float, pdo: _Pdo, frame: can.Message) -> list[can.Message]:
        if self.nmt_state != HB_OPERATIONAL:
            return []  # PDOs are not processed outside operational (CiA 301)
        if frame.is_remote_frame or frame.dlc != pdo.msg.length:
            self.stats.bad_frame(FrameError(f"0x{frame.arbitration_id:03X}: expected {pdo.msg.length} data bytes, "
                                            f"got {frame.dlc}"))
            code = EMCY_PDO_LENGTH if frame.dlc < pdo.msg.length else EMCY_PDO_LENGTH_EXCEEDED
            return self._emcy(code, REASON_MALFORMED)
        values = pdo.msg.decode(bytes(frame.data), decode_choices=False)
        self._now = now
        if self.watchdog_timeout > 0:
            self.watchdog_deadline = now + self.watchdog_timeout
        for name, index, sub in pdo.others:
            try:
                self._on_write(index, sub, int(values[name]))
            except SdoAbort:
                pass
        out = self._controlword(now, int(values[pdo.controlword])) if pdo.controlword is not None else []
        if pdo.target is not None:
            out += self._target_velocity(now, float(values[pdo.target]))
        if self.config.respond:
            if self._event_tpdos:
                self.responses.append(now + self.config.turnaround)
            self._acyclic_due = True
        self.stats.tx += len(out)
        return out

    def _controlword(self, now: float, controlword: int) -> list[can.Message]:
        was = self.drive
        self.drive = new = cia402.next_state(was, controlword, self._last_cw)
        if controlword != self._last_cw:
            self._last_cw = controlword
            self.values[(0x6040, 0)] = controlword
        out: list[can.Message] = []
        if new is was:
            return out
        if was is DriveState.OPERATION_ENABLED:
            if new is DriveState.QUICK_STOP_ACTIVE:
                self.pending = None
                self._set_target(now, 0.0, self.accel_stop)
                self.stop_deadline = self.segment.t_reach
            else:
                self._stop_motion(now)
                self._feed_watchdog(now)
        elif was is DriveState.QUICK_STOP_ACTIVE:
            self.stop_deadline = math.inf
        if was is DriveState.FAULT:  # fault reset: the error is gone
            self.error_code = 0
            out.extend(self._emcy(EMCY_NONE, 0))
        self._update_limit_deadline(now)
        return out

    def _target_velocity(self, now: float, velocity: float) -> list[can.Message]:
        enabled = self.drive is DriveState.OPERATION_ENABLED
        out: list[can.Message] = []
        if not math.isfinite(velocity):
            out.extend(self._emcy(EMCY_VELOCITY, REASON_NOT_FINITE))
            return out
        clamped = abs(velocity) > self.max_velocity
        if clamped and self.config.over_velocity == "reject":
            out.extend(self._emcy(EMCY_VELOCITY, REASON_OUT_OF_RANGE, velocity))
            return out
        if clamped:
            velocity = math.copysign(self.max_velocity, velocity)
        self.target = velocity
        if enabled:
            self.warning = False
            self.clamped = clamped
            if self.sync_mode:
                self.pending = velocity
            else:
                self._set_target(now, velocity)
                self.commands_applied += 1
        return out

    def statusword(self, now: float) -> int:
        v = self.segment.at(max(now, self.segment.t0))[1]
        return cia402.statusword(self.drive, self.warning, target_reached=(v == self.segment.target),
                                 internal_limit=self.clamped)

    def _state_frame(self, now: float) -> can.Message:
        """TPDO1 as it would be sent at `now`."""
        return self._tpdo(self.tpdos[0], now)

    def _tpdo(self, pdo: _Pdo, now: float) -> can.Message:
        q, v = self.segment.at(now)
        values = {name: self.value(index, sub) for name, index, sub in pdo.others} if pdo.others else {}
        if pdo.status is not None:
            values[pdo.status] = cia402.statusword(self.drive, self.warning, v == self.segment.target, self.clamped)
        if pdo.position is not None:
            name, lo, hi = pdo.position
            values[name] = min(max(q, lo), hi)
        if pdo.velocity is not None:
            name, lo, hi = pdo.velocity
            values[name] = min(max(v, lo), hi)
        return can.Message(arbitration_id=pdo.cob_id, data=pdo.msg.encode(values, strict=False),
                           is_extended_id=False, channel=self.codec.channel)

    def _emcy(self, code: int, reason: int, detail: float = 0.0) -> list[can.Message]:
        """The EMCY frame of an error ([] where 0x1014's bit 31 switches EMCY off); the error is
        counted and kept (0x1001, 0x603F) either way."""
        self.emcy_sent += 1
        self.last_emcy = (code, reason)
        if self.emcy_id & 0x80000000:
            return []
        frame = self.codec.emcy(self.config.index, code, reason, detail if math.isfinite(detail) else 0.0)
        if self.emcy_id != frame.arbitration_id:
            frame.arbitration_id = self.emcy_id & 0x7FF
        return [frame]

