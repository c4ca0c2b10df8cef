"""The joint's compiled steady path (firmware_emu/_cjoint.c) against the Python joint it shortcuts:
two joints, one compiled and one not (`JointNode(..., compiled=False)`), are given the same random
frames and timers; every frame they send and their whole state after each step (the plant store's
too) must be the same, to the bit."""

from __future__ import annotations

import dataclasses
import math
import struct
from collections import deque

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_emu import joint as joint_module
from firmware_emu import od as odmod
from firmware_emu.cia402 import DriveState
from firmware_emu.joint import JointConfig, JointNode
from hil.core.plant import PlantState, Segment
from hil.core.protocol import (
    CW_ENABLE_OPERATION,
    CW_SHUTDOWN,
    CW_SWITCH_ON,
    NMT_PREOP,
    NMT_RESET_COMM,
    NMT_RESET_NODE,
    NMT_START,
    NMT_STOP,
    ArmCodec,
)

pytestmark = pytest.mark.skipif(joint_module._cjoint is None, reason="the compiled joint is not built")

CODEC = ArmCodec(range(1, 8))
NID, INDEX = 3, 2
COMMAND = CODEC._command[INDEX]
CW_NAME, TV_NAME = CODEC.mapping.command_control, CODEC.mapping.command_velocity


def _frame_key(f: can.Message) -> tuple:
    return (f.arbitration_id, f.is_extended_id, f.is_remote_frame, f.is_error_frame, f.is_fd, f.is_rx, f.dlc,
            bytes(f.data), f.channel, f.timestamp, f.bitrate_switch, f.error_state_indicator, type(f))


def _plain(value):
    """A value made comparable to the bit: floats by repr (-0.0, nan), Segments and PDOs by fields."""
    if isinstance(value, float):
        return ("float", repr(value))
    if isinstance(value, Segment):
        held = [name for name in Segment.__slots__ if hasattr(value, name)]  # every slot filled, in order
        return ("Segment", type(value), tuple(_plain(getattr(value, name)) for name in held), held)
    if isinstance(value, joint_module._Pdo):
        return ("Pdo", value.cob_id, value.valid, value.trans, value.event, value.count, value.controlword,
                value.target, value.status, _plain(value.position), _plain(value.velocity), value.others)
    if isinstance(value, (list, tuple, deque)):
        return (type(value).__name__, [_plain(v) for v in value])
    if isinstance(value, dict):
        return ("dict", [(_plain(k), _plain(v)) for k, v in value.items()])
    if hasattr(value, "__dataclass_fields__") and not isinstance(value, JointConfig):
        return (type(value).__name__, _plain({f: getattr(value, f) for f in value.__dataclass_fields__}))
    return value


SKIP = {"_fast", "steady", "compiled", "sdo", "od", "layout", "codec", "plant", "config"}


def _state(joint: JointNode) -> dict:
    plant = joint.plant
    own = {k: _plain(v) for k, v in vars(joint).items() if k not in SKIP}
    seg, terms = joint.segment, plant._terms[INDEX]
    own["shared objects"] = (seg.accel is joint.accel_up, seg.accel is joint.accel_down, seg.target is joint.target,
                             terms is not None and plant.segments[INDEX] is seg
                             and [terms[k] is getattr(seg, f) for k, f in enumerate(("t0", "q0", "v0", "target", "accel"))]
                             + [terms[6] is seg.accel])
    own["plant"] = (_plain(plant.segments), _plain(plant._terms), _plain(plant.history),
                    [_plain(list(plant.positions(t))) for t in (0.0, 0.37, 2.5)] if all(plant._terms) else None)
    return own


def _pair(config: JointConfig):
    joints = []
    for compiled in (True, False):
        plant = PlantState(7, history=True)
        for i in range(7):  # the other joints' motion, so that the plant's positions can be asked
            if i != INDEX:
                plant.publish(i, Segment(0.0, 0.1 * i, 0.0, 0.0, 1.0))
        joints.append(JointNode(config, CODEC, plant, compiled=compiled))
    return joints


def _command(cw: int, raw_velocity: int, dlc_change: int = 0, remote: bool = False, extended: bool = False):
    data = COMMAND.encode({CW_NAME: cw, TV_NAME: raw_velocity}, scaling=False, strict=False)
    data = (data + bytes(8))[:max(0, len(data) + dlc_change)]
    return can.Message(arbitration_id=COMMAND.frame_id, data=data, is_extended_id=extended, is_remote_frame=remote,
                       dlc=len(data), channel=CODEC.channel)


