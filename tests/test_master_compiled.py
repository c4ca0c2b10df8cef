"""The master's compiled run-phase frames (master/_cmaster.c) against the Python master it shortcuts:
two masters, one compiled and one not (`MasterNode(..., compiled=False)`), are given the same random
state, force and other frames in random phases; what they send and their whole state after each
frame (estimator and log included) must be the same, to the bit."""

from __future__ import annotations

import math

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.arm.kinematics import ArmModel
from hil.config import scenario
from hil.config.assemble import build_nodes
from hil.core.plant import PlantState, Segment
from hil.core.protocol import ArmCodec
from master import node as node_module
from master.control import ControlLaw
from master.estimator import FrameEstimator, IdealEstimator
from master.node import MasterNode
from master.schedulers import Action, OptimizedOrdering, make_scheduler

pytestmark = pytest.mark.skipif(node_module._cmaster is None, reason="the compiled master frames are not built")

SCENARIO = scenario.load("paper-sim")
NODES = {task: build_nodes(SCENARIO, task, "E", 450) for task in ("force", "line")}
STATUSWORDS = [0x0627, 0x0627, 0x0627, 0x0227, 0x0A27, 0x0027, 0x0021, 0x0023, 0x0007, 0x0040, 0x0008, 0x0218,
               0x0238, 0x000F, 0x022F, 0x0000, 0x0060]


def _plain(value):
    if isinstance(value, can.Message):
        return ("frame", _key(value))
    if isinstance(value, float):
        return ("float", repr(value))
    if isinstance(value, np.ndarray):
        return ("array", value.dtype.str, value.shape, [_plain(float(x)) if value.dtype.kind == "f" else x
                                                      for x in value.ravel().tolist()])
    if isinstance(value, Segment):
        return ("Segment", [_plain(getattr(value, name)) for name in Segment.__slots__ if hasattr(value, name)])
    if isinstance(value, (list, tuple)):
        return (type(value).__name__, [_plain(v) for v in value])
    if isinstance(value, dict):
        return ("dict", [(_plain(k), _plain(v)) for k, v in value.items()])
    if isinstance(value, FrameEstimator):  # (its joints' segments, kept compiled)
        return ("FrameEstimator", _plain({"accel": value.accel, "segments": value.segments,
                                          "reported": value.reported}))
    if hasattr(value, "__dataclass_fields__"):
        return (type(value).__name__, _plain({f: getattr(value, f) for f in value.__dataclass_fields__}))
    return value


SKIP = {"_fast", "steady", "codec", "sensor_codec", "scheduler", "law", "config"}


def _state(master: MasterNode) -> dict:
    out = {k: _plain(v) for k, v in vars(master).items() if k not in SKIP and k != "estimator"}
    est = master.estimator
    out["estimator"] = _plain(est) if isinstance(est, FrameEstimator) else type(est).__name__
    return out


def _pair(task: str, estimator: str):
    nodes = NODES[task]
    template = nodes.master
    masters = []
    for compiled in (True, False):
        est = (IdealEstimator(nodes.plant) if estimator == "ideal"
               else FrameEstimator(np.zeros(7), SCENARIO.joints.acceleration))
        master = MasterNode(template.config, nodes.codec, make_scheduler("E", 7), template.law, est,
                            nodes.sensor_codec, compiled=compiled)
        master.start(0.0)
        master.phase = "run"
        masters.append(master)
    assert masters[0]._fast is not None and masters[1]._fast is None
    return nodes, masters


def _key(f: can.Message) -> tuple:
    return (f.arbitration_id, f.is_extended_id, f.dlc, bytes(f.data), f.channel)


