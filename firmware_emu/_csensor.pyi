"""Types of the compiled F/T sample (firmware_emu/_csensor.c); firmware_emu.sensor documents it."""

from collections.abc import Callable, Sequence

from numpy.typing import NDArray

class Sampler:
    def __init__(self, terms: object, chain: object, q: NDArray,
                 surface: tuple[float, float, float, float, int, float, float], noise: float,
                 normal: Callable[[], float], layout: object, fallback: Callable[[Sequence[object]], bytes],
                 count: int, slots: tuple[int, int, int], clamps: Sequence[tuple[float, float]],
                 counter_slot: int) -> None: ...
    def sample(self, t: float, counter: int) -> bytes | None: ...
    def force(self, t: float) -> float | None: ...
