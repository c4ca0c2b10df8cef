"""Command ordering schemes: which joint gets the next bus slot, and with what command.

A scheduler is asked once per bus slot. It returns `Action(joint, value)`, or `SYNC` for a SYNC
broadcast slot. It gets the control law through a context object:

- ``ctx.n``: number of joints; ``ctx.slot_period``: seconds between slots;
- ``ctx.control(t)``: (u, J) from the current state estimate at time t;
- ``ctx.predicted_control(t_apply)``: (u, J) for the state and time at which a command will act;
- ``ctx.u_sent``: the last command sent to each joint (the paper's theta_dot_old);
- ``ctx.u_running(t)``: what each joint is known or expected to run: the last command it answered,
  or one sent whose answer may still come (scheme F);
- G-J also read the master's ``law``, ``estimator``, ``t0``, ``force``, ``integral`` and
  ``config.stiffness_model`` (the model their rollout plays forward; MasterNode has them all).

Schemes (Section IV-A of the paper):
    A  sequential, same control: u computed once per cycle of n slots, u_1..u_n sent in turn.
    B  sequential, updated control: u recomputed every slot, joints in turn.
    C  synchronized: n command slots (joints latch), then one SYNC slot; u recomputed every slot.
    D  synchronized predictive: as C, each command computed for the state and time of its SYNC.
    E  optimized ordering: every slot, E = W J diag(u - u_old); send u_k for the column of largest norm.

Beyond the paper:
    F  E with acknowledged commands: u_old is the command a joint last answered (or one sent whose
       answer may still come), not the last one sent. A command lost on the bus leaves its joint
       stale, so F sends it again; E takes it for running. With no loss F chooses as E does.
    G  predictive hold: F's choice of joint (E's where nothing is lost), sent the value that minimises
       the predicted task error over the joint's expected hold: the running command plus g times the
       step toward u_k, g in (1, 3/4, 1/2, 1/4), each played forward over the hold (the mean of the
       joint's last refresh intervals, at most 12 slots, in at most 4 steps) with E choosing the other
       joints' updates meanwhile (master/lookahead.py's model: J held, the joints' acceleration
       ramps, the contact spring at the height the measured force implies). Another value than u_k
       only where its predicted cost is 0.2% lower: where a full step does not overshoot over its
       hold, G sends what E sends.
    H  rollout: every joint a candidate with the law's u_k, each played forward 6 slots with E as the
       base policy; the least predicted task cost is sent (E's choice where costs tie).
    I  F with an analytic hold-aware value: the step toward u_k scaled by g = min(1, 1 / (gamma h_k)),
       h_k the joint's expected hold and gamma the task loop's rate (k_P times the contact stiffness
       in the force task, `a` in free motion). A command held for h_k in a loop of rate gamma
       overshoots when gamma h_k > 1; scaled, it does not.
    J  H and G together: every joint, each with g in (1, 1/2), played forward 6 slots.
docs/schedulers.md has what each buys, and the oracle (hil/sim/oracle.py) that bounds them.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from master._claw import choose
from master.lookahead import Model, rollout


def _plain(a) -> bool:
    """A C-contiguous float64 array (what the compiled kernels read)."""
    return type(a) is np.ndarray and a.dtype == np.float64 and a.flags.c_contiguous


class Action(NamedTuple):
    joint: int  # 0-based joint index, -1 for SYNC
    value: float = 0.0


SYNC = Action(-1, 0.0)


class Scheduler:
    name = "?"
    synchronized = False  # joints latch commands until SYNC

    def __init__(self, n: int) -> None:
        self.n = n
        self.slot = 0

    def next(self, ctx, t: float) -> Action:
        raise NotImplementedError


class SequentialSameControl(Scheduler):
    name = "A"

    def next(self, ctx, t):
        k = self.slot
        if k == 0:
            self.u = ctx.control(t)[0]
        self.slot = (k + 1) % self.n
        return Action(k, float(self.u[k]))


class SequentialUpdatedControl(Scheduler):
    name = "B"

    def next(self, ctx, t):
        k = self.slot
        self.slot = (k + 1) % self.n
        return Action(k, float(ctx.control(t)[0][k]))


class Synchronized(Scheduler):
    name = "C"
    synchronized = True

    def command(self, ctx, t, k):
        return ctx.control(t)[0][k]

    def next(self, ctx, t):
        k = self.slot
        self.slot = (k + 1) % (self.n + 1)
        if k == self.n:
            return SYNC
        return Action(k, float(self.command(ctx, t, k)))


class SynchronizedPredictive(Synchronized):
    name = "D"

    def command(self, ctx, t, k):
        t_apply = t + (self.n - k) * ctx.slot_period  # the SYNC slot of this cycle
        return ctx.predicted_control(t_apply)[0][k]


class OptimizedOrdering(Scheduler):
    """Scheme E, eqs. 8-11, with a diagonal weight W (identity in the paper)."""

    name = "E"

    def __init__(self, n: int, weights=None) -> None:
        super().__init__(n)
        self.weights = None if weights is None else np.asarray(weights, dtype=float)[:, None]
        self._weights = None if weights is None else np.ascontiguousarray(weights, dtype=float)

    def scores(self, u: np.ndarray, jac: np.ndarray, u_old: np.ndarray) -> np.ndarray:
        """||e_i|| for every joint: column norms of W J diag(u - u_old)."""
        wj = jac if self.weights is None else self.weights * jac
        return np.abs(u - u_old) * np.sqrt(np.einsum("ij,ij->j", wj, wj))

    def choose(self, u: np.ndarray, jac: np.ndarray, u_old: np.ndarray) -> int:
        """argmax of `scores`, compiled (master/_claw.c, the same operations) for float64 arrays."""
        if _plain(u) and _plain(jac) and _plain(u_old) and jac.ndim == 2 and jac.shape[1] == len(u) == len(u_old) \
                and len(jac) > 0 and (self._weights is None or len(self._weights) == len(jac)):
            return choose(u, jac, u_old, self._weights)
        return int(np.argmax(self.scores(u, jac, u_old)))

    def next(self, ctx, t):
        u, jac = ctx.control(t)
        k = self.choose(u, jac, ctx.u_sent)
        return Action(k, float(u[k]))


class AcknowledgedOrdering(OptimizedOrdering):
    """Scheme F: E's scores against what the joints are known to run (see the module's doc)."""

    name = "F"

    def next(self, ctx, t):
        u, jac = ctx.control(t)
        k = self.choose(u, jac, ctx.u_running(t))
        return Action(k, float(u[k]))


class HoldAwareOrdering(AcknowledgedOrdering):
    """Scheme I (see the module's doc)."""

    name = "I"
    smoothing = 0.3  # weight of the newest refresh interval in a joint's expected hold

    def __init__(self, n: int, weights=None) -> None:
        super().__init__(n, weights)
        self.hold: np.ndarray | None = None  # expected hold of each joint's command, s
        self.last = np.full(n, -math.inf)  # when each joint was last sent a command

    @staticmethod
    def loop_rate(ctx) -> float:
        """gamma: how fast the task's loop corrects an error (1/s)."""
        law = ctx.law
        if law.task.is_force:
            return law.gains.kp * ctx.config.stiffness_model
        return law.gains.a

    def next(self, ctx, t):
        if self.hold is None:
            self.hold = np.full(self.n, self.n * ctx.slot_period)
        u, jac = ctx.control(t)
        running = ctx.u_running(t)
        k = self.choose(u, jac, running)
        if math.isfinite(self.last[k]):
            self.hold[k] += self.smoothing * (t - self.last[k] - self.hold[k])
        self.last[k] = t
        product = self.loop_rate(ctx) * self.hold[k]
        gain = min(1.0, 1.0 / product) if product > 0 else 1.0  # (a loop rate of 0: nothing overshoots)
        return Action(k, float(running[k] + gain * (u[k] - running[k])))


class Lookahead(AcknowledgedOrdering):
    """Scheme H: rollout with E as the base policy (see the module's doc and master/lookahead.py).

    Every joint is a candidate with the control law's u_k (as E would send it); each is played
    forward `horizon` slots with E after it, and the one of least predicted task cost is sent. E's
    own choice is the first candidate, so where the costs tie the scheme sends what F sends."""

    name = "H"
    horizon = 6  # slots played forward
    substeps = 2  # cost samples per slot
    position_weight = 0.1  # of the non-force coordinates' error in the force task (see rollout)
    step_gains: tuple[float, ...] = (1.0,)  # candidate values: running + g (u_k - running)
    every_joint = True  # candidates: every joint (else E's choice only)
    max_steps: int | None = 6  # the rollout's steps at most (longer horizons in steps of several slots)
    base_policy = True  # E updates the other joints over the horizon (else their commands hold)

    def observe(self, ctx, t):
        """(Model, u): the rollout's start from what the master knows, and the law's u now."""
        law = ctx.law
        q = ctx.estimator.positions(t)
        p, jac = law.arm.jacobian(q)
        tau = t - ctx.t0
        v_d = law.desired_task_velocity(tau, p, ctx.force, ctx.integral)
        if law.square:
            jinv = np.linalg.inv(jac)
            u = jinv @ v_d
            ratio = float(np.max(np.abs(u) / law.max_velocity))
            if ratio > 1.0:
                u = u / ratio
        else:
            damped = jac @ jac.T
            damped[np.diag_indices_from(damped)] += law.gains.damping ** 2
            jinv = jac.T @ np.linalg.inv(damped)
            u = law(tau, q, ctx.force, ctx.integral)[0]
        velocity, accel = joint_motion(ctx.estimator, t)
        return Model(jac=jac, jinv=jinv, p=p, velocity=velocity, running=ctx.u_running(t), accel=accel,
                     max_velocity=law.max_velocity, tau=tau, period=ctx.slot_period, task=law.task,
                     gains=law.gains, force=ctx.force, integral=ctx.integral,
                     stiffness=ctx.config.stiffness_model), u

    def candidates(self, u, running, scores):
        """(joints, values, slots): E's choice first."""
        first = int(np.argmax(scores))
        if self.every_joint:
            order = [first] + [i for i in range(self.n) if i != first]
        else:
            order = [first]
        joints = np.repeat(order, len(self.step_gains))
        gains = np.tile(self.step_gains, len(order))
        return joints, running[joints] + gains * (u[joints] - running[joints]), self.horizon

    def next(self, ctx, t):
        try:
            model, u = self.observe(ctx, t)
        except np.linalg.LinAlgError:  # a singular J: the law's non-finite u makes the master stop
            return AcknowledgedOrdering.next(self, ctx, t)
        if not np.all(np.isfinite(u)):
            return Action(0, math.nan)
        scores = self.scores(u, model.jac, model.running)
        joints, values, slots = self.candidates(u, model.running, scores)
        if len(joints) == 1:
            return Action(int(joints[0]), float(values[0]))
        costs = rollout(model, joints, values, slots, self.substeps, self.position_weight, self.max_steps,
                        self.base_policy)
        best = int(np.argmin(costs))  # the first of equal costs: E's choice
        return Action(int(joints[best]), float(values[best]))


class PredictiveHold(Lookahead):
    """Scheme G: E's (F's) joint, sent the value of least predicted task cost over its expected hold.

    The candidate values are the running command plus g (u_k - running), g in `step_gains`; each is
    played forward over the joint's expected hold (the mean of its last refresh intervals, in slots,
    at least 1 and at most `horizon`) with E choosing the other joints' updates meanwhile. A value
    other than u_k is sent only where its predicted cost is lower than u_k's by `margin`."""

    name = "G"
    step_gains = (1.0, 0.75, 0.5, 0.25)
    every_joint = False
    horizon = 12
    substeps = 1
    max_steps = 4
    smoothing = 0.3  # weight of the newest refresh interval in a joint's expected hold
    # another value replaces u_k only where its predicted cost is lower by this fraction: where the
    # first slot hardly tells the values apart (a short slot spent on the joint's ramp), the rollout,
    # which assumes E's full steps after it, would otherwise favour the smallest step every slot
    margin = 0.002

    def __init__(self, n: int, weights=None) -> None:
        super().__init__(n, weights)
        self.hold: np.ndarray | None = None  # expected hold of each joint's command, s
        self.last = np.full(n, -math.inf)

    def expected_hold(self, ctx, k: int, t: float) -> float:
        if self.hold is None:
            self.hold = np.full(self.n, self.n * ctx.slot_period)
        if math.isfinite(self.last[k]):
            self.hold[k] += self.smoothing * (t - self.last[k] - self.hold[k])
        self.last[k] = t
        return float(self.hold[k])

    def next(self, ctx, t):
        try:
            model, u = self.observe(ctx, t)
        except np.linalg.LinAlgError:
            return AcknowledgedOrdering.next(self, ctx, t)
        if not np.all(np.isfinite(u)):
            return Action(0, math.nan)
        k = int(np.argmax(self.scores(u, model.jac, model.running)))
        slots = min(self.horizon, max(1, round(self.expected_hold(ctx, k, t) / ctx.slot_period)))
        joints = np.full(len(self.step_gains), k)
        values = model.running[k] + np.asarray(self.step_gains) * (u[k] - model.running[k])
        costs = rollout(model, joints, values, slots, self.substeps, self.position_weight, self.max_steps,
                        self.base_policy)
        best = int(np.argmin(costs))
        if costs[best] > (1.0 - self.margin) * costs[0]:
            best = 0  # not clearly better than E's value: E's value
        return Action(k, float(values[best]))


class LookaheadHold(Lookahead):
    """Scheme J: H and G together: every joint, each with the step gains (1, 0.5), played forward
    `horizon` slots (E's joint with E's value first)."""

    name = "J"
    step_gains = (1.0, 0.5)


def joint_motion(estimator, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(velocities, accelerations) of the joints as the master's estimator has them: the plant's
    segments for the ideal estimator, the frame estimator's own model otherwise."""
    if hasattr(estimator, "plant"):
        segments = estimator.plant.segments
        velocity = np.array([seg.at(max(t, seg.t0))[1] for seg in segments])
        return velocity, np.array([seg.accel for seg in segments])
    return estimator.velocities(t), np.array(estimator.accel, dtype=float)


SCHEMES = {"A": SequentialSameControl, "B": SequentialUpdatedControl, "C": Synchronized,
           "D": SynchronizedPredictive, "E": OptimizedOrdering, "F": AcknowledgedOrdering,
           "G": PredictiveHold, "H": Lookahead, "I": HoldAwareOrdering, "J": LookaheadHold}
PAPER_SCHEMES = ("A", "B", "C", "D", "E")


def make_scheduler(name: str, n: int) -> Scheduler:
    try:
        return SCHEMES[name.upper()](n)
    except KeyError:
        raise ValueError(f"unknown scheme {name!r}; choose from {', '.join(SCHEMES)}") from None
