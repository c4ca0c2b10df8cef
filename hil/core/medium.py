"""A CAN bus as a medium: one frame on the wire at a time, lowest identifier wins arbitration.

Sans-IO like the nodes: the runtime tells it the time. Frames submitted while the bus is busy wait;
when the bus goes idle, the pending frame with the lowest arbitration priority value wins (identifier,
then, for equal base identifiers, standard before extended); frames of equal priority go in
submission order. A frame is delivered to every other node at its end-of-frame time, which is also
its timestamp. Statistics: frames and bits per identifier, busy time, queueing delay.

With a `hil.core.faults.FaultInjector`, frames can be hit by errors (the failed attempt holds the bus up to
the error and for the error frame; the frame is retransmitted at the next arbitration) or dropped
before they reach the wire, and a node whose transmissions keep failing goes bus-off for a while
(`hil.core.faults.ErrorCounters`). Without one the medium draws nothing.

`Medium` is compiled (hil/core/_cmedium.c, built by `pip install`): the simulator and the live bus
process both use it, so there is one timing model. `ReferenceMedium` is the same medium in Python,
kept as the reference the compiled one is tested against frame by frame (tests/test_medium_compiled.py);
nothing else uses it. docs/compiled-core.md says what is compiled and how it is built.
"""

from __future__ import annotations

import heapq
import math
from collections import Counter
from dataclasses import dataclass, field

import can

from hil.core.faults import ErrorCounters, FaultInjector
from hil.core.timing import _cmedium, reference_frame_bits


def priority(frame: can.Message) -> int:
    """Arbitration order key: lower wins. Compares the 11-bit base id first, as the bus does."""
    if frame.is_extended_id:
        return ((frame.arbitration_id >> 18) << 19) | (1 << 18) | (frame.arbitration_id & 0x3FFFF)
    return frame.arbitration_id << 19


@dataclass
class BusStats:
    frames: int = 0
    bits: int = 0
    busy_time: float = 0.0
    per_id: Counter = field(default_factory=Counter)  # frames carried (delivered)
    max_wait: float = 0.0  # longest time a frame waited for the bus
    error_frames: int = 0  # transmissions hit by an injected error (each retransmitted)
    errors_per_id: Counter = field(default_factory=Counter)
    dropped_per_id: Counter = field(default_factory=Counter)  # injected drops: never on the wire
    bus_off: int = 0  # times a node went bus-off
    lost_bus_off_per_id: Counter = field(default_factory=Counter)  # frames lost to a node being bus-off

    def load(self, duration: float) -> float:
        return self.busy_time / duration if duration > 0 else 0.0

    def faults_summary(self) -> dict:
        """The injected faults' counts (identifiers as 0x hex keys)."""
        return {"error_frames": self.error_frames, "errors_per_id": hex_counts(self.errors_per_id),
                "dropped": sum(self.dropped_per_id.values()), "dropped_per_id": hex_counts(self.dropped_per_id),
                "bus_off": self.bus_off, "lost_bus_off": sum(self.lost_bus_off_per_id.values()),
                "lost_bus_off_per_id": hex_counts(self.lost_bus_off_per_id)}


def hex_counts(counts: Counter) -> dict[str, int]:
    """Counts per identifier with the identifiers as 0x hex keys, in order (for JSON)."""
    return {f"0x{k:03X}": n for k, n in sorted(counts.items())}


def _record_frame(ident: int, flags: int, dlc: int, data: bytes) -> can.Message:
    """The can.Message of a frame the compiled medium took in as a wire record (for the fault rules)."""
    remote = bool(flags & 2)
    return can.Message(arbitration_id=ident, is_extended_id=bool(flags & 1), is_remote_frame=remote, dlc=dlc,
                       data=None if remote else data, check=False)


class Medium(_cmedium.Medium):
    """The medium, compiled: what `ReferenceMedium` does, the same times to the last bit.

    Also, for the live bus process (hil.live.busserver), `read_records` (a client's wire records
    into the queue, without a can.Message each) and `deliver` (the frame that has ended, to every
    client whose acceptance filters pass it); see hil/core/_cmedium.c."""

    def __init__(self, name: str, bitrate: float, faults: FaultInjector | None = None) -> None:
        counters = ErrorCounters(bitrate) if faults is not None and bitrate > 0 else None
        super().__init__(name, float(bitrate), faults, counters, _record_frame)
        self._counters = counters
        self._leaving: set[object] = set()  # senders gone whose frames the bus still carries

    def forget(self, sender: object) -> None:
        """`sender` has left the bus (the bus process drops a client whose socket ended): its error
        counter goes once nothing of it waits for the bus or is on the wire (what it sent before it
        went is still carried, and counted as before); so does that of any sender that left before
        it and whose last frame has gone since."""
        if self._counters is None:
            return
        self._leaving.add(sender)
        for gone in [s for s in self._leaving if not self.queued_of(s)]:
            self._counters.forget(gone)
            self._leaving.discard(gone)

    @property
    def _pending(self) -> list[tuple[int, int, float, can.Message, object]]:
        """The waiting frames as `ReferenceMedium` keeps them, in no order (for tests)."""
        return self.pending()

    @property
    def stats(self) -> BusStats:
        """The statistics so far (a snapshot)."""
        c = self._counts()
        return BusStats(frames=c["frames"], bits=c["bits"], busy_time=c["busy_time"], per_id=Counter(c["per_id"]),
                        max_wait=c["max_wait"], error_frames=c["error_frames"],
                        errors_per_id=Counter(c["errors_per_id"]), dropped_per_id=Counter(c["dropped_per_id"]),
                        bus_off=c["bus_off"], lost_bus_off_per_id=Counter(c["lost_bus_off_per_id"]))


