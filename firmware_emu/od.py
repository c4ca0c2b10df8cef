"""A joint's CANopen object dictionary (CiA 301 + CiA 402), built from its configuration and the DBC.

The dictionary is data: a `canopen.objectdictionary.ObjectDictionary` (the `canopen` package's own
classes, so that it exports to an EDS file with that package and imports back from one). Object
values are the raw integers the DBC's signals carry: position in the unit of the state frame's
position signal (1e-6 rad with the shipped DBC), velocities in that of the command's velocity signal
(1e-6 rad/s), velocity actual 0x606C in that of the state frame's velocity signal (1e-4 rad/s, 16
bit: the shipped DBC's size, not CiA 402's INTEGER32), accelerations in the velocity unit per second.

The default PDO mapping is read from the DBC: RPDO1 is the joint's command message, TPDO1 its state
message, each signal mapped to the object of its role (controlword 0x6040, target velocity 0x60FF,
statusword 0x6041, position actual 0x6064, velocity actual 0x606C), in the order of their bits.
"""

from __future__ import annotations

import io
import math
import re
from dataclasses import dataclass
from typing import Protocol, cast

import cantools
from canopen import objectdictionary as cod
from canopen.objectdictionary import datatypes as dt

from hil.core.protocol import ArmCodec, ProtocolError

VENDOR_ID = 0x00000000  # no CiA vendor id: an emulator
PRODUCT_CODE = 0x00000402
REVISION = 0x00010000
DEVICE_TYPE = 0x00020192  # CiA 402 drive (profile 0x192), servo drive
DEVICE_NAME = "canarm-hil joint"
MODE_PV, MODE_CSV = 3, 9
SUPPORTED_MODES = (1 << (MODE_PV - 1)) | (1 << (MODE_CSV - 1))  # 0x6502 bits 2 and 8
EDS_FILE_INFO = {"FileName": "joint.eds", "FileVersion": 1, "FileRevision": 0, "EdsVersion": "4.0",
                 "Description": "canarm-hil emulated joint drive (CiA 301, CiA 402 velocity modes)",
                 "CreationTime": "12:00PM", "CreationDate": "01-01-2026", "CreatedBy": "canarm-hil",
                 "ModificationTime": "12:00PM", "ModificationDate": "01-01-2026", "ModifiedBy": "canarm-hil"}

# PDO parameter objects: (communication, mapping) of RPDO1, RPDO2, TPDO1, TPDO2
RPDO_COMM, RPDO_MAP, TPDO_COMM, TPDO_MAP = 0x1400, 0x1600, 0x1800, 0x1A00
N_PDO = 2
PDO_INVALID = 0x80000000
WATCHDOG = 0x2000  # manufacturer object: the master watchdog, in us (0: off)

_BY_SIZE = {(8, False): dt.UNSIGNED8, (16, False): dt.UNSIGNED16, (32, False): dt.UNSIGNED32,
            (8, True): dt.INTEGER8, (16, True): dt.INTEGER16, (32, True): dt.INTEGER32}
INT_RANGES = {dt.UNSIGNED8: (0, 0xFF), dt.UNSIGNED16: (0, 0xFFFF), dt.UNSIGNED32: (0, 0xFFFFFFFF),
              dt.INTEGER8: (-0x80, 0x7F), dt.INTEGER16: (-0x8000, 0x7FFF), dt.INTEGER32: (-0x80000000, 0x7FFFFFFF)}


@dataclass(frozen=True)
class Layout:
    """How the joint's objects meet the DBC: the default PDO messages and the signal of each mapped
    object (its conversion gives the raw unit)."""
    rpdo1: cantools.database.can.Message
    tpdo1: cantools.database.can.Message
    signal_of: dict  # (index, subindex) -> cantools Signal of the DBC
    rpdo1_entries: tuple[int, ...]
    tpdo1_entries: tuple[int, ...]
    position_scale: float  # rad (or m) per raw unit of position (0x6064, 0x607D)
    velocity_scale: float  # per raw unit of velocity (0x60FF, 0x607F); accelerations: per second


def layout(codec: ArmCodec, joint_index: int) -> Layout:
    m = codec.mapping
    rpdo1, tpdo1 = codec._command[joint_index], codec._state[joint_index]
    roles = {(rpdo1.name, m.command_control): 0x6040, (rpdo1.name, m.command_velocity): 0x60FF,
             (tpdo1.name, m.state_status): 0x6041, (tpdo1.name, m.state_position): 0x6064,
             (tpdo1.name, m.state_velocity): 0x606C}
    signal_of = {}
    entries = []
    for msg in (rpdo1, tpdo1):
        bit = 0
        mapped = []
        for sig in sorted(msg.signals, key=lambda s: s.start):
            index = roles.get((msg.name, sig.name))
            if index is None:
                raise ProtocolError(f"{m.dbc}: message {msg.name!r}: signal {sig.name!r} is no PDO-mapped object of a "
                                    "joint")
            if sig.byte_order != "little_endian" or sig.start != bit or (sig.length, sig.is_signed) not in _BY_SIZE:
                raise ProtocolError(f"{m.dbc}: message {msg.name!r}: signal {sig.name!r} is not laid out as a CANopen PDO "
                                    "maps objects (little endian, contiguous from bit 0, 8, 16 or 32 bits)")
            bit += sig.length
            signal_of[(index, 0)] = sig
            mapped.append((index << 16) | sig.length)
        entries.append(tuple(mapped))
    return Layout(rpdo1, tpdo1, signal_of, entries[0], entries[1],
                  position_scale=signal_of[(0x6064, 0)].scale, velocity_scale=signal_of[(0x60FF, 0)].scale)