def _reshape(frame: can.Message, how: str) -> can.Message:
    data = bytes(frame.data)
    kw = dict(arbitration_id=frame.arbitration_id, data=data, is_extended_id=False, channel=frame.channel)
    if how == "short":
        kw["data"] = data[:-1]
    elif how == "long":
        kw["data"] = data + b"\0"
    elif how == "remote":
        kw.update(is_remote_frame=True, dlc=len(data), data=None)
    elif how == "error":
        kw["is_error_frame"] = True
    elif how == "extended":
        kw["is_extended_id"] = True
    elif how == "dlc":  # a dlc that is not the data's length
        kw["dlc"] = len(data) - 1
    elif how == "channel":
        kw["channel"] = "elsewhere"
    out = can.Message(**kw)
    if how == "thin":  # the dlc the message's, the data two bytes short (a frame made by hand)
        out.data = bytearray(data[:-2])
    elif how == "bytes":  # data as bytes, not the bytearray can.Message makes
        out.data = data
    return out


actions = st.one_of(
    st.tuples(st.just("state"), st.integers(0, 6), st.sampled_from(STATUSWORDS) | st.integers(0, 0xFFFF),
              st.floats(-4.0, 4.0), st.floats(-3.0, 3.0), st.sampled_from(["ok"] * 6 + ["short", "long", "remote",
                                                                                     "error", "extended", "channel",
                                                                                     "dlc", "thin", "bytes"])),
    st.tuples(st.just("force"), st.just(0), st.integers(0, 255), st.floats(-100.0, 100.0),
              st.floats(-5.0, 60.0), st.sampled_from(["ok"] * 6 + ["short", "remote", "error", "extended", "dlc",
                                                                   "thin", "bytes"])),
    st.tuples(st.just("hb"), st.integers(0, 6), st.sampled_from([0x05, 0x7F, 0x04]), st.just(0.0), st.just(0.0),
              st.sampled_from(["ok"] * 4 + ["short", "long", "remote", "error", "extended", "channel", "dlc", "thin",
                                            "bytes"])),
    st.tuples(st.just("sent"), st.integers(0, 6), st.just(0), st.floats(-2.0, 2.0), st.just(0.0), st.just("")),
    st.tuples(st.just("other"), st.integers(0, 6), st.sampled_from(["heartbeat", "emcy", "unknown", "sensor_hb"]),
              st.just(0.0), st.just(0.0), st.just("")),
    st.tuples(st.just("phase"), st.just(0), st.sampled_from(["run", "run", "run", "bringup", "stop"]), st.just(0.0),
              st.just(0.0), st.just("")),
    st.tuples(st.just("advance"), st.just(0), st.just(0), st.floats(0.0, 0.01), st.just(0.0), st.just("")),
)


def _outcome(handler, now, frame):
    """The frames a handler sends, or the exception it raises."""
    try:
        return handler(now, frame)
    except Exception as exc:  # noqa: BLE001 - compared between the two masters
        return exc


def step_frame(nodes, kind: str, index: int, a, x: float, y: float, how: str) -> can.Message:
    """The frame of one of `actions`' frame steps ("state", "force", "hb", "other")."""
    codec, sensor = nodes.codec, nodes.sensor_codec
    if kind == "state":
        return _reshape(codec.state(index, a, x, y), how)
    if kind == "force":
        return _reshape(sensor.force(0.5, -0.25, x, a), how)
    if kind == "hb":
        return _reshape(codec.heartbeat(index, a), how)
    if a == "heartbeat":
        return codec.heartbeat(index, 0x05)
    if a == "emcy":
        return codec.emcy(index, 0x8400, 1, 3.0)
    if a == "sensor_hb":
        return sensor.heartbeat(0x05)
    return can.Message(arbitration_id=0x6F0, data=b"\1\2", is_extended_id=False, channel=codec.channel)


