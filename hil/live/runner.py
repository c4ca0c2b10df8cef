"""Drive a sans-IO node with python-can buses and the wall clock.

The node's time is ``time.monotonic() - epoch`` (CLOCK_MONOTONIC is the same in every process of
the machine, so all processes of a run share one clock). Frames are read with `select` on the
buses' file descriptors where the interface has one (the emulated bus, SocketCAN), else with one
reader thread per bus. A frame is handed to the node with its bus timestamp as the time (converted
to node time; the time of reading where the timestamp is missing or implausible), as the simulator
does. Every timer wake-up's lateness is recorded; one later than `deadline_tolerance` is a deadline
miss.

While the node says `batch_frames` (the master in its run phase), a runner given `batch_lead` does
not wake for each frame: it sleeps until a lead before the node's next timer, hands the node every
frame that has arrived, waits out the rest of the lead on the CPU, hands it the few that came
meanwhile and fires the timer; the frames are logged after the timer's frames are sent. One wake-up
per timer instead of one per frame and timer. The lead is what handing over the batch took (the
upper decile of the last BATCH_WINDOW batches, `batch_lead_tracker`) plus BATCH_MARGIN, at most `batch_lead`
(also the lead until the first window is full): long enough that the timer fires on time, short
enough that little is spent waiting. Figures: docs/benchmarks.md. On the emulated bus, with a log
that takes records (`record_log`), a batch's frames go to the node's compiled steady state as the
bus's records, without a message per frame, and to the log as records (hil/live/_cintake.c).

With a `wake_advance` (hil.live.realtime.WakeAdvance; every live node has one) the sleep to a timer
ends that much early and the rest is waited out on the CPU, so that the timer fires on time rather
than as late as the machine's wake-ups.
"""

from __future__ import annotations

import math
import queue
import select
import signal
import threading
import time
from dataclasses import dataclass, field

import can

from hil.core.node import Node

try:
    from hil.live._cintake import intake
except ImportError:  # not built: every batch as messages
    intake = None  # type: ignore[assignment]
from hil.live.busopen import ECHO_WINDOW, LOOPBACK_WINDOW, Loopbacks, marks_own_frames
from hil.live.realtime import WakeAdvance, freeze_heap
from hil.results.percentiles import Histogram
from hil.results.timebase import wall_clock_offset


@dataclass
class RunnerStats:
    # fixed-size histograms (hil.results.percentiles), not lists: a run of any length takes the same memory
    lateness: Histogram = field(default_factory=Histogram)  # s, timer wake-ups after their deadline
    # (one handling in CPU_SAMPLED of each kind measured: the percentiles and max are the sample's)
    timer_cpu: Histogram = field(default_factory=Histogram)  # s of CPU per timer wake-up handled
    frame_cpu: Histogram = field(default_factory=Histogram)  # s of CPU per frame received (and logged, unless batched)
    deadline_misses: int = 0
    sent: int = 0
    received: int = 0
    send_errors: int = 0

    def summary(self) -> dict:
        return {"timer_lateness_us": self.lateness.summary_us(),
                "timer_cpu_us": self.timer_cpu.summary_us(), "frame_cpu_us": self.frame_cpu.summary_us(),
                "deadline_misses": self.deadline_misses, "sent": self.sent, "received": self.received,
                "send_errors": self.send_errors}


def lost_reason(exc: BaseException) -> str:
    """Why a bus connection failed, in a few words ("connection reset"), from python-can's error."""
    cause = exc.__cause__ or exc.__context__
    for kind, text in ((ConnectionResetError, "connection reset"), (BrokenPipeError, "connection broken"),
                       (ConnectionAbortedError, "connection aborted")):
        if isinstance(exc, kind) or isinstance(cause, kind):
            return text
    message = str(exc)
    if message.endswith(" closed"):  # the emulated bus's end of file: the bus process closed it
        return "connection closed"
    return message or type(exc).__name__


