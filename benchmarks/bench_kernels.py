"""The compiled per-slot pieces against their Python references, per call (docs/simulation.md).

    .venv/bin/python benchmarks/bench_kernels.py

Times each call with timeit (the minimum of three repeats) on the paper-sim arm: p(q) and J(q), the
square control law with its J, scheme E's choice, FastMessage's encode and decode, a joint's limit
crossing, the joints' positions from their segments, the tool's position, the F/T sensor's sample, scheme G's
rollout (its candidates over 12 slots, the model taken mid-run). A benchmark: it prints figures and asserts nothing.
"""

from __future__ import annotations

import os
import timeit

import numpy as np

from firmware_emu.joint import limit_crossing, limit_crossing_reference
from hil.config import scenario
from hil.config.assemble import build_nodes
from hil.core.medium import Medium
from hil.core.plant import PlantState, Segment
from hil.core.protocol import ArmCodec
from hil.sim.engine import Simulation
from hil.sim.run import STARTUP
from master.lookahead import rollout, rollout_reference


def mid_run(scheme: str):
    """The nodes of a simulated force run with `scheme`, 0.5 s into the task."""
    s = scenario.load("paper-sim")
    nodes = build_nodes(s, "force", scheme, 450.0, duration=2.0)
    media = [Medium("arm", s.arm_bus.bitrate), Medium("sensor", s.sensor_bus.bitrate)]
    Simulation(nodes.all, media, t_start=-STARTUP, t_end=3.0).run(until=0.5)
    return nodes


def per_call(fn, number: int = 20000) -> float:
    """µs per call: the minimum of three timeit repeats."""
    return min(timeit.repeat(fn, number=number, repeat=3)) / number * 1e6


def python_loop(fast, fn) -> float:
    """`per_call(fn)` with FastMessage's Python loop instead of the compiled one."""
    compiled, fast._compiled = fast._compiled, None
    try:
        return per_call(fn)
    finally:
        fast._compiled = compiled


def main() -> None:
    nodes = build_nodes(scenario.load("paper-sim"), "force", "E", 1000.0, None, None, with_sensor=False)
    law, scheme = nodes.master.law, nodes.master.scheduler
    q = np.linspace(-0.5, 0.5, law.arm.n)
    u, jac = law(1.0, q, 10.0, 0.1)
    old = np.zeros(law.arm.n)
    seg = Segment(0.0, 0.1, 0.2, -0.5, 5.0)
    plant = PlantState(law.arm.n)
    for i in range(law.arm.n):
        plant.publish(i, Segment(0.0, 0.1 * i, 0.2, -0.5, 5.0))
    codec = ArmCodec(range(1, 8))
    command, state = codec._command[0], codec._state[0]
    values = {"Controlword": 15, "TargetVelocity": 0.123}
    data = bytes(codec.state(0, 0x1237, 0.5, 0.1).data)
    j_ref = per_call(lambda: law.arm.jacobian_reference(q), 5000)
    g = mid_run("G")
    sensor, g_master = g.sensor, g.master
    model, g_u = g_master.scheduler.observe(g_master, 0.5)
    joints, g_values, _ = g_master.scheduler.candidates(g_u, model.running, g_master.scheduler.scores(g_u, model.jac,
                                                                                                    model.running))
    g_args = (model, joints, g_values, 12, 2, 0.1, 6, True)
    sampler = sensor._sampler
    rows = [
        ("p(q), J(q)", per_call(lambda: law.arm.jacobian(q)), j_ref),
        ("control law with J", per_call(lambda: law(1.0, q, 10.0, 0.1)),
         per_call(lambda: law.reference(1.0, q, 10.0, 0.1)) - per_call(lambda: law.arm.jacobian(q)) + j_ref),
        ("E's choice", per_call(lambda: scheme.choose(u, jac, old)),
         per_call(lambda: int(np.argmax(scheme.scores(u, jac, old))))),
        ("FastMessage.encode", per_call(lambda: command.encode(values)),
         python_loop(command, lambda: command.encode(values))),
        ("FastMessage.decode", per_call(lambda: state.decode(data, decode_choices=False)),
         python_loop(state, lambda: state.decode(data, decode_choices=False))),
        ("limit crossing", per_call(lambda: limit_crossing(seg, 0.01, -2.0, 2.0)),
         per_call(lambda: limit_crossing_reference(seg, 0.01, -2.0, 2.0))),
        ("plant positions", per_call(lambda: plant.positions(0.3)), per_call(lambda: plant.positions_reference(0.3))),
        ("tool position", per_call(lambda: law.arm.tool_height(q)),
         per_call(lambda: law.arm.tool_position_reference(q)[2])),
        ("F/T sensor sample", per_call(lambda: sampler.sample(0.5, 3)),
         per_call(lambda: g.sensor_codec.force(0.0, 0.0, sensor.measure(0.5), 3))),
        ("G's rollout", per_call(lambda: rollout(*g_args), 5000), per_call(lambda: rollout_reference(*g_args), 2000)),
    ]
    print(f"load average {os.getloadavg()[0]:.1f}")
    print(f"{'piece':24s} {'compiled us':>12s} {'reference us':>13s} {'ratio':>6s}")
    for name, fast, ref in rows:
        print(f"{name:24s} {fast:12.2f} {ref:13.2f} {ref / fast:6.1f}")


if __name__ == "__main__":
    main()
