"""A short-horizon model of the arm for the lookahead schedulers (master/schedulers.py: G, H, I).

`rollout` plays candidate first commands forward over the next few bus slots, all candidates at
once (numpy arrays of shape (candidates, n)), and returns each one's predicted task cost. After the
first slot the base policy is scheme E: every slot the joint whose column of J diag(u - u_old) is
largest gets the control law's u_k. This is the rollout of Bertsekas (a one-step lookahead with a
base policy, which does no worse than the base policy where the model is right) and, read as a
choice among transmissions, a model-predictive scheduler in the sense of the networked-control
literature (e.g. Walsh, Ye and Bushnell's maximum-error-first is E; the lookahead asks what each
choice does over the hold that follows).

The model, all of it known to the master:
- J is held at the decision's configuration over the horizon (a few slots: the arm moves little),
  so p = p_now + J (q - q_now);
- every joint ramps at its acceleration toward the command it runs, then holds it (the drive's
  local controller, hil.core.plant.Segment), evaluated exactly;
- the force task's contact is a spring of the master's stiffness model k, the surface at the
  height the measured force implies now, z_s = z + F / k, held (a causal master does not know when
  the surface steps); `surface` replaces that with a known future (the simulator's oracle);
- the control law over the horizon is the master's law, eq. 12 / eq. 15, with J held: u = J^-1 v_d,
  scaled as a whole to the joints' velocity limit; the force integral is integrated as the master
  does.
The cost is the squared task error sampled `substeps` times per slot: (F_d - F)^2 plus
`position_weight` (k e)^2 for the other coordinates' error e in the force task (the force in N
that e would be worth at the contact's stiffness), |p_d - p|^2 in free motion (the metrics' RMSD).

Sans-IO and pure: nothing here reads a clock or keeps state. The rollout runs compiled
(master/_clookahead.c: the same operations in the same order, to the bit where numpy's BLAS rounds as
this machine's does; tests/test_lookahead_compiled.py); `rollout_reference` is the Python it is
tested against.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

try:
    from master import _clookahead
except ImportError:  # not built: the Python rollout
    _clookahead = None  # type: ignore[assignment]

if TYPE_CHECKING:
    from master.control import Gains
    from master.tasks import Task


@dataclass
class Model:
    """What the rollout starts from: the state at the decision's time and the task's law."""

    jac: np.ndarray  # (m, n), held over the horizon
    jinv: np.ndarray  # (n, m): J^-1 (or its damped pseudo-inverse)
    p: np.ndarray  # (m,) task coordinates now
    velocity: np.ndarray  # (n,) joint velocities now
    running: np.ndarray  # (n,) the command each joint runs (ramps toward)
    accel: np.ndarray  # (n,) rad/s^2
    max_velocity: np.ndarray  # (n,)
    tau: float  # task time now
    period: float  # s between slots
    task: Task
    gains: Gains
    force: float = 0.0  # N, measured
    integral: float = 0.0  # N s, the force loop's integral
    stiffness: float = 10_000.0  # N/m, the contact model
    surface: Callable[[np.ndarray], np.ndarray] | None = None  # surface height at task times (oracle)


def rollout(model: Model, joints: np.ndarray, values: np.ndarray, slots: int, substeps: int = 2,
            position_weight: float = 0.1, max_steps: int | None = None, base_policy: bool = True) -> np.ndarray:
    """`rollout_reference`, compiled where its products are the ones numpy rounds as the compiled
    path does (`_compilable`: 2 to 8 task coordinates, 2 to 31 joints, 2 to 64 candidates) and its
    inputs are what the reference reads them as; else the reference."""
    if not _compilable(model, joints, values, slots, substeps, max_steps):
        return rollout_reference(model, joints, values, slots, substeps, position_weight, max_steps, base_policy)
    m = model.jac.shape[0]
    count = len(joints)
    task, gains, k = model.task, model.gains, model.stiffness
    stride, period, slots, h, times, p_ref, col_norm, surface = _horizon(model, slots, substeps, max_steps)
    if surface is not None and np.shape(surface) != (len(times),):  # a surface model of other samples
        return rollout_reference(model, joints, values, slots, substeps, position_weight, max_steps, base_policy)
    pd = np.zeros((slots, m))  # the task's reference at each slot's start, for the base policy
    dpd = np.zeros((slots, m))
    for j in range(1, slots if base_policy else 1):
        pd[j], dpd[j] = task.reference(model.tau + j * period)
    cost = np.empty(count)
    _clookahead.rollout(_f64(model.jac), _f64(model.jinv), _f64(model.p), _f64(model.velocity),
                        _f64(model.running), _f64(model.accel), _f64(model.max_velocity), _f64(col_norm),
                        [int(x) for x in np.asarray(joints)], _f64(values), _f64(p_ref), pd, dpd,
                        None if surface is None else _f64(surface),
                        (slots, substeps, stride, base_policy, task.is_force, gains.a, gains.kp, gains.ki,
                         task.force_target, gains.integral_limit, k, model.force, model.integral, h,
                         position_weight * k * k), cost)
    return cost


def _compilable(model: Model, joints, values, slots: int, substeps: int, max_steps: int | None) -> bool:
    """Whether the compiled rollout computes what the reference does for these inputs.

    Sizes: numpy hands `x @ M.T` to OpenBLAS's dgemm, which on this machine kind rounds it as a fused
    multiply-add chain while the summed dimension is at most 31 (the joints) and with one row or
    column goes to other kernels (tests/test_lookahead_compiled.py probes every size allowed here).
    Inputs: float64 arrays of the model's shapes (the reference would broadcast, or compute in
    float32, or refuse), one value per candidate, a horizon of a bounded length."""
    if _clookahead is None or np.ndim(model.jac) != 2:
        return False
    m, n = model.jac.shape
    count = len(joints)
    if not (2 <= m <= 8 and 2 <= n <= 31 and 2 <= count <= 64 and 1 <= slots and 1 <= substeps
            and slots * substeps <= 100_000 and (max_steps is None or max_steps >= 1)):
        return False
    shapes = ((model.jac, (m, n)), (model.jinv, (n, m)), (model.p, (m,)), (model.velocity, (n,)),
              (model.running, (n,)), (model.accel, (n,)), (model.max_velocity, (n,)))
    if not all(isinstance(x, np.ndarray) and x.dtype == np.float64 and x.shape == shape for x, shape in shapes):
        return False
    return np.shape(values) == (count,) and np.ndim(joints) == 1


def _f64(x) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=float)


def _horizon(model: Model, slots: int, substeps: int, max_steps: int | None):
    """(stride, period, slots, h, times, p_ref, col_norm, surface) of a rollout: its steps of
    `stride` slots, the substeps' times and the task's reference there, J's column norms, and the
    surface height at the substeps (force task; else None)."""
    stride = 1 if max_steps is None or slots <= max_steps else -(-slots // max_steps)
    period = model.period * stride
    slots = -(-slots // stride)
    h = period / substeps
    times = model.tau + h * np.arange(1, slots * substeps + 1)
    p_ref = model.task.reference_many(times)
    col_norm = np.sqrt(np.einsum("ij,ij->j", model.jac, model.jac))
    surface = None
    if model.task.is_force:
        if model.surface is not None:
            surface = model.surface(times)
        else:
            surface = np.full(len(times), model.p[2] + model.force / model.stiffness)
    return stride, period, slots, h, times, p_ref, col_norm, surface


def _squares(err: np.ndarray) -> np.ndarray:
    """Each row's sum of squares, column after column (an order the compiled rollout repeats; einsum's
    depends on the SIMD width numpy picks)."""
    total = err[:, 0] * err[:, 0]
    for q in range(1, err.shape[1]):
        total = total + err[:, q] * err[:, q]
    return total


def rollout_reference(model: Model, joints: np.ndarray, values: np.ndarray, slots: int, substeps: int = 2,
                      position_weight: float = 0.1, max_steps: int | None = None,
                      base_policy: bool = True) -> np.ndarray:
    """Predicted cost of sending `values[c]` to `joints[c]` now and following E for slots - 1
    more slots, for every candidate c at once.

    With `max_steps` (a bound on the CPU a decision takes) a horizon of more slots is played in
    steps of r = ceil(slots / max_steps) slots each, in which the base policy updates the r joints
    E ranks first at the step's start (instead of one joint a slot, each ranked after the last).
    Without `base_policy` no joint is updated after the first slot (every other command holds)."""
    stride, period, slots, h, times, p_ref, col_norm, surface = _horizon(model, slots, substeps, max_steps)
    joints = np.asarray(joints, dtype=int)
    count = len(joints)
    rows = np.arange(count)
    task, gains, jac = model.task, model.gains, model.jac
    force_task = task.is_force
    running = np.tile(model.running, (count, 1))
    running[rows, joints] = values
    velocity = np.tile(model.velocity, (count, 1))
    dq = np.zeros_like(running)
    accel = model.accel
    k = model.stiffness
    force = np.full(count, model.force)
    integral = np.full(count, model.integral)
    if force_task:
        target = task.force_target
        limit = gains.integral_limit
    cost = np.zeros(count)
    for j in range(slots):
        if j and base_policy:  # the base policy: E's choice with the law's u at the predicted state
            p_d, dp_d = task.reference(model.tau + j * period)
            p = model.p + dq @ jac.T
            v_d = gains.a * (p_d - p) + dp_d
            if force_task:
                v_d[:, 2] = -(gains.kp * (target - force) + gains.ki * integral)
            u = v_d @ model.jinv.T
            ratio = np.max(np.abs(u) / model.max_velocity, axis=1)
            u /= np.maximum(ratio, 1.0)[:, None]
            scores = np.abs(u - running) * col_norm
            if stride == 1:
                best = np.argmax(scores, axis=1)
                running[rows, best] = u[rows, best]
            elif stride >= running.shape[1]:
                running = u
            else:  # the `stride` joints of largest score, ties to the lower index (a stable sort)
                best = np.argsort(-scores, axis=1, kind="stable")[:, :stride]
                np.put_along_axis(running, best, np.take_along_axis(u, best, axis=1), axis=1)
        for s in range(substeps):
            dv = running - velocity
            ramp = np.abs(dv) / accel
            within = np.minimum(ramp, h)
            step = np.copysign(accel, dv)
            dq += velocity * within + 0.5 * step * within * within + running * (h - within)
            velocity = np.where(ramp > h, velocity + step * h, running)
            i = j * substeps + s
            p = model.p + dq @ jac.T
            err = p_ref[i] - p
            if force_task:
                force = k * np.maximum(surface[i] - p[:, 2], 0.0)
                integral = np.clip(integral + (target - force) * h, -limit, limit)
                err[:, 2] = 0.0
                cost += (target - force) ** 2 + position_weight * k * k * _squares(err)
            else:
                cost += _squares(err)
    return cost
