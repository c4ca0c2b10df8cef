"""The master's compiled per-slot work against its Python reference: the arm's p(q) and J(q)
(hil/arm/_cchain.c against Pinocchio) and the control law (master/_claw.c against numpy and eigenpy).

Where the reference hands a small product to numpy, numpy's BLAS rounds it; on this project's
machines (numpy's OpenBLAS on Intel's AVX-512) it rounds as fused multiply-adds, and there the compiled
path must agree to the bit (that is what keeps `hil paper`'s files unchanged). On a machine whose
BLAS rounds otherwise the tests ask for 1e-12 instead, and say so."""

import math
from fractions import Fraction

import eigenpy
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.arm.kinematics import ArmModel
from hil.config import scenario
from hil.config.assemble import build_nodes
from master._claw import solve
from tests.test_own_arm import PANDA, UR5, chain_urdf


def _fma(a: float, b: float, c: float) -> float:
    """a b + c rounded once (math.fma is Python 3.13's)."""
    return float(Fraction(a) * Fraction(b) + Fraction(c))


def _blas_fuses() -> bool:
    """Whether numpy's matrix product rounds as the compiled path does: a fused multiply-add chain
    in index order, fma(a2, b2, fma(a1, b1, a0 b0)) (probed on numbers where fusing shows)."""
    rng = np.random.default_rng(7)
    a, b = rng.normal(size=(3, 3)), rng.normal(size=(3, 7))
    fused = [[_fma(a[i, 2], b[2, j], _fma(a[i, 1], b[1, j], a[i, 0] * b[0, j])) for j in range(7)] for i in range(3)]
    # and a vector times a matrix (the elbow row's products), which OpenBLAS computes with other kernels
    # (on AMD EPYC's it rounds otherwise while the matrix product fuses)
    vector = [np.array_equal(a[i] @ b, np.array(fused[i])) for i in range(3)]
    return np.array_equal(a @ b, np.array(fused)) and all(vector)


BITWISE = _blas_fuses()


def _agree(compiled, reference, what):
    if BITWISE:
        assert np.array_equal(compiled, reference), f"{what}: {compiled - reference}"
    else:  # numpy's BLAS rounds otherwise here: the two paths differ by a few ulp
        np.testing.assert_allclose(compiled, reference, rtol=1e-12, atol=1e-12, err_msg=what)


def _configurations(arm, count, seed=1):
    rng = np.random.default_rng(seed)
    lo = np.where(np.isfinite(arm.lower), arm.lower, -np.pi)
    hi = np.where(np.isfinite(arm.upper), arm.upper, np.pi)
    return [rng.uniform(lo, hi) for _ in range(count)]


@pytest.mark.parametrize("name", ["paper-sim", "paper-robot"])
def test_the_shipped_arm_s_jacobian_is_pinocchio_s_to_the_bit(name):
    arm = build_nodes(scenario.load(name), "force", "E", 450.0, None, None, with_sensor=False).arm
    assert arm._compiled is not None
    for q in _configurations(arm, 500):
        p, jac = arm.jacobian(q)
        p_ref, jac_ref = arm.jacobian_reference(q)
        # positions and their rows take no BLAS product: equal on every machine
        assert np.array_equal(p[:3], p_ref[:3]) and np.array_equal(jac[:3], jac_ref[:3])
        _agree(p, p_ref, "p")
        _agree(jac, jac_ref, "J")


@pytest.mark.parametrize("name", ["paper-sim", "paper-robot"])
def test_the_tool_position_is_pinocchio_s_to_the_bit(name):
    arm = build_nodes(scenario.load(name), "force", "E", 450.0, None, None, with_sensor=False).arm
    for q in _configurations(arm, 500, seed=2):
        reference = arm.tool_position_reference(q)
        assert np.array_equal(arm.tool_position(q), reference)  # no BLAS product on this path
        assert arm.tool_height(q) == reference[2] and arm.tool_height(list(q)) == reference[2]


ARMS = {
    "panda": dict(urdf=PANDA, tool_frame="panda_link8", locked=(("panda_finger_joint1", 0.0),
                                                                 ("panda_finger_joint2", 0.0))),
    "ur5": dict(urdf=UR5, tool_frame="tool0"),
}


