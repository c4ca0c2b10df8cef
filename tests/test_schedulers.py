import numpy as np
import pytest

from master.schedulers import SYNC, Action, OptimizedOrdering, make_scheduler


class Ctx:
    """A hand-made scheduler context: u_i(t) = 10 i + t, a fixed Jacobian."""

    def __init__(self, n=3, period=0.01, jac=None):
        self.n = n
        self.slot_period = period
        self.jac = np.eye(n) if jac is None else np.asarray(jac, dtype=float)
        self.u_sent = np.zeros(n)
        self.control_calls = []
        self.predict_calls = []

    def u(self, t):
        return 10.0 * np.arange(self.n) + t

    def control(self, t):
        self.control_calls.append(t)
        return self.u(t), self.jac

    def predicted_control(self, t_apply):
        self.predict_calls.append(t_apply)
        return self.u(t_apply), self.jac


def run(scheme, ctx, slots):
    sched = make_scheduler(scheme, ctx.n)
    actions = []
    for k in range(slots):
        t = k * ctx.slot_period
        action = sched.next(ctx, t)
        if action.joint >= 0:
            ctx.u_sent[action.joint] = action.value
        actions.append(action)
    return sched, actions


def test_a_computes_once_per_cycle_and_sends_in_sequence():
    ctx = Ctx()
    _, actions = run("A", ctx, 6)
    assert ctx.control_calls == pytest.approx([0.0, 0.03])
    assert [a.joint for a in actions] == [0, 1, 2, 0, 1, 2]
    assert [a.value for a in actions] == pytest.approx([0, 10, 20, 0.03, 10.03, 20.03])


def test_b_recomputes_every_slot_round_robin():
    ctx = Ctx()
    _, actions = run("B", ctx, 4)
    assert ctx.control_calls == pytest.approx([0.0, 0.01, 0.02, 0.03])
    assert [a.joint for a in actions] == [0, 1, 2, 0]
    assert [a.value for a in actions] == pytest.approx([0, 10.01, 20.02, 0.03])


def test_c_sends_n_commands_then_sync():
    ctx = Ctx()
    sched, actions = run("C", ctx, 8)
    assert sched.synchronized
    assert actions[3] == SYNC and actions[7] == SYNC
    assert [a.joint for a in actions] == [0, 1, 2, -1, 0, 1, 2, -1]
    assert actions[1].value == pytest.approx(10.01)  # computed for the time it is sent


def test_d_computes_for_the_time_of_its_sync():
    ctx = Ctx()
    sched, actions = run("D", ctx, 8)
    assert sched.synchronized
    # slots 0, 1, 2 at t = 0, 0.01, 0.02 all act at the SYNC at 0.03; the next cycle's at 0.07
    assert ctx.predict_calls == pytest.approx([0.03, 0.03, 0.03, 0.07, 0.07, 0.07])
    assert actions[0].value == pytest.approx(0.03) and actions[3] == SYNC
    assert ctx.control_calls == []


def test_e_picks_the_column_with_the_largest_error_norm():
    # J columns have norms 5 and 1: with u = (0.1, 1.0) and nothing sent yet, e_1 = 0.5, e_2 = 1.0
    sched = OptimizedOrdering(2)
    jac = np.array([[3.0, 0.0], [4.0, 1.0]])
    np.testing.assert_allclose(sched.scores(np.array([0.1, 1.0]), jac, np.zeros(2)), [0.5, 1.0])

    class Fixed(Ctx):
        def control(self, t):
            return np.array([0.1, 1.0]), jac

    ctx = Fixed(n=2)
    assert sched.next(ctx, 0.0) == Action(1, 1.0)
    ctx.u_sent[:] = [0.0, 0.6]  # joint 2 is now close to its target: e_2 = 0.4 < e_1 = 0.5
    assert sched.next(ctx, 0.01) == Action(0, 0.1)


