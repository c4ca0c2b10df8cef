"""The simulator's compiled event loop (hil/sim/_cengine.c) against its Python reference
(Simulation._loop_reference): the same deliveries at the same times to the same nodes, the same
steps, on random traffic with random acceptance filters and on whole runs with bus faults."""

from __future__ import annotations

import dataclasses
import gc
import math

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import hil.sim.engine as engine
from firmware_emu.sensor import SensorNode
from hil.config import scenario
from hil.config.assemble import build_nodes
from hil.core.medium import Medium
from hil.core.node import Node
from hil.sim.engine import Simulation
from hil.sim.run import simulate

pytestmark = pytest.mark.skipif(engine._cengine is None, reason="the compiled event loop is not built")


class Chatter(Node):
    """Sends its (time, bus, id, extended, dlc) frames when due; answers each frame it is handed
    whose id is in `answers` with one of its own on the same bus a little later; switches its filters
    to `then` after the second frame it is handed. Records what it is handed, with the time."""

    def __init__(self, name, channels, frames, filters, then, answers):
        super().__init__()
        self.name, self.channels = name, tuple(channels)
        self.frames = sorted(frames)
        self.filters, self.then, self.answers = filters, then, set(answers)
        self.seen: list[tuple] = []
        self.replies: list[tuple] = []

    def acceptance_filters(self, channel):
        return self.filters[channel] if isinstance(self.filters, dict) else self.filters

    def next_wakeup(self):
        due = [f[0] for f in self.frames[:1]] + [r[0] for r in self.replies[:1]]
        return min(due) if due else math.inf

    def on_frame(self, now, frame):
        self.seen.append((now, frame.channel, frame.arbitration_id, frame.is_extended_id, bytes(frame.data)))
        if len(self.seen) == 2 and self.then is not None:
            self.filters = self.then
        if frame.arbitration_id in self.answers:
            self.replies.append((now + 1e-5, frame.channel, 0x700 + len(self.seen) % 64, False, 2))
            self.replies.sort()
        return []

    def on_timer(self, now):
        out = []
        for queue in (self.frames, self.replies):
            while queue and queue[0][0] <= now:
                _, bus, fid, ext, dlc = queue.pop(0)
                # an unnamed channel goes on the node's first bus (the engine's rule)
                out.append(can.Message(arbitration_id=fid, is_extended_id=ext, data=bytes(range(dlc)),
                                       channel=None if bus == self.channels[0] and fid % 2 else bus))
        return out


frame = st.tuples(st.floats(0.0, 0.02), st.sampled_from(["a", "b"]), st.integers(0, 0x7FF), st.booleans(),
                  st.integers(0, 8))
a_filter = st.fixed_dictionaries({"can_id": st.integers(0, 0x7FF), "can_mask": st.sampled_from([0x7FF, 0x700, 0])},
                                 optional={"extended": st.booleans()})
one_bus = st.one_of(st.none(), st.lists(a_filter, min_size=1, max_size=3))
filters = st.one_of(one_bus, st.fixed_dictionaries({"a": one_bus, "b": one_bus}))  # the same on both buses, or each its own
node = st.tuples(st.lists(frame, max_size=12), filters, filters, st.lists(st.integers(0, 0x7FF), max_size=3))


def _run(specs, compiled, t_end, hook_log, done_after=None):
    nodes = [Chatter(f"n{i}", ["a", "b"] if i % 2 else ["b", "a"], frames, flt, then, answers)
             for i, (frames, flt, then, answers) in enumerate(specs)]
    media = [Medium("a", 500_000), Medium("b", 1_000_000)]
    sim = Simulation(nodes, media, t_end=t_end,
                     frame_hook=lambda f, sender: hook_log.append((f.timestamp, f.channel, f.arbitration_id,
                                                                    sender.name, sim.events)),
                     done=None if done_after is None else lambda: len(hook_log) >= done_after)
    sim.compiled = compiled
    sim.run(until=0.005)  # two calls: the second picks up where the first stopped
    sim.run()
    return sim, nodes, media


