"""Task metrics from the true state of the arm, sampled at a fixed period.

- free motion (line, osc): the task error e = p_d - p over all 7 task coordinates with W = I, as in
  the paper's cost (eq. 3): metres for x, y, z and radians for the angles, unweighted. RMSD is
  sqrt(mean(|e|^2)), reported in "m"; position-only and orientation-only RMSDs come with it.
- force: RMSD of F_d - F, F the true contact force, in "N".
"""

from __future__ import annotations

import math

import numpy as np

from firmware_emu.world import Surface
from hil.kinematics import ArmModel, wrap_angle
from hil.plant import PlantState
from master.tasks import Task


class Recorder:
    """A probe: call it with t to record one sample of the truth."""

    def __init__(self, arm: ArmModel, plant: PlantState, task: Task, world: Surface) -> None:
        self.arm, self.plant, self.task, self.world = arm, plant, task, world
        self.t: list[float] = []
        self.p: list[np.ndarray] = []
        self.err: list[np.ndarray] = []
        self.force: list[float] = []

    def __call__(self, t: float) -> None:
        self.record(t, self.plant.positions(t))

    def record(self, t: float, q: np.ndarray) -> None:
        """One sample from joint positions already read (the live recorder reads them during the run
        and computes the task coordinates afterwards)."""
        p = self.arm.task(q)
        p_d, _ = self.task.reference(t)
        e = p_d - p
        e[3:7] = wrap_angle(e[3:7])
        self.t.append(t)
        self.p.append(p)
        self.err.append(e)
        self.force.append(self.world.force(t, p[2]) if self.task.is_force else 0.0)

    def arrays(self) -> dict[str, np.ndarray]:
        return {"t": np.array(self.t), "p": np.array(self.p).reshape(-1, 7),
                "err": np.array(self.err).reshape(-1, 7), "force": np.array(self.force)}


def _rmsd(task: Task, rec: dict[str, np.ndarray], mask: np.ndarray) -> float:
    if not mask.any():
        return math.nan
    if task.is_force:
        return float(np.sqrt(np.mean((task.force_target - rec["force"][mask]) ** 2)))
    return float(np.sqrt(np.mean(np.sum(rec["err"][mask] ** 2, axis=1))))


def rmsd(task: Task, rec: dict[str, np.ndarray], settle: float = 0.0) -> dict[str, float]:
    """RMSDs over the whole run; with `settle` > 0 also `rmsd_settled`, over t >= settle only (whether
    the error has settled after a disturbance)."""
    everything = rec["t"] >= 0.0
    err = rec["err"]
    out = {"unit": "N" if task.is_force else "m", "rmsd": _rmsd(task, rec, everything)}
    if len(err):
        out.update(rmsd_position_m=float(np.sqrt(np.mean(np.sum(err[:, :3] ** 2, axis=1)))),
                   rmsd_orientation_rad=float(np.sqrt(np.mean(np.sum(err[:, 3:6] ** 2, axis=1)))),
                   rmsd_elbow_rad=float(np.sqrt(np.mean(err[:, 6] ** 2))))
    if settle > 0:
        out["rmsd_settled"] = _rmsd(task, rec, rec["t"] >= settle)
        out["settled_from_s"] = settle
    return out


def is_stable(metrics: dict, threshold: float, fault) -> bool:
    """The scenario's rule: no fault, and the RMSD (the settled one where the scenario has a settle
    time) at or below the task's threshold."""
    value = metrics.get("rmsd_settled", metrics["rmsd"])
    return bool(fault is None and math.isfinite(value) and value <= threshold)
