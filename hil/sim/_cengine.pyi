"""Types of the compiled event loop (hil/sim/_cengine.c); hil.sim.engine.Simulation documents it."""

from collections.abc import Callable

class Clock:
    """A simulation's now and events, as the compiled loop keeps them."""

    now: float
    events: int

def loop(sim: object, media: list, routes: list[list[list]], nodes: list, wake: list[float], filtered: list[bool],
         t_stop: float, done: Callable[[], bool] | None, hook: Callable[[object, object], None] | None,
         done_by: int) -> None: ...
