"""The F/T sensor's compiled sample (firmware_emu/_csensor.c) against its Python reference
(SensorNode.measure and SensorCodec.force): the same frame to the byte, noise draws included."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_emu import sensor as sensor_module
from firmware_emu.sensor import SensorConfig, SensorNode
from firmware_emu.world import Surface
from hil.config import scenario
from hil.config.assemble import build_nodes
from hil.core.plant import PlantState, Segment

pytestmark = pytest.mark.skipif(sensor_module._csensor is None, reason="the compiled sample is not built")

NODES = build_nodes(scenario.load("paper-sim"), "force", "E", 450)


def _pair(surface: Surface, noise: float, plant: PlantState):
    config = SensorConfig(noise=noise, seed=7)
    compiled = SensorNode(config, NODES.sensor_codec, NODES.arm, plant, surface)
    reference = SensorNode(config, NODES.sensor_codec, NODES.arm, plant, surface)
    reference._sampler = None
    assert compiled._sampler is not None
    return compiled, reference


def _frame(node: SensorNode, t: float) -> bytes:
    node.t_first, node.next_sample, node.next_heartbeat = 0.0, -math.inf, math.inf
    (frame,) = node.on_timer(t)
    return bytes(frame.data)


surfaces = st.builds(Surface, height=st.floats(-0.5, 1.5), step=st.sampled_from([0.0, 0.001, 0.3]),
                     omega=st.floats(0.0, 50.0), stiffness=st.floats(0.0, 1e7),
                     profile=st.sampled_from(["steps", "bump"]), bump_start=st.floats(0.0, 1.0),
                     bump_end=st.floats(0.0, 2.0))
segments = st.lists(st.tuples(st.floats(-1.0, 0.0), st.floats(-3.0, 3.0), st.floats(-2.0, 2.0), st.floats(-2.0, 2.0),
                              st.floats(0.1, 50.0)), min_size=7, max_size=7)


@settings(max_examples=150, deadline=None)
@given(surfaces, st.sampled_from([0.0, 0.5]), segments, st.lists(st.floats(0.0, 3.0), min_size=1, max_size=8))
def test_the_compiled_sample_is_the_reference_frame(surface, noise, segs, times):
    plant = PlantState(7)
    for i, seg in enumerate(segs):
        plant.publish(i, Segment(*seg))
    compiled, reference = _pair(surface, noise, plant)
    for k, t in enumerate(sorted(times + [surface.bump_start, surface.bump_end])):  # the bump's edges too
        compiled.counter = reference.counter = k * 97  # the counter wraps at 256
        assert _frame(compiled, t) == _frame(reference, t)
        value, expected = compiled._sampler.force(t), reference.measure(t)  # the value, before its encoding
        assert value == expected or (math.isnan(value) and math.isnan(expected))


def test_forces_beyond_the_signal_range_are_clamped_alike():
    plant = PlantState(7)
    for i in range(7):
        plant.publish(i, Segment(0.0, 0.3, 0.0, 0.0, 1.0))
    for stiffness in (1e12, -1e12):
        compiled, reference = _pair(Surface(height=5.0, stiffness=stiffness), 0.0, plant)
        assert _frame(compiled, 0.5) == _frame(reference, 0.5)
    compiled, reference = _pair(Surface(height=5.0, stiffness=math.nan), 0.0, plant)
    for node in (compiled, reference):  # a NaN force: cantools refuses it on either path
        with pytest.raises(ValueError, match="NaN"):
            _frame(node, 0.5)


def test_before_every_joint_has_published_the_python_path_answers_and_no_noise_is_drawn():
    plant = PlantState(7)
    plant.publish(0, Segment(0.0, 0.1, 0.0, 0.0, 1.0))
    compiled, reference = _pair(Surface(), 0.5, plant)
    state = compiled.rng.bit_generator.state
    assert compiled._sampler.sample(0.1, 0) is None
    assert compiled.rng.bit_generator.state == state
    for i in range(1, 7):
        plant.publish(i, Segment(0.0, 0.1 * i, 0.0, 0.0, 1.0))
    assert _frame(compiled, 0.2) == _frame(reference, 0.2)


def test_a_sensor_on_another_plant_store_samples_in_python():
    """The live runtime's plant is shared memory, not PlantState: `measure` answers there."""

    class OtherPlant:
        def positions(self, t):
            return np.zeros(7)

    node = SensorNode(SensorConfig(), NODES.sensor_codec, NODES.arm, OtherPlant(), Surface())
    assert node._sampler is None and len(_frame(node, 0.1)) == NODES.sensor_codec.force_length()


