"""Types of the compiled event loop (hil/sim/_cengine.c); hil.sim.engine.Simulation documents it."""

from collections.abc import Callable

def loop(sim: object, media: list, routes: list[list[list]], nodes: list, wake: list[float], filtered: list[bool],
         t_stop: float, done: Callable[[], bool] | None, hook: Callable[[object, object], None] | None) -> None: ...
