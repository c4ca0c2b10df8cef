"""Arm kinematics: the paper's 7-D task coordinates p(theta) and their Jacobian, with Pinocchio.

p = (x, y, z, alpha, beta, gamma, phi):
- x, y, z: the tool frame's origin in the base frame;
- alpha, beta, gamma: ZYX Euler angles of the tool orientation relative to a reference orientation
  R_ref, i.e. R_ref^T R = Rz(gamma) Ry(beta) Rx(alpha). Relative angles keep the working range far
  from the Euler singularity (beta = +-90 deg) and from the +-pi wrap;
- phi: the elbow angle, the angle of the elbow point on the circle around the shoulder-wrist axis,
  measured from the projection of a reference direction onto that circle's plane, positive about
  the shoulder-to-wrist axis.

The Jacobian is analytic: Pinocchio's frame Jacobians (LOCAL_WORLD_ALIGNED) for positions and the
angular velocity, the Euler-rate map for the angles, and the chain rule through atan2 for phi.
Any URDF with 7 revolute joints loads the same way; name its tool, shoulder, elbow and wrist frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin


class KinematicsError(ValueError):
    pass


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    return pin.rpy.rpyToMatrix(roll, pitch, yaw)


def zyx_angles(rot: np.ndarray) -> np.ndarray:
    """(alpha, beta, gamma) with rot = Rz(gamma) Ry(beta) Rx(alpha)."""
    beta = math.atan2(-rot[2, 0], math.hypot(rot[2, 1], rot[2, 2]))
    alpha = math.atan2(rot[2, 1], rot[2, 2])
    gamma = math.atan2(rot[1, 0], rot[0, 0])
    return np.array([alpha, beta, gamma])


def euler_rate_inverse(angles: np.ndarray) -> np.ndarray:
    """E^-1: (alpha_dot, beta_dot, gamma_dot) = E^-1 @ omega (singular at beta = +-pi/2)."""
    _, beta, gamma = angles
    cb, sb, cg, sg = math.cos(beta), math.sin(beta), math.cos(gamma), math.sin(gamma)
    return np.array([[cg / cb, sg / cb, 0.0], [-sg, cg, 0.0], [cg * sb / cb, sg * sb / cb, 1.0]])


def euler_rate_matrix(angles: np.ndarray) -> np.ndarray:
    """E with omega = E @ (alpha_dot, beta_dot, gamma_dot) for R = Rz(gamma) Ry(beta) Rx(alpha)."""
    _, beta, gamma = angles
    cb, sb, cg, sg = math.cos(beta), math.sin(beta), math.cos(gamma), math.sin(gamma)
    return np.array([[cg * cb, -sg, 0.0], [sg * cb, cg, 0.0], [-sb, 0.0, 1.0]])


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product along the last axis of 3-vectors (broadcasting); faster than np.cross here."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


def wrap_angle(x):
    """Wrap to (-pi, pi]."""
    return (np.asarray(x) + math.pi) % (2 * math.pi) - math.pi


@dataclass
class ArmModel:
    """A 7-revolute-joint arm loaded from a URDF, with the paper's task coordinates."""

    urdf: Path
    tool_frame: str = "tool"
    shoulder_frame: str = "link1"
    elbow_frame: str = "link4"
    wrist_frame: str = "link5"
    orientation_reference_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    elbow_reference: tuple[float, float, float] = (0.0, 0.0, -1.0)
    n: int = field(init=False)

    def __post_init__(self) -> None:
        try:
            self.model = pin.buildModelFromUrdf(str(self.urdf))
        except (RuntimeError, ValueError) as exc:
            raise KinematicsError(f"{self.urdf}: cannot load URDF: {exc}") from exc
        if self.model.nq != 7 or self.model.nv != 7:
            raise KinematicsError(f"{self.urdf}: expected 7 revolute joints, found nq={self.model.nq}")
        for j in range(1, self.model.njoints):
            if self.model.joints[j].nq != 1:
                raise KinematicsError(f"{self.urdf}: joint {self.model.names[j]} is not revolute")
        self.data = self.model.createData()
        self.n = 7
        ids = {}
        for role in ("tool", "shoulder", "elbow", "wrist"):
            name = getattr(self, f"{role}_frame")
            if not self.model.existFrame(name):
                raise KinematicsError(f"{self.urdf}: no frame named {name!r} (the {role} frame)")
            ids[role] = self.model.getFrameId(name)
        self._tool, self._shoulder, self._elbow, self._wrist = (
            ids["tool"], ids["shoulder"], ids["elbow"], ids["wrist"])
        self.r_ref = rpy_matrix(*self.orientation_reference_rpy)
        self.elbow_ref = np.asarray(self.elbow_reference, dtype=float)
        self._elbow_ref_tuple = tuple(float(x) for x in self.elbow_ref)
        self.lower = np.array(self.model.lowerPositionLimit)
        self.upper = np.array(self.model.upperPositionLimit)
        self.velocity_limit = np.array(self.model.velocityLimit)

    # -- forward kinematics ------------------------------------------------------------------
    def _fk(self, q: np.ndarray) -> None:
        pin.framesForwardKinematics(self.model, self.data, q)

    def tool_position(self, q: np.ndarray) -> np.ndarray:
        pin.forwardKinematics(self.model, self.data, q)
        return pin.updateFramePlacement(self.model, self.data, self._tool).translation.copy()

    def _elbow_angle(self, s, e, w) -> float:
        """phi from the shoulder, elbow and wrist points, in plain float arithmetic (it runs at every
        truth sample and slot; numpy's per-call cost dominates on 3-vectors)."""
        sx, sy, sz = float(s[0]), float(s[1]), float(s[2])
        dx, dy, dz = float(w[0]) - sx, float(w[1]) - sy, float(w[2]) - sz
        inv = 1.0 / math.sqrt(dx * dx + dy * dy + dz * dz)
        nx, ny, nz = dx * inv, dy * inv, dz * inv
        ex, ey, ez = float(e[0]) - sx, float(e[1]) - sy, float(e[2]) - sz
        en = ex * nx + ey * ny + ez * nz
        ex, ey, ez = ex - en * nx, ey - en * ny, ez - en * nz  # elbow, projected on the circle's plane
        rx, ry, rz = self._elbow_ref_tuple
        rn = rx * nx + ry * ny + rz * nz
        rx, ry, rz = rx - rn * nx, ry - rn * ny, rz - rn * nz  # reference, projected
        cx, cy, cz = ry * ez - rz * ey, rz * ex - rx * ez, rx * ey - ry * ex
        return math.atan2(nx * cx + ny * cy + nz * cz, rx * ex + ry * ey + rz * ez)

    def task(self, q: np.ndarray) -> np.ndarray:
        """The 7 task coordinates p(q)."""
        self._fk(q)
        return self._task_from_data()

    def _task_from_data(self) -> np.ndarray:
        o = self.data.oMf
        tool = o[self._tool]
        angles = zyx_angles(self.r_ref.T @ tool.rotation)
        phi = self._elbow_angle(o[self._shoulder].translation, o[self._elbow].translation,
                                o[self._wrist].translation)
        return np.concatenate([tool.translation, angles, [phi]])

    def jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(p(q), J(q)) with J = dp/dq, 7x7."""
        model, data = self.model, self.data
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        p = self._task_from_data()
        lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        j_tool = pin.getFrameJacobian(model, data, self._tool, lwa)
        jac = np.empty((7, 7))
        jac[0:3] = j_tool[0:3]
        omega_ref = self.r_ref.T @ j_tool[3:6]
        jac[3:6] = euler_rate_inverse(p[3:6]) @ omega_ref
        jac[6] = self._elbow_jacobian(
            pin.getFrameJacobian(model, data, self._shoulder, lwa)[0:3],
            pin.getFrameJacobian(model, data, self._elbow, lwa)[0:3],
            pin.getFrameJacobian(model, data, self._wrist, lwa)[0:3])
        return p, jac

    def _elbow_jacobian(self, js, je, jw) -> np.ndarray:
        """d(phi)/dq by the chain rule through phi = atan2(y, x).

        Vectors are 3-vectors, their derivatives 3x7 (one column per joint)."""
        o = self.data.oMf
        s, e, w = (o[self._shoulder].translation, o[self._elbow].translation, o[self._wrist].translation)
        r = self.elbow_ref
        d, dd = w - s, jw - js
        nd = np.linalg.norm(d)
        n = d / nd
        dn = (dd - np.outer(n, n @ dd)) / nd
        ev, dev = e - s, je - js
        en = ev @ n
        den = n @ dev + ev @ dn
        e_p = ev - en * n
        de_p = dev - np.outer(n, den) - en * dn
        rn = r @ n
        r_p = r - rn * n
        dr_p = -np.outer(n, r @ dn) - rn * dn
        x = r_p @ e_p
        dx = e_p @ dr_p + r_p @ de_p
        c = cross(r_p, e_p)
        y = n @ c
        dc = cross(dr_p.T, e_p) + cross(r_p, de_p.T)  # 7x3
        dy = c @ dn + dc @ n
        return (x * dy - y * dx) / (x * x + y * y)

    # -- inverse kinematics (for start configurations) ----------------------------------------
    def inverse(self, p_target: np.ndarray, q_seed: np.ndarray, tol: float = 1e-10,
                max_iter: int = 200) -> np.ndarray:
        """Joint configuration reaching p_target, by damped Newton steps from q_seed."""
        q = np.array(q_seed, dtype=float)
        for _ in range(max_iter):
            p, jac = self.jacobian(q)
            err = np.asarray(p_target, dtype=float) - p
            err[3:7] = wrap_angle(err[3:7])
            if np.max(np.abs(err)) < tol:
                return q
            q = q + np.linalg.lstsq(jac, err, rcond=None)[0]
        raise KinematicsError(f"inverse kinematics did not converge to {p_target} from {q_seed}")