def _download(joint: JointNode, index: int, sub: int, value: int) -> can.Message:
    entry = joint.od[index]
    var = entry if sub == 0 and not hasattr(entry, "subindices") else entry.subindices[sub]
    size = len(var) // 8
    payload = (value & ((1 << (8 * size)) - 1)).to_bytes(size, "little")
    data = struct.pack("<BHB", 0x23 | ((4 - size) << 2), index, sub) + payload.ljust(4, b"\0")
    return can.Message(arbitration_id=0x600 + NID, data=data, is_extended_id=False, channel=CODEC.channel)


VEL_SIG = COMMAND.get_signal_by_name(TV_NAME)
RAW_LIMIT = (1 << (VEL_SIG.length - 1)) - 1 if VEL_SIG.is_signed else (1 << VEL_SIG.length) - 1
STEADY_CWS = [CW_ENABLE_OPERATION] * 6 + [0x8F, 0x1F, 0x4F]
OTHER_CWS = [0x07, 0x06, 0x0E, 0x0B, 0x02, 0x00, 0x80, 0x86, 0x0D]
SDO_WRITES = [(0x6083, 0), (0x6084, 0), (0x6085, 0), (0x607F, 0), (0x607D, 1), (0x607D, 2), (odmod.WATCHDOG, 0),
              (0x1017, 0), (0x605A, 0), (0x1400, 2), (0x1800, 2)]

actions = st.one_of(
    st.tuples(st.just("command"), st.sampled_from(STEADY_CWS + OTHER_CWS), st.integers(-RAW_LIMIT, RAW_LIMIT)),
    st.tuples(st.just("command"), st.just(CW_ENABLE_OPERATION), st.integers(-300, 300)),
    st.tuples(st.just("bad"), st.sampled_from(["short", "long", "remote", "extended", "thin", "bytes"]),
              st.integers(-100, 100)),
    st.tuples(st.just("wake"), st.just(0), st.just(0)),
    st.tuples(st.just("advance"), st.floats(0.0, 0.05), st.just(0)),
    st.tuples(st.just("timer"), st.floats(0.0, 0.002), st.just(0)),
    st.tuples(st.just("sync"), st.sampled_from([0, 0, 0, 1, 2, 8, -1]), st.just(0)),  # data bytes; -1: remote
    st.tuples(st.just("master_hb"), st.sampled_from(["ok", "ok", "ok", "short", "long", "remote", "extended", "error"]),
              st.sampled_from([0x05, 0x7F, 0x04])),
    st.tuples(st.just("nmt"), st.sampled_from([NMT_START, NMT_STOP, NMT_PREOP, NMT_RESET_COMM, NMT_RESET_NODE]),
              st.just(0)),
    st.tuples(st.just("sdo"), st.sampled_from(SDO_WRITES), st.integers(-(1 << 31), (1 << 31) - 1)),
    st.tuples(st.just("sdo"), st.sampled_from(SDO_WRITES[:4]), st.integers(0, 50_000)),
    st.tuples(st.just("sdo"), st.sampled_from([(0x1400, 2), (0x1800, 2)]), st.sampled_from([0, 1, 3, 254, 255])),
)

configs = st.builds(
    JointConfig, node_id=st.just(NID), index=st.just(INDEX), accel=st.sampled_from([0.5, 10.0, 37.25]),
    max_velocity=st.sampled_from([0.3, 2.0, 5.0]), turnaround=st.sampled_from([0.0, 0.0003, 0.001]),
    heartbeat_period=st.sampled_from([0.0, 0.05]), watchdog_timeout=st.sampled_from([0.0, 0.02, 0.5]),
    sync_mode=st.booleans(), respond=st.booleans(), q0=st.floats(-0.5, 0.5),
    lower=st.sampled_from([-math.inf, -0.6, -0.2]), upper=st.sampled_from([math.inf, 0.6, 0.2]),
    over_velocity=st.sampled_from(["reject", "clamp"]))


class _Counting:
    """The compiled path with a count of the calls it took (not None)."""

    def __init__(self, fast, hits):
        self.fast, self.hits = fast, hits

    def command(self, node, now, frame):
        out = self.fast.command(node, now, frame)
        self.hits["sync" if frame.arbitration_id == node.sync_id else "command"] += out is not None
        return out

    def answer(self, node, now):
        out = self.fast.answer(node, now)
        self.hits["answer"] += out is not None
        return out


def _outcome(call, joint):
    """What a call on the joint sends, or the exception it raises."""
    try:
        return call(joint)
    except Exception as exc:  # noqa: BLE001 - compared between the two joints
        return exc