@settings(max_examples=60, deadline=None)
@given(st.lists(node, min_size=1, max_size=4), st.sampled_from([math.inf, 0.012]),
       st.one_of(st.none(), st.integers(0, 12)))
def test_random_traffic_is_delivered_the_same(specs, t_end, done_after):
    """...with the step count as the frame hook reads it, and a `done` that holds after some frames."""
    log_c, log_py = [], []
    sim_c, nodes_c, media_c = _run(specs, True, t_end, log_c, done_after)
    sim_py, nodes_py, media_py = _run(specs, False, t_end, log_py, done_after)
    assert log_c == log_py
    assert [n.seen for n in nodes_c] == [n.seen for n in nodes_py]
    assert (sim_c.now, sim_c.events) == (sim_py.now, sim_py.events)
    assert [m.stats.frames for m in media_c] == [m.stats.frames for m in media_py]


class Failing(Node):
    name = "failing"
    channels = ("a",)

    def __init__(self, at):
        super().__init__()
        self.at = at

    def next_wakeup(self):
        return self.at

    def on_timer(self, now):
        raise RuntimeError(f"node failed at {now}")


@pytest.mark.parametrize("compiled", [True, False])
def test_a_node_that_raises_stops_the_loop_with_its_error(compiled):
    sim = Simulation([Failing(0.25)], [Medium("a", 1e6)])
    sim.compiled = compiled
    with pytest.raises(RuntimeError, match="node failed at 0.25"):
        sim.run()
    assert sim.now == 0.25 and sim.events == 1


class Watching(Node):
    """Records the garbage collector's thresholds at each wake-up; raises at `fail_at`."""

    name, channels = "watching", ("a",)

    def __init__(self, fail_at=math.inf):
        super().__init__()
        self.fail_at, self.seen, self.next = fail_at, [], 0.0

    def on_timer(self, now):
        self.seen.append(gc.get_threshold())
        if now >= self.fail_at:
            raise RuntimeError("failed")
        self.next = now + 0.1
        return []

    def next_wakeup(self):
        return self.next


@pytest.mark.parametrize("compiled", [True, False])
def test_the_loop_collects_garbage_rarely_and_gives_the_thresholds_back(compiled):
    """(engine.rare_collections: the loop's garbage is freed by reference counting.) The thresholds
    are the loop's while it runs and the process's own after it, also after an error and a nested run."""
    before = gc.get_threshold()
    node = Watching()
    sim = Simulation([node], [Medium("a", 1e6)], t_end=0.35)
    sim.compiled = compiled
    sim.run()
    assert node.seen == [engine.LOOP_GC_THRESHOLDS] * 4 and gc.get_threshold() == before
    failing = Simulation([Watching(fail_at=0.2)], [Medium("a", 1e6)])
    failing.compiled = compiled
    with pytest.raises(RuntimeError, match="failed"):
        failing.run()
    assert gc.get_threshold() == before
    with engine.rare_collections():  # a loop inside another (a node that simulates)
        Simulation([Watching()], [Medium("a", 1e6)], t_end=0.1).run()
        assert gc.get_threshold() == engine.LOOP_GC_THRESHOLDS
    assert gc.get_threshold() == before


