"""Schemes G, H, J (master/schedulers.py) and their rollout (master/lookahead.py) on hand-made cases:
a 3-joint arm with J = I (task coordinates x, y, z = the joint positions), the master's real control
law and frame estimator, joints that reach their command at once, and the oracle on a short run."""

from types import SimpleNamespace

import numpy as np
import pytest

from hil.config import scenario
from hil.sim.oracle import simulate_oracle
from master.control import ControlLaw, Gains
from master.estimator import FrameEstimator
from master.lookahead import Model, rollout
from master.schedulers import make_scheduler
from master.tasks import Task

FAST = 1e9  # rad/s^2: a joint reaches its command at once


def linear_arm(jac):
    jac = np.asarray(jac, dtype=float)
    return SimpleNamespace(m=jac.shape[0], n=jac.shape[1], angles=slice(0, 0),
                           jacobian=lambda q: (jac @ q, jac.copy()))


class Ctx:
    """What a lookahead scheme reads of the master, hand-made."""

    def __init__(self, task, period, force=0.0, jac=None, kp=0.0065, running=None):
        self.law = ControlLaw(linear_arm(np.eye(3) if jac is None else jac), task, Gains(a=5.0, kp=kp, ki=0.0), np.full(3, 2.0))
        self.estimator = FrameEstimator(np.zeros(3), FAST)
        self.t0 = 0.0
        self.force = force
        self.integral = 0.0
        self.slot_period = period
        self.n = 3
        self.config = SimpleNamespace(stiffness_model=10_000.0)
        self.running = np.zeros(3) if running is None else np.asarray(running, dtype=float)
        for i, v in enumerate(self.running):  # the joints run these already
            self.estimator.segments[i] = self.estimator.segments[i].retarget(0.0, float(v))
        self.u_sent = self.running.copy()

    def control(self, t):
        return self.law(t - self.t0, self.estimator.positions(t), self.force, self.integral)

    def u_running(self, t):
        return self.running.copy()


def force_task(start=(0.0, 0.0, 0.0)):
    return Task(name="force", start=start, line_length=0.0, force_target=20.0, space="position")


def free_task(start=(0.0, 0.0, 0.0)):
    return Task(name="line", start=start, line_length=0.0, space="position")


def test_rollout_of_free_motion_matches_the_hand_computed_cost():
    """Send v to joint 1 at rest on a constant reference: after one slot T the error is v T; E then sends
    the law's u = -a v T, and after the second slot the error is v T (1 - a T)."""
    ctx = Ctx(free_task(), period=0.01)
    v, T, a = 0.1, 0.01, 5.0
    model = Model(jac=np.eye(3), jinv=np.eye(3), p=np.zeros(3), velocity=np.zeros(3), running=np.zeros(3),
                  accel=np.full(3, FAST), max_velocity=np.full(3, 2.0), tau=0.0, period=T, task=ctx.law.task,
                  gains=ctx.law.gains)
    cost = rollout(model, [0, 1], [v, 0.0], slots=2, substeps=1)
    assert cost[0] == pytest.approx((v * T) ** 2 + (v * T * (1 - a * T)) ** 2, rel=1e-6)
    assert cost[1] == pytest.approx(0.0, abs=1e-15)  # nothing moves: no error
    # a horizon of no more slots than max_steps is played slot by slot: the same costs
    np.testing.assert_allclose(rollout(model, [0, 1], [v, 0.0], 2, 1, max_steps=2), cost)


def test_rollout_in_steps_of_several_slots_updates_several_joints_a_step():
    """12 slots in at most 4 steps: steps of 3 slots, in each of which E's first 3 joints (all of them
    here) get the law's u; the cost is sampled once a step."""
    ctx = Ctx(free_task(start=(0.01, 0.02, 0.03)), period=0.001)
    model = Model(jac=np.eye(3), jinv=np.eye(3), p=np.zeros(3), velocity=np.zeros(3), running=np.zeros(3),
                  accel=np.full(3, FAST), max_velocity=np.full(3, 2.0), tau=0.0, period=0.001, task=ctx.law.task,
                  gains=ctx.law.gains)
    coarse = rollout(model, [0], [0.0], slots=12, substeps=1, max_steps=4)
    # by hand: e_0 = (0.01, 0.02, 0.03), no motion in the first step; then every joint runs a e, so the
    # error decays by (1 - 3 a T) a step
    e0 = np.array([0.01, 0.02, 0.03])
    decay = 1 - 5.0 * 0.003
    expected = sum((e0 @ e0) * decay ** (2 * k) for k in range(4))
    assert coarse[0] == pytest.approx(expected, rel=1e-6)