def test_e_with_identity_jacobian_follows_the_largest_velocity_change():
    ctx = Ctx(n=3)
    _, actions = run("E", ctx, 3)
    # u = (t, 10 + t, 20 + t): joint 3 first, then joint 2, then joint 1
    assert [a.joint for a in actions] == [2, 1, 0]


def test_e_weights_scale_rows():
    sched = OptimizedOrdering(2, weights=[1.0, 0.0])
    jac = np.array([[1.0, 0.0], [0.0, 10.0]])
    assert sched.scores(np.ones(2), jac, np.zeros(2)).tolist() == [1.0, 0.0]


def test_unknown_scheme():
    with pytest.raises(ValueError, match="unknown scheme"):
        make_scheduler("Z", 7)


def test_f_scores_against_what_the_joints_run_not_what_was_sent():
    """Joint 2's command was sent but lost: E takes it for running and sends joint 1; F sees joint 2
    still stale and sends it again. With everything answered, F chooses as E."""
    ctx = Ctx(n=3)
    ctx.u = lambda t: np.array([0.0, 1.0, 5.0])
    ctx.u_sent[:] = [0.0, 0.0, 5.0]
    ctx.u_running = lambda t: np.array([0.0, 0.0, 0.0])  # joint 2 never answered its 5.0
    assert make_scheduler("E", 3).next(ctx, 0.0) == Action(1, 1.0)
    assert make_scheduler("F", 3).next(ctx, 0.0) == Action(2, 5.0)
    ctx.u_running = lambda t: ctx.u_sent.copy()
    assert make_scheduler("F", 3).next(ctx, 0.0) == Action(1, 1.0)


class LoopCtx(Ctx):
    """Ctx with what scheme I reads of the master: the task's gains and the contact stiffness model."""

    def __init__(self, force: bool, a=5.0, kp=0.0065, stiffness=10_000.0, **kw):
        super().__init__(**kw)
        from types import SimpleNamespace

        self.law = SimpleNamespace(task=SimpleNamespace(is_force=force), gains=SimpleNamespace(a=a, kp=kp))
        self.config = SimpleNamespace(stiffness_model=stiffness)

    def u_running(self, t):
        return self.u_sent  # nothing lost: every command sent is running


def test_i_chooses_as_e_and_sends_e_s_value_where_updates_are_frequent():
    # free motion, a = 5/s; at 100 slots/s a joint's hold of 3 slots is 0.03 s: gamma h = 0.15 <= 1
    e_ctx, g_ctx = Ctx(jac=np.diag([1.0, 2.0, 0.5])), LoopCtx(force=False, jac=np.diag([1.0, 2.0, 0.5]))
    _, e_actions = run("E", e_ctx, 12)
    _, g_actions = run("I", g_ctx, 12)
    assert g_actions == e_actions


def test_i_scales_the_step_by_its_hold_in_a_fast_loop():
    """Force task, gamma = kp * stiffness = 65/s; 3 joints at 10 slots/s: each holds ~0.3 s, so the
    step toward u is scaled by 1 / (65 * hold)."""
    ctx = LoopCtx(force=True, n=3, period=0.1)
    sched = make_scheduler("I", 3)
    action = sched.next(ctx, 0.0)
    k = action.joint
    assert k == 2  # E's choice: the largest |u_k - u_old_k| with J = I
    assert action.value == pytest.approx(ctx.u(0.0)[k] / (65.0 * 3 * 0.1))  # the first hold: n slots
    ctx.u_sent[k] = action.value
    # after one more refresh 0.5 s later the hold estimate moves 30% of the way to 0.5 s
    sched.last[k] = -0.5
    second = sched.next(ctx, 0.0)
    assert second.joint == k
    hold = 0.3 + 0.3 * (0.5 - 0.3)
    assert second.value == pytest.approx(ctx.u_sent[k] + (ctx.u(0.0)[k] - ctx.u_sent[k]) / (65.0 * hold))