@pytest.mark.parametrize("space", ["pose", "position"])
@pytest.mark.parametrize("name", ["panda", "ur5"])
def test_third_party_arms_jacobian_agrees_with_pinocchio(name, space):
    arm = ArmModel(space=space, **ARMS[name])
    assert arm._compiled is not None  # every joint turns about an axis of its frame
    for q in _configurations(arm, 200):
        p, jac = arm.jacobian(q)
        p_ref, jac_ref = arm.jacobian_reference(q)
        np.testing.assert_allclose(p, p_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(jac, jac_ref, rtol=0, atol=1e-12)


def test_prismatic_and_x_y_z_joints_agree_with_pinocchio(tmp_path):
    urdf = tmp_path / "chain.urdf"
    urdf.write_text(chain_urdf(["revolute", "prismatic", "continuous", "revolute", "prismatic", "prismatic",
                                "revolute"]))
    arm = ArmModel(urdf, tool_frame="tool", space="pose")
    assert arm._compiled is not None and arm.prismatic.tolist() == [False, True, False, False, True, True, False]
    for q in _configurations(arm, 200):
        p, jac = arm.jacobian(q)
        p_ref, jac_ref = arm.jacobian_reference(q)
        np.testing.assert_allclose(p, p_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(jac, jac_ref, rtol=0, atol=1e-12)


def test_a_joint_off_the_frame_axes_takes_the_pinocchio_path(tmp_path):
    urdf = tmp_path / "chain.urdf"
    text = chain_urdf(["revolute"] * 3).replace('<axis xyz="0 1 0"/>', '<axis xyz="0 0.6 0.8"/>', 1)
    urdf.write_text(text)
    arm = ArmModel(urdf, tool_frame="tool", space="position")
    assert arm._compiled is None
    q = np.array([0.1, -0.2, 0.3])
    p, jac = arm.jacobian(q)
    p_ref, jac_ref = arm.jacobian_reference(q)
    assert np.array_equal(p, p_ref) and np.array_equal(jac, jac_ref)


def test_the_compiled_jacobian_refuses_wrong_arrays():
    arm = build_nodes(scenario.load("paper-sim"), "line", "E", 450.0, None, None, with_sensor=False).arm
    with pytest.raises(ValueError, match="float64 arrays of 7, 7 and 7 x 7"):
        arm._compiled.jacobian(np.zeros(6), np.empty(7), np.empty((7, 7)))
    with pytest.raises(ValueError, match="float64"):
        arm._compiled.jacobian(np.zeros(7, dtype=np.float32), np.empty(7), np.empty((7, 7)))
    with pytest.raises(BufferError):
        arm._compiled.jacobian(np.zeros(7), b"read-only buffer", np.empty((7, 7)))
    p, jac = arm.jacobian([0.0] * 7)  # a list is made an array first
    assert p.shape == (7,) and jac.shape == (7, 7)


@pytest.mark.parametrize("n", range(1, 17))
def test_the_compiled_solve_is_eigenpy_s_partial_pivot_lu_to_the_bit(n):
    rng = np.random.default_rng(n)
    for _ in range(50):
        a, b = rng.normal(size=(n, n)), rng.normal(size=n)
        if n > 2:
            a[rng.integers(n), :] *= 1e-6  # pivoting has work to do
        x = np.empty(n)
        solve(a, b, x)
        reference = eigenpy.PartialPivLU(a).solve(b).reshape(-1)
        assert np.array_equal(x, reference), (n, x - reference)


def test_a_singular_j_gives_a_non_finite_command_as_the_reference_does():
    a = np.zeros((3, 3))
    x = np.empty(3)
    solve(a, np.ones(3), x)
    reference = eigenpy.PartialPivLU(a).solve(np.ones(3))
    assert not np.isfinite(x).all() and np.array_equal(np.isnan(x), np.isnan(reference))


@pytest.mark.parametrize("name", ["paper-sim", "paper-robot"])
@pytest.mark.parametrize("task", ["line", "osc", "force"])
def test_the_compiled_law_is_the_python_law(name, task):
    law = build_nodes(scenario.load(name), task, "E", 450.0, None, None, with_sensor=False).master.law
    assert law._compiled is not None
    rng = np.random.default_rng(3)
    for q in _configurations(law.arm, 300):
        t, force, integral = rng.uniform(-0.1, 5.5), rng.uniform(0.0, 30.0), rng.uniform(-5.0, 5.0)
        u, jac = law(t, q, force, integral)
        error = law.last_error
        u_ref, jac_ref = law.reference(t, q, force, integral)
        _agree(u, u_ref, "u")
        _agree(np.array([error]), np.array([law.last_error]), "last_error")
    # past the velocity limits, u is scaled down as a whole, as the reference does
    q = _configurations(law.arm, 1)[0]
    fast = type(law)(law.arm, law.task, law.gains, law.max_velocity * 1e-3)
    u, _ = fast(1.0, q)
    u_ref, _ = fast.reference(1.0, q)
    _agree(u, u_ref, "u scaled")
    assert np.max(np.abs(u) / fast.max_velocity) == pytest.approx(1.0)


def test_the_joint_space_law_is_compiled_too(tmp_path):
    arm = ArmModel(PANDA, tool_frame="panda_link8", space="joint",
                   locked=(("panda_finger_joint1", 0.0), ("panda_finger_joint2", 0.0)))
    from master.control import ControlLaw, Gains
    from master.tasks import Task

    q0 = tuple(_configurations(arm, 1)[0])
    law = ControlLaw(arm, Task("osc", q0, space="joint", line_axes=tuple(range(7)), osc_amplitude=0.1, osc_axis=6),
                     Gains(), np.full(7, 2.0))
    assert law._compiled is not None
    for q in _configurations(arm, 100, seed=4):
        u, _ = law(0.7, q)
        u_ref, _ = law.reference(0.7, q)
        _agree(u, u_ref, "u")


@pytest.mark.parametrize("m, n", [(7, 7), (6, 6), (3, 7), (6, 9), (1, 1)])
@pytest.mark.parametrize("weighted", [False, True])
def test_the_compiled_choice_is_e_s_argmax_of_its_scores(m, n, weighted):
    from master.schedulers import OptimizedOrdering

    rng = np.random.default_rng(m * 31 + n)
    scheme = OptimizedOrdering(n, weights=rng.uniform(0.5, 2.0, m) if weighted else None)
    for k in range(300):
        u, u_old, jac = rng.normal(size=n), rng.normal(size=n), rng.normal(size=(m, n))
        if k % 5 == 0:
            u_old[: n // 2] = u[: n // 2]  # ties at 0
        if k % 7 == 0:
            u[rng.integers(n)] = np.nan  # a singular J's command
        assert scheme.choose(u, jac, u_old) == int(np.argmax(scheme.scores(u, jac, u_old)))
    u = rng.normal(size=n)
    assert scheme.choose(u, np.asfortranarray(rng.normal(size=(m, n))), u) == 0  # not C-ordered: numpy's path


# -- what a review of the C found: each is now as the reference, or refused ---------------------

def _law_args(**changes):
    args = dict(start=[0.0] * 3, line_axes=[0], line_length=0.1, line_time=2.0, osc_amplitude=0.0, osc_omega=1.0,
                osc_axis=0, is_force=False, force_target=0.0, angles=(0, 0), gains=(5.0, 0.002, 0.01),
                max_velocity=[1.0] * 3)
    return {**args, **changes}


def test_a_failed_reinit_or_no_init_leaves_the_compiled_objects_unusable():
    from hil.arm._cchain import Chain
    from hil.core._ccodec import Layout
    from master._claw import Law

    law = Law(**_law_args())
    with pytest.raises(ValueError):
        law.__init__(**_law_args(osc_amplitude=1.0, osc_axis=100000))
    with pytest.raises(RuntimeError, match="not initialised"):
        law.command(0.5, np.zeros(3), np.eye(3), 0.0, 0.0, np.empty(3))
    with pytest.raises(RuntimeError, match="not initialised"):
        Law.__new__(Law).command(0.5, np.zeros(0), np.zeros(0), 0.0, 0.0, np.empty(0))

    chain = ArmModel(space="position", **ARMS["ur5"])._compiled  # its own (the scenarios' arms are shared)
    with pytest.raises(ValueError):
        chain.__init__([(2, 0, 0, [1.0, 0, 0, 0, 1, 0, 0, 0, 1], [0.0] * 3)] * 2, [(2, [1.0], [0.0] * 3)], 3,
                       [1.0, 0, 0, 0, 1, 0, 0, 0, 1], [0.0, 0.0, -1.0])
    for c in (chain, Chain.__new__(Chain)):
        with pytest.raises(RuntimeError, match="not initialised"):
            c.jacobian(np.zeros(0), np.empty(0), np.empty(0))
        with pytest.raises(RuntimeError, match="not initialised"):
            c.tool_position([])

    layout = Layout(2, [("a", 0, 8, False, 0, 1.0, 0.0, 0, 255, -math.inf, math.inf)])
    with pytest.raises(ValueError):
        layout.__init__(2, [("a", 0, 8, False, 0, 1.0, 0.0, 0, 255, -math.inf, math.inf),
                            ("b", 2**31 - 10, 20, False, 0, 1.0, 0.0, 0, 2**20 - 1, -math.inf, math.inf)])
    assert layout.decode(b"\x07\x00") == {}  # no signals left from either call

    class Name(str):
        pass

    with pytest.raises(ValueError, match="a str name"):
        Layout(1, [(Name("a"), 0, 8, False, 0, 1.0, 0.0, 0, 255, -math.inf, math.inf)])


def test_degenerate_inputs_raise_as_the_reference_does():
    from master._claw import Law

    law = Law(**_law_args(max_velocity=[1.0, 0.0, 1.0]))
    with pytest.raises(ZeroDivisionError):
        law.command(0.5, np.zeros(3), np.eye(3), 0.0, 0.0, np.empty(3))
    from hil.arm._cchain import Chain

    eye = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]
    # seven z joints stacked on z, the elbow on the shoulder-wrist line: the reference's
    # 1.0 / (x * x + y * y) in _elbow_jacobian divides by zero
    straight = Chain([(2, j, j, eye, [0.0, 0.0, 0.3]) for j in range(7)],
                     [(7, eye, [0, 0, 0.1]), (1, eye, [0, 0, 0]), (3, eye, [0, 0, 0]), (5, eye, [0, 0, 0])], 7, eye,
                     [0.0, 0.0, 1.0])
    with pytest.raises(ZeroDivisionError):
        straight.jacobian(np.zeros(7), np.empty(7), np.empty((7, 7)))
    from firmware_emu.joint import limit_crossing, limit_crossing_reference
    from hil.core.plant import Segment

    for fn in (limit_crossing, limit_crossing_reference):
        with pytest.raises(ZeroDivisionError):
            fn(Segment(0.0, 0.0, 0.0, 1.0, 0.0), 0.0, -1.0, 1.0)


def test_a_nan_time_gives_what_the_reference_gives():
    law = build_nodes(scenario.load("paper-sim"), "line", "E", 450.0, None, None, with_sensor=False).master.law
    q = _configurations(law.arm, 1)[0]
    u, _ = law(math.nan, q)
    u_ref, _ = law.reference(math.nan, q)
    assert np.array_equal(np.isnan(u), np.isnan(u_ref)) and np.isnan(u).all()


def test_overlapping_outputs_are_refused():
    arm = ArmModel(PANDA, tool_frame="panda_link8", space="position",
                   locked=(("panda_finger_joint1", 0.0), ("panda_finger_joint2", 0.0)))
    buf = np.empty(3 + 21)
    with pytest.raises(ValueError, match="overlap"):
        arm._compiled.jacobian(np.zeros(7), buf[:3], buf[2:23].reshape(3, 7))
    x = np.arange(4.0)
    solve(np.eye(3), x[:3], x[1:])  # b and x overlap: read before written
    assert np.array_equal(x[1:], [0.0, 1.0, 2.0])


def test_the_compiled_plant_positions_are_the_reference_s():
    from hil.core.plant import PlantState, Segment

    rng = np.random.default_rng(11)
    plant = PlantState(7)
    with pytest.raises(RuntimeError, match="has published no state"):  # as before: a joint with no segment
        plant.positions(0.0)
    for _ in range(300):
        i = int(rng.integers(7))
        plant.publish(i, Segment(rng.uniform(0, 1), rng.normal(), rng.normal(), rng.normal(), rng.uniform(0.1, 10)))
        if all(s is not None for s in plant.segments):
            t = rng.uniform(0, 3)
            assert np.array_equal(plant.positions(t), plant.positions_reference(t))


speeds = st.floats(-2.0, 2.0) | st.sampled_from([0.0, 1.0, -1.0])  # (equal ones: a segment that does not ramp)
segment = st.tuples(st.floats(-1.0, 2.0) | st.sampled_from([0.0, 0.5]), st.floats(-3.0, 3.0),
                    speeds | st.integers(-2, 2), speeds, st.floats(0.05, 30.0) | st.just(20))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.lists(segment, min_size=1, max_size=40), min_size=1, max_size=8),
       st.lists(st.floats(-1.5, 3.0) | st.sampled_from([0.0, 0.5]), max_size=60), st.booleans())