def test_g_sends_a_fraction_of_the_step_where_the_full_one_overshoots_over_its_hold():
    """Force task at 10 N of a 20 N target against a 10 kN/m contact: the law asks for 0.065 m/s down.
    Held for a 50 ms slot that adds 32.5 N (12.5 N over the target); a quarter of it adds 8 N. G sends
    E's joint (z) a quarter of the step."""
    ctx = Ctx(force_task(), period=0.05, force=10.0)
    u = ctx.control(0.0)[0]
    assert u == pytest.approx([0.0, 0.0, -0.065])
    e = make_scheduler("E", 3).next(ctx, 0.0)
    g = make_scheduler("G", 3).next(ctx, 0.0)
    assert e.joint == g.joint == 2
    assert e.value == pytest.approx(-0.065)
    assert g.value == pytest.approx(0.25 * -0.065)


def test_g_sends_e_s_value_where_the_loop_is_slow_for_its_hold():
    """The same force error with 1 ms slots: a slot of the full step adds 0.65 N, far from overshooting;
    G sends what E sends."""
    ctx = Ctx(force_task(), period=0.001, force=10.0)
    assert make_scheduler("G", 3).next(ctx, 0.0) == make_scheduler("E", 3).next(ctx, 0.0)


def test_g_keeps_e_s_choice_in_free_motion_when_the_full_step_is_best():
    ctx = Ctx(free_task(start=(0.01, 0.0, 0.002)), period=0.001)
    e = make_scheduler("E", 3).next(ctx, 0.0)
    assert e.joint == 0
    assert make_scheduler("G", 3).next(ctx, 0.0) == e


def test_h_refreshes_the_joint_that_hurts_the_task_most_over_the_horizon():
    """Free motion: joint 1 still runs 0.06 rad/s (x moves off a reference it is on); z is 1 cm off,
    for which the law asks 0.05 rad/s of joint 3. E sends joint 1 (the larger change). Over the next
    slots the squared error of the 1 cm (shrinking a slot earlier) outweighs the 0.3 mm x error
    (growing a slot longer): H sends joint 3."""
    ctx = Ctx(free_task(start=(0.0, 0.0, 0.01)), period=0.005, running=[0.06, 0.0, 0.0])
    e = make_scheduler("E", 3).next(ctx, 0.0)
    h = make_scheduler("H", 3).next(ctx, 0.0)
    assert e.joint == 0 and e.value == pytest.approx(0.0)
    assert h.joint == 2 and h.value == pytest.approx(0.05)


def test_h_and_j_send_what_e_sends_where_e_s_choice_is_also_the_lookahead_s():
    ctx = Ctx(free_task(start=(0.0, 0.0, 0.01)), period=0.001)
    e = make_scheduler("E", 3).next(ctx, 0.0)
    assert e.joint == 2
    assert make_scheduler("H", 3).next(ctx, 0.0) == e
    assert make_scheduler("J", 3).next(ctx, 0.0) == e


def test_j_may_send_another_joint_a_fraction_of_its_step():
    ctx = Ctx(force_task(), period=0.05, force=10.0)
    j = make_scheduler("J", 3).next(ctx, 0.0)
    assert j.joint == 2 and j.value == pytest.approx(0.5 * -0.065)  # J's fractions are 1 and 1/2


def test_lookahead_schemes_stop_the_arm_on_a_singular_jacobian_as_e_does():
    ctx = Ctx(free_task(start=(0.01, 0.0, 0.0)), period=0.001, jac=np.diag([1.0, 1.0, 0.0]))
    for scheme in "GHJ":
        action = make_scheduler(scheme, 3).next(ctx, 0.0)
        assert not np.isfinite(action.value)  # the master stops with a named fault on it


def test_the_oracle_runs_from_the_truth_and_sees_the_surface_coming():
    sim = scenario.load("paper-sim")
    result = simulate_oracle(sim, "force", 200, duration=0.3)
    m = result.metrics
    assert m["scheme"] == "oracle" and m["fault"] is None and np.isfinite(m["rmsd"])
    assert sum(m["commands_per_joint"]) == 60
    nodes = result.nodes
    oracle = nodes.master.scheduler
    model, _ = oracle.observe(nodes.master, 0.3)
    np.testing.assert_array_equal(model.running, [seg.target for seg in nodes.plant.segments])
    times = np.array([0.1, 0.2, 3.0, 3.1])  # the surface steps at 3.04 s (eq. 16)
    np.testing.assert_array_equal(model.surface(times), nodes.surface.z_many(times + nodes.master.t0))
    assert model.surface(np.array([3.0]))[0] != model.surface(np.array([3.1]))[0]


def test_g_runs_live(bus_dir, tmp_path):
    """hil up with scheme G: the emulated arm as processes, the master's scheduler G on the live bus."""
    import json
    import subprocess
    import sys

    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "up", "--out", str(out), "--task", "force",
                           "--scheme", "G", "--rate", "300", "--duration", "1"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["scheme"] == "G" and metrics["fault"] is None
    assert sum(metrics["commands_per_joint"]) > 200  # the master's slots were scheduled by G
