"""Control laws of the paper: free motion (eq. 12) and hybrid force control in z (eq. 15).

    v_d = a (p_d - p) + dp_d/dt                     (eq. 12, W = I)
    v_dz = -(k_P F_e + k_I integral F_e),  F_e = F_d - F   (eq. 15, force task)
    u = J(theta)^-1 v_d

Sign of eq. 15: the tool presses down on a surface below it and F is the (positive) contact force,
so more force needs motion in -z; the paper writes the law for the velocity into the surface.
The joint velocity vector is scaled down as a whole if any joint would exceed its limit, which keeps
the commanded task-space direction.
"""

from __future__ import annotations

from dataclasses import dataclass

import eigenpy
import numpy as np

from hil.kinematics import ArmModel, wrap_angle
from master.tasks import Task


@dataclass(frozen=True)
class Gains:
    a: float = 5.0  # 1/s, eq. 12
    kp: float = 0.002  # (m/s)/N, eq. 15
    ki: float = 0.01  # (m/s)/(N s), eq. 15
    integral_limit: float = 50.0  # N s, anti-windup bound on the force error integral


class ControlLaw:
    def __init__(self, arm: ArmModel, task: Task, gains: Gains, max_velocity: np.ndarray) -> None:
        self.arm = arm
        self.task = task
        self.gains = gains
        self.max_velocity = np.asarray(max_velocity, dtype=float)
        self.last_error = 0.0  # |p_d - p| of the last call, z left out in the force task (for logs)

    def desired_task_velocity(self, t: float, p: np.ndarray, force: float, integral: float) -> np.ndarray:
        p_d, dp_d = self.task.reference(t)
        err = p_d - p
        err[3:7] = wrap_angle(err[3:7])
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
        p, jac = self.arm.jacobian(q)
        # LU with partial pivoting (Eigen's, as LAPACK's gesv; a third of numpy.linalg.solve's call
        # cost): a singular J gives a non-finite u, which the master turns into a stop with a fault
        u = eigenpy.PartialPivLU(jac).solve(self.desired_task_velocity(t, p, force, integral))
        ratio = (np.abs(u) / self.max_velocity).max()
        if ratio > 1.0:
            u = u / ratio
        return u, jac