def _run(task: str, estimator: str, steps) -> dict:
    nodes, (compiled, reference) = _pair(task, estimator)
    hits = {"state": 0, "force": 0, "other": 0, "hb": 0}
    now = 0.01
    for kind, index, a, x, y, how in steps:
        if kind == "advance":
            now += x
            continue
        if kind == "sent":
            for m in (compiled, reference):
                m._unanswered[index] = (x, now + 0.002)
            continue
        if kind == "phase":
            for m in (compiled, reference):
                m.phase = a
            continue
        frame = step_frame(nodes, kind, index, a, x, y, how)
        steady = compiled._fast.frame(compiled, now, frame)
        if steady is not None:
            hits[kind] += 1
            out_c = steady
        else:
            out_c = _outcome(compiled.on_frame, now, frame)
        out_r = _outcome(reference.on_frame, now, frame)
        if isinstance(out_r, Exception):  # (a hand-made frame shorter than its dlc: cantools refuses it)
            assert repr(out_c) == repr(out_r)
        else:
            assert [_key(f) for f in out_c] == [_key(f) for f in out_r]
        assert _state(compiled) == _state(reference)
        wake = compiled.steady.wakeup(compiled)  # what a runtime reads instead of next_wakeup()
        assert (wake is None) == (compiled.phase != "run")
        assert wake is None or repr(wake) == repr(float(reference.next_wakeup()))
    return hits


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(["force", "line"]), st.sampled_from(["ideal", "frames"]), st.lists(actions, max_size=60))
def test_the_compiled_master_frames_are_the_python_masters(task, estimator, steps):
    _run(task, estimator, steps)


def test_the_run_phase_frames_take_the_compiled_path():
    steps = [("sent", 2, 0, 0.3, 0.0, ""), ("state", 2, 0x0627, 0.1, 0.2, "ok"), ("advance", 0, 0, 0.001, 0.0, ""),
             ("force", 0, 1, 9.5, 0.0, "ok"), ("advance", 0, 0, 0.001, 0.0, ""), ("force", 0, 2, 10.5, 0.0, "ok"),
             ("other", 5, "heartbeat", 0.0, 0.0, ""), ("advance", 0, 0, 0.001, 0.0, ""),
             ("other", 2, "heartbeat", 0.0, 0.0, ""), ("other", 2, "emcy", 0.0, 0.0, ""),  # an EMCY: Python's
             ("state", 4, 0x0238, 0.1, 0.2, "ok"),  # a fault: Python's (the arm is stopped)
             ("state", 3, 0x0627, 0.1, 0.2, "ok"), ("other", 1, "heartbeat", 0.0, 0.0, "")]
    hits = _run("force", "frames", steps)
    assert hits == {"state": 1, "force": 2, "other": 2, "hb": 0}  # after the fault the master is stopping: Python's


def test_the_force_integral_is_clamped_as_pythons_min_and_max():
    nodes, (compiled, reference) = _pair("force", "ideal")
    limit = compiled.law.gains.integral_limit
    for m in (compiled, reference):
        m._last_force_t, m.integral = 0.0, limit - 1e-9
    for t, force in ((0.5, -1e6), (1.0, 1e6), (1.5, 0.0), (9.0, 0.0)):
        frame = nodes.sensor_codec.force(0.0, 0.0, force, 1)
        compiled.on_frame(t, frame)
        reference.on_frame(t, frame)
        assert _state(compiled) == _state(reference)


def _slot_pair(scheme: str, estimator: str):
    nodes = NODES["force"]
    template = nodes.master
    masters = []
    for compiled in (True, False):
        est = (IdealEstimator(nodes.plant) if estimator == "ideal"
               else FrameEstimator(np.zeros(7), SCENARIO.joints.acceleration))
        master = MasterNode(template.config, nodes.codec, make_scheduler(scheme, 7), template.law, est,
                            nodes.sensor_codec, compiled=compiled)
        master.start(0.0)
        master.phase = "run"
        masters.append(master)
    return masters


slot_actions = st.tuples(st.integers(-1, 6), st.floats(-2.0, 2.0) | st.sampled_from([math.nan, math.inf, -math.inf]),
                         st.floats(0.0, 0.01), st.floats(0.0, 50.0))


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(["E", "C"]), st.sampled_from(["ideal", "frames"]), st.lists(slot_actions, max_size=30))
def test_the_compiled_slot_is_the_python_slot(scheme, estimator, steps):
    """_run_slot after the scheduler's choice (a command, SYNC, a non-finite value) on both masters."""
    compiled, reference = _slot_pair(scheme, estimator)
    t = 0.0
    for joint, value, dt, force in steps:
        t += dt
        action = Action(joint, value)
        for m in (compiled, reference):
            m.scheduler.next = lambda ctx, t_slot, a=action: a
            m.force, m.law.last_error = force, dt  # (the law is shared: its last error set for both alike)
        out_c, out_r = compiled._run_slot(t), reference._run_slot(t)
        assert _key(out_c) == _key(out_r)
        assert _state(compiled) == _state(reference)


