"""The physical truth of the emulated arm: each joint's motion as an exact piecewise function of time.

A joint-local velocity controller accelerates with constant acceleration toward its target velocity
and then holds it. Between two commands its motion is therefore a `Segment`: a constant-acceleration
phase followed by a constant-velocity phase, evaluated exactly at any time (no integration error).

Each joint emulator owns its joint's segment and publishes it here whenever it changes; the sensor
emulator reads joint positions from here to compute the contact force. In simulation the store is
this plain object; the live runtime puts the same numbers in shared memory.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil.core._cplant import Terms, history_positions


@dataclass(frozen=True, slots=True)  # (slots: the compiled joint and plant read and fill them in place)
class Segment:
    t0: float
    q0: float
    v0: float
    target: float
    accel: float  # magnitude, > 0

    @property
    def t_reach(self) -> float:
        """Time at which the target velocity is reached."""
        return self.t0 + abs(self.target - self.v0) / self.accel

    def at(self, t: float) -> tuple[float, float]:
        """(position, velocity) at time t >= t0."""
        return motion_at(self.t0, self.q0, self.v0, self.target, self.accel, t)

    def retarget(self, t: float, target: float) -> Segment:
        q, v = self.at(t)
        return Segment(t, q, v, target, self.accel)


def motion_at(t0: float, q0: float, v0: float, target: float, accel: float, t: float) -> tuple[float, float]:
    """(position, velocity) at time t >= t0 of the segment (t0, q0, v0, target, accel)."""
    dt = t - t0
    dv = target - v0
    ramp = abs(dv) / accel
    if dt < ramp:
        a = accel if dv > 0 else -accel
        return q0 + v0 * dt + 0.5 * a * dt * dt, v0 + a * dt
    q_ramp = q0 + 0.5 * (v0 + target) * ramp
    return q_ramp + target * (dt - ramp), target


class PlantState:
    """Segments of all joints; positions and velocities of the whole arm at any time.

    With `history`, it also keeps every segment each joint published, so that the simulator can
    evaluate the true positions at all sample times after the run, vectorised (`positions_many`)."""

    def __init__(self, n: int, history: bool = False) -> None:
        self.segments: list[Segment | None] = [None] * n
        self.history: list[list[Segment]] | None = [[] for _ in range(n)] if history else None
        # per joint, what `positions` needs of its segment: (t0, q0, v0, target, ramp, q_ramp, a)
        self._terms: list[tuple | None] = [None] * n
        self._compiled = Terms(n) if 1 <= n <= 32 else None  # the same terms, evaluated compiled

    def publish(self, index: int, segment: Segment) -> None:
        self.segments[index] = segment
        t0, q0, v0, target, accel = segment.t0, segment.q0, segment.v0, segment.target, segment.accel
        dv = target - v0
        ramp = abs(dv) / accel
        # the terms of motion_at that do not depend on t, computed as it computes them
        terms = self._terms[index] = (t0, q0, v0, target, ramp, q0 + 0.5 * (v0 + target) * ramp,
                                      accel if dv > 0 else -accel)
        if self._compiled is not None:
            self._compiled.set(index, *terms)
        if self.history is not None:
            self.history[index].append(segment)

    def state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        q = np.empty(len(self.segments))
        v = np.empty(len(self.segments))
        for i, seg in enumerate(self.segments):
            if seg is None:
                raise RuntimeError(f"joint {i + 1} has published no state")
            q[i], v[i] = seg.at(t)
        return q, v

    def positions(self, t: float) -> np.ndarray:
        """The joints' positions at t: `Segment.at(t)[0]` of each (the same operations, inlined and
        compiled in hil/core/_cplant.c: the sensor and the master read them at every sample and slot)."""
        if self._compiled is not None:
            out_array = np.empty(len(self._terms))
            if self._compiled.positions(t, out_array):
                return out_array
        return self.positions_reference(t)

    def positions_reference(self, t: float) -> np.ndarray:
        """`positions` in Python."""
        out = []
        for terms in self._terms:
            if terms is None:  # a joint has published nothing yet (the check is off the hot path)
                return self.state(t)[0]
            t0, q0, v0, target, ramp, q_ramp, a = terms
            dt = t - t0
            out.append(q0 + v0 * dt + 0.5 * a * dt * dt if dt < ramp else q_ramp + target * (dt - ramp))
        return np.array(out)

    def positions_many(self, times: np.ndarray) -> np.ndarray:
        """(len(times), n) true positions from the history: at each time, the segment published last
        at or before it, evaluated as `Segment.at` does."""
        if self.history is None:
            raise RuntimeError("this plant store keeps no history")
        for i, segments in enumerate(self.history):
            if not segments:
                raise RuntimeError(f"joint {i + 1} has published no state")
        times = np.ascontiguousarray(times, dtype=float)
        out = np.empty((len(times), len(self.history)))
        if history_positions(self.history, times, out):  # compiled, the same operations (hil/core/_cplant.c)
            return out
        return self.positions_many_reference(times)

    def positions_many_reference(self, times: np.ndarray) -> np.ndarray:
        """`positions_many` with numpy (positions_from_history)."""
        assert self.history is not None
        return positions_from_history([np.array([(s.t0, s.q0, s.v0, s.target, s.accel) for s in segments])
                                       for segments in self.history], times)


def positions_from_history(histories: list[np.ndarray], times) -> np.ndarray:
    """(len(times), n) positions from each joint's segments in the order published ((m, 5) arrays of
    t0, q0, v0, target, accel): at each time, the last segment that had started by then."""
    times = np.asarray(times, dtype=float)
    out = np.empty((len(times), len(histories)))
    for i, rows in enumerate(histories):
        t0, q0, v0, target, accel = np.asarray(rows, dtype=float).reshape(-1, 5).T
        # a live joint may publish a segment a few microseconds before its predecessor's start (a frame
        # read after a timer): the search runs on the running maximum, which is t0 itself in simulation
        k = np.maximum(np.searchsorted(np.maximum.accumulate(t0), times, side="right") - 1, 0)
        out[:, i] = segment_positions(times - t0[k], q0[k], v0[k], target[k], accel[k])
    return out


def segment_positions(dt, q0, v0, target, accel) -> np.ndarray:
    """`Segment.at(t0 + dt)[0]` elementwise, for arrays of segment parameters and elapsed times."""
    dv = target - v0
    ramp = np.abs(dv) / accel
    a = np.where(dv > 0, accel, -accel)
    q_ramp = q0 + 0.5 * (v0 + target) * ramp
    return np.where(dt < ramp, q0 + v0 * dt + 0.5 * a * dt * dt, q_ramp + target * (dt - ramp))