def test_terms_and_a_chain_of_other_types_are_called_through_their_methods():
    """The sample calls the compiled plant and chain in C (hil/_ccapi.h); anything else that has their
    methods (here the same Terms behind a Python wrapper) is called through them, with the same
    result."""
    plant = PlantState(7)
    for i in range(7):
        plant.publish(i, Segment(0.0, 0.2 * i - 0.5, 0.1, 0.3, 2.0))
    compiled, reference = _pair(Surface(height=0.9, step=0.01, omega=3.0), 0.0, plant)
    terms, chain = plant._compiled, NODES.arm._compiled

    class Wrapped:  # a stand-in of another type
        def __init__(self, inner):
            self.inner = inner

        def positions(self, t, out):
            return self.inner.positions(t, out)

        def tool_position(self, q):
            return self.inner.tool_position(q)

    sampler = compiled._sampler
    args = [Wrapped(terms), chain, Wrapped(chain)]
    for t in (0.05, 0.5, 1.7):
        expected = reference.measure(t)
        assert sampler.force(t) == expected
        for other_terms, other_chain in ((args[0], chain), (terms, args[2])):
            wrapped = sensor_module._csensor.Sampler(
                other_terms, other_chain, np.empty(7), (0.9, 0.01, 3.0, Surface().stiffness, 0, 0.0, 0.0), 0.0,
                compiled.rng.standard_normal, *NODES.sensor_codec.force_encoding())
            assert wrapped.force(t) == expected


def test_a_surface_sine_of_a_non_finite_angle_raises_as_the_reference_does():
    plant = PlantState(7)
    for i in range(7):
        plant.publish(i, Segment(0.0, 0.3, 0.0, 0.0, 1.0))
    compiled, reference = _pair(Surface(omega=math.inf), 0.5, plant)
    state = compiled.rng.bit_generator.state
    assert compiled._sampler.sample(0.5, 0) is None and compiled.rng.bit_generator.state == state
    for node in (compiled, reference):
        with pytest.raises(ValueError, match="math domain error"):
            _frame(node, 0.5)


@settings(max_examples=100, deadline=None)
@given(st.sampled_from([0.0, 0.5]), st.sampled_from([1000.0, 1000, 250.0]), st.sampled_from([0.0, 0.05]),
       st.lists(st.tuples(st.sampled_from(["wake", "wake", "wake", "early", "late"]), st.floats(0.0, 0.003)),
                max_size=40))
def test_the_compiled_step_is_on_timers_python(noise, rate, heartbeat, steps):
    """SensorNode.on_timer with the sampler's step (a sample due, no heartbeat) and without it: the same
    frames, counter, next sample time, statistics and noise generator state at every wake-up."""
    plant = PlantState(7)
    for i in range(7):
        plant.publish(i, Segment(0.0, 0.2 * i - 0.4, 0.1, -0.3, 5.0))
    config = SensorConfig(noise=noise, seed=7, rate=rate, heartbeat_period=heartbeat)
    compiled = SensorNode(config, NODES.sensor_codec, NODES.arm, plant, Surface())
    reference = SensorNode(config, NODES.sensor_codec, NODES.arm, plant, Surface())
    reference._sampler = None

    def state(node):
        return (node.counter, repr(node.next_sample), repr(node.next_heartbeat), node.stats.tx,
                node.rng.bit_generator.state)

    out_c, out_r = compiled.start(0.0), reference.start(0.0)
    now = 0.0
    for how, dt in steps:
        wake = compiled.next_wakeup()
        now = wake if how == "wake" else max(0.0, wake - dt) if how == "early" else wake + dt
        out_c, out_r = compiled.on_timer(now), reference.on_timer(now)
        assert [(f.arbitration_id, bytes(f.data), f.channel, f.is_extended_id) for f in out_c] == \
               [(f.arbitration_id, bytes(f.data), f.channel, f.is_extended_id) for f in out_r]
        assert state(compiled) == state(reference)
        assert repr(compiled.steady.wakeup(compiled)) == repr(float(reference.next_wakeup()))


def test_a_due_sample_takes_the_compiled_step():
    plant = PlantState(7)
    for i in range(7):
        plant.publish(i, Segment(0.0, 0.1 * i, 0.0, 0.0, 1.0))
    node = SensorNode(SensorConfig(heartbeat_period=0.1), NODES.sensor_codec, NODES.arm, plant, Surface())
    node.start(0.0)
    assert node._sampler.step(node, node.next_sample - 1e-6) is None  # not due
    (frame,) = node._sampler.step(node, node.next_sample)
    assert node.counter == 1 and frame.arbitration_id == NODES.sensor_codec._force.frame_id
    assert node._sampler.step(node, node.next_heartbeat) is None  # the heartbeat too: Python's
