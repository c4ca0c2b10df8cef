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
`task_many` evaluates p for many configurations at once (the simulator's truth samples, after a
run): the same joint chain, read from the Pinocchio model, in vectorised numpy.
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
        self._chain = self._revolute_chain()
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
        self._r_ref_t = np.ascontiguousarray(self.r_ref.T)
        self.lower = np.array(self.model.lowerPositionLimit)
        self.upper = np.array(self.model.upperPositionLimit)
        self.velocity_limit = np.array(self.model.velocityLimit)

    # -- forward kinematics ------------------------------------------------------------------
    def _revolute_chain(self) -> list[tuple[int, int, np.ndarray, np.ndarray, np.ndarray]]:
        """(parent joint, q index, placement rotation, placement translation, unit axis) per joint,
        for the batched forward kinematics; the axis is the joint's motion subspace."""
        model, data = self.model, self.data
        pin.forwardKinematics(model, data, pin.neutral(model))
        chain = []
        for j in range(1, model.njoints):
            s = np.asarray(data.joints[j].S).ravel()
            if np.linalg.norm(s[:3]) > 1e-12 or abs(np.linalg.norm(s[3:]) - 1.0) > 1e-12:
                raise KinematicsError(f"{self.urdf}: joint {model.names[j]} is not a revolute joint")
            placement = model.jointPlacements[j]
            chain.append((model.parents[j], model.joints[j].idx_q, placement.rotation.copy(),
                          placement.translation.copy(), s[3:].copy()))
        return chain

    def _placements_many(self, qs: np.ndarray) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """World placements (rotations (N, 3, 3), translations (N, 3)) of the tool, shoulder, elbow
        and wrist frames for N configurations at once, by the same chain Pinocchio walks."""
        count = len(qs)
        rot = {0: np.broadcast_to(np.eye(3), (count, 3, 3))}
        pos = {0: np.zeros((count, 3))}
        for j, (parent, iq, r_place, t_place, axis) in enumerate(self._chain, start=1):
            k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
            angle = qs[:, iq][:, None, None]
            r_joint = np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)  # Rodrigues
            pos[j] = pos[parent] + rot[parent] @ t_place
            rot[j] = rot[parent] @ r_place @ r_joint
        out = {}
        for fid in (self._tool, self._shoulder, self._elbow, self._wrist):
            frame = self.model.frames[fid]
            parent = frame.parentJoint
            out[fid] = (rot[parent] @ frame.placement.rotation,
                        pos[parent] + rot[parent] @ frame.placement.translation)
        return out

    def task_many(self, qs: np.ndarray) -> np.ndarray:
        """p(q) for N configurations, (N, 7) to (N, 7): the same map as `task`, vectorised (the
        simulator's truth samples are computed this way after the run)."""
        qs = np.asarray(qs, dtype=float).reshape(-1, 7)
        frames = self._placements_many(qs)
        r_tool, p_tool = frames[self._tool]
        r = self._r_ref_t @ r_tool
        alpha = np.arctan2(r[:, 2, 1], r[:, 2, 2])
        beta = np.arctan2(-r[:, 2, 0], np.hypot(r[:, 2, 1], r[:, 2, 2]))
        gamma = np.arctan2(r[:, 1, 0], r[:, 0, 0])
        s, e, w = (frames[f][1] for f in (self._shoulder, self._elbow, self._wrist))
        d = w - s
        n = d / np.linalg.norm(d, axis=1, keepdims=True)
        ev = e - s
        ref = self.elbow_ref
        x = ev @ ref - (n @ ref) * np.einsum("ij,ij->i", ev, n)
        y = np.einsum("ij,ij->i", n, np.cross(ref, ev))
        return np.column_stack([p_tool, alpha, beta, gamma, np.arctan2(y, x)])

    def _fk(self, q: np.ndarray) -> None:
        pin.framesForwardKinematics(self.model, self.data, q)

    def tool_position(self, q: np.ndarray) -> np.ndarray:
        pin.forwardKinematics(self.model, self.data, q)
        return pin.updateFramePlacement(self.model, self.data, self._tool).translation.copy()

    def _task_from_data(self, phi: float | None = None) -> list[float]:
        """p(q) from the frame placements in `self.data`, as 7 floats (`phi` if already computed).

        Plain float arithmetic throughout: this runs at every bus slot, and on 3-vectors numpy's
        per-call cost is larger than the arithmetic."""
        o = self.data.oMf
        tool = o[self._tool]
        x, y, z = tool.translation.tolist()
        (r00, _, _), (r10, _, _), (r20, r21, r22) = (self._r_ref_t @ tool.rotation).tolist()
        alpha = math.atan2(r21, r22)
        beta = math.atan2(-r20, math.hypot(r21, r22))
        gamma = math.atan2(r10, r00)
        if phi is None:
            phi = self._elbow_terms()[0]
        return [x, y, z, alpha, beta, gamma, phi]

    def _elbow_terms(self) -> tuple:
        """phi and what its derivative needs, (phi, x, y, n, ev, c, |d|, r.n, ev.n) with
        phi = atan2(y, x), from the frame placements in `self.data`.

        With the shoulder s, elbow e, wrist w, the unit axis n = d / |d|, d = w - s, ev = e - s and
        the reference direction r: the projections on the circle's plane give
        x = r_p . e_p = r . ev - (r . n)(ev . n) and y = n . (r_p x e_p) = n . (r x ev)."""
        o = self.data.oMf
        sx, sy, sz = o[self._shoulder].translation.tolist()
        ex, ey, ez = o[self._elbow].translation.tolist()
        wx, wy, wz = o[self._wrist].translation.tolist()
        dx, dy, dz = wx - sx, wy - sy, wz - sz
        nd = math.sqrt(dx * dx + dy * dy + dz * dz)
        n = (dx / nd, dy / nd, dz / nd)
        ev = (ex - sx, ey - sy, ez - sz)
        rx, ry, rz = self._elbow_ref_tuple
        c = (ry * ev[2] - rz * ev[1], rz * ev[0] - rx * ev[2], rx * ev[1] - ry * ev[0])  # r x ev
        rn = rx * n[0] + ry * n[1] + rz * n[2]
        en = ev[0] * n[0] + ev[1] * n[1] + ev[2] * n[2]
        x = rx * ev[0] + ry * ev[1] + rz * ev[2] - rn * en
        y = n[0] * c[0] + n[1] * c[1] + n[2] * c[2]
        return math.atan2(y, x), x, y, n, ev, c, nd, rn, en

    def task(self, q: np.ndarray) -> np.ndarray:
        """The 7 task coordinates p(q)."""
        self._fk(q)
        return np.array(self._task_from_data())

    def jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(p(q), J(q)) with J = dp/dq, 7x7."""
        model, data = self.model, self.data
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        elbow = self._elbow_terms()
        p = self._task_from_data(elbow[0])
        lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        j_tool = pin.getFrameJacobian(model, data, self._tool, lwa)
        jac = np.empty((7, 7))
        jac[0:3] = j_tool[0:3]
        # Euler rates: (alpha, beta, gamma)_dot = E^-1 R_ref^T omega
        jac[3:6] = (euler_rate_inverse(p[3:6]) @ self._r_ref_t) @ j_tool[3:6]
        jac[6] = self._elbow_jacobian(
            elbow,
            pin.getFrameJacobian(model, data, self._shoulder, lwa)[0:3],
            pin.getFrameJacobian(model, data, self._elbow, lwa)[0:3],
            pin.getFrameJacobian(model, data, self._wrist, lwa)[0:3])
        return np.array(p), jac

    def _elbow_jacobian(self, elbow: tuple, js, je, jw) -> np.ndarray:
        """d(phi)/dq from the `_elbow_terms`, with js, je, jw the 3x7 position Jacobians of shoulder,
        elbow and wrist.

        phi = atan2(y, x) gives d phi = (x dy - y dx) / (x^2 + y^2), with the gradients
        dx/d ev = r - (r.n) n, dy/d ev = n x r, dx/dn = -(ev.n) r - (r.n) ev, dy/dn = r x ev;
        n = d / |d| passes the part of the n-gradient normal to n, over |d|, to d = w - s."""
        _, x, y, n, ev, c, nd, rn, en = elbow
        rx, ry, rz = self._elbow_ref_tuple
        n0, n1, n2 = n
        k = 1.0 / (x * x + y * y)
        # gradient with respect to ev = e - s
        ge = ((x * (n1 * rz - n2 * ry) - y * (rx - rn * n0)) * k,
              (x * (n2 * rx - n0 * rz) - y * (ry - rn * n1)) * k,
              (x * (n0 * ry - n1 * rx) - y * (rz - rn * n2)) * k)
        # gradient with respect to n, then to d = w - s
        gn = [(x * c[i] + y * (en * r + rn * ev[i])) * k for i, r in enumerate((rx, ry, rz))]
        gnn = gn[0] * n0 + gn[1] * n1 + gn[2] * n2
        gd = ((gn[0] - gnn * n0) / nd, (gn[1] - gnn * n1) / nd, (gn[2] - gnn * n2) / nd)
        g = np.array([ge, gd, (-ge[0] - gd[0], -ge[1] - gd[1], -ge[2] - gd[2])])  # for e, w, s
        return (g[0] @ je) + (g[1] @ jw) + (g[2] @ js)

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
