"""Type stubs of the compiled control law (master/_claw.c)."""

from collections.abc import Sequence

from numpy.typing import NDArray

class Law:
    def __init__(self, start: Sequence[float], line_axes: Sequence[int], line_length: float, line_time: float,
                 osc_amplitude: float, osc_omega: float, osc_axis: int, is_force: bool, force_target: float,
                 angles: tuple[int, int], gains: tuple[float, float, float], max_velocity: Sequence[float]) -> None: ...
    def command(self, t: float, p: NDArray, jac: NDArray, force: float, integral: float, u: NDArray) -> float: ...

def solve(jac: NDArray, b: NDArray, x: NDArray) -> None: ...

def choose(u: NDArray, jac: NDArray, u_old: NDArray, weights: NDArray | None) -> int: ...
