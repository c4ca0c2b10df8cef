"""Type stubs of the compiled chain (hil/arm/_cchain.c)."""

from collections.abc import Sequence

from numpy.typing import ArrayLike, NDArray

Placement = tuple[Sequence[float], Sequence[float]]  # (rotation, row by row; translation)

class Chain:
    n: int
    m: int

    def __init__(self, joints: Sequence[tuple[int, int, int, Sequence[float], Sequence[float]]],
                 frames: Sequence[tuple[int, Sequence[float], Sequence[float]]], m: int,
                 r_ref_t: Sequence[float], elbow_ref: Sequence[float]) -> None: ...
    def jacobian(self, q: ArrayLike, p: NDArray, jac: NDArray) -> None: ...
    def tool_position(self, q: ArrayLike) -> tuple[float, float, float]: ...
    def task_many(self, qs: NDArray, out: NDArray) -> None: ...
    def frames(self, q: ArrayLike) -> list[Placement]: ...