def test_a_sweep_worker_keeps_the_loop_thresholds_between_runs():
    """engine.collect_rarely (a sweep's worker processes start with it): the loop's thresholds stay
    after each run, also when called inside a loop; a sweep's workers have them."""
    import subprocess
    import sys

    code = """
import gc
import hil.sim.engine as engine
from hil.core.medium import Medium
from hil.sim.engine import Simulation
engine.collect_rarely()
Simulation([], [Medium("a", 1e6)], t_end=0.1).run()
print(gc.get_threshold() == engine.LOOP_GC_THRESHOLDS)
gc.set_threshold(700, 10, 10)
with engine.rare_collections():
    engine.collect_rarely()
print(gc.get_threshold() == engine.LOOP_GC_THRESHOLDS)
from hil.sim import sweep
gc.set_threshold(700, 10, 10)
def thresholds(spec):
    return gc.get_threshold()
sweep.run_one = thresholds  # (the forked workers have it too)
spec = sweep.RunSpec("paper-sim", "line", "A", 100.0, 0.1)
print(sweep.run_grid([spec, spec], jobs=2) == [engine.LOOP_GC_THRESHOLDS] * 2 and gc.get_threshold() == (700, 10, 10))
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.stdout.split() == ["True"] * 3, done.stderr


@pytest.mark.parametrize("task, scheme, rate, faults", [
    ("force", "E", 450.0, ["error:*:0.02", "drop:0x181-0x187:0.1"]),
    ("line", "B", 300.0, ["drop:0x201-0x207:0.05"]),
    ("force", "D", 130.0, []),
])
def test_whole_runs_are_the_same_with_either_loop(monkeypatch, task, scheme, rate, faults):
    sim = scenario.load("paper-sim")
    sim = dataclasses.replace(sim, arm_bus=dataclasses.replace(sim.arm_bus, faults=faults))
    compiled = simulate(sim, task, scheme, rate, duration=1.0)
    monkeypatch.setattr(engine, "_cengine", None)
    reference = simulate(sim, task, scheme, rate, duration=1.0)
    assert compiled.metrics == reference.metrics
    np.testing.assert_array_equal(np.asarray(compiled.choices), np.asarray(reference.choices))


class Ticker(Node):
    """Sends 0x100 at each of its wake times on bus "x"; records what it is handed. `act(node)` runs
    at its timer: a callback that changes the simulation's lists."""

    channels = ("x",)

    def __init__(self, name, times, act=None):
        super().__init__()
        self.name, self.times, self.act, self.seen = name, list(times), act, []

    def next_wakeup(self):
        return self.times[0] if self.times else math.inf

    def on_frame(self, now, frame):
        self.seen.append((now, frame.arbitration_id))
        return []

    def on_timer(self, now):
        self.times.pop(0)
        if self.act is not None:
            self.act(self)
        return [can.Message(arbitration_id=0x100, data=b"\x01", is_extended_id=False, channel="x")]


def _changing_run(change: str, compiled: bool):
    hooks: list = []
    other = Ticker("c", [])
    running: list[Simulation] = []

    def act(node):
        sim = running[0]
        if change == "clear nodes":
            sim.nodes.clear()
        elif change == "replace a node":
            sim.nodes[1] = other
        else:
            sim._routes[0].clear()

    a, b = Ticker("a", [1.0], act), Ticker("b", [1.0, 1.5])
    sim = Simulation([a, b], [Medium("x", 1e6)], frame_hook=lambda f, s: hooks.append((f.timestamp, s.name)))
    running.append(sim)
    sim.compiled = compiled
    sim.run(until=2.0)
    return hooks, a.seen, b.seen, other.seen, sim.events


@pytest.mark.parametrize("change", ["clear nodes", "replace a node", "clear a route"])
def test_a_callback_that_changes_the_lists_of_a_running_simulation(change):
    """The compiled loop works on copies of the node and route lists, as the Python loop works on a
    snapshot of the nodes: a node leaving from a callback cannot crash it (it did, reading a cleared
    list); the nodes of the run go on being driven as in the Python loop."""
    compiled, reference = _changing_run(change, True), _changing_run(change, False)
    if change == "clear a route":  # the Python loop stops handing out that frame midway; both go on
        assert compiled[0] == reference[0]
    else:
        assert compiled == reference



def test_a_node_that_overrides_a_method_has_no_steady_state():
    """The compiled loop calls a node's steady state instead of its methods: a subclass that overrides
    one of them is called through its methods."""
    class Louder(SensorNode):
        def on_timer(self, now):
            return super().on_timer(now)

    plain = build_nodes(scenario.load("paper-sim"), "force", "E", 450.0, 0.05).sensor
    louder = Louder(plain.config, plain.codec, plain.arm, plain.plant, plain.surface)
    assert plain.steady is not None and louder.steady is None


