"""The oracle: a scheduler for the simulation only, that knows the future. It bounds what a causal
scheme can hope for.

It is the rollout of master/lookahead.py (every joint a candidate, each with the step gains
`step_gains`, played forward `horizon` slots with E as the base policy after the first), started
not from what the master knows but from the simulated truth, and with the future the master cannot
know:
- the joints' true positions, velocities and running commands from the plant store (a command lost
  on the bus is known to be lost);
- the true contact force, from the world's surface and stiffness, and the surface's *future*
  height: the oracle sees each step of eq. 16 coming, `horizon` slots ahead.
What the oracle sends is still the control law's u_k (or a fraction of the step toward it), so it
bounds better ordering and hold-aware values, not a better control law. Its model is the rollout's
(J held over the horizon), exact otherwise in the ideal-state scenarios.

`simulate_oracle` runs one experiment with it (metrics as `hil sim` writes them, scheme "oracle");
`oracle_grid` many, on at most `jobs` worker processes. scripts/oracle_bound.py prints thresholds.
"""

from __future__ import annotations

import dataclasses
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from hil.config import scenario as scenarios
from hil.config.assemble import ArmNodes
from hil.sim.engine import collect_rarely
from hil.sim.run import SimResult, simulate
from hil.sim.sweep import min_stable_rate
from master.lookahead import Model
from master.schedulers import Lookahead


class Oracle(Lookahead):
    """Rollout from the simulated truth, with the surface's future (see the module's doc)."""

    name = "oracle"
    horizon = 4  # slots: the best of 2-5 on paper-sim force (docs/schedulers.md)
    step_gains = (1.0, 0.75, 0.5, 0.25)
    substeps = 2
    max_steps = None

    def __init__(self, n: int, nodes: ArmNodes, horizon: int | None = None,
                 step_gains: tuple[float, ...] | None = None) -> None:
        super().__init__(n)
        self.plant = nodes.plant
        self.surface = nodes.surface
        if horizon is not None:
            self.horizon = horizon
        if step_gains is not None:
            self.step_gains = tuple(step_gains)

    def observe(self, ctx, t):
        law = ctx.law
        u = ctx.control(t)[0]  # what the master's law asks (from its own estimate and measurement)
        q, velocity = self.plant.state(t)
        segments = self.plant.segments
        p, jac = law.arm.jacobian(q)
        jinv = np.linalg.inv(jac) if law.square else np.linalg.pinv(jac)
        t0 = ctx.t0
        surface = self.surface
        force = surface.force(t, float(p[2])) if law.task.is_force else 0.0
        return Model(jac=jac, jinv=jinv, p=p, velocity=velocity,
                     running=np.array([seg.target for seg in segments]),
                     accel=np.array([seg.accel for seg in segments]), max_velocity=law.max_velocity,
                     tau=t - t0, period=ctx.slot_period, task=law.task, gains=law.gains, force=force,
                     integral=ctx.integral, stiffness=surface.stiffness,
                     surface=lambda tau: surface.z_many(tau + t0)), u


def simulate_oracle(s: scenarios.Scenario, task: str, rate: float, duration: float | None = None,
                    seed: int | None = None, horizon: int | None = None,
                    step_gains: tuple[float, ...] | None = None) -> SimResult:
    def install(nodes: ArmNodes) -> None:
        nodes.master.scheduler = Oracle(nodes.master.n, nodes, horizon, step_gains)

    result = simulate(s, task, "E", rate, duration, seed, configure=install)
    result.metrics["scheme"] = "oracle"
    return result


def _run(args) -> dict:
    scenario, task, rate, duration, faults, horizon, step_gains = args
    s = scenarios.load(scenario)
    if faults:
        s = dataclasses.replace(s, arm_bus=dataclasses.replace(s.arm_bus, faults=[*s.arm_bus.faults, *faults]))
    return simulate_oracle(s, task, rate, duration, horizon=horizon, step_gains=step_gains).metrics


def oracle_grid(scenario: str, task: str, rates: list[float], duration: float | None = None,
                faults: tuple[str, ...] = (), jobs: int = 1, horizon: int | None = None,
                step_gains: tuple[float, ...] | None = None) -> tuple[list[dict], float | None]:
    """(metrics of every rate, the lowest rate from which every higher one of the grid is stable)."""
    args = [(scenario, task, rate, duration, tuple(faults), horizon, step_gains) for rate in rates]
    if jobs == 1:
        rows = [_run(a) for a in args]
    else:
        with ProcessPoolExecutor(max_workers=jobs, initializer=collect_rarely) as pool:
            rows = list(pool.map(_run, args))
    return rows, min_stable_rate(rows)
