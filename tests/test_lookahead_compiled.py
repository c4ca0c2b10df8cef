"""The lookahead schedulers' compiled rollout (master/_clookahead.c) against its Python reference
(master.lookahead.rollout_reference): every candidate's predicted cost to the bit where numpy's BLAS
rounds its small products as fused multiply-add chains (this project's machines; probed), else to
1e-12; ties in the steps of several joints broken alike; whole runs of G, H and J the same."""

from __future__ import annotations

import dataclasses
from fractions import Fraction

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

pytestmark = pytest.mark.skipif(lookahead._clookahead is None, reason="the compiled rollout is not built")


def _fma(a: float, b: float, c: float) -> float:
    return float(Fraction(a) * Fraction(b) + Fraction(c))


def _products_fuse() -> bool:
    """Whether numpy's `x @ M.T` on the rollout's shapes rounds as a fused multiply-add chain from 0
    in index order (what the compiled rollout computes)."""
    rng = np.random.default_rng(11)
    for rows, inner, cols in ((7, 7, 3), (7, 3, 7), (7, 7, 7), (12, 6, 6)):
        x, m = rng.normal(size=(rows, inner)), rng.normal(size=(cols, inner))
        want = np.empty((rows, cols))
        for r in range(rows):
            for c in range(cols):
                acc = 0.0
                for k in range(inner):
                    acc = _fma(x[r, k], m[c, k], acc)
                want[r, c] = acc
        if not np.array_equal(x @ m.T, want):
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


def _model(rng, task, n=7, integers=False, surface=False):
    m = 7 if task.space == "pose+elbow" else 3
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


@settings(max_examples=120, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(sorted(TASKS)), st.integers(1, 14), st.integers(1, 3),
       st.sampled_from([None, 2, 6]), st.booleans(), st.booleans(), st.integers(2, 9))
def test_the_compiled_rollout_is_the_reference(seed, task, slots, substeps, max_steps, base_policy, surface, count):
    rng = np.random.default_rng(seed)
    model = _model(rng, TASKS[task], surface=surface)
    joints = rng.integers(0, 7, size=count)
    values = rng.normal(size=count)
    args = (model, joints, values, slots, substeps, 0.1, max_steps, base_policy)
    _agree(rollout(*args), rollout_reference(*args))


@pytest.mark.parametrize("max_steps", [1, 2, 3, 4])
def test_steps_of_several_joints_break_ties_alike(max_steps):
    """Integer models: many equal scores, and every product exact (no rounding question)."""
    rng = np.random.default_rng(3)
    for _ in range(200):
        model = _model(rng, TASKS["line"], integers=True)
        joints = rng.integers(0, 7, size=7)
        values = rng.integers(-2, 3, size=7).astype(float)
        args = (model, joints, values, 12, 1, 0.1, max_steps, True)
        np.testing.assert_array_equal(rollout(*args), rollout_reference(*args))


def test_non_finite_states_give_the_same_costs():
    rng = np.random.default_rng(5)
    for bad in ("velocity", "running", "p"):
        model = _model(rng, TASKS["force"])
        getattr(model, bad)[1] = np.nan
        args = (model, np.arange(7), rng.normal(size=7), 8, 2, 0.1, 6, True)
        np.testing.assert_array_equal(rollout(*args), rollout_reference(*args))


def test_a_model_past_the_compiled_sizes_takes_the_reference():
    """More than 8 task coordinates, or one candidate (numpy's products then take other kernels)."""
    rng = np.random.default_rng(9)
    model = _model(rng, TASKS["line"])
    args = (model, np.array([3]), np.array([0.5]), 7, 1, 0.1, 6, True)
    np.testing.assert_array_equal(rollout(*args), rollout_reference(*args))
    task = dataclasses.replace(TASKS["line"], start=tuple(range(9)), space="joint", line_axes=tuple(range(9)))
    model = _model(rng, TASKS["line"], n=9)
    model.jac, model.jinv, model.p = rng.normal(size=(9, 9)), rng.normal(size=(9, 9)), rng.normal(size=9)
    model.task = task
    args = (model, np.arange(9), rng.normal(size=9), 4, 2, 0.1, None, True)
    np.testing.assert_array_equal(rollout(*args), rollout_reference(*args))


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
