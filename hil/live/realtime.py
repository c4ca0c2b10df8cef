"""Scheduling of the emulated hardware: real-time priority where the OS allows it, tight timer slack.

A HIL rig must keep the emulated devices' timing whatever the master under test does, and on a small
machine the processes compete for the cores. The emulated bus processes define every frame's timing,
so they run highest; the emulated devices (joints, sensor) next; the master and the supervisor stay
ordinary processes, as a user's master would be.

Policies:
- "realtime": SCHED_FIFO at the role's level (needs root or CAP_SYS_NICE), else as "nice";
- "nice": nice -10 (needs the same rights), else unchanged;
- "none": unchanged.
The processes block in select() between events, so they leave the cores to others; Linux's real-time
throttling (by default 5% of every second kept for ordinary processes) bounds a runaway one.

`poll_idle` (`--poll-idle`, off by default) also holds the CPU wake-up latency at 0 while the process
lives (`hold_cpu_latency`: Linux PM QoS, as cyclictest does). Idle CPUs then poll instead of
halting, so a woken process runs at once and with warm caches: less CPU per process and quicker
wake-ups. But the CPUs never sleep while a run lasts (that time is the idle loop's, in no
process's figure), and on a VM the host may stop the always-busy vCPUs for milliseconds at a time.
docs/benchmarks.md, has the figures of both on this project's machine.

Every live loop starts with `freeze_heap()`, so that the garbage collector does not stall it.

`WakeAdvance` says how early to set a timer so that the wake-up lands on its deadline (the bus
process's frame ends).

CPU placement (`hil up`, on by default): the master gets a CPU of its own and everything else shares
the others, so that the emulated hardware does not take the master's core from it between slots.
"""

from __future__ import annotations

import ctypes
import gc
import os
import struct

POLICIES = ("realtime", "nice", "none")
FIFO_LEVEL = {"bus": 30, "device": 20}  # SCHED_FIFO priorities: the medium above the devices on it
NICENESS = -10
CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"  # Linux PM QoS: the wake-up latency every CPU must keep
_latency_fd: int | None = None


class WakeAdvance:
    """How long before a deadline to set a sleep's timer, so that the wake-up lands on the deadline
    (the rest is waited out on the CPU, see `BusServer.serve`): a wake-up from a timer comes some
    20-60 us late here (the machine's floor, docs/benchmarks.md), a frame's delivery with it.

    The advance is the `quantile` of the last `window` wake-ups' lateness, at most `limit`: at the
    lower quartile a quarter of the wake-ups come early and wait a few microseconds, the others are
    that much less late. A machine that wakes faster gets a smaller advance, and waits less."""

    def __init__(self, initial: float = 30e-6, quantile: float = 0.25, window: int = 256,
                 limit: float = 100e-6) -> None:
        self.value = initial
        self.quantile = quantile
        self.window = window
        self.limit = limit
        self._late: list[float] = []

    def record(self, lateness: float) -> None:
        """A wake-up `lateness` s after the timer (set `value` before its deadline) should have fired."""
        self._late.append(lateness)
        if len(self._late) >= self.window:
            self._late.sort()
            self.value = min(self.limit, max(0.0, self._late[int(self.quantile * len(self._late))]))
            self._late.clear()

    def record_many(self, lateness) -> None:
        """`record` each, in order (the bus's compiled loop hands them over in batches)."""
        for late in lateness:
            self.record(late)

    def wait_out(self, woke: float, timer: float, slept: bool, deadline: float, clock) -> float:
        """After a sleep whose timer was set at `timer` (`value` before `deadline`) ended at `woke`:
        record how late it came if it slept, and wait on the CPU until `deadline` (on `clock`).
        The time then."""
        if slept:
            self.record(woke - timer)
        now = woke
        while now < deadline:
            now = clock()
        return now


def freeze_heap() -> None:
    """Collect once, then move every object alive (the imports, models and codecs of start-up) to
    the garbage collector's permanent generation, so that a full collection in the loop scans only
    what the loop made. With all that a process imports (python-can, cantools, numpy, Pinocchio:
    about 45 000 objects) a full collection takes 8-18 ms, and stalled the emulated bus for 16-28 ms
    in the middle of a run (docs/benchmarks.md; benchmarks/bench_live.py --floor-only)."""
    gc.collect()
    gc.freeze()


def tighten_timer_slack() -> None:
    """Ask Linux for 1 us timer slack (default 50 us), so sleeps wake closer to their deadline."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(29, 1, 0, 0, 0)  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        pass


def hold_cpu_latency() -> bool:
    """Ask the kernel that no CPU take longer than 0 us to wake while this process lives (idle CPUs
    then poll instead of halting); False where it refuses (it needs root) or has no PM QoS."""
    global _latency_fd
    if _latency_fd is not None:
        return True
    try:
        fd = os.open(CPU_LATENCY_DEVICE, os.O_WRONLY)
    except OSError:
        return False
    try:
        os.write(fd, struct.pack("i", 0))
    except OSError:
        os.close(fd)
        return False
    _latency_fd = fd  # kept open: closing it (or exiting) withdraws the request
    return True


def release_cpu_latency() -> None:
    global _latency_fd
    if _latency_fd is not None:
        os.close(_latency_fd)
        _latency_fd = None


def raise_priority(role: str, policy: str = "realtime", poll_idle: bool = False) -> str:
    """Apply `policy` to this process as an emulated `role` ("bus" or "device"), and with
    `poll_idle` hold the CPU wake-up latency at 0; says what it got."""
    got = _apply_policy(role, policy)
    if poll_idle:
        got += ("; idle CPUs poll (CPU wake-up latency held at 0)" if hold_cpu_latency()
                else "; idle CPUs not kept polling (no access to /dev/cpu_dma_latency: it needs root)")
    return got


def _apply_policy(role: str, policy: str) -> str:
    if policy not in POLICIES:
        raise ValueError(f"priority policy must be one of {', '.join(POLICIES)}, got {policy!r}")
    if policy == "realtime":
        level = FIFO_LEVEL[role]
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(level))
            return f"real-time priority (SCHED_FIFO {level})"
        except (PermissionError, OSError, AttributeError):
            pass  # no right to it: try nice
    if policy in ("realtime", "nice"):
        try:
            os.setpriority(os.PRIO_PROCESS, 0, NICENESS)
            return f"priority raised (nice {NICENESS})"
        except (PermissionError, OSError, AttributeError):
            return "priority unchanged (raising it needs root or CAP_SYS_NICE)"
    return "priority unchanged"


def master_cpu_split() -> tuple[set[int], set[int]] | None:
    """(CPUs for the emulated hardware, CPU for the master) out of those this process may use: the
    master gets the last one to itself, the rest go to the buses, devices and supervisor. None with
    fewer than two CPUs, or where the OS has no CPU affinity."""
    try:
        allowed = sorted(os.sched_getaffinity(0))
    except AttributeError:
        return None
    if len(allowed) < 2:
        return None
    return set(allowed[:-1]), {allowed[-1]}


def pin(pid: int, cpus: set[int]) -> bool:
    """Restrict a process (0: this one) to `cpus`; False where the OS refuses."""
    try:
        os.sched_setaffinity(pid, cpus)
        return True
    except (AttributeError, OSError):
        return False
