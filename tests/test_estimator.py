"""The frame estimator's compiled joint model (master/_cestimator.c) against its Python reference
(master.estimator.FrameSegments, each joint a hil.core.plant.Segment): the same state frames,
commands applied and position queries, in any order, give the same segments and positions, to the bit."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from master import estimator as estimator_module
from master.estimator import FrameEstimator, FrameSegments

pytestmark = pytest.mark.skipif(estimator_module._cestimator is None, reason="the compiled estimator is not built")

N = 4
times = st.floats(-1.0, 5.0)
values = st.floats(-3.0, 3.0) | st.sampled_from([0.0, -0.0, 1e-300, 2.5])
steps = st.one_of(
    st.tuples(st.just("state"), st.integers(0, N - 1), times, values, values),
    st.tuples(st.just("applied"), st.integers(0, N - 1), times, values, st.just(0.0)),
    st.tuples(st.just("positions"), st.just(0), times, st.just(0.0), st.just(0.0)),
)


def _bits(values) -> list[str]:
    return [repr(float(v)) for v in values]


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(-2.0, 2.0), min_size=N, max_size=N), st.lists(st.floats(0.1, 50.0), min_size=N, max_size=N),
       st.lists(steps, max_size=40))
def test_the_compiled_segments_are_the_python_segments(q0, accel, actions):
    compiled, reference = estimator_module._cestimator.FrameState(q0, accel), FrameSegments(q0, accel)
    for kind, i, t, a, b in actions:
        for state in (compiled, reference):
            if kind == "state":
                state.on_state(t, i, a, b)
            elif kind == "applied":
                state.on_applied(t, i, a)
        if kind == "positions":
            for query in ("positions", "velocities"):
                got, want = np.empty(N), np.empty(N)
                getattr(compiled, query)(t, got)
                getattr(reference, query)(t, want)
                assert _bits(got) == _bits(want)
        assert [_bits(compiled.segment(k)) for k in range(N)] == [_bits(reference.segment(k)) for k in range(N)]
        assert compiled.reported == reference.reported


def test_an_arm_beyond_the_compiled_size_is_estimated_in_python():
    n = estimator_module._cestimator.MAX_JOINTS + 1
    big, small = FrameEstimator(np.zeros(n), 2.0), FrameEstimator(np.zeros(3), 2.0)
    assert isinstance(big._state, FrameSegments) and isinstance(small._state, estimator_module._cestimator.FrameState)
    for est in (big, small):
        est.on_applied(0.0, 1, 0.5)
        est.on_state(0.1, 2, 0.3, 0.0)
        assert est.positions(0.2)[1] == pytest.approx(0.5 * 2.0 * 0.2 ** 2)  # still accelerating toward 0.5
        assert est.positions(0.0)[2] == 0.3 and list(est.reported[:3]) == [False, False, True]  # (before t0: at t0)


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="accel"):
        estimator_module._cestimator.FrameState([0.0], [0.0])
    state = estimator_module._cestimator.FrameState([0.0, 0.0], [1.0, 1.0])
    with pytest.raises(IndexError):
        state.on_state(0.0, 2, 0.0, 0.0)
    with pytest.raises(ValueError, match="float64"):
        state.positions(0.0, np.empty(3))
