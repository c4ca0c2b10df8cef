"""What the master knows of the joint state.

- `IdealEstimator`: the exact joint state (the paper's simulation assumes high-frequency state
  updates). Simulation only: it reads the plant store.
- `FrameEstimator`: only what the state frames tell: the last reported position and velocity of each
  joint, carried forward with the joint model (constant acceleration toward the target the master
  knows it has applied). This is what runs against real hardware.

Both predict the state at a future time assuming no further command takes effect before it, which
scheme D needs.
"""

from __future__ import annotations

import numpy as np

from hil.core.plant import PlantState, Segment


class IdealEstimator:
    def __init__(self, plant: PlantState) -> None:
        self.plant = plant

    def on_state(self, t: float, index: int, position: float, velocity: float) -> None:
        pass

    def on_applied(self, t: float, index: int, target: float) -> None:
        pass

    def positions(self, t: float) -> np.ndarray:
        return self.plant.positions(t)


class FrameEstimator:
    def __init__(self, q0, accel) -> None:
        q0 = np.asarray(q0, dtype=float)
        self.accel = np.broadcast_to(np.asarray(accel, dtype=float), q0.shape)
        self.segments = [Segment(0.0, float(q), 0.0, 0.0, float(a)) for q, a in zip(q0, self.accel)]
        self.reported = np.zeros(len(q0), dtype=bool)

    def on_state(self, t: float, index: int, position: float, velocity: float) -> None:
        target = self.segments[index].target
        self.segments[index] = Segment(t, position, velocity, target, float(self.accel[index]))
        self.reported[index] = True

    def on_applied(self, t: float, index: int, target: float) -> None:
        self.segments[index] = self.segments[index].retarget(max(t, self.segments[index].t0), target)

    def positions(self, t: float) -> np.ndarray:
        return np.array([seg.at(max(t, seg.t0))[0] for seg in self.segments])