def to_raw(value: float, scale: float, data_type: int) -> int:
    """A physical value in raw units, saturated to the data type (infinite limits become its ends)."""
    lo, hi = INT_RANGES[data_type]
    if math.isnan(value):
        return 0
    if math.isinf(value):
        return lo if value < 0 else hi
    return min(max(round(value / scale), lo), hi)


class _WithDefaultText(Protocol):
    default_raw: str


def _var(name, index, subindex=0, data_type=dt.UNSIGNED32, access="rw", default=None, mappable=False,
         relative: str | None = None, low=None, high=None):
    var = cod.ODVariable(name, index, subindex)
    var.data_type = data_type
    var.access_type = access
    var.pdo_mappable = mappable
    if relative is not None:  # a COB-ID relative to the node id: "$NODEID+0x180"
        # canopen's EDS reader and writer keep a $NODEID default's text in default_raw, an attribute
        # ODVariable does not declare
        cast(_WithDefaultText, var).default_raw = relative
        var.relative = True
    var.default = default
    var.min, var.max = low, high
    return var


def _record(name, index, members, array: bool = False):
    rec = (cod.ODArray if array else cod.ODRecord)(name, index)
    highest = max(sub for sub, _ in members)
    rec.add_member(_var("Highest sub-index supported", index, 0, dt.UNSIGNED8, "const", highest))
    for sub, var in members:
        var.subindex = sub
        rec.add_member(var)
    return rec