def _run(config: JointConfig, steps, hits: dict) -> None:
    compiled, reference = _pair(config)
    now = 0.0

    def both(call):
        if type(compiled._fast) is joint_module._cjoint.Fast:
            compiled._fast = _Counting(compiled._fast, hits)
        out_c, out_r = _outcome(call, compiled), _outcome(call, reference)
        if isinstance(out_r, Exception):  # (a hand-made frame shorter than its dlc: cantools refuses it)
            assert repr(out_c) == repr(out_r)
        else:
            assert [_frame_key(f) for f in out_c] == [_frame_key(f) for f in out_r]
        assert _state(compiled) == _state(reference)

    both(lambda j: j.start(now))
    for frame in [CODEC.nmt(NMT_START, 0)] + [CODEC.command(INDEX, cw, 0.0) for cw in
                                               (CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OPERATION)]:
        both(lambda j, f=frame, t=now: j.on_frame(t, f))
    for kind, a, b in steps:
        if kind == "command":
            frame = _command(a, b)
        elif kind == "bad" and a in ("thin", "bytes"):  # frames made by hand: a short data with the dlc, or bytes
            frame = _command(CW_ENABLE_OPERATION, b)
            frame.data = bytearray(frame.data[:-2]) if a == "thin" else bytes(frame.data)
        elif kind == "bad":
            frame = _command(CW_ENABLE_OPERATION, b, **{"short": {"dlc_change": -1}, "long": {"dlc_change": 1},
                                                        "remote": {"remote": True}, "extended": {"extended": True}}[a])
        elif kind == "sync":
            frame = CODEC.sync()
            if a:
                frame = can.Message(arbitration_id=frame.arbitration_id, data=bytes(max(a, 0)), is_remote_frame=a < 0,
                                    is_extended_id=False, channel=CODEC.channel)
        elif kind == "master_hb":
            frame = CODEC.master_heartbeat(b if b else 0x05)
            data = bytes(frame.data)
            if a != "ok":  # malformed: Python's (a bad frame counted, or an unknown one)
                frame = can.Message(arbitration_id=frame.arbitration_id, is_extended_id=a == "extended",
                                    data=data[:-1] if a == "short" else data + b"\0" if a == "long" else data,
                                    is_remote_frame=a == "remote", is_error_frame=a == "error", channel=CODEC.channel)
        elif kind == "nmt":
            frame = CODEC.nmt(a, 0)
        elif kind == "sdo":
            frame = _download(reference, a[0], a[1], b)
        else:
            if kind == "wake":
                due = compiled.next_wakeup()
                assert repr(due) == repr(reference.next_wakeup())
                steady = compiled.steady.wakeup(compiled) if compiled.steady is not None else None
                assert steady is None or repr(steady) == repr(float(due))  # what a runtime reads instead
                if not math.isfinite(due):
                    continue
                now = max(now, due)
            else:
                now += a
            both(lambda j, t=now: j.on_timer(t))
            continue
        both(lambda j, f=frame, t=now: j.on_frame(t, f))


@settings(max_examples=300, deadline=None)
@given(configs, st.lists(actions, max_size=60))
def test_the_compiled_joint_is_the_python_joint(config, steps):
    _run(config, steps, {"command": 0, "answer": 0, "sync": 0})


def test_the_steady_path_is_taken():
    """A plain run of commands and their answers goes the compiled way (else the test above proves little)."""
    hits = {"command": 0, "answer": 0, "sync": 0}
    steps = [("command", CW_ENABLE_OPERATION, v) for v in (100, -250, 3000, 0)]
    steps = [s for step in steps for s in (step, ("wake", 0, 0), ("advance", 0.001, 0), ("sync", 0, 0))]
    for respond, sync_mode in ((True, False), (False, False), (True, True)):  # SYNC applies the latched target
        _run(JointConfig(node_id=NID, index=INDEX, accel=10.0, max_velocity=2.0, upper=0.5, lower=-0.5,
                         respond=respond, sync_mode=sync_mode, over_velocity="clamp"), steps, hits)
    assert hits == {"command": 12, "answer": 12, "sync": 12}  # (the joint that does not answer: its heartbeats)