def test_a_command_slot_takes_the_compiled_path():
    compiled, _ = _slot_pair("E", "frames")
    assert compiled._fast.slot(compiled, 0.5, Action(3, 0.25)) is not None
    assert compiled._fast.slot(compiled, 0.5, Action(-1, 0.0)) is None  # SYNC: Python's
    assert compiled._fast.slot(compiled, 0.5, Action(3, math.nan)) is None  # a non-finite command stops the arm
    assert compiled._fast.slot(compiled, 0.5, Action(3, 1e9)) is None  # beyond the signal: cantools' error
    # beyond the DBC's range [-3.2, 3.2] but not the signal's bits: refused too (the encode is strict)
    assert compiled._fast.slot(compiled, 0.5, Action(3, 3.3)) is None
    assert compiled._fast.slot(compiled, 0.5, Action(3, -3.3)) is None


def test_a_master_given_another_scheduler_or_estimator_is_left_to_python():
    """(hil.sim.oracle swaps the scheduler after the master is made.)"""
    nodes, (compiled, _) = _pair("force", "frames")
    frame = nodes.codec.state(2, 0x0627, 0.1, 0.2)
    assert compiled._fast.frame(compiled, 0.5, frame) == []
    original, compiled.scheduler = compiled.scheduler, make_scheduler("C", 7)  # a synchronised one: commands are latched, not applied
    assert compiled._fast.slot(compiled, 0.5, Action(3, 0.25)) is None
    assert compiled._fast.frame(compiled, 0.5, frame) is None
    compiled.scheduler, compiled.estimator = original, IdealEstimator(nodes.plant)
    assert compiled._fast.frame(compiled, 0.5, frame) is None


@pytest.mark.parametrize("earliest", ["_next_hb", "_next_queued", "_next_slot", "_hb_first", "_enable_deadline"])
def test_the_compiled_wakeup_is_next_wakeup(earliest):
    """steady.wakeup (what the compiled loop reads) against next_wakeup, each deadline the earliest in
    turn; in any other phase than the run phase it leaves the answer to Python."""
    _, (compiled, _) = _pair("force", "ideal")
    for k, name in enumerate(("_next_hb", "_next_queued", "_next_slot", "_hb_first", "_enable_deadline")):
        setattr(compiled, name, 0.5 + 0.1 * k)
    setattr(compiled, earliest, 0.25)
    assert compiled.steady.wakeup(compiled) == compiled.next_wakeup() == 0.25
    setattr(compiled, earliest, 3)  # an int, as Python's min() takes it
    assert compiled.steady.wakeup(compiled) == float(compiled.next_wakeup())
    setattr(compiled, earliest, None)
    assert compiled.steady.wakeup(compiled) is None
    compiled.phase = "bringup"
    assert compiled.steady.wakeup(compiled) is None


# -- the compiled slot: the scheduler's choice and the whole on_timer of a run-phase command slot ----------

def _timer_pair(task: str, scheme: str, estimator: str, q0: np.ndarray, weights=None):
    """A compiled and a Python master of `scheme`, each with its own law and scheduler, reading one plant
    (the truth both ideal estimators read) whose joints have published a segment at q0."""
    nodes = NODES[task]
    template = nodes.master
    plant = PlantState(7)
    for i in range(7):
        plant.publish(i, Segment(0.0, float(q0[i]), 0.0, 0.0, 20.0))
    masters = []
    for compiled in (True, False):
        law = ControlLaw(template.law.arm, template.law.task, template.law.gains, template.law.max_velocity,
                         q_rest=template.law.q_rest)
        est = IdealEstimator(plant) if estimator == "ideal" else FrameEstimator(q0, SCENARIO.joints.acceleration)
        scheduler = make_scheduler(scheme, 7) if weights is None else OptimizedOrdering(7, weights)
        master = MasterNode(template.config, nodes.codec, scheduler, law, est, nodes.sensor_codec, compiled=compiled)
        master.start(0.0)
        master.phase = "run"
        master._slot, master._next_slot, master.t0 = 0, 0.0, 0.0
        masters.append(master)
    return nodes, plant, masters


