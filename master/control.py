"""Control laws of the paper: free motion (eq. 12) and hybrid force control in z (eq. 15).

    v_d = a (p_d - p) + dp_d/dt                     (eq. 12, W = I)
    v_dz = -(k_P F_e + k_I integral F_e),  F_e = F_d - F   (eq. 15, force task)
    u = J(theta)^-1 v_d                              (J square: m = n, as in the paper)

Where J is not square (hil.arm.kinematics task spaces other than the arm's own size), u is the damped
least-squares solution u = J^T (J J^T + lambda^2 I)^-1 v_d (Wampler; Nakamura and Hanafusa): the
exact least-squares one far from singularities, bounded near them. On a redundant arm (n > m) the
motion that leaves p unchanged is used to hold the joints near the start pose q_rest:
u += (I - J^+ J) k_null (q_rest - q), J^+ the same damped pseudo-inverse, so the elbow does not
drift over a run (and the schedulers, which see only u and J, are unchanged). The square case keeps
the exact solve, so the paper's results do not move.

The square case runs compiled (master/_claw.c: the same operations in the same order, to the bit;
tests/test_compiled_kernels.py); `reference` is the Python computation it is tested against, and the
path for everything else (J not square, a coordinate the line moves twice).

Sign of eq. 15: the tool presses down on a surface below it and F is the (positive) contact force,
so more force needs motion in -z; the paper writes the law for the velocity into the surface.
The joint velocity vector is scaled down as a whole if any joint would exceed its limit, which keeps
the commanded task-space direction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import eigenpy
import numpy as np

from hil.arm.kinematics import ArmModel, wrap_angle
from master._claw import Law
from master.tasks import Task


@dataclass(frozen=True)
class Gains:
    a: float = 5.0  # 1/s, eq. 12
    kp: float = 0.002  # (m/s)/N, eq. 15
    ki: float = 0.01  # (m/s)/(N s), eq. 15
    integral_limit: float = 50.0  # N s, anti-windup bound on the force error integral
    damping: float = 0.01  # lambda of the damped least-squares inverse (J not square)
    null_gain: float = 1.0  # 1/s, pull of the redundant motion toward the start pose (n > m)


class ControlLaw:
    def __init__(self, arm: ArmModel, task: Task, gains: Gains, max_velocity: np.ndarray,
                 q_rest: np.ndarray | None = None) -> None:
        self.arm = arm
        self.task = task
        self.gains = gains
        self.max_velocity = np.asarray(max_velocity, dtype=float)
        self._max_velocity = self.max_velocity.tolist() if self.max_velocity.ndim == 1 else []
        self.q_rest = None if q_rest is None else np.asarray(q_rest, dtype=float)
        self.square = arm.m == arm.n
        self.last_error = 0.0  # |p_d - p| of the last call, z left out in the force task (for logs)
        self._compiled = self._compiled_law()

    def _compiled_law(self) -> Law | None:
        """master/_claw.c for this law, where it computes what `reference` does: J square and at most
        16 x 16 (Eigen's LU is blocked above), one velocity limit per joint, every coordinate the line
        moves named once."""
        task, arm = self.task, self.arm
        if not (self.square and arm.n <= 16 and len(self._max_velocity) == arm.n and len(task.start) == arm.m
                and len(set(task.line_axes)) == len(task.line_axes)):
            return None
        axes_inside = all(0 <= k < arm.m for k in task.line_axes) and (
            not task.osc_amplitude or 0 <= task.osc_axis < arm.m) and (not task.is_force or arm.m >= 3)
        angles = range(arm.m)[arm.angles]
        if angles.step != 1 or not axes_inside:  # (the reference raises IndexError at its first call)
            return None
        return Law(task._start, list(task.line_axes), task.line_length, task.line_time, task.osc_amplitude,
                   task.osc_omega, task.osc_axis, task.is_force, task.force_target,
                   (angles.start, angles.stop) if len(angles) else (0, 0),
                   (self.gains.a, self.gains.kp, self.gains.ki), self._max_velocity)

    def desired_task_velocity(self, t: float, p: np.ndarray, force: float, integral: float) -> np.ndarray:
        """v_d of eq. 12 (with eq. 15 in z for the force task). On Python floats: it runs at every
        bus slot, and on 3- to 7-vectors numpy's per-call cost is larger than the arithmetic; the
        operations are numpy's elementwise ones, in the same order (float % is numpy's remainder)."""
        if type(p) is not np.ndarray or p.ndim != 1 or len(p) != len(self.task.start):
            return self._desired_task_velocity_numpy(t, p, force, integral)
        p_d, dp_d = self.task.reference(t)
        err = [a - b for a, b in zip(p_d.tolist(), p.tolist())]
        for k in range(len(err))[self.arm.angles]:
            err[k] = (err[k] + math.pi) % (2 * math.pi) - math.pi  # wrap_angle
        a = self.gains.a
        v_d = [a * e + d for e, d in zip(err, dp_d.tolist())]
        is_force = self.task.is_force
        if is_force:
            err[2] = 0.0
        e = np.array(err)
        self.last_error = float(np.sqrt(e @ e))
        if is_force:
            f_err = self.task.force_target - force
            v_d[2] = -(self.gains.kp * f_err + self.gains.ki * integral)
        return np.array(v_d)

    def _desired_task_velocity_numpy(self, t: float, p: np.ndarray, force: float, integral: float) -> np.ndarray:
        p_d, dp_d = self.task.reference(t)
        err = p_d - p
        angles = self.arm.angles
        err[angles] = wrap_angle(err[angles])
        v_d = self.gains.a * err + dp_d
        if self.task.is_force:
            err[2] = 0.0
        self.last_error = float(np.sqrt(err @ err))
        if self.task.is_force:
            f_err = self.task.force_target - force
            v_d[2] = -(self.gains.kp * f_err + self.gains.ki * integral)
        return v_d

    def __call__(self, t: float, q: np.ndarray, force: float = 0.0,
                 integral: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(u, J): joint velocity command and the Jacobian it was computed with."""
        compiled = self._compiled
        if compiled is None:
            return self.reference(t, q, force, integral)
        p, jac = self.arm.jacobian(q)
        u = np.empty(self.arm.n)
        self.last_error = compiled.command(float(t), p, jac, float(force), float(integral), u)
        return u, jac

    def reference(self, t: float, q: np.ndarray, force: float = 0.0,
                  integral: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """`__call__` in Python (numpy, Eigen's LU through eigenpy)."""
        p, jac = self.arm.jacobian(q)
        v_d = self.desired_task_velocity(t, p, force, integral)
        if self.square:
            # LU with partial pivoting (Eigen's, as LAPACK's gesv; a third of numpy.linalg.solve's call
            # cost): a singular J gives a non-finite u, which the master turns into a stop with a fault
            u = eigenpy.PartialPivLU(jac).solve(v_d)
            if u.ndim != 1:  # eigenpy gives a 1x1 system's solution as a matrix
                u = u.reshape(-1)
        else:
            u = self.damped_least_squares(q, jac, v_d)
        ratios = [abs(x) / m for x, m in zip(u.tolist(), self._max_velocity)] if len(u) == len(self._max_velocity) \
            else None
        # numpy's max, on floats (a NaN, from a singular J, propagates as numpy's does)
        ratio = (np.abs(u) / self.max_velocity).max() if ratios is None or any(r != r for r in ratios) \
            else max(ratios)
        if ratio > 1.0:
            u = u / ratio
        return u, jac

    def damped_least_squares(self, q: np.ndarray, jac: np.ndarray, v_d: np.ndarray) -> np.ndarray:
        """u = J^+ v_d with J^+ = J^T (J J^T + lambda^2 I)^-1, plus the null-space pull toward q_rest
        on a redundant arm (see the module's doc)."""
        damped = jac @ jac.T
        damped[np.diag_indices_from(damped)] += self.gains.damping ** 2
        if not (self.arm.n > self.arm.m and self.q_rest is not None and self.gains.null_gain):
            return jac.T @ np.linalg.solve(damped, v_d)
        pinv = jac.T @ np.linalg.inv(damped)  # J^+ twice: for v_d and for the null-space projector
        pull = self.gains.null_gain * (self.q_rest - np.asarray(q))
        return pinv @ v_d + pull - pinv @ (jac @ pull)