def test_commands_off_the_steady_path_leave_everything_to_python():
    joint = _pair(JointConfig(node_id=NID, index=INDEX, accel=10.0, max_velocity=2.0))[0]
    joint.start(0.0)
    fast = joint._fast
    frame = _command(CW_ENABLE_OPERATION, 100)
    assert fast.command(joint, 0.0, frame) is None  # pre-operational
    joint.on_frame(0.0, CODEC.nmt(NMT_START, 0))
    assert fast.command(joint, 0.0, frame) is None  # not enabled yet
    for cw in (CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OPERATION):
        joint.on_frame(0.0, CODEC.command(INDEX, cw, 0.0))
    assert joint.drive is DriveState.OPERATION_ENABLED
    before = _state(joint)
    assert fast.command(joint, 0, frame) is None  # an int time: the Python path keeps its type
    assert fast.command(joint, 0.0, _command(0x07, 100)) is None  # leaves operation enabled
    assert fast.command(joint, 0.0, _command(CW_ENABLE_OPERATION, 100, dlc_change=-1)) is None
    joint._last_cw = 0x07  # (not reached by frames: the last controlword is what brought the drive here)
    assert fast.command(joint, 0.0, _command(0x07, 100)) is None  # the last one, but it leaves operation enabled
    joint._last_cw = CW_ENABLE_OPERATION
    joint.pending, joint.drive = 0.5, DriveState.SWITCHED_ON  # (frames clear a latched target on leaving)
    assert fast.command(joint, 0.0, CODEC.sync()) is None  # a latched target outside operation enabled
    joint.pending, joint.drive = None, DriveState.OPERATION_ENABLED
    assert _state(joint) == before
    assert fast.command(joint, 0.0, frame) == []
    assert _state(joint) != before


def test_a_node_given_another_plant_or_config_is_left_to_python():
    joint = _pair(JointConfig(node_id=NID, index=INDEX, accel=10.0, max_velocity=2.0))[0]
    joint.start(0.0)
    joint.on_frame(0.0, CODEC.nmt(NMT_START, 0))
    for cw in (CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OPERATION):
        joint.on_frame(0.0, CODEC.command(INDEX, cw, 0.0))
    frame = _command(CW_ENABLE_OPERATION, 100)
    assert joint._fast.command(joint, 0.0, frame) == []
    plant, joint.plant = joint.plant, PlantState(7)
    assert joint._fast.command(joint, 0.0, frame) is None and joint._fast.answer(joint, 1.0) is None
    joint.plant = plant
    joint.config = dataclasses.replace(joint.config, turnaround=0.01)
    assert joint._fast.command(joint, 0.0, frame) is None


@pytest.mark.parametrize("earliest", ["responses", "next_heartbeat", "watchdog_deadline", "limit_deadline",
                                      "stop_deadline", "event_deadline"])
def test_the_compiled_wakeup_is_next_wakeup(earliest):
    """steady.wakeup (what the compiled loop reads) against next_wakeup, each deadline the earliest in turn."""
    joint, _ = _pair(JointConfig(node_id=INDEX + 1, index=INDEX, accel=0.5, max_velocity=0.3))
    names = ("next_heartbeat", "watchdog_deadline", "limit_deadline", "stop_deadline", "event_deadline")
    for k, name in enumerate(names):
        setattr(joint, name, 0.5 + 0.1 * k)
    joint.responses.clear()
    joint.responses.append(0.45 if earliest != "responses" else 0.25)
    if earliest != "responses":
        setattr(joint, earliest, 0.25)
    assert joint.steady.wakeup(joint) == joint.next_wakeup() == 0.25
    joint.responses.clear()
    assert joint.steady.wakeup(joint) == joint.next_wakeup()
    if earliest != "responses":
        setattr(joint, earliest, None)
        assert joint.steady.wakeup(joint) is None


@pytest.mark.parametrize("late", [0.0, 0.01, 0.05, 0.175, 1.0])
@pytest.mark.parametrize("other_due", [None, "event_deadline", "watchdog_deadline"])
def test_a_heartbeat_woken_late_or_with_other_work_due_is_pythons_frame(late, other_due):
    """The heartbeat on the compiled path: the frame and the next heartbeat time as on_timer advances
    it (periods skipped when woken late); with another deadline due too, Python's."""
    config = JointConfig(node_id=NID, index=INDEX, accel=10.0, max_velocity=2.0, heartbeat_period=0.05)
    joints = _pair(config)
    for joint in joints:
        joint.start(0.0)
        joint.on_frame(0.0, CODEC.nmt(NMT_START, 0))
    compiled, reference = joints
    now = compiled.next_heartbeat + late
    if other_due:
        for joint in joints:
            setattr(joint, other_due, now)
    steady = compiled._fast.answer(compiled, now)
    assert (steady is None) == (other_due is not None)
    out_c = steady if steady is not None else compiled.on_timer(now)
    out_r = reference.on_timer(now)
    assert [_frame_key(f) for f in out_c] == [_frame_key(f) for f in out_r]
    assert _state(compiled) == _state(reference)
