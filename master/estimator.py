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

try:
    from master import _cestimator
except ImportError:  # not built: Python's
    _cestimator = None  # type: ignore[assignment]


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
    """The joints' motion as the state frames and the commands applied tell it, kept compiled
    (master/_cestimator.c, up to its MAX_JOINTS joints) or, for a larger arm, in Python
    (`FrameSegments`, the reference the compiled one is tested against)."""

    def __init__(self, q0, accel) -> None:
        q0 = np.asarray(q0, dtype=float)
        self.accel = np.broadcast_to(np.asarray(accel, dtype=float), q0.shape)
        q, a = [float(x) for x in q0], [float(x) for x in self.accel]
        compiled = _cestimator is not None and 1 <= len(q) <= _cestimator.MAX_JOINTS
        self._state = _cestimator.FrameState(q, a) if compiled else FrameSegments(q, a)

    @property
    def segments(self) -> list[Segment]:
        return [Segment(*self._state.segment(i)) for i in range(self._state.n)]

    @property
    def reported(self) -> np.ndarray:
        return np.array(self._state.reported, dtype=bool)

    def on_state(self, t: float, index: int, position: float, velocity: float) -> None:
        self._state.on_state(t, index, position, velocity)

    def on_applied(self, t: float, index: int, target: float) -> None:
        self._state.on_applied(t, index, target)

    def positions(self, t: float) -> np.ndarray:
        out = np.empty(self._state.n)
        self._state.positions(t, out)
        return out

    def velocities(self, t: float) -> np.ndarray:
        """Each joint's velocity at t (at its segment's start where t is before it)."""
        out = np.empty(self._state.n)
        self._state.velocities(t, out)
        return out


class FrameSegments:
    """FrameState (master/_cestimator.c) in Python: each joint's Segment."""

    def __init__(self, q0: list[float], accel: list[float]) -> None:
        self.n = len(q0)
        self._segments = [Segment(0.0, q, 0.0, 0.0, a) for q, a in zip(q0, accel)]
        self.reported = [False] * self.n

    def _check(self, index: int) -> None:
        if not 0 <= index < self.n:  # (as the compiled one: no index from the end)
            raise IndexError("joint index out of range")

    def on_state(self, t: float, index: int, position: float, velocity: float) -> None:
        self._check(index)
        seg = self._segments[index]
        self._segments[index] = Segment(t, position, velocity, seg.target, seg.accel)
        self.reported[index] = True

    def on_applied(self, t: float, index: int, target: float) -> None:
        self._check(index)
        seg = self._segments[index]
        self._segments[index] = seg.retarget(max(t, seg.t0), target)

    def positions(self, t: float, out: np.ndarray) -> None:
        out[:] = [seg.at(max(t, seg.t0))[0] for seg in self._segments]

    def velocities(self, t: float, out: np.ndarray) -> None:
        out[:] = [seg.at(max(t, seg.t0))[1] for seg in self._segments]

    def segment(self, index: int) -> tuple[float, float, float, float, float]:
        self._check(index)
        seg = self._segments[index]
        return seg.t0, seg.q0, seg.v0, seg.target, seg.accel