def _whole(master: MasterNode) -> dict:
    return {**_state(master), "scheduler": _plain(vars(master.scheduler)), "last_error": _plain(master.law.last_error)}


timer_steps = st.one_of(
    st.tuples(st.just("timer"), st.integers(0, 6), st.floats(0.0, 0.004)),  # advance, then on_timer
    st.tuples(st.just("force"), st.integers(0, 6), st.floats(-5.0, 60.0) | st.sampled_from([math.nan, math.inf])),
    st.tuples(st.just("integral"), st.integers(0, 6), st.floats(-50.0, 50.0)),
    st.tuples(st.just("publish"), st.integers(0, 6), st.floats(-1.0, 1.0)),  # a joint's new segment (the truth)
    st.tuples(st.just("state"), st.integers(0, 6), st.floats(-0.2, 0.2)),  # a state frame (the frame estimator)
    st.tuples(st.just("u_sent"), st.integers(0, 6), st.floats(-2.0, 2.0)),
    st.tuples(st.just("late"), st.integers(0, 6), st.floats(0.004, 0.02)),  # a stall: slots skipped (Python's)
    st.tuples(st.just("queue"), st.integers(0, 6), st.just(0.0)),  # a frame queued: Python's
    st.tuples(st.just("stop"), st.integers(0, 6), st.just(0.0)),
    st.tuples(st.just("end"), st.integers(0, 6), st.just(0.0)),  # the task's end at the next slot
)


def _timer_run(task: str, scheme: str, estimator: str, steps, weights=None) -> int:
    q0 = _Q0[task]
    nodes, plant, (compiled, reference) = _timer_pair(task, scheme, estimator, q0, weights)
    hits, now = 0, 0.0
    for kind, index, x in steps:
        if kind in ("timer", "late"):
            now += x
            steady = compiled.steady.timer(compiled, now)
            hits += steady is not None
            out_c = steady if steady is not None else compiled.on_timer(now)
            out_r = reference.on_timer(now)
            assert [_key(f) for f in out_c] == [_key(f) for f in out_r]
        elif kind == "force":
            for m in (compiled, reference):
                m.force = x
        elif kind == "integral":
            for m in (compiled, reference):
                m.integral = x
        elif kind == "publish":
            q, v = plant.segments[index].at(now)
            plant.publish(index, Segment(now, q, v, x, 20.0))
        elif kind == "state":
            frame = nodes.codec.state(index, 0x0627, float(q0[index]) + x, x)
            for m in (compiled, reference):
                m.on_frame(now, frame)
        elif kind == "u_sent":
            for m in (compiled, reference):
                m.u_sent[index] = x
        elif kind == "queue":
            for m in (compiled, reference):
                m._queue.append(nodes.codec.command(index, 0x0F, 0.0))
                m._next_queued = now
        elif kind == "end":
            for m in (compiled, reference):
                m.t0 = m._next_slot - m.config.duration - 1e-6
        else:
            for m in (compiled, reference):
                m.stop(now, None)
        assert _whole(compiled) == _whole(reference)
    return hits


_Q0 = {task: np.array(NODES[task].master.law.q_rest) for task in ("force", "line")}


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(["force", "line"]), st.sampled_from(["A", "B", "C", "D", "E"]), st.sampled_from(["ideal", "frames"]),
       st.lists(timer_steps, max_size=50))
def test_the_compiled_slot_makes_the_python_schedulers_choice(task, scheme, estimator, steps):
    """Fast.timer against on_timer in Python: the same frames and the whole state after every step
    (scheduler, law and log included), over random slot times, forces, integrals, joint motions, state
    frames, commands sent, stalls, queued frames and stops."""
    _timer_run(task, scheme, estimator, steps)