def test_the_compiled_history_positions_are_numpy_s(history, times, in_order):
    """PlantState.positions_many (the truth's joint positions, hil/core/_cplant.c) against numpy's
    positions_from_history, to the bit: segments published out of order (a live joint's), times before
    the first segment, between and at a start, in order (the sample grid) or not, integer fields."""
    from hil.core.plant import PlantState, Segment

    plant = PlantState(len(history), history=True)
    for i, segments in enumerate(history):
        for t0, q0, v0, target, accel in segments:
            plant.history[i].append(Segment(t0, q0, v0, target, accel))
    t = np.array(sorted(times) if in_order else times, dtype=float)
    assert np.array_equal(plant.positions_many(t), plant.positions_many_reference(t))


def test_the_history_positions_leave_nan_to_numpy():
    from hil.core._cplant import history_positions
    from hil.core.plant import Segment

    out = np.zeros((2, 1))
    assert not history_positions([[Segment(0.0, 1.0, 0.0, 1.0, 2.0)]], np.array([0.5, math.nan]), out)
    assert not history_positions([[Segment(math.nan, 1.0, 0.0, 1.0, 2.0)]], np.array([0.5, 1.0]), out)
    assert not history_positions([[]], np.array([0.5, 1.0]), out)
    assert np.array_equal(out, np.zeros((2, 1)))  # (the one joint: nothing written)
    with pytest.raises(ValueError, match="float64 times"):
        history_positions([[Segment(0.0, 1.0, 0.0, 1.0, 2.0)]], np.array([0.5, 1.0]), np.zeros((3, 1)))
