"""Figures drawn while the runs that do not feed them still go, and the rest on the machine's cores.

A study's figure is a few tenths of a second of matplotlib. Drawn after the last run, six of them
were an eighth of `hil paper`'s time with one core idle for most of it. `EarlyDrawer` draws each
figure in a thread of this process as soon as its rows are in (the runs' workers are separate
processes, so the thread takes the place of a run, not of a core); `draw_all` draws what is left
at the end, on forked processes."""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor

from hil.results import figures

Plot = tuple[Callable, tuple, dict]  # (draw function, its args, its kwargs)


class EarlyDrawer:
    """One thread that imports matplotlib, then draws the plots given to it, in order. Start it only
    when nothing will fork any more (a run pool's workers are all started: ProcessPoolExecutor forks
    them all at its first submits, as long as no worker is replaced), since a fork while it draws
    could copy a held lock; `finish` before forking again. What a drawing raised is kept in `error`
    (the owner writes its results first, then raises it)."""

    def __init__(self) -> None:
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._work, name="hil-figures", daemon=True)
        self._finishing = False
        self._left: list[Plot] = []
        self.error: BaseException | None = None
        self.drawn = 0

    @property
    def started(self) -> bool:
        return self._thread.ident is not None

    def start(self) -> None:
        if not self.started:
            self._thread.start()

    def put(self, plot: Plot) -> None:
        self._queue.put(plot)

    def _work(self) -> None:
        try:
            figures.preload()
        except BaseException as exc:  # noqa: BLE001 - kept for the owner
            self.error = exc
        while (plot := self._queue.get()) is not None:
            if self._finishing or self.error is not None:
                self._left.append(plot)
                continue
            try:
                draw, args, kwargs = plot
                draw(*args, **kwargs)
                self.drawn += 1
            except BaseException as exc:  # noqa: BLE001 - kept for the owner
                self.error = exc

    def finish(self) -> list[Plot]:
        """Let the plot being drawn end; the plots not begun, in the order given (all of them if the
        thread never started, or after a drawing failed). Never raises: see `error`."""
        self._finishing = True
        self._queue.put(None)
        if self.started:
            self._thread.join()
        else:
            while (plot := self._queue.get()) is not None:
                self._left.append(plot)
        return self._left


def draw_all(plots: list[Plot], jobs: int) -> None:
    """The plots on `jobs` forked processes (one: here, one after the other). A plot that fails does
    not stop the others: the first failure is raised when all are done."""
    errors: list[BaseException] = []
    if jobs == 1 or len(plots) < 2:
        for draw, args, kwargs in plots:
            try:
                draw(*args, **kwargs)
            except Exception as exc:  # noqa: BLE001 - raised after the others
                errors.append(exc)
    else:
        with ProcessPoolExecutor(max_workers=min(jobs, len(plots))) as pool:
            for future in [pool.submit(draw, *args, **kwargs) for draw, args, kwargs in plots]:
                if (failure := future.exception()) is not None:
                    errors.append(failure)
    if errors:
        raise errors[0]
