"""Task metrics from the true state of the arm, sampled at a fixed period.

- free motion (line, osc): the task error e = p_d - p over all task coordinates with W = I, as in
  the paper's cost (eq. 3): metres for x, y, z and radians for the angles, unweighted. RMSD is
  sqrt(mean(|e|^2)), reported in "m" (in joint space: "rad" or, with prismatic joints, "rad|m");
  position-only, orientation-only and elbow RMSDs come with it where the task space has them.
- force: RMSD of F_d - F, F the true contact force, in "N".
"""

from __future__ import annotations

import math

import numpy as np

from firmware_emu.world import Surface
from hil.arm.kinematics import ArmModel, wrap_angle
from master.tasks import Task


def sample_times(end: float, period: float) -> np.ndarray:
    """The truth's sample grid, k * period in [0, end) (both runtimes)."""
    return period * np.arange(max(0, math.ceil(end / period - 1e-9)))


def truth_series(arm: ArmModel, task: Task, world: Surface, t: np.ndarray, q: np.ndarray) -> dict[str, np.ndarray]:
    """The task-space truth at sample times `t` from the true joint positions `q` (N, n): task
    coordinates `p`, task error `err` = p_d - p (angles wrapped) and the true contact `force`
    (zero outside the force task); all computed at once, after the run."""
    t = np.asarray(t, dtype=float)
    q = np.asarray(q, dtype=float).reshape(-1, arm.n)
    p = arm.task_many(q)
    err = task.reference_many(t) - p
    err[:, arm.angles] = wrap_angle(err[:, arm.angles])
    force = world.force_many(t, p[:, 2]) if task.is_force else np.zeros(len(t))
    return {"t": t, "p": p, "err": err, "force": force}


def _rmsd(task: Task, rec: dict[str, np.ndarray], mask: np.ndarray) -> float:
    if not mask.any():
        return math.nan
    if task.is_force:
        return float(np.sqrt(np.mean((task.force_target - rec["force"][mask]) ** 2)))
    return float(np.sqrt(np.mean(np.sum(rec["err"][mask] ** 2, axis=1))))


def rmsd(task: Task, rec: dict[str, np.ndarray], settle: float = 0.0) -> dict[str, float | str]:
    """RMSDs over the whole run; with `settle` > 0 also `rmsd_settled`, over t >= settle only (whether
    the error has settled after a disturbance)."""
    everything = rec["t"] >= 0.0
    err = rec["err"]
    unit = "N" if task.is_force else task.unit
    out: dict[str, float | str] = {"unit": unit, "rmsd": _rmsd(task, rec, everything)}
    if len(err) and task.space != "joint":
        out["rmsd_position_m"] = float(np.sqrt(np.mean(np.sum(err[:, :3] ** 2, axis=1))))
        if err.shape[1] >= 6:
            out["rmsd_orientation_rad"] = float(np.sqrt(np.mean(np.sum(err[:, 3:6] ** 2, axis=1))))
        if err.shape[1] >= 7:
            out["rmsd_elbow_rad"] = float(np.sqrt(np.mean(err[:, 6] ** 2)))
    if settle > 0:
        out["rmsd_settled"] = _rmsd(task, rec, rec["t"] >= settle)
        out["settled_from_s"] = settle
    return out


def is_stable(metrics: dict, threshold: float, fault) -> bool:
    """The scenario's rule: no fault, and the RMSD (the settled one where the scenario has a settle
    time) at or below the task's threshold."""
    value = metrics.get("rmsd_settled", metrics["rmsd"])
    return bool(fault is None and math.isfinite(value) and value <= threshold)