def build(config, codec: ArmCodec) -> tuple[cod.ObjectDictionary, Layout]:
    """The object dictionary of a joint with `config` (a JointConfig) on the bus `codec` describes."""
    lay = layout(codec, config.index)
    nid = config.node_id
    od = cod.ObjectDictionary()
    od.node_id = nid
    info = od.device_information
    info.vendor_name, info.vendor_number = "canarm-hil", VENDOR_ID
    info.product_name, info.product_number, info.revision_number = DEVICE_NAME, PRODUCT_CODE, REVISION
    info.order_code = "emulated"
    info.simple_boot_up_slave, info.simple_boot_up_master = True, False
    info.granularity, info.dynamic_channels_supported, info.group_messaging, info.LSS_supported = 8, False, False, False
    info.nr_of_RXPDO, info.nr_of_TXPDO = N_PDO, N_PDO
    info.allowed_baudrates = {125_000, 250_000, 500_000, 1_000_000}
    od.comments = (f"Joint {config.index + 1} (node id {nid}) of a canarm-hil arm.\n"
                   "Object values are the raw integers of the DBC signals; see docs/canopen.md.")

    def add(obj):
        od.add_object(obj)

    add(_var("Device type", 0x1000, 0, dt.UNSIGNED32, "ro", DEVICE_TYPE))
    add(_var("Error register", 0x1001, 0, dt.UNSIGNED8, "ro", 0))
    add(_var("COB-ID SYNC", 0x1005, 0, dt.UNSIGNED32, "rw", codec.frame_id("sync")))
    add(_var("Manufacturer device name", 0x1008, 0, dt.VISIBLE_STRING, "const", DEVICE_NAME))
    add(_var("Manufacturer software version", 0x100A, 0, dt.VISIBLE_STRING, "const", "1.0"))
    emcy_id = codec._emcy[config.index].frame_id
    add(_var("COB-ID EMCY", 0x1014, 0, dt.UNSIGNED32, "rw", emcy_id,
             relative=f"$NODEID+0x{emcy_id - nid:X}" if emcy_id > nid else None))
    add(_var("Producer heartbeat time", 0x1017, 0, dt.UNSIGNED16, "rw", round(config.heartbeat_period * 1000)))
    add(_record("Identity object", 0x1018, [
        (1, _var("Vendor-ID", 0x1018, 1, dt.UNSIGNED32, "ro", VENDOR_ID)),
        (2, _var("Product code", 0x1018, 2, dt.UNSIGNED32, "ro", PRODUCT_CODE)),
        (3, _var("Revision number", 0x1018, 3, dt.UNSIGNED32, "ro", REVISION)),
        (4, _var("Serial number", 0x1018, 4, dt.UNSIGNED32, "ro", nid))]))
    sync_rpdo = 1 if config.sync_mode else 255
    defaults = {  # (comm index, default COB-ID, trans type, mapping)
        RPDO_COMM: (lay.rpdo1.frame_id, sync_rpdo, lay.rpdo1_entries),
        RPDO_COMM + 1: (PDO_INVALID | (0x300 + nid), 255, (0x60400010, 0x60600008)),
        TPDO_COMM: (lay.tpdo1.frame_id, 254, lay.tpdo1_entries),
        TPDO_COMM + 1: (PDO_INVALID | (0x280 + nid), 254, (0x60410010, 0x60610008)),
    }
    for comm, (cob, trans, entries) in defaults.items():
        rx = comm < TPDO_COMM
        n = comm - (RPDO_COMM if rx else TPDO_COMM) + 1
        kind = "RPDO" if rx else "TPDO"
        base = cob & 0x7FF
        rel = f"$NODEID+0x{(cob & PDO_INVALID) | (base - nid):X}" if base > nid else None
        members = [(1, _var("COB-ID used by PDO", comm, 1, dt.UNSIGNED32, "rw", cob, relative=rel)),
                   (2, _var("Transmission type", comm, 2, dt.UNSIGNED8, "rw", trans))]
        if not rx:
            members += [(3, _var("Inhibit time", comm, 3, dt.UNSIGNED16, "rw", 0)),
                        (5, _var("Event timer", comm, 5, dt.UNSIGNED16, "rw", 0)),
                        (6, _var("SYNC start value", comm, 6, dt.UNSIGNED8, "rw", 0))]
        add(_record(f"{kind}{n} communication parameter", comm, members))
        mapping = comm + 0x200
        rec = cod.ODRecord(f"{kind}{n} mapping parameter", mapping)
        rec.add_member(_var("Number of mapped objects", mapping, 0, dt.UNSIGNED8, "rw", len(entries), low=0, high=8))
        for k in range(1, 9):
            rec.add_member(_var(f"Mapped object {k}", mapping, k, dt.UNSIGNED32, "rw",
                                entries[k - 1] if k <= len(entries) else 0))
        add(rec)
    add(_var("Master watchdog time (us)", WATCHDOG, 0, dt.UNSIGNED32, "rw", round(config.watchdog_timeout * 1e6)))

    def mapped_type(index, fallback):
        sig = lay.signal_of.get((index, 0))
        return _BY_SIZE[(sig.length, sig.is_signed)] if sig is not None else fallback

    add(_var("Error code", 0x603F, 0, dt.UNSIGNED16, "ro", 0, mappable=True))
    add(_var("Controlword", 0x6040, 0, mapped_type(0x6040, dt.UNSIGNED16), "rw", 0, mappable=True))
    add(_var("Statusword", 0x6041, 0, mapped_type(0x6041, dt.UNSIGNED16), "ro", 0, mappable=True))
    add(_var("Quick stop option code", 0x605A, 0, dt.INTEGER16, "rw", 2))
    mode = MODE_CSV if config.sync_mode else MODE_PV
    add(_var("Modes of operation", 0x6060, 0, dt.INTEGER8, "rw", mode, mappable=True))
    add(_var("Modes of operation display", 0x6061, 0, dt.INTEGER8, "ro", mode, mappable=True))
    add(_var("Position actual value", 0x6064, 0, mapped_type(0x6064, dt.INTEGER32), "ro", 0, mappable=True))
    add(_var("Velocity actual value", 0x606C, 0, mapped_type(0x606C, dt.INTEGER32), "ro", 0, mappable=True))
    pos_type = dt.INTEGER32
    add(_record("Software position limit", 0x607D, [
        (1, _var("Min position limit", 0x607D, 1, pos_type, "rw", to_raw(config.lower, lay.position_scale, pos_type))),
        (2, _var("Max position limit", 0x607D, 2, pos_type, "rw", to_raw(config.upper, lay.position_scale, pos_type)))],
        array=True))
    vel = lay.velocity_scale
    add(_var("Max profile velocity", 0x607F, 0, dt.UNSIGNED32, "rw", to_raw(config.max_velocity, vel, dt.UNSIGNED32)))
    for index, name in ((0x6083, "Profile acceleration"), (0x6084, "Profile deceleration"),
                        (0x6085, "Quick stop deceleration")):
        add(_var(name, index, 0, dt.UNSIGNED32, "rw", to_raw(config.accel, vel, dt.UNSIGNED32), low=1))
    add(_var("Target velocity", 0x60FF, 0, mapped_type(0x60FF, dt.INTEGER32), "rw", 0, mappable=True))
    add(_var("Supported drive modes", 0x6502, 0, dt.UNSIGNED32, "ro", SUPPORTED_MODES))
    return od, lay


_NEGATIVE_HEX = re.compile(r"^((?:DefaultValue|LowLimit|HighLimit)=)0x-([0-9A-Fa-f]+)$", re.MULTILINE)


def eds_text(od: cod.ObjectDictionary) -> str:
    """The EDS file of a dictionary (deterministic: fixed file dates).

    The `canopen` package (2.4) writes a negative integer as ``0x-5FDFB1``, which no EDS reader
    parses (its own reads it back as no value); CiA 306 allows decimal, so such values are
    written as decimal integers (``-6283185``)."""
    from canopen.objectdictionary import eds

    buf = io.StringIO()
    eds.export_eds(od, buf, file_info=dict(EDS_FILE_INFO))
    return _NEGATIVE_HEX.sub(lambda m: f"{m.group(1)}-{int(m.group(2), 16)}", buf.getvalue())
