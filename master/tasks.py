"""The tasks of the paper's Section IV: reference trajectories p_d(t) and dp_d/dt in task space.

- line:  a straight line parallel to y. The paper's eq. 13 is missing; we use a smooth start and stop,
         y_d(t) = y0 + L/2 (1 - cos(pi t / T)) for 0 <= t <= T (held afterwards), all other
         coordinates constant. It starts at rest, so a run starts on the trajectory with no transient
         that would hide the differences between the schemes.
- osc:   the line plus gamma_d = gamma0 + A sin(omega t) (eq. 14: gamma0 = 0.05, A = 0.005, omega = 20).
- force: the line, with z replaced by force control against the surface (eq. 15).

In the other task spaces (hil.arm.kinematics.SPACES): ``pose`` has all three; ``position`` has line and
force (no orientation to oscillate); ``joint`` moves every joint by L along the same profile (line)
and oscillates the last joint (osc), and has no force task (no z to control). `task_support` says so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

TASKS = ("line", "osc", "force")


def task_support(space: str, task: str) -> str | None:
    """Why `task` is not defined in `space`, or None where it is."""
    if task == "osc" and space == "position":
        return "the osc task oscillates the tool's orientation, which the position space does not hold"
    if task == "force" and space == "joint":
        return "the force task controls the tool's z against the surface, which the joint space does not hold"
    return None


@dataclass(frozen=True)
class Task:
    name: str
    start: tuple[float, ...]  # p_d(0) in the task space (pose+elbow: x, y, z, alpha, beta, gamma, phi)
    line_length: float = 0.2  # m along +y
    line_time: float = 5.0  # s
    osc_amplitude: float = 0.0  # rad, on gamma
    osc_omega: float = 20.0  # rad/s
    force_target: float = 0.0  # N (force task only)
    space: str = "pose+elbow"  # hil.arm.kinematics.SPACES
    unit: str = "m"  # of the free-motion error: m, or in joint space rad (m for prismatic joints, rad|m mixed)
    line_axes: tuple[int, ...] = (1,)  # the coordinates the line moves (y; joint space: all)
    osc_axis: int = 5  # the coordinate that oscillates (gamma; joint space: the last joint)

    @property
    def is_force(self) -> bool:
        return self.name == "force"

    @cached_property
    def _start(self) -> list[float]:
        return [float(x) for x in self.start]

    @cached_property
    def _distinct_axes(self) -> bool:
        return len(set(self.line_axes)) == len(self.line_axes)

    def reference(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(p_d(t), dp_d/dt(t)). Computed on Python floats, then made arrays: it runs at every bus slot,
        and on a few numbers numpy's per-call cost is larger than the arithmetic (the same operations)."""
        if not self._distinct_axes:  # a coordinate named twice: numpy's fancy-index assignment semantics
            return self._reference_numpy(t)
        p = list(self._start)
        dp = [0.0] * len(p)
        tau = min(max(t, 0.0), self.line_time)
        w = math.pi / self.line_time
        shift = 0.5 * self.line_length * (1.0 - math.cos(w * tau))
        speed = 0.5 * self.line_length * w * math.sin(w * t) if 0.0 < t < self.line_time else None
        for k in self.line_axes:
            p[k] += shift
            if speed is not None:
                dp[k] = speed
        if self.osc_amplitude:
            k = self.osc_axis
            p[k] += self.osc_amplitude * math.sin(self.osc_omega * t)
            dp[k] = self.osc_amplitude * self.osc_omega * math.cos(self.osc_omega * t)
        return np.array(p), np.array(dp)

    def _reference_numpy(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        p = np.array(self.start, dtype=float)
        dp = np.zeros(len(p))
        tau = min(max(t, 0.0), self.line_time)
        w = math.pi / self.line_time
        axes = list(self.line_axes)
        p[axes] += 0.5 * self.line_length * (1.0 - math.cos(w * tau))
        if 0.0 < t < self.line_time:
            dp[axes] = 0.5 * self.line_length * w * math.sin(w * t)
        if self.osc_amplitude:
            k = self.osc_axis
            p[k] += self.osc_amplitude * math.sin(self.osc_omega * t)
            dp[k] = self.osc_amplitude * self.osc_omega * math.cos(self.osc_omega * t)
        return p, dp

    def reference_many(self, t: np.ndarray) -> np.ndarray:
        """p_d at many times at once, (N, m): the same as `reference(t)[0]`, vectorised."""
        t = np.asarray(t, dtype=float)
        p = np.tile(np.array(self.start, dtype=float), (len(t), 1))
        tau = np.clip(t, 0.0, self.line_time)
        p[:, list(self.line_axes)] += (0.5 * self.line_length * (1.0 - np.cos(math.pi / self.line_time * tau)))[:, None]
        if self.osc_amplitude:
            p[:, self.osc_axis] += self.osc_amplitude * np.sin(self.osc_omega * t)
        return p
