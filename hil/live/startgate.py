"""The start handshake between `hil up` and its children.

Every child sets itself up (imports, models, shared plant), says it is ready and waits; once every
child is ready, `hil up` fixes task time 0 (the epoch on CLOCK_MONOTONIC) a short margin ahead and
sends it, with the task's length, to all of them. The task so starts when the slowest process is up,
not after a guessed delay that a cold or loaded machine overruns (10 processes importing NumPy,
Pinocchio and cantools on 2 cores can take longer than any fixed start-up).

One Unix socket pair per child; the child's end is passed as an inherited file descriptor
(``--start-fd N``). The exchange is two lines: ``ready`` from the child, ``start EPOCH DURATION``
from `hil up`. A child whose `hil up` is gone before the start (end of file) stops with an error.
"""

from __future__ import annotations

import select
import socket
import time

READY = b"ready\n"


class StartError(RuntimeError):
    """`hil up` went away before the start, or sent something that is not a start."""


class StartSignal:
    """Child side: `wait()` says ready and returns (epoch, duration) once `hil up` starts the task."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.epoch: float | None = None
        self.duration: float | None = None

    def wait(self) -> tuple[float, float]:
        if self.epoch is None:
            try:
                sock = socket.socket(fileno=self.fd)
            except OSError as exc:
                raise StartError(f"--start-fd {self.fd}: {exc.strerror}") from exc
            with sock:
                sock.sendall(READY)
                data = b""
                while not data.endswith(b"\n"):
                    chunk = sock.recv(256)
                    if not chunk:
                        raise StartError("hil up ended before the task started")
                    data += chunk
            words = data.split()
            try:
                if len(words) != 3 or words[0] != b"start":
                    raise ValueError
                self.epoch, self.duration = float(words[1]), float(words[2])
            except ValueError:
                raise StartError(f"not a start message: {data!r}") from None
        return self.epoch, self.duration


def task_epoch(start: float | StartSignal) -> float:
    """The epoch itself, or the one `hil up` sends (waiting for it)."""
    return start.wait()[0] if isinstance(start, StartSignal) else float(start)


class StartGate:
    """`hil up`'s side: a socket pair per child, who is ready, and the start sent to all."""

    def __init__(self) -> None:
        self._socks: dict[str, socket.socket] = {}
        self._child_ends: dict[str, socket.socket] = {}
        self.ready: set[str] = set()
        self.gone: set[str] = set()  # closed their end before saying ready (they exited)

    def child_fd(self, name: str) -> int:
        """A new pair for child `name`; the descriptor to pass to it (`pass_fds`, ``--start-fd``)."""
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        self._socks[name], self._child_ends[name] = ours, theirs
        return theirs.fileno()

    def spawned(self, name: str) -> None:
        """The child has its copy of its end: close ours of it (so its exit shows as end of file)."""
        self._child_ends.pop(name).close()

    @property
    def waiting(self) -> list[str]:
        return [name for name in self._socks if name not in self.ready and name not in self.gone]

    def poll(self, timeout: float) -> set[str]:
        """Wait up to `timeout` s for ready messages; the names of the children ready so far."""
        pending = {self._socks[name]: name for name in self.waiting}
        if pending:
            readable, _, _ = select.select(list(pending), [], [], max(0.0, timeout))
            for sock in readable:
                data = sock.recv(64)
                if data.startswith(READY.strip()):
                    self.ready.add(pending[sock])
                elif not data:  # the child closed it (it exited): its exit is reaped elsewhere
                    self.gone.add(pending[sock])
        return self.ready

    def release(self, epoch: float, duration: float) -> None:
        """Send task time 0 and the task's length to every child that is ready."""
        message = f"start {epoch!r} {duration!r}\n".encode()
        for name in self.ready:
            try:
                self._socks[name].sendall(message)
            except OSError:
                pass  # it died meanwhile: its exit is reaped elsewhere

    def close(self) -> None:
        for sock in [*self._socks.values(), *self._child_ends.values()]:
            sock.close()
        self._socks.clear()
        self._child_ends.clear()


def wait_all_ready(gate: StartGate, timeout: float, keep_going, poll: float = 0.05) -> list[str]:
    """Poll the gate until every child is ready, `keep_going()` is false or `timeout` s pass; the
    names still not ready."""
    end = time.monotonic() + timeout
    while gate.waiting and keep_going() and time.monotonic() < end:
        gate.poll(min(poll, max(0.0, end - time.monotonic())))
    return gate.waiting
