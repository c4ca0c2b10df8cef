"""Types of the compiled rollout (master/_clookahead.c); master.lookahead documents it."""

from collections.abc import Sequence

from numpy.typing import NDArray

def rollout(jac: NDArray, jinv: NDArray, p: NDArray, velocity: NDArray, running: NDArray, accel: NDArray,
            max_velocity: NDArray, col_norm: NDArray, joints: Sequence[int], values: NDArray, p_ref: NDArray,
            pd: NDArray, dpd: NDArray, surface: NDArray | None,
            params: tuple[int, int, int, bool, bool, float, float, float, float, float, float, float, float, float,
                          float],
            out: NDArray) -> None: ...
