"""The tasks of the paper's Section IV: reference trajectories p_d(t) and dp_d/dt in task space.

- line:  a straight line parallel to y. The paper's eq. 13 is missing; we use a smooth start and stop,
         y_d(t) = y0 + L/2 (1 - cos(pi t / T)) for 0 <= t <= T (held afterwards), all other
         coordinates constant. It starts at rest, so a run starts on the trajectory with no transient
         that would hide the differences between the schemes.
- osc:   the line plus gamma_d = gamma0 + A sin(omega t) (eq. 14: gamma0 = 0.05, A = 0.005, omega = 20).
- force: the line, with z replaced by force control against the surface (eq. 15).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TASKS = ("line", "osc", "force")


@dataclass(frozen=True)
class Task:
    name: str
    start: tuple[float, ...]  # p_d(0): x, y, z, alpha, beta, gamma, phi
    line_length: float = 0.2  # m along +y
    line_time: float = 5.0  # s
    osc_amplitude: float = 0.0  # rad, on gamma
    osc_omega: float = 20.0  # rad/s
    force_target: float = 0.0  # N (force task only)

    @property
    def is_force(self) -> bool:
        return self.name == "force"

    def reference(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        p = np.array(self.start, dtype=float)
        dp = np.zeros(7)
        tau = min(max(t, 0.0), self.line_time)
        w = math.pi / self.line_time
        p[1] += 0.5 * self.line_length * (1.0 - math.cos(w * tau))
        if 0.0 < t < self.line_time:
            dp[1] = 0.5 * self.line_length * w * math.sin(w * t)
        if self.osc_amplitude:
            p[5] += self.osc_amplitude * math.sin(self.osc_omega * t)
            dp[5] = self.osc_amplitude * self.osc_omega * math.cos(self.osc_omega * t)
        return p, dp

    def reference_many(self, t: np.ndarray) -> np.ndarray:
        """p_d at many times at once, (N, 7): the same as `reference(t)[0]`, vectorised."""
        t = np.asarray(t, dtype=float)
        p = np.tile(np.array(self.start, dtype=float), (len(t), 1))
        tau = np.clip(t, 0.0, self.line_time)
        p[:, 1] += 0.5 * self.line_length * (1.0 - np.cos(math.pi / self.line_time * tau))
        if self.osc_amplitude:
            p[:, 5] += self.osc_amplitude * np.sin(self.osc_omega * t)
        return p
