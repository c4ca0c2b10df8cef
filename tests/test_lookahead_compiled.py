"""The lookahead schedulers' compiled rollout (master/_clookahead.c) against its Python reference
(master.lookahead.rollout_reference): every candidate's predicted cost to the bit where numpy's BLAS
rounds its small products as fused multiply-add chains (this project's machines; probed), else to
1e-12; ties in the steps of several joints broken alike; whole runs of G, H and J the same."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import master.lookahead as lookahead
from hil.config import scenario
from hil.config.assemble import build_nodes
from hil.sim.run import simulate
from master.control import Gains
from master.lookahead import Model, rollout, rollout_reference
from tests.test_compiled_kernels import _fma

pytestmark = pytest.mark.skipif(lookahead._clookahead is None, reason="the compiled rollout is not built")


def _products_fuse() -> bool:
    """Whether numpy's `x @ M.T` rounds as a fused multiply-add chain from 0 in index order (what the
    compiled rollout computes) on every shape the compiled path takes (master.lookahead._compilable):
    rows the candidates (2 to 64), summed over the joints (2 to 31) or the task coordinates (2 to 8)."""
    rng = np.random.default_rng(11)
    for rows in (2, 7, 28, 64):
        for n in (2, 7, 16, 31):
            for m in (2, 3, 7, 8):
                for inner, cols in ((n, m), (m, n)):
                    x, mat = rng.normal(size=(rows, inner)), rng.normal(size=(cols, inner))
                    got = x @ mat.T
                    for r in range(rows):
                        for c in range(cols):
                            acc = 0.0
                            for k in range(inner):
                                acc = _fma(x[r, k], mat[c, k], acc)
                            if got[r, c] != acc:
                                return False
    return True


BITWISE = _products_fuse()
TASKS = {name: build_nodes(scenario.load("paper-sim"), name, "G", 300.0).master.law.task
         for name in ("force", "line", "osc")}


def _agree(compiled, reference):
    if BITWISE:
        np.testing.assert_array_equal(compiled, reference)
    else:  # numpy's BLAS rounds otherwise here: a few ulp apart
        np.testing.assert_allclose(compiled, reference, rtol=1e-12, atol=1e-12)


POSITION = {name: dataclasses.replace(TASKS[name], start=(0.4, 0.0, 0.3), space="position", line_axes=(1,),
                                      osc_amplitude=0.0) for name in ("force", "line")}


def _model(rng, task, n=7, integers=False, surface=False):
    m = len(task.start)
    draw = (lambda *shape: rng.integers(-3, 4, size=shape).astype(float)) if integers else \
        (lambda *shape: rng.normal(size=shape))
    jac = draw(m, n)
    jinv = draw(n, m) if integers else np.linalg.pinv(jac)
    oracle = (lambda times: 0.05 + 0.001 * np.sign(np.sin(9.0 * times))) if surface else None
    return Model(jac=jac, jinv=jinv, p=draw(m), velocity=draw(n), running=draw(n),
                 accel=rng.uniform(0.5, 20.0, n), max_velocity=rng.uniform(0.2, 3.0, n),
                 tau=float(rng.uniform(0, 5)), period=1 / float(rng.choice([130, 450, 1200])), task=task,
                 gains=Gains(a=5.0, kp=0.0065, ki=0.02, integral_limit=2.0), force=float(rng.normal(20, 3)),
                 integral=float(rng.normal(0, 1)), stiffness=10_000.0, surface=oracle)


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(sorted(TASKS) + ["force3", "line3"]), st.integers(1, 14),
       st.integers(1, 3), st.sampled_from([None, 2, 6]), st.booleans(), st.booleans(), st.integers(2, 64),
       st.sampled_from([2, 7, 16, 31]))
def test_the_compiled_rollout_is_the_reference(seed, task, slots, substeps, max_steps, base_policy, surface, count,
                                              n):
    """Every task space the shipped tasks use (7 coordinates, and 3: position), 2 to 31 joints."""
    rng = np.random.default_rng(seed)
    model = _model(rng, POSITION[task[:-1]] if task.endswith("3") else TASKS[task], n=n, surface=surface)
    joints = rng.integers(-n, n, size=count)  # negative indices count from the end, as numpy's
    values = rng.normal(size=count)
    args = (model, joints, values, slots, substeps, 0.1, max_steps, base_policy)
    _agree(rollout(*args), rollout_reference(*args))


@pytest.mark.parametrize("max_steps", [1, 2, 3, 4])
def test_steps_of_several_joints_break_ties_alike(max_steps):
    """Integer models: many equal scores (a stable sort's order among them, on both paths)."""
    rng = np.random.default_rng(3)
    for _ in range(200):
        model = _model(rng, TASKS["line"], integers=True)
        joints = rng.integers(0, 7, size=7)
        values = rng.integers(-2, 3, size=7).astype(float)
        args = (model, joints, values, 12, 1, 0.1, max_steps, True)
        _agree(rollout(*args), rollout_reference(*args))


@pytest.mark.parametrize("bad, value", [("velocity", np.nan), ("running", np.nan), ("p", np.nan),
                                        ("max_velocity", np.inf), ("max_velocity", 0.0), ("jinv", np.inf)])
def test_non_finite_states_give_the_same_costs(bad, value):
    """NaN wherever the reference has it; an infinite or zero velocity limit (a NaN or 0 ratio)."""
    rng = np.random.default_rng(5)
    model = _model(rng, TASKS["force"])
    getattr(model, bad).flat[1] = value
    args = (model, np.arange(7), rng.normal(size=7), 8, 2, 0.1, 6, True)
    with np.errstate(all="ignore"):
        reference = rollout_reference(*args)
        _agree(rollout(*args), reference)


def test_inputs_past_the_compiled_path_take_the_reference(monkeypatch):
    """32 joints (numpy's product rounds otherwise there), one candidate, more than 64, float32 or
    integer states, one value for every candidate, a non-positive max_steps: the reference answers."""
    rng = np.random.default_rng(9)

    def refuse(*args):
        raise AssertionError("the compiled rollout was called")

    cases = []
    for n, count in ((32, 7), (7, 1), (7, 65)):
        cases.append((_model(rng, TASKS["line"], n=n), rng.integers(0, n, size=count), rng.normal(size=count), 6))
    model = _model(rng, TASKS["force"])
    model.running = model.running.astype(np.float32)
    cases.append((model, np.arange(7), rng.normal(size=7), 6))
    model = _model(rng, TASKS["force"], integers=True)
    model.velocity = model.velocity.astype(int)
    cases.append((model, np.arange(7), rng.normal(size=7), 6))
    cases.append((_model(rng, TASKS["osc"]), np.arange(7), np.float64(0.5), 6))
    cases.append((_model(rng, TASKS["osc"]), np.arange(7), rng.normal(size=7), -1))
    expected = [rollout_reference(model, joints, values, 9, 2, 0.1, steps) for model, joints, values, steps in cases]
    monkeypatch.setattr(lookahead._clookahead, "rollout", refuse)
    for (model, joints, values, steps), want in zip(cases, expected):
        np.testing.assert_array_equal(rollout(model, joints, values, 9, 2, 0.1, steps), want)


def test_the_oracle_gives_the_same_runs(monkeypatch):
    """The simulator's oracle rolls out from the truth with a known surface (28 candidates)."""
    from hil.sim.oracle import simulate_oracle

    sim = scenario.load("paper-sim")
    compiled = simulate_oracle(sim, "force", 200, duration=0.4)
    monkeypatch.setattr(lookahead, "_clookahead", None)
    reference = simulate_oracle(sim, "force", 200, duration=0.4)
    assert compiled.metrics == reference.metrics or not BITWISE
    np.testing.assert_allclose(np.asarray(compiled.choices), np.asarray(reference.choices), rtol=0 if BITWISE else 1e-9)


@pytest.mark.parametrize("task, scheme", [("force", "G"), ("line", "H"), ("osc", "J")])
def test_whole_runs_are_the_same(monkeypatch, task, scheme):
    sim = scenario.load("paper-robot")
    compiled = simulate(sim, task, scheme, 300, duration=1.0)
    monkeypatch.setattr(lookahead, "_clookahead", None)
    reference = simulate(sim, task, scheme, 300, duration=1.0)
    if BITWISE:
        assert compiled.metrics == reference.metrics
        np.testing.assert_array_equal(np.asarray(compiled.choices), np.asarray(reference.choices))
    else:
        assert compiled.metrics["rmsd"] == pytest.approx(reference.metrics["rmsd"], rel=1e-6)