@pytest.mark.parametrize("estimator", ["ideal", "frames"])
@pytest.mark.parametrize("scheme", ["A", "B", "C", "D", "E"])
def test_command_slots_take_the_compiled_path(scheme, estimator):
    """16 slots 1/450 s apart: each compiled (C and D: every eighth a SYNC, the estimator told of
    every latched command), except the first, where the heartbeat is due; the whole state after each
    the Python path's."""
    steps = [("timer", 0, 0.0)] + [("timer", 0, 1 / 450)] * 15
    assert _timer_run("force", scheme, estimator, steps) == 15


def test_a_sync_slot_is_python_s_where_the_codec_s_sync_is_not_its_own():
    steps = [("timer", 0, 0.0)] + [("timer", 0, 1 / 450)] * 15
    original = ArmCodec.sync
    try:
        ArmCodec.sync = lambda self: original(self)  # (taken when the master is made)
        assert _timer_run("force", "C", "ideal", steps) == 13
    finally:
        ArmCodec.sync = original


@pytest.mark.parametrize("force", [-30.0, 0.5, 25.0])
def test_the_predictive_scheme_s_force_is_predicted_as_in_python(force):
    """Scheme D in the force task: the contact force at the SYNC's time from the tool's predicted
    motion (clamped at 0 from below) and the force integral carried to it, with the joints moving."""
    steps = [("timer", 0, 0.0), ("force", 0, force), ("integral", 0, 3.0)]
    steps += [("publish", i, 0.3 * (-1) ** i) for i in range(7)]
    steps += [("timer", 0, 1 / 450)] * 20
    assert _timer_run("force", "D", "ideal", steps) > 0


def test_scheme_e_with_weights_chooses_as_in_python():
    """E's weighted scores (W = diag(weights)), weights that change the choice."""
    steps = [("timer", 0, 0.0)] + [("publish", i, 0.2 * i - 0.5) for i in range(7)] + [("timer", 0, 1 / 450)] * 30
    weights = [1.0, 0.1, 10.0, 1.0, 0.01, 3.0, 1.0]
    assert _timer_run("line", "E", "ideal", steps, weights) == 30


def test_a_slot_with_a_part_swapped_is_pythons():
    _, _, (compiled, _) = _timer_pair("force", "E", "ideal", _Q0["force"])
    compiled._next_hb = math.inf
    assert compiled.steady.timer(compiled, 0.0) is not None
    compiled.law.task = compiled.law.task  # the same object: still compiled
    assert compiled.steady.timer(compiled, 1 / 450) is not None
    for obj, name in ((compiled.law, "arm"), (compiled.law.arm, "_compiled"), (compiled.estimator, "plant"),
                      (compiled.estimator.plant, "_compiled")):
        original = getattr(obj, name)
        setattr(obj, name, None)  # (not the object the path was made for)
        assert compiled.steady.timer(compiled, compiled._next_slot) is None, name
        setattr(obj, name, original)
    assert compiled.steady.timer(compiled, compiled._next_slot) is not None


@pytest.mark.parametrize("where", ["ArmModel.jacobian", "ControlLaw.__call__", "PlantState.positions",
                                   "OptimizedOrdering.choose", "MasterNode.control", "an arm's jacobian"])
def test_a_master_whose_slot_methods_are_replaced_keeps_its_python_slot(where, monkeypatch):
    """A method the compiled slot stands for, replaced (a test's monkeypatch, a user's instrumentation):
    the slot is Python's, so the replacement is called."""
    classes = {"ArmModel": ArmModel, "ControlLaw": ControlLaw, "PlantState": PlantState,
               "OptimizedOrdering": OptimizedOrdering, "MasterNode": MasterNode}
    if where == "an arm's jacobian":
        arm = NODES["force"].master.law.arm
        monkeypatch.setattr(arm, "jacobian", arm.jacobian, raising=False)
    else:
        cls, name = where.split(".")
        original = getattr(classes[cls], name)
        monkeypatch.setattr(classes[cls], name, lambda *args, **kw: original(*args, **kw))  # what it did, wrapped
    _, _, (compiled, _) = _timer_pair("force", "E", "ideal", _Q0["force"])
    compiled._next_hb = math.inf
    assert compiled.steady.timer(compiled, 0.0) is None