def test_a_method_replaced_on_a_node_object_is_called_by_either_loop():
    """A node whose on_timer is replaced on the object (a user's instrumentation) has it called, not its
    steady state, which stands for the class's methods: the same calls from both loops."""
    calls = {}
    for compiled in (True, False):
        nodes = build_nodes(scenario.load("paper-sim"), "force", "E", 450, duration=0.1)
        master, seen = nodes.master, []

        def counting(now, master=master, seen=seen):
            seen.append(now)
            return type(master).on_timer(master, now)

        master.on_timer = counting
        sim = Simulation(nodes.all, [Medium("arm", 1e6), Medium("sensor", 1e6)], t_start=-1.0, t_end=0.1)
        sim.compiled = compiled
        sim.run()
        calls[compiled] = seen
    assert calls[True] == calls[False] and len(calls[True]) > 40


class Counted(Medium):
    """A medium whose steps a subclass replaces (a user's instrumentation): the compiled loop calls
    them through Python, not the medium's C functions (hil/_ccapi.h)."""

    calls: dict = {}

    def _count(self, name):
        Counted.calls[name] = Counted.calls.get(name, 0) + 1

    def next_event(self):
        self._count("next_event")
        return super().next_event()

    def finish(self, now):
        self._count("finish")
        return super().finish(now)

    def try_start(self, now):
        self._count("try_start")
        return super().try_start(now)

    def submit(self, now, frame, sender=None):
        self._count("submit")
        return super().submit(now, frame, sender)


@pytest.mark.parametrize("how", ["class", "object"])
def test_a_medium_whose_steps_are_replaced_is_called_through_them(how):
    specs = [([(0.001 * k, "a", 0x100 + k, False, 8) for k in range(6)] + [(0.0035, "b", 0x50, False, 2)], None, None,
              [0x102]),
             ([(0.002, "a", 0x20, False, 1), (0.0021, "b", 0x21, True, 3)], None, None, [0x50, 0x101])]
    logs = {}
    for variant in ("plain", how):
        log, seen = [], {}
        nodes = [Chatter(f"n{i}", ["a", "b"], frames, flt, then, answers)
                 for i, (frames, flt, then, answers) in enumerate(specs)]
        media = [Medium("a", 500_000), Counted("b", 1_000_000) if variant == "class" else Medium("b", 1_000_000)]
        if variant == "object":  # replaced on the object: the bound attribute is no longer the C method
            def finish(now, real=media[1].finish, seen=seen):
                seen["finish"] = seen.get("finish", 0) + 1
                return real(now)

            media[1].finish = finish
        Counted.calls = {}

        def hook(f, sender, log=log):
            log.append((f.timestamp, f.channel, f.arbitration_id, sender.name))

        sim = Simulation(nodes, media, frame_hook=hook)
        sim.run()
        logs[variant] = (log, [n.seen for n in nodes], sim.events)
        if variant == "class":
            assert set(Counted.calls) == {"next_event", "finish", "try_start", "submit"}
        if variant == "object":
            assert seen["finish"] >= 3
    assert logs["plain"] == logs[how] and len(logs["plain"][0]) == 11


class Finishing(Node):
    """Sends a frame every millisecond and finishes (`over`) at its fifth timer, or at the fifth
    frame it is handed; meanwhile another node keeps its own timers going."""

    def __init__(self, name, on_frame_finish):
        super().__init__()
        self.name, self.channels = name, ("a",)
        self.timers = self.frames = 0
        self.on_frame_finish = on_frame_finish
        self.over = False

    def next_wakeup(self):
        return math.inf if self.over else 0.001 * (self.timers + 1)

    def on_timer(self, now):
        self.timers += 1
        self.over = self.over or (not self.on_frame_finish and self.timers >= 5)
        return [can.Message(arbitration_id=0x100 + self.timers, data=b"\x01", channel="a")]

    def on_frame(self, now, frame):
        self.frames += 1
        self.over = self.over or (self.on_frame_finish and self.frames >= 5)
        return []