def _connection_lost(exc: BaseException) -> bool:
    """A send error that means the bus is gone (the emulated bus's socket), not a full queue."""
    return isinstance(exc.__cause__ or exc.__context__, ConnectionError)


# One handling (a timer, a frame, a batch of records) in CPU_SAMPLED has its CPU measured for
# `stats`: the thread's CPU clock is a system call (1.5 us on a virtual machine, two per handling,
# about 1% of a core for a master at 1200 slots/s), and a sample of the handlings gives the same
# percentiles.
CPU_SAMPLED = 8
BATCH_MARGIN = 20e-6  # s added to the batch's handling time in the lead (hil.live.runner's doc)
BATCH_WINDOW = 64  # batches over which the lead's handling time is taken


def batch_lead_tracker(batch_lead: float) -> WakeAdvance:
    """The lead's handling time: the upper decile of the last BATCH_WINDOW batches' handling times,
    at most `batch_lead` less BATCH_MARGIN, which it is until the first window is full."""
    limit = max(0.0, batch_lead - BATCH_MARGIN)
    return WakeAdvance(initial=limit, quantile=0.9, window=BATCH_WINDOW, limit=limit)


class NodeRunner:
    def __init__(self, node: Node, buses: dict[str, can.BusABC], epoch: float,
                 deadline_tolerance: float = 0.001, on_interrupt=None, frame_log=None, after_step=None,
                 batch_lead: float | None = None, wake_advance: WakeAdvance | None = None,
                 log_when_sent: set[str] | frozenset = frozenset(), on_bus_lost=None,
                 measure_cpu: bool = True, record_log=None) -> None:
        """`frame_log(channel, frame)` sees every frame received, including the echoes of the node's
        own frames (buses opened with receive_own_messages), which are not given to the node. On the
        channels in `log_when_sent` (interfaces that do not echo) it sees the node's frames as they
        are sent instead, stamped with the time of sending; where such an interface hands them back as
        received frames (udp_multicast), those copies (hil.live.busopen.Loopbacks) are neither logged
        again nor given to the node. On every other channel a received frame is the echo of the
        node's own frame if it equals one the node sent and whose echo is awaited (Loopbacks,
        ECHO_WINDOW), except on the emulated bus, which marks echoes itself (is_rx): python-can's
        `is_rx` is no guide on SocketCAN, where every frame created on the host, another process's
        included, comes marked not is_rx (hil.live.busopen). Frames given to the node and logged as
        received have is_rx True, echoes and frames logged when sent is_rx False.
        `after_step()` runs after every handled frame or timer (while batching, after the timer
        only). `batch_lead`: see the module's doc (None: every frame is handled as it arrives).
        `wake_advance` (hil.live.realtime.WakeAdvance): set the timer's sleep that much early and
        wait out the rest, so that the timer fires on time (None: sleep to the timer).
        A bus whose connection fails (its bus process died: "connection reset") is lost: the runner
        stops reading and sending on it, sets `fault` ("bus arm lost: connection reset") and calls
        `on_bus_lost(now, channel, fault)` (the master stops the arm and finishes); without one it
        stops running. It never raises for a lost bus. `measure_cpu=False` leaves the CPU figures
        of `stats` (timer_cpu, frame_cpu) empty: two system calls fewer per wake-up for a node
        whose figures nobody reads (the emulated devices); with it, one handling in CPU_SAMPLED is
        measured.
        `record_log` (hil.live.logwriter.ProcessLog, whose `frame` `frame_log` calls): while
        batching, the frames go to it as records (`prefix`, `records`), and a bus that hands over
        records (hil.live.canbus.EmulatedBus.ready_records) has them taken by the node's compiled
        steady state without a message per frame (hil.live._cintake), where the node's steady state
        has a record path (hil/_ccapi.h); the rest as before. Without it the batches go through
        `frame_log` and messages."""
        self.node = node
        self.frame_log = frame_log
        self.after_step = after_step
        self.buses = buses
        self.epoch = epoch
        self.deadline_tolerance = deadline_tolerance
        self.on_interrupt = on_interrupt
        self.batch_lead = batch_lead
        self.wake_advance = wake_advance
        self.log_when_sent = frozenset(log_when_sent) if frame_log is not None else frozenset()
        self._loopbacks = {channel: Loopbacks(LOOPBACK_WINDOW) for channel in self.log_when_sent}
        # the frames sent whose echo may come back, on the buses whose is_rx cannot be trusted
        self._echoes = {channel: Loopbacks(ECHO_WINDOW) for channel, bus in buses.items()
                        if channel not in self.log_when_sent and not marks_own_frames(bus)}
        self._unlogged: list[tuple[str, can.Message]] = []  # frames whose logging waits for the timer
        self.record_log = record_log if frame_log is not None else None
        self._unlogged_records = bytearray()  # ... as records, with a record_log
        self._prefixes: dict[str, bytes] = {}  # channel -> record_log.prefix(channel)
        self._batching = False
        self._handling = batch_lead_tracker(batch_lead) if batch_lead is not None else None
        self._batch_woke: float | None = None  # when the lead's sleep ended, until the batch is handed over
        self.stats = RunnerStats()
        self._sent_on = {channel: 0 for channel in buses}
        self._echoed_on = {channel: 0 for channel in buses}
        self.interrupted = False
        self.error: Exception | None = None
        self.on_bus_lost = on_bus_lost
        self._cpu = time.thread_time if measure_cpu else None
        self._cpu_turns: dict[str, int] = {}  # per channel and for the timer: handlings since the last measured
        self.lost: dict[str, str] = {}  # channel -> why its bus was lost
        self.fault: str | None = None  # the first bus lost, as a named fault
        self._stop = threading.Event()
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._wall_offset = wall_clock_offset()  # frame timestamps are on the wall clock
        self._fds = {}
        self._filters: dict[str, list[dict] | None] = {}  # the node's lists as last programmed into each bus
        for channel, bus in buses.items():
            filters = self._filters[channel] = node.acceptance_filters(channel)
            if filters is not None:
                bus.set_filters(filters)
            try:
                fd = bus.fileno()
            except (AttributeError, NotImplementedError, OSError):
                fd = -1
            self._fds[channel] = fd
        # the buses whose batches the node's steady state may take as records (hil.live._cintake)
        self._record_buses = {channel for channel, bus in buses.items()
                              if intake is not None and hasattr(bus, "ready_records") and marks_own_frames(bus)
                              and channel not in self.log_when_sent and (frame_log is None or self.record_log is not None)}

    def missing_echoes(self) -> dict[str, tuple[int, int]]:
        """(sent, echoed) of every channel awaiting echoes where fewer came back than were sent: on
        an interface that accepted receive_own_messages but does not echo, the log lacks the node's
        frames."""
        return {channel: (sent, self._echoed_on[channel]) for channel, sent in self._sent_on.items()
                if self._echoed_on[channel] < sent and channel not in self.lost}

    def now(self) -> float:
        return time.monotonic() - self.epoch

    def frame_time(self, msg: can.Message, now: float) -> float:
        """Node time of a received frame: its bus timestamp if that lies in the last second, else now."""
        t = (msg.timestamp or 0.0) - self._wall_offset - self.epoch
        return min(t, now) if now - 1.0 < t else now

    def install_signal_handlers(self) -> None:
        def handler(signum, frame):
            self.interrupted = True

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)

    def _send(self, frames: list[can.Message]) -> None:
        if not frames:
            return
        default = next(iter(self.buses))
        for frame in frames:
            channel = frame.channel or default
            bus = self.buses.get(channel)
            if bus is None:
                continue
            if channel in self.lost:
                self.stats.send_errors += 1
                continue
            try:
                bus.send(frame)
            except can.CanError as exc:
                self.stats.send_errors += 1
                if _connection_lost(exc):
                    self._lose(channel, exc)
                continue
            self.stats.sent += 1
            if channel in self.log_when_sent:
                self._log_sent(channel, frame)
            else:
                self._sent_on[channel] += 1  # its echo is awaited at the end (_drain)
                if (echoes := self._echoes.get(channel)) is not None:
                    echoes.sent(frame, time.monotonic())

    def _log_sent(self, channel: str, frame: can.Message) -> None:
        """Log a frame just sent on a bus that does not echo, as its echo would be (not is_rx)."""
        self._loopbacks[channel].sent(frame, time.monotonic())
        frame.timestamp = time.time()
        frame.is_rx = False
        frame.channel = channel
        if self._batching:
            self._log_later(channel, frame)
        else:
            self.frame_log(channel, frame)

    def _deliver(self, channel: str, msg: can.Message) -> None:
        if channel in self.log_when_sent:
            if self._loopbacks[channel].is_loopback(msg, time.monotonic()):
                return  # the copy of a frame sent, already logged
            own = False  # the interface does not echo: every other frame is another node's
        elif (echoes := self._echoes.get(channel)) is not None:
            own = echoes.is_loopback(msg, time.monotonic())  # one of ours, whatever is_rx says
        else:
            own = not msg.is_rx  # the emulated bus marks the echoes of a client's own frames
        msg.is_rx = not own
        msg.channel = channel
        clock = self._cpu_clock(channel) if not own else None  # (an echo's handling is not timed)
        cpu = clock() if clock is not None else 0.0
        if self.frame_log is not None:
            if self._batching:
                self._log_later(channel, msg)
            else:
                self.frame_log(channel, msg)
        if own:
            self._echoed_on[channel] += 1
            return  # the echo of our own frame: logged, not an input
        self.stats.received += 1
        node, now = self.node, self.frame_time(msg, self.now())
        steady = node.steady  # (its frame stands for on_frame where it answers, the filters left as they were)
        out = steady.frame(node, now, msg) if steady is not None else None
        if out is None:
            out = node.on_frame(now, msg)
            self._refilter()  # (before its answers go: a master may send to a new COB-ID once it has the reply)
        self._send(out)
        if self.after_step is not None and not self._batching:
            self.after_step()
        if clock is not None:
            self.stats.frame_cpu.append(clock() - cpu)

    def _cpu_clock(self, kind: str):
        """The CPU clock if this handling (of the timer, "", or on a channel) is one of those
        measured (one in CPU_SAMPLED of each kind, the first included), else None."""
        if self._cpu is None:
            return None
        turn = self._cpu_turns.get(kind, 0)
        self._cpu_turns[kind] = turn + 1 if turn + 1 < CPU_SAMPLED else 0
        return self._cpu if turn == 0 else None

    def _refilter(self) -> None:
        """Program the node's acceptance filters again where a frame changed them (a joint's RPDO
        given a new COB-ID by SDO, a reset of communication): the node keeps the same list object
        while they stay, so this is one comparison per bus."""
        for channel, given in self._filters.items():
            filters = self.node.acceptance_filters(channel)
            if filters is given:
                continue
            self._filters[channel] = filters
            if filters != given and channel not in self.lost:
                try:
                    self.buses[channel].set_filters(filters)
                except (can.CanError, OSError) as exc:
                    self._lose(channel, exc)

    def _lose(self, channel: str, exc: BaseException) -> None:
        """The bus of `channel` is gone: name the fault, tell the node's owner (or stop)."""
        if channel in self.lost:
            return
        reason = lost_reason(exc)
        self.lost[channel] = reason
        fault = f"bus {channel} lost: {reason}"
        if self.fault is None:
            self.fault = fault
        if self.on_bus_lost is not None:
            self.on_bus_lost(self.now(), channel, fault)

    def _read_or_lose(self, channel: str, bus: can.BusABC) -> None:
        try:
            self._read_ready(channel, bus)
        except can.CanError as exc:
            self._lose(channel, exc)

    def _log_later(self, channel: str, msg: can.Message) -> None:
        """Log the frame with the batch, after the timer (as a record, with a record_log)."""
        if self.record_log is not None:
            self._unlogged_records += self.record_log.frame_record(msg, channel)
        else:
            self._unlogged.append((channel, msg))

    def _prefix(self, channel: str) -> bytes:
        prefix = self._prefixes.get(channel)
        if prefix is None:
            prefix = self._prefixes[channel] = self.record_log.prefix(channel)
        return prefix

    def _log_unlogged(self) -> None:
        for channel, msg in self._unlogged:
            self.frame_log(channel, msg)
        self._unlogged.clear()
        if self._unlogged_records:
            self.record_log.records(bytes(self._unlogged_records))
            self._unlogged_records.clear()

    def _sleep_to(self, wake: float, now: float, timeout: float, fds: list) -> set:
        """Sleep until the node's timer at `wake` (node time; at most `timeout` s from `now`) or until
        a frame comes on `fds`; the fds that are readable. With a `wake_advance` the timer is set
        that much early and the rest is waited out on the CPU, so that the node's timer fires on
        time rather than as late as the machine's wake-ups."""
        advance = self.wake_advance
        if advance is None or wake > now + timeout:  # no advance, or woken before the timer anyway
            return set(select.select(fds, [], [], max(0.0, timeout))[0])
        target = wake - advance.value
        ready = set(select.select(fds, [], [], max(0.0, target - now))[0])
        if not ready:
            advance.wait_out(self.now(), target, target > now, wake, self.now)
        return ready

    def _read_ready(self, channel: str, bus: can.BusABC) -> None:
        """Hand the node every frame that has arrived on `bus`, in one read where the interface
        can (the emulated bus's `recv_ready`)."""
        recv_ready = getattr(bus, "recv_ready", None)
        if recv_ready is not None:
            for msg in recv_ready():
                self._deliver(channel, msg)
        else:
            while (msg := bus.recv(0)) is not None:
                self._deliver(channel, msg)

    def _take_records(self, channel: str, bus, records: bytes) -> None:
        """A batch's records: the frames the node's steady state takes as records (hil.live._cintake,
        logged as records with the echoes), the others handed over as messages (`_deliver`). The CPU
        of the records taken is shared among their frames in `stats.frame_cpu`."""
        log = self._unlogged_records if self.record_log is not None else None
        prefix = self._prefix(channel) if log is not None else b""
        end, pos = len(records), 0
        while pos < end:
            clock = self._cpu_clock(channel)
            cpu = clock() if clock is not None else 0.0
            pos, taken, echoes, answer = intake(records, pos, self.node, channel, self.now(), self.epoch,
                                                self._wall_offset, log, prefix)
            if clock is not None:
                if taken:
                    share = (clock() - cpu) / taken
                    for _ in range(taken):
                        self.stats.frame_cpu.append(share)
                else:  # (nothing taken, nothing to measure: the next read is measured)
                    self._cpu_turns[channel] = 0
            self.stats.received += taken
            self._echoed_on[channel] += echoes
            if answer is not None:
                self._send(answer)
            elif pos < end:  # a frame its steady state does not take, as a message
                msg, pos = bus.message_of(records, pos)
                self._deliver(channel, msg)

    def _reader(self, channel: str, bus: can.BusABC) -> None:
        while not self._stop.is_set():
            try:
                msg = bus.recv(0.05)
            except can.CanError as exc:
                self._queue.put((channel, exc))
                return
            if msg is not None:
                self._queue.put((channel, msg))

    def _drain(self, selectable, grace: float = 0.2) -> None:
        """After the node is done: read until every frame it sent has come back as an echo (so the
        frame log has them, e.g. the stop sequence's last zero command), for at most `grace` s."""
        end = time.monotonic() + grace
        while (left := end - time.monotonic()) > 0:
            while not self._queue.empty():  # what the reader threads (buses without a file descriptor) got
                channel, item = self._queue.get_nowait()
                if not isinstance(item, Exception):  # a bus that failed at the end: its echoes are lost
                    self._deliver(channel, item)
            waiting = {ch for ch, sent in self._sent_on.items() if self._echoed_on[ch] < sent and ch not in self.lost}
            if not waiting:
                return
            polled = [(ch, bus, fd) for ch, bus, fd in selectable if ch in waiting]
            if polled:  # (short sleeps where reader threads feed the other channels' echoes)
                select.select([fd for _, _, fd in polled], [], [], left if len(polled) == len(waiting) else 0.005)
                for channel, bus, _ in polled:
                    self._read_or_lose(channel, bus)
            else:
                try:
                    channel, item = self._queue.get(timeout=left)
                except queue.Empty:
                    return
                if not isinstance(item, Exception):
                    self._deliver(channel, item)

    def run(self, until: float = math.inf) -> None:
        """Run until the node is finished, `until` (node time) or an interrupt has been handled."""
        readers = self._start_readers()
        freeze_heap()
        self._batching = False
        self._send(self.node.start(self.now()))
        try:
            self._loop(until)
            self._shut_down()
        except can.CanError as exc:
            self.error = exc
            raise
        finally:
            self._stop_readers(readers)

    def _start_readers(self) -> list[threading.Thread]:
        """Sort the buses into those read with `select` and those read by a thread of their own
        (started here), and decide whether the runner may batch frames."""
        self._threaded = [channel for channel, fd in self._fds.items() if fd < 0]
        readers = [threading.Thread(target=self._reader, args=(channel, self.buses[channel]), daemon=True)
                   for channel in self._threaded]
        for reader in readers:
            reader.start()
        self._selectable = [(channel, self.buses[channel], fd) for channel, fd in self._fds.items() if fd >= 0]
        self._watched_fds = [fd for _, _, fd in self._selectable]
        self._buffered = {bus for _, bus, _ in self._selectable if hasattr(bus, "pending")}
        self._lost_seen = 0  # buses lost so far: the lists above are rebuilt without them
        self._may_batch = self.batch_lead is not None and bool(self._watched_fds) and not self._threaded
        return readers

    def _loop(self, until: float) -> None:
        """Until the node is finished or `until`: read and dispatch the frames that came, fire the
        node's timer when due, else wait for a frame or the timer."""
        node = self.node
        ready: set | tuple = set(self._watched_fds)  # read everything once at start
        interrupt_handled = False
        while not node.finished:
            now = self.now()
            if now >= until:
                break
            if self.interrupted and not interrupt_handled:
                interrupt_handled = True
                if self.on_interrupt is None:
                    break
                self.on_interrupt(now)
            self._read_frames(ready)
            ready = ()
            if len(self.lost) != self._lost_seen:
                if self.on_bus_lost is None:
                    break
                self._forget_lost()
                continue
            steady = node.steady
            wake = steady.wakeup(node) if steady is not None else None
            if wake is None:
                wake = node.next_wakeup()
            now = self.now()
            if now >= wake:
                self._wake_node(now, wake)
                continue
            ready = self._wait(wake, now, min(wake - now, until - now, 0.05))

    def _read_frames(self, ready) -> None:
        """Hand the node the frames on the readable buses (`ready` fds, and those an interface has
        already buffered), then those the reader threads have queued. While batching, a bus that
        hands over records has its batch taken as records (`_take_records`)."""
        buffered = self._buffered
        records_from = self._record_buses if self._batching else ()
        for channel, bus, fd in self._selectable:
            if fd in ready or (bus in buffered and bus.pending()):
                if channel in records_from:
                    try:
                        records = bus.ready_records()
                        if records:
                            self._take_records(channel, bus, records)
                        if records is not None:
                            continue
                    except can.CanError as exc:
                        self._lose(channel, exc)
                        continue
                self._read_or_lose(channel, bus)
        while not self._queue.empty():
            self._dispatch_queued(*self._queue.get_nowait())

    def _dispatch_queued(self, channel: str, item: can.Message | Exception) -> None:
        """A reader thread's frame goes to the node, its bus's failure loses the bus."""
        if isinstance(item, Exception):
            self._lose(channel, item)
        elif channel not in self.lost:
            self._deliver(channel, item)

    def _forget_lost(self) -> None:
        """A bus is gone: watch the others only."""
        self._lost_seen = len(self.lost)
        self._selectable = [entry for entry in self._selectable if entry[0] not in self.lost]
        self._watched_fds = [fd for _, _, fd in self._selectable]
        self._threaded = [channel for channel in self._threaded if channel not in self.lost]
        if not self._watched_fds:  # batching waits on nothing but the node's timers: not without buses to read
            self._may_batch = self._batching = False

    def _wake_node(self, now: float, wake: float) -> None:
        """Fire the node's timer (due at `wake`), send what it returns, log the frames batched
        meanwhile, and count the wake-up's lateness and CPU."""
        self._record_lateness(now - wake)
        self._batch_woke = None  # (a lead's sleep that ended after the timer: its batch is not timed)
        clock = self._cpu_clock("")
        cpu = clock() if clock is not None else 0.0
        node = self.node
        steady = node.steady  # (its timer stands for on_timer where it answers: hil.core.node.Node)
        out = steady.timer(node, now) if steady is not None else None
        self._send(out if out is not None else node.on_timer(now))
        if self._unlogged or self._unlogged_records:
            self._log_unlogged()
        if self.after_step is not None:
            self.after_step()
        if clock is not None:
            self.stats.timer_cpu.append(clock() - cpu)
        self._batching = self._may_batch and self.node.batch_frames

    def _record_lateness(self, late: float) -> None:
        self.stats.lateness.append(late)
        if late > self.deadline_tolerance:
            self.stats.deadline_misses += 1

    def _wait(self, wake: float, now: float, timeout: float) -> set:
        """Wait at most `timeout` s for the node's timer at `wake` or a frame; the readable fds (a
        frame a reader thread queued is handed to the node here)."""
        fds = self._watched_fds
        if self._batching:
            return self._wait_batching(wake, now, timeout, fds)
        if fds and self._threaded:
            return set(select.select(fds, [], [], min(max(0.0, timeout), 0.001))[0])
        if fds:
            return self._sleep_to(wake, now, timeout, fds)
        try:
            channel, item = self._queue.get(timeout=max(0.0, timeout))
        except queue.Empty:
            return set()
        self._dispatch_queued(channel, item)
        return set()

    def _wait_batching(self, wake: float, now: float, timeout: float, fds: list) -> set:
        """While batching (the module's doc): sleep, without watching the buses, until the lead
        before the timer at `wake` (the sleep set early by the wake advance); once the batch read
        then has been handed over, wait out the rest on the CPU. Every bus is read after either."""
        handling, advance = self._handling, self.wake_advance
        early = advance.value if advance is not None else 0.0
        lead = handling.value + BATCH_MARGIN
        if self._batch_woke is not None:  # the batch is handed over: how long that took sets the next leads
            handling.record(now - self._batch_woke)
            self._batch_woke = None
            spin = wake - now <= lead + early
        else:
            spin = now >= wake - lead
        if not spin:
            target = wake - lead - early
            if target - now > timeout:  # woken by the timeout, before the lead
                select.select([], [], [], max(0.0, timeout))
                return set(fds)
            if target > now:
                select.select([], [], [], target - now)
            woke = self.now()
            if advance is not None and target > now:
                advance.record(woke - target)
            self._batch_woke = woke
            return set(fds)
        while now < wake:  # the rest of the lead, on the CPU
            now = self.now()
        return set(fds)

    def _shut_down(self) -> None:
        """The node is done: log the frames still batched and wait for the echoes of its last ones."""
        self._batching = False
        if self.frame_log is not None:
            self._log_unlogged()
            self._drain(self._selectable)

    def _stop_readers(self, readers: list[threading.Thread]) -> None:
        self._stop.set()
        for reader in readers:
            reader.join(timeout=0.5)
