"""The environment the tool touches: a surface with normal +z and a linear contact spring.

Two surface profiles:
- "steps" (Section IV): z(t) = z0 + step * round(sin(omega t)), eq. 16 of the paper read with the
  1 mm amplitude outside the rounding (z = 0.05 + 0.001 round(sin 5t); with the amplitude inside the
  rounding the surface would never move). Steps at t = 3.04 s and 3.25 s, as in Figs. 5-6.
- "bump" (Section V): the surface is `step` higher between `bump_start` and `bump_end`, as when the
  tool runs over the second fork lying on the table.
The tool presses down on the surface; the contact force on the tool is k * penetration along +z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def round_half_away(x: float) -> float:
    return math.floor(x + 0.5) if x >= 0 else -math.floor(-x + 0.5)


@dataclass(frozen=True)
class Surface:
    height: float = 0.05  # m
    step: float = 0.001  # m, amplitude of the step disturbance (0 = flat)
    omega: float = 5.0  # rad/s of the sine inside the rounding
    stiffness: float = 10_000.0  # N/m
    profile: str = "steps"  # or "bump"
    bump_start: float = 0.0  # s (bump profile)
    bump_end: float = 0.0  # s

    def z(self, t: float) -> float:
        if self.step == 0.0:
            return self.height
        if self.profile == "bump":
            return self.height + (self.step if self.bump_start <= t < self.bump_end else 0.0)
        return self.height + self.step * round_half_away(math.sin(self.omega * t))

    def z_many(self, t: np.ndarray) -> np.ndarray:
        """`z` at many times at once."""
        t = np.asarray(t, dtype=float)
        if self.step == 0.0:
            return np.full(t.shape, self.height)
        if self.profile == "bump":
            return self.height + np.where((self.bump_start <= t) & (t < self.bump_end), self.step, 0.0)
        x = np.sin(self.omega * t)
        return self.height + self.step * np.where(x >= 0, np.floor(x + 0.5), -np.floor(-x + 0.5))

    def force_many(self, t: np.ndarray, tool_z: np.ndarray) -> np.ndarray:
        """`force` at many times at once."""
        return self.stiffness * np.maximum(self.z_many(t) - np.asarray(tool_z, dtype=float), 0.0)

    def force(self, t: float, tool_z: float) -> float:
        """Normal contact force on the tool (N, >= 0)."""
        penetration = self.z(t) - tool_z
        return self.stiffness * penetration if penetration > 0 else 0.0

    def step_times(self, t_end: float) -> list[float]:
        """Times in [0, t_end] at which the surface height steps."""
        if self.step == 0.0:
            return []
        if self.profile == "bump":
            return [t for t in (self.bump_start, self.bump_end) if t <= t_end]
        times: list[float] = []
        k = 0
        while True:
            base = 2 * math.pi * (k // 4) + (math.pi / 6, 5 * math.pi / 6, 7 * math.pi / 6, 11 * math.pi / 6)[k % 4]
            t = base / self.omega
            if t > t_end:
                return times
            times.append(t)
            k += 1
