"""Arm kinematics: task coordinates p(theta) of a serial arm from a URDF, and their Jacobian, with Pinocchio.

The arm is the chain of joints from the URDF's root to the tool frame. Its actuated joints (n of
them, 1..32) are the movable joints on that chain, or the ones a scenario names; every other joint
(a gripper's fingers, a joint off the chain) is locked at a fixed value, so the model Pinocchio
computes on has exactly the n actuated joints, in chain order from the base. Revolute, continuous
(read as revolute without limits) and prismatic joints.

Task spaces (`SPACES`), the scenario's `task.space`:
- ``pose+elbow`` (the paper's 7-D p = x, y, z, alpha, beta, gamma, phi; n >= 7):
  - x, y, z: the tool frame's origin in the base frame;
  - alpha, beta, gamma: ZYX Euler angles of the tool orientation relative to a reference orientation
    R_ref, i.e. R_ref^T R = Rz(gamma) Ry(beta) Rx(alpha). Relative angles keep the working range far
    from the Euler singularity (beta = +-90 deg) and from the +-pi wrap;
  - phi: the elbow angle, the angle of the elbow point on the circle around the shoulder-wrist axis,
    measured from the projection of a reference direction onto that circle's plane, positive about
    the shoulder-to-wrist axis (needs the shoulder, elbow and wrist frames);
- ``pose`` (6-D: x, y, z, alpha, beta, gamma), ``position`` (3-D: x, y, z);
- ``joint`` (n-D: p = theta, J = I).

The Jacobian is analytic: Pinocchio's frame Jacobians (LOCAL_WORLD_ALIGNED) for positions and the
angular velocity, the Euler-rate map for the angles, and the chain rule through atan2 for phi.
`jacobian` computes it in one compiled call (hil/arm/_cchain.c: the same operations, from the
Pinocchio model's joint placements) wherever every joint turns or slides along an axis of its frame;
`jacobian_reference` is the Pinocchio computation it is tested against, and the fallback.
`task_many` evaluates p for many configurations at once (the simulator's truth samples, after a
run): the same joint chain, read from the Pinocchio model, in vectorised numpy.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from hil.arm._cchain import Chain

MAX_JOINTS = 32
UNBOUNDED = 1e9  # a continuous joint is given these limits (rad) when read as revolute: no limit


class KinematicsError(ValueError):
    """An arm that cannot be built; `key` is the scenario key it comes from."""

    def __init__(self, message: str, key: str = "arm.urdf") -> None:
        super().__init__(message)
        self.key = key


class TaskSpace(NamedTuple):
    name: str
    dim: int | None  # None: one coordinate per joint
    angles: slice  # the coordinates that are angles (wrapped to (-pi, pi] in errors)
    coordinates: tuple[str, ...]  # names (joint space: q1..qn)


SPACES = {
    "pose+elbow": TaskSpace("pose+elbow", 7, slice(3, 7), ("x", "y", "z", "alpha", "beta", "gamma", "phi")),
    "pose": TaskSpace("pose", 6, slice(3, 6), ("x", "y", "z", "alpha", "beta", "gamma")),
    "position": TaskSpace("position", 3, slice(0, 0), ("x", "y", "z")),
    "joint": TaskSpace("joint", None, slice(0, 0), ()),
}


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    return pin.rpy.rpyToMatrix(roll, pitch, yaw)


def euler_rate_inverse(angles: np.ndarray | Sequence[float]) -> np.ndarray:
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


def _times_constant(stack: np.ndarray, m: np.ndarray) -> np.ndarray:
    """`stack @ m` for a stack of 3 x 3 matrices (N, 3, 3) and one matrix (3, 3) or vector (3,), as one
    product of the (3N, 3) rows instead of N small ones (a third of the truth samples' time)."""
    return (stack.reshape(-1, 3) @ m).reshape(stack.shape[:-1] + m.shape[1:])


_MERGES: list[bool] = []


def _stack_merges_exactly() -> bool:
    """Whether `_times_constant` gives `stack @ m`'s numbers to the bit here (numpy's BLAS rounds a
    product the same whatever the number of rows: checked once per process on random stacks of
    several sizes; where it does not, the N small products are kept)."""
    if not _MERGES:
        rng = np.random.default_rng(20261215)
        ok = True
        for count in (1, 3, 7, 64, 1000, 5001, 20011):
            stack = rng.normal(size=(count, 3, 3)) * rng.uniform(0.1, 10.0, size=(count, 1, 1))
            matrix = rng.normal(size=(3, 3))
            for m in (matrix, np.asfortranarray(matrix), rng.normal(size=3), np.eye(3)):  # (Pinocchio's: column order)
                ok = ok and np.array_equal(stack @ m, _times_constant(stack, m))
            eye = np.broadcast_to(np.eye(3), (count, 3, 3))
            ok = ok and np.array_equal(eye @ m, _times_constant(eye, m))
        _MERGES.append(ok)
    return _MERGES[0]


def read_urdf(path: Path) -> pin.Model:
    """The URDF's whole kinematic tree as a Pinocchio model; continuous joints are read as revolute
    joints without limits, so that every 1-DoF joint has one coordinate (Pinocchio gives a
    continuous joint two: cos and sin)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
        root = ET.fromstring(text)
    except (OSError, UnicodeDecodeError, ET.ParseError) as exc:
        raise KinematicsError(f"{path}: cannot read URDF: {exc}") from exc
    if root.tag != "robot":
        raise KinematicsError(f"{path}: not a URDF (the root element is <{root.tag}>, not <robot>)")
    continuous = [j for j in root.findall("joint") if j.get("type") == "continuous"]
    for joint in continuous:
        joint.set("type", "revolute")
        limit = joint.find("limit")
        if limit is None:
            limit = ET.SubElement(joint, "limit", effort="0", velocity="0")
        limit.set("lower", repr(-UNBOUNDED))
        limit.set("upper", repr(UNBOUNDED))
    try:
        if continuous:
            return pin.buildModelFromXML(ET.tostring(root, encoding="unicode"))
        return pin.buildModelFromUrdf(str(path))
    except (RuntimeError, ValueError) as exc:
        raise KinematicsError(f"{path}: cannot load URDF: {exc}") from exc


def chain_to(model: pin.Model, frame_id: int) -> list[int]:
    """Joint ids from the root to the frame, in order."""
    ids = []
    j = model.frames[frame_id].parentJoint
    while j > 0:
        ids.append(j)
        j = model.parents[j]
    return ids[::-1]


def leaf_frames(model: pin.Model) -> list[str]:
    """Names of the body frames on joints no other joint hangs from (the ends of the tree's chains)."""
    has_children = {model.parents[j] for j in range(1, model.njoints)}
    return [fr.name for fr in model.frames if fr.type == pin.FrameType.BODY and fr.parentJoint not in has_children]


TOOL_NAMES = ("tcp", "tool", "end_effector", "flange", "ee")  # preferred where a link's fixed children branch


def frame_id(model: pin.Model, name: str) -> int:
    """The frame of that name, its link's (BODY) frame where a joint has the same name."""
    if model.existFrame(name, pin.FrameType.BODY):
        return model.getFrameId(name, pin.FrameType.BODY)
    return model.getFrameId(name)


def default_tool_frame(model: pin.Model, locked=()) -> str:
    """The chain's last link. From the root, follow the one movable child joint (locked joints left
    out) until there is none or several (a gripper's fingers); on that joint's body, follow the one
    child link fixed to it, and where several are, the one named like a tool (`TOOL_NAMES`).
    KinematicsError where the tree branches before any movable joint (two arms: name the tool)."""
    children: dict[int, list[int]] = {}
    for j in range(1, model.njoints):
        if model.names[j] not in locked:
            children.setdefault(model.parents[j], []).append(j)
    j = 0
    while len(children.get(j, [])) == 1:
        j = children[j][0]
    if j == 0:
        raise KinematicsError("the URDF's tree branches before its first movable joint: name the tool frame "
                              f"(ends of its chains: {', '.join(leaf_frames(model))})", key="arm.tool_frame")
    bodies = [f for f in range(model.nframes)
              if model.frames[f].type == pin.FrameType.BODY and model.frames[f].parentJoint == j]
    # a fixed link's frame hangs from its fixed joint's frame, which hangs from the parent link's
    link_of = {f: model.frames[model.frames[f].parentFrame].parentFrame for f in bodies}
    current = next(f for f in bodies if link_of[f] not in bodies or link_of[f] == f)
    while True:
        kids = [f for f in bodies if link_of[f] == current and f != current]
        if len(kids) > 1:
            named = [next((f for f in kids if word in model.frames[f].name.lower()), None) for word in TOOL_NAMES]
            kids = [next(f for f in named if f is not None)] if any(f is not None for f in named) else []
        if len(kids) != 1:
            return model.frames[current].name
        current = kids[0]


def reduce_to_chain(model: pin.Model, tool_frame: str, joints=(), locked=None) -> pin.Model:
    """The model with only the actuated joints movable: `joints` (names, base to tool) or every
    movable joint on the chain from the root to `tool_frame`; every other joint is locked at its
    value in `locked` (name -> value), else at 0 (or the nearest limit to 0)."""
    locked = dict(locked or {})
    names = list(model.names)
    chain = chain_to(model, frame_id(model, tool_frame))
    for name in locked:
        if not model.existJointName(name):
            raise KinematicsError(f"no joint named {name!r} in the URDF", key=f"arm.locked.{name}")
    if joints:
        for name in joints:
            if not model.existJointName(name):
                raise KinematicsError(f"no joint named {name!r} in the URDF (on the chain to {tool_frame!r}: "
                                      f"{', '.join(names[j] for j in chain) or 'none'})", key="arm.joints")
            if name in locked:
                raise KinematicsError(f"joint {name!r} is both actuated (arm.joints) and locked (arm.locked)",
                                      key="arm.joints")
        actuated = [model.getJointId(name) for name in joints]
        off = [names[j] for j in actuated if j not in chain]
        if off:
            raise KinematicsError(f"{', '.join(off)}: not on the chain from the root to the tool frame "
                                  f"{tool_frame!r} (it has: {', '.join(names[j] for j in chain)})", key="arm.joints")
        if actuated != sorted(actuated, key=chain.index) or len(set(actuated)) != len(actuated):
            raise KinematicsError("list each actuated joint once, from the base to the tool: "
                                  f"{', '.join(names[j] for j in chain if j in actuated)}", key="arm.joints")
    else:
        actuated = [j for j in chain if model.joints[j].nv > 0 and names[j] not in locked]
    for j in actuated:
        jm = model.joints[j]
        if jm.nq != 1 or jm.nv != 1:
            raise KinematicsError(f"joint {names[j]!r} is a {jm.shortname()}: only revolute, continuous and "
                                  "prismatic joints can be actuated; lock it (arm.locked) or name the actuated "
                                  "joints (arm.joints)", key="arm.joints")
    if not actuated:
        raise KinematicsError(f"no movable joint on the chain from the root to {tool_frame!r}", key="arm.tool_frame")
    to_lock = [j for j in range(1, model.njoints) if j not in actuated]
    if not to_lock:
        return model
    q_ref = pin.neutral(model)
    for j in to_lock:
        jm, name = model.joints[j], names[j]
        if jm.nq != 1:
            if name in locked:
                raise KinematicsError(f"a {jm.shortname()} cannot be locked at one value (it is locked at its "
                                      "neutral configuration when left out)", key=f"arm.locked.{name}")
            continue
        lo, hi = model.lowerPositionLimit[jm.idx_q], model.upperPositionLimit[jm.idx_q]
        if name in locked:
            value = float(locked[name])
            if not (math.isfinite(value) and lo - 1e-12 <= value <= hi + 1e-12):
                raise KinematicsError(f"{value!r} is outside the joint's limits [{lo:g}, {hi:g}]",
                                      key=f"arm.locked.{name}")
        else:
            value = min(max(0.0, lo), hi)
        q_ref[jm.idx_q] = value
    return pin.buildReducedModel(model, to_lock, q_ref)


@dataclass
class ArmModel:
    """A serial arm loaded from a URDF: its actuated joints (see the module's doc) and the task
    coordinates p(q) of one task space, with their Jacobian (m x n)."""

    urdf: Path
    tool_frame: str = "tool"
    shoulder_frame: str = "link1"
    elbow_frame: str = "link4"
    wrist_frame: str = "link5"
    orientation_reference_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    elbow_reference: tuple[float, float, float] = (0.0, 0.0, -1.0)
    space: str = "pose+elbow"
    joints: tuple[str, ...] = ()  # actuated joints, base to tool (default: the chain's movable joints)
    locked: tuple[tuple[str, float], ...] = ()  # (joint, value): fixed joints off or on the chain
    n: int = field(init=False)

    def __post_init__(self) -> None:
        if self.space not in SPACES:
            raise KinematicsError(f"unknown task space {self.space!r}; choose from {', '.join(SPACES)}",
                                  key="task.space")
        full = read_urdf(self.urdf)
        if not full.existFrame(self.tool_frame):
            raise KinematicsError(f"{self.urdf}: no frame named {self.tool_frame!r} (ends of its chains: "
                                  f"{', '.join(leaf_frames(full))})", key="arm.tool_frame")
        self.model = reduce_to_chain(full, self.tool_frame, self.joints, dict(self.locked))
        model = self.model
        self.n = model.nv
        if self.n > MAX_JOINTS:
            raise KinematicsError(f"{self.n} actuated joints: at most {MAX_JOINTS} are supported", key="arm.joints")
        self.data = model.createData()
        self.joint_names = [model.names[j] for j in range(1, model.njoints)]
        self.task_space = SPACES[self.space]
        self.m = self.task_space.dim or self.n
        self.angles = self.task_space.angles
        self.coordinates = self.task_space.coordinates or tuple(f"q{i + 1}" for i in range(self.n))
        self._with_elbow = self.space == "pose+elbow"
        if self._with_elbow and self.n < 7:
            raise KinematicsError(f"pose+elbow needs at least 7 joints, the arm has {self.n}: use pose, position "
                                  "or joint", key="task.space")
        roles = ("tool", "shoulder", "elbow", "wrist") if self._with_elbow else ("tool",)
        ids = {}
        for role in roles:
            name = getattr(self, f"{role}_frame")
            if not model.existFrame(name):
                raise KinematicsError(f"{self.urdf}: no frame named {name!r} (the {role} frame)",
                                      key=f"arm.{role}_frame")
            ids[role] = frame_id(model, name)
        self._tool = ids["tool"]
        self._shoulder, self._elbow, self._wrist = (ids.get(r, -1) for r in ("shoulder", "elbow", "wrist"))
        self._frames = tuple(ids.values())
        self._chain = self._joint_chain()
        self.prismatic = np.array([c[5] for c in self._chain])
        self.r_ref = rpy_matrix(*self.orientation_reference_rpy)
        self.elbow_ref = np.asarray(self.elbow_reference, dtype=float)
        self._elbow_ref_tuple = tuple(float(x) for x in self.elbow_ref)
        self._r_ref_t = np.ascontiguousarray(self.r_ref.T)
        lower, upper = np.array(model.lowerPositionLimit), np.array(model.upperPositionLimit)
        self.lower = np.where(lower <= -UNBOUNDED, -np.inf, lower)
        self.upper = np.where(upper >= UNBOUNDED, np.inf, upper)
        self.velocity_limit = np.array(model.velocityLimit)
        self._compiled = self._compiled_chain()

    def _compiled_chain(self) -> Chain | None:
        """The compiled p(q), J(q) (hil/arm/_cchain.c), where every joint is one it computes: a
        revolute or prismatic joint along x, y or z of its frame (Pinocchio's RX ... PZ)."""
        if self.space == "joint":
            return None
        model = self.model
        kinds = {f"JointModel{k}": i for i, k in enumerate(("RX", "RY", "RZ", "PX", "PY", "PZ"))}
        joints = []
        for j in range(1, model.njoints):
            kind = kinds.get(model.joints[j].shortname())
            if kind is None:
                return None
            placement = model.jointPlacements[j]
            joints.append((kind, model.parents[j], model.joints[j].idx_q, placement.rotation.ravel().tolist(),
                           placement.translation.tolist()))
        frames = [(model.frames[f].parentJoint, model.frames[f].placement.rotation.ravel().tolist(),
                   model.frames[f].placement.translation.tolist()) for f in self._frames]
        return Chain(joints, frames, self.m, self._r_ref_t.ravel().tolist(), list(self._elbow_ref_tuple))

    # -- forward kinematics ------------------------------------------------------------------
    def _joint_chain(self) -> list[tuple[int, int, np.ndarray, np.ndarray, np.ndarray, bool]]:
        """(parent joint, q index, placement rotation, placement translation, unit axis, prismatic)
        per joint, for the batched forward kinematics; the axis is the joint's motion subspace."""
        model, data = self.model, self.data
        pin.forwardKinematics(model, data, pin.neutral(model))
        chain = []
        for j in range(1, model.njoints):
            s = np.asarray(data.joints[j].S).ravel()
            linear, angular = np.linalg.norm(s[:3]), np.linalg.norm(s[3:])
            if linear < 1e-12 and abs(angular - 1.0) < 1e-12:
                axis, prismatic = s[3:], False
            elif angular < 1e-12 and abs(linear - 1.0) < 1e-12:
                axis, prismatic = s[:3], True
            else:
                raise KinematicsError(f"{self.urdf}: joint {model.names[j]} is neither revolute nor prismatic",
                                      key="arm.joints")
            placement = model.jointPlacements[j]
            chain.append((model.parents[j], model.joints[j].idx_q, placement.rotation.copy(),
                          placement.translation.copy(), axis.copy(), prismatic))
        return chain

    def _placements_many(self, qs: np.ndarray) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """World placements (rotations (N, 3, 3), translations (N, 3)) of the task's frames for N
        configurations at once, by the same chain Pinocchio walks."""
        count = len(qs)
        times = _times_constant if _stack_merges_exactly() else np.matmul
        rot = {0: np.broadcast_to(np.eye(3), (count, 3, 3))}
        pos = {0: np.zeros((count, 3))}
        for j, (parent, iq, r_place, t_place, axis, prismatic) in enumerate(self._chain, start=1):
            value = qs[:, iq]
            pos[j] = pos[parent] + times(rot[parent], t_place)
            if prismatic:
                rot[j] = times(rot[parent], r_place)
                pos[j] = pos[j] + times(rot[j], axis) * value[:, None]
                continue
            k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
            angle = value[:, None, None]
            r_joint = np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)  # Rodrigues
            rot[j] = times(rot[parent], r_place) @ r_joint
        out = {}
        for fid in self._frames:
            frame = self.model.frames[fid]
            parent = frame.parentJoint
            out[fid] = (times(rot[parent], frame.placement.rotation),
                        pos[parent] + times(rot[parent], frame.placement.translation))
        return out

    def task_many(self, qs: np.ndarray) -> np.ndarray:
        """p(q) for N configurations, (N, n) to (N, m): the same map as `task` (the simulator's truth
        samples are computed this way after the run). Compiled where the chain is (hil/arm/_cchain.c:
        each row's placements as Pinocchio computes them, to the bit on this project's machines, then
        the coordinates as `task_many_reference` computes them from its own placements); the two agree
        to a few ulp, as their placements' roundings do."""
        qs = np.ascontiguousarray(qs, dtype=float).reshape(-1, self.n)
        if self.space == "joint":
            return qs.copy()
        if self._compiled is not None:
            out = np.empty((len(qs), self.m))
            self._compiled.task_many(qs, out)
            return out
        return self.task_many_reference(qs)

    def task_many_reference(self, qs: np.ndarray) -> np.ndarray:
        """`task_many` with numpy: the task frames' placements for all N at once (`_placements_many`),
        then the coordinates."""
        qs = np.asarray(qs, dtype=float).reshape(-1, self.n)
        if self.space == "joint":
            return qs.copy()
        frames = self._placements_many(qs)
        r_tool, p_tool = frames[self._tool]
        if self.space == "position":
            return np.array(p_tool)
        r = self._r_ref_t @ r_tool
        alpha = np.arctan2(r[:, 2, 1], r[:, 2, 2])
        beta = np.arctan2(-r[:, 2, 0], np.hypot(r[:, 2, 1], r[:, 2, 2]))
        gamma = np.arctan2(r[:, 1, 0], r[:, 0, 0])
        if not self._with_elbow:
            return np.column_stack([p_tool, alpha, beta, gamma])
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
        if self._compiled is not None:  # the same forward kinematics, compiled (hil/arm/_cchain.c)
            return np.array(self._compiled.tool_position(q))
        return self.tool_position_reference(q)

    def tool_position_reference(self, q: np.ndarray) -> np.ndarray:
        """`tool_position` with Pinocchio's forward kinematics."""
        pin.forwardKinematics(self.model, self.data, q)
        return pin.updateFramePlacement(self.model, self.data, self._tool).translation.copy()

    def tool_height(self, q: np.ndarray) -> float:
        """`tool_position(q)[2]` (the F/T sensor's question at every sample), without the array."""
        if self._compiled is not None:
            return self._compiled.tool_position(q)[2]
        pin.forwardKinematics(self.model, self.data, q)
        return float(pin.updateFramePlacement(self.model, self.data, self._tool).translation[2])

    def _task_from_data(self, phi: float | None = None) -> list[float]:
        """p(q) from the frame placements in `self.data`, as m floats (`phi` if already computed).

        Plain float arithmetic throughout: this runs at every bus slot, and on 3-vectors numpy's
        per-call cost is larger than the arithmetic."""
        o = self.data.oMf
        tool = o[self._tool]
        x, y, z = tool.translation.tolist()
        if self.space == "position":
            return [x, y, z]
        (r00, _, _), (r10, _, _), (r20, r21, r22) = (self._r_ref_t @ tool.rotation).tolist()
        alpha = math.atan2(r21, r22)
        beta = math.atan2(-r20, math.hypot(r21, r22))
        gamma = math.atan2(r10, r00)
        if not self._with_elbow:
            return [x, y, z, alpha, beta, gamma]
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
        """The m task coordinates p(q)."""
        if self.space == "joint":
            return np.array(q, dtype=float)
        self._fk(q)
        return np.array(self._task_from_data())

    def jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(p(q), J(q)) with J = dp/dq, m x n."""
        compiled = self._compiled
        if compiled is not None:
            p, jac = np.empty(self.m), np.empty((self.m, self.n))
            compiled.jacobian(q if type(q) is np.ndarray and q.dtype == np.float64 and q.flags.c_contiguous
                              else np.ascontiguousarray(q, dtype=float), p, jac)
            return p, jac
        return self.jacobian_reference(q)

    def jacobian_reference(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`jacobian` computed with Pinocchio's frame Jacobians (the reference the compiled one is
        tested against, and the path for joints it does not compute)."""
        if self.space == "joint":
            return np.array(q, dtype=float), np.eye(self.n)
        model, data = self.model, self.data
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        elbow = self._elbow_terms() if self._with_elbow else None
        p = self._task_from_data(elbow[0] if elbow else None)
        lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        j_tool = pin.getFrameJacobian(model, data, self._tool, lwa)
        jac = np.empty((self.m, self.n))
        jac[0:3] = j_tool[0:3]
        if self.m == 3:
            return np.array(p), jac
        # Euler rates: (alpha, beta, gamma)_dot = E^-1 R_ref^T omega
        jac[3:6] = (euler_rate_inverse(p[3:6]) @ self._r_ref_t) @ j_tool[3:6]
        if elbow is None:
            return np.array(p), jac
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
        """Joint configuration reaching p_target, by Newton steps (least squares: the smallest step
        where the arm is redundant) from q_seed."""
        if self.space == "joint":
            return np.array(p_target, dtype=float)
        q = np.array(q_seed, dtype=float)
        for _ in range(max_iter):
            p, jac = self.jacobian(q)
            err = np.asarray(p_target, dtype=float) - p
            err[self.angles] = wrap_angle(err[self.angles])
            if np.max(np.abs(err)) < tol:
                return q
            q = q + np.linalg.lstsq(jac, err, rcond=None)[0]
        raise KinematicsError(f"inverse kinematics did not converge to {p_target} from {q_seed}")


def manipulability(jac: np.ndarray) -> float:
    """Yoshikawa's measure sqrt(det(J J^T)) (0 at a singularity; for m <= n)."""
    return float(math.sqrt(max(0.0, np.linalg.det(jac @ jac.T))))


def condition_number(jac: np.ndarray) -> float:
    """Ratio of J's largest to smallest singular value (inf at a singularity)."""
    sv = np.linalg.svd(jac, compute_uv=False)
    return float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
