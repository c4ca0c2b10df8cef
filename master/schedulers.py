"""Command ordering schemes: which joint gets the next bus slot, and with what command.

A scheduler is asked once per bus slot. It returns `Action(joint, value)`, or `SYNC` for a SYNC
broadcast slot. It gets the control law through a context object:

- ``ctx.n``: number of joints; ``ctx.slot_period``: seconds between slots;
- ``ctx.control(t)``: (u, J) from the current state estimate at time t;
- ``ctx.predicted_control(t_apply)``: (u, J) for the state and time at which a command will act;
- ``ctx.u_sent``: the last command sent to each joint (the paper's theta_dot_old);
- ``ctx.u_running(t)``: what each joint is known or expected to run: the last command it answered,
  or one sent whose answer may still come (scheme F).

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
    G  F with a hold-aware value (experimental): F's choice of joint (E's where nothing is lost), but
       the step from the joint's running command toward u_k is scaled by g = min(1, 1 / (gamma h_k)),
       h_k the joint's expected
       hold (the mean of its last refresh intervals) and gamma the task loop's rate (k_P times the
       contact stiffness in the force task, `a` in free motion). A command held for h_k in a loop of
       rate gamma overshoots when gamma h_k > 1; scaled, it does not. Where updates are frequent
       (gamma h_k <= 1) and nothing is lost, G sends what E sends. docs/schedulers.md has what it buys.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np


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

    def scores(self, u: np.ndarray, jac: np.ndarray, u_old: np.ndarray) -> np.ndarray:
        """||e_i|| for every joint: column norms of W J diag(u - u_old)."""
        wj = jac if self.weights is None else self.weights * jac
        return np.abs(u - u_old) * np.sqrt(np.einsum("ij,ij->j", wj, wj))

    def next(self, ctx, t):
        u, jac = ctx.control(t)
        k = int(np.argmax(self.scores(u, jac, ctx.u_sent)))
        return Action(k, float(u[k]))


class AcknowledgedOrdering(OptimizedOrdering):
    """Scheme F: E's scores against what the joints are known to run (see the module's doc)."""

    name = "F"

    def next(self, ctx, t):
        u, jac = ctx.control(t)
        k = int(np.argmax(self.scores(u, jac, ctx.u_running(t))))
        return Action(k, float(u[k]))


class HoldAwareOrdering(AcknowledgedOrdering):
    """Scheme G (see the module's doc)."""

    name = "G"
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
        k = int(np.argmax(self.scores(u, jac, running)))
        if math.isfinite(self.last[k]):
            self.hold[k] += self.smoothing * (t - self.last[k] - self.hold[k])
        self.last[k] = t
        product = self.loop_rate(ctx) * self.hold[k]
        gain = min(1.0, 1.0 / product) if product > 0 else 1.0  # (a loop rate of 0: nothing overshoots)
        return Action(k, float(running[k] + gain * (u[k] - running[k])))


SCHEMES = {"A": SequentialSameControl, "B": SequentialUpdatedControl, "C": Synchronized,
           "D": SynchronizedPredictive, "E": OptimizedOrdering, "F": AcknowledgedOrdering,
           "G": HoldAwareOrdering}
PAPER_SCHEMES = ("A", "B", "C", "D", "E")


def make_scheduler(name: str, n: int) -> Scheduler:
    try:
        return SCHEMES[name.upper()](n)
    except KeyError:
        raise ValueError(f"unknown scheme {name!r}; choose from {', '.join(SCHEMES)}") from None