@pytest.mark.parametrize("on_frame", [False, True])
def test_done_by_stops_the_compiled_loop_at_the_reference_step(on_frame):
    """With done_by (a node whose next wake-up is inf once done() holds), the compiled loop asks
    done() only while that node's wake-up is inf: it stops at the same step and time as the reference
    loop, which asks at every drained step."""
    ends = {}
    for compiled in (True, False):
        other = Finishing("other", False)
        other.next_wakeup = lambda other=other: 0.0007 * (other.timers + 1)  # keeps going: never done
        node, asked = Finishing("node", on_frame), []

        def done(node=node, asked=asked):
            asked.append(node.next_wakeup())
            return node.over

        sim = Simulation([node, other], [Medium("a", 1e6)], t_end=1.0, done=done, done_by=node)
        sim.compiled = compiled
        sim.run()
        ends[compiled] = (sim.now, sim.events, node.timers, node.frames, other.timers)
        if compiled:  # asked only once the node's wake-up is inf: at the end
            assert asked == [math.inf]
    assert ends[True] == ends[False] and ends[True][0] < 0.02


def test_the_compiled_modules_import_on_their_own():
    """Each compiled module that calls another's C functions (hil/_ccapi.h) imports it itself."""
    import subprocess
    import sys

    for module in ("master._cmaster", "firmware_emu._cjoint", "firmware_emu._csensor", "hil.sim._cengine"):
        done = subprocess.run([sys.executable, "-c", f"import {module}"], capture_output=True, text=True)
        assert done.returncode == 0, (module, done.stderr)



class PySteady:
    """A steady state in Python (no `_steady_capi`): the compiled loop calls it by its method names.
    It answers the timers of even milliseconds (and the wake-up), and leaves the rest and every frame
    to the node, having changed nothing."""

    def __init__(self):
        self.calls = {"frame": 0, "timer": 0, "wakeup": 0}

    def frame(self, node, now, frame):
        self.calls["frame"] += 1
        return None

    def timer(self, node, now):
        self.calls["timer"] += 1
        if round(now * 1000) % 2:
            return None
        return node.tick(now)

    def wakeup(self, node):
        self.calls["wakeup"] += 1
        return node.due


class SteadyTicker(Node):
    """Sends a frame every millisecond from 0 to 10 ms; its methods ask its steady state first, as the
    project's nodes do."""

    channels = ("a",)

    def __init__(self, name, due):
        super().__init__()
        self.name, self.due, self.log = name, due, []
        self.steady = PySteady()

    def tick(self, now):
        self.log.append(("timer", now))
        self.due = now + 0.001 if now < 0.0095 else math.inf
        return [can.Message(arbitration_id=0x300 + len(self.log) % 8, data=b"\x01", is_extended_id=False)]

    def next_wakeup(self):
        return self.steady.wakeup(self)

    def on_timer(self, now):
        return self.steady.timer(self, now) or self.tick(now)

    def on_frame(self, now, frame):
        self.steady.frame(self, now, frame)
        self.log.append(("frame", now, frame.arbitration_id))
        return []


def test_a_steady_state_without_c_functions_is_called_by_its_method_names():
    runs = {}
    for compiled in (True, False):
        ticker, listener = SteadyTicker("ticker", 0.0), SteadyTicker("listener", math.inf)
        sim = Simulation([ticker, listener], [Medium("a", 1e6)], t_end=1.0)
        sim.compiled = compiled
        sim.run()
        runs[compiled] = (ticker.log, listener.log, sim.events), ticker.steady.calls
    assert runs[True][0] == runs[False][0] and len(runs[True][0][1]) == 11
    # the compiled loop asked the steady states first, by name: the timers they left to the node were
    # asked twice (by the loop, then by the node's method)
    assert runs[True][1]["timer"] == runs[False][1]["timer"] + 5


def test_the_steady_states_offer_their_c_functions_for_their_own_type():
    """Each compiled steady state's type carries its C functions (hil/_ccapi.h's SteadyCAPI), which the
    compiled loop calls instead of the methods (whole runs are the same as by the methods: above)."""
    from firmware_emu import _cjoint, _csensor
    from master import _cmaster

    for kind in (_cmaster.Fast, _cjoint.Fast, _csensor.Sampler):
        assert type(kind._steady_capi).__name__ == "PyCapsule" and '"hil.steady"' in repr(kind._steady_capi)
        with pytest.raises(TypeError):
            type("Sub", (kind,), {})  # not subclassable: no method can be replaced under the capsule
