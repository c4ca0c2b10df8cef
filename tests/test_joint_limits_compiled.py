"""The joints' compiled limit crossing (firmware_emu/_climit.c) against its Python reference, to the bit."""

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_emu.joint import limit_crossing, limit_crossing_reference
from hil.core.plant import Segment

finite = st.floats(-10.0, 10.0, allow_nan=False)


def _same(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))


@settings(max_examples=2000, deadline=None)
@given(t0=finite, q0=finite, v0=finite, target=finite, accel=st.floats(1e-3, 100.0), later=st.floats(0.0, 5.0),
       lower=st.one_of(st.just(-math.inf), finite), width=st.one_of(st.just(math.inf), st.floats(0.0, 20.0)))
def test_the_compiled_crossing_is_the_reference_s(t0, q0, v0, target, accel, later, lower, width):
    seg = Segment(t0, q0, v0, target, accel)
    upper = lower + width if math.isfinite(lower) else (math.inf if math.isinf(width) else q0 + width)
    now = t0 + later
    assert _same(limit_crossing(seg, now, lower, upper), limit_crossing_reference(seg, now, lower, upper))


def test_a_joint_at_rest_inside_its_limits_never_crosses_and_one_moving_out_does():
    assert limit_crossing(Segment(0.0, 0.0, 0.0, 0.0, 1.0), 0.0, -1.0, 1.0) == math.inf
    t = limit_crossing(Segment(0.0, 0.0, 0.0, 1.0, 10.0), 0.0, -1.0, 0.5)
    assert t == limit_crossing_reference(Segment(0.0, 0.0, 0.0, 1.0, 10.0), 0.0, -1.0, 0.5)
    assert 0.5 < t < 0.6  # 0.05 s of ramp (0.005 rad), then 1 rad/s