class ReferenceMedium:
    """The medium in Python: the reference `Medium` is tested against (tests/test_medium_compiled.py)."""

    def __init__(self, name: str, bitrate: float, faults: FaultInjector | None = None) -> None:
        if bitrate <= 0:
            raise ValueError("bitrate must be positive")
        self.name = name
        self.bitrate = float(bitrate)
        self.faults = faults
        self._counters = ErrorCounters(bitrate) if faults is not None else None
        self._failing = False  # the frame on the wire is hit by an injected error
        # its pending entry, to go back in the queue (None if its sender went bus-off)
        self._retry: tuple[int, int, float, can.Message, object] | None = None
        self.stats = BusStats()
        self._pending: list[tuple[int, int, float, can.Message, object]] = []
        self._seq = 0
        self.current: tuple[float, float, can.Message, object] | None = None  # start, end, frame, sender
        self.last_end = -math.inf

    def submit(self, now: float, frame: can.Message, sender: object = None) -> None:
        if self.faults is not None and self._counters is not None:  # (both or neither)
            if self._counters.off(sender, now):
                self.stats.lost_bus_off_per_id[frame.arbitration_id] += 1
                return
            if self.faults.drops(frame, now):
                self.stats.dropped_per_id[frame.arbitration_id] += 1
                return
        heapq.heappush(self._pending, (priority(frame), self._seq, now, frame, sender))
        self._seq += 1

    @property
    def idle(self) -> bool:
        return self.current is None

    @property
    def failing(self) -> bool:
        """Whether the frame on the wire is hit by an injected error (it will not be delivered)."""
        return self._failing

    @property
    def queued(self) -> int:
        return len(self._pending)

    def next_event(self) -> float:
        """End time of the frame on the wire, else inf (pending frames start at `try_start`)."""
        return self.current[1] if self.current is not None else math.inf

    def try_start(self, now: float, back_to_back: bool = False) -> bool:
        """If the bus is idle and frames are waiting, start the winner of arbitration at `now`.

        With `back_to_back` (the live runtime, which wakes up a little late and learns of frames after
        they arrived) the bus's real history is replayed: the next frame starts when the bus was
        free and a frame was waiting (the previous end, or the first arrival since), won by the lowest
        identifier among the frames waiting then, as on a real bus."""
        if self.current is not None or not self._pending:
            return False
        if back_to_back:
            # the bus was free from max(last end, first arrival): arbitration is among the frames
            # waiting at that instant, which may be before `now`
            now = min(now, max(self.last_end, min(entry[2] for entry in self._pending)))
            entry = min(entry for entry in self._pending if entry[2] <= now)
            self._pending.remove(entry)
            heapq.heapify(self._pending)
        else:
            entry = heapq.heappop(self._pending)
        _, _, ready, frame, sender = entry
        bits = reference_frame_bits(frame)
        st = self.stats
        failed = self.faults.error_bits(frame, bits, now) if self.faults is not None else None
        if failed is not None:  # on the wire until the error and its error frame, then retransmitted
            end = now + failed / self.bitrate
            self.current = (now, end, frame, sender)
            self._failing = True
            st.error_frames += 1
            st.errors_per_id[frame.arbitration_id] += 1
            st.busy_time += end - now
            assert self._counters is not None  # errors are injected only with fault rules, which count them
            if self._counters.failed(sender, end):  # bus-off: this frame and the sender's waiting ones are lost
                st.bus_off += 1
                lost = [e for e in self._pending if e[4] is sender]
                self._pending = [e for e in self._pending if e[4] is not sender]
                heapq.heapify(self._pending)
                for e in [entry, *lost]:
                    st.lost_bus_off_per_id[e[3].arbitration_id] += 1
            else:
                self._retry = entry
            return True
        if self._counters is not None:
            self._counters.succeeded(sender)
        end = now + bits / self.bitrate
        self.current = (now, end, frame, sender)
        wait = now - ready
        st.frames += 1
        st.bits += bits
        st.busy_time += end - now
        st.per_id[frame.arbitration_id] += 1
        if wait > st.max_wait:
            st.max_wait = wait
        return True

    def finish(self, now: float) -> tuple[can.Message, object] | None:
        """The frame that ends at or before `now` (timestamped with its end time), else None."""
        if self.current is None or self.current[1] > now:
            return None
        _, end, frame, sender = self.current
        self.current = None
        self.last_end = end
        if self._failing:  # an injected error: nobody receives it, it waits for the bus again
            self._failing = False
            if self._retry is not None:
                heapq.heappush(self._pending, self._retry)
                self._retry = None
            return None
        frame.timestamp = end
        return frame, sender
