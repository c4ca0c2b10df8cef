"""Types of the compiled histogram (hil/results/_chist.c); hil.results.percentiles documents it."""

BINS: int
LINEAR_US: int
STEP: float
TOP_US: float

def bin_of(seconds: float) -> int: ...

class Histogram:
    n: int
    total: float
    min: float
    max: float
    def add(self, seconds: float) -> None: ...
    def append(self, seconds: float) -> None: ...
    def __len__(self) -> int: ...
    @property
    def counts(self) -> list[int]: ...
