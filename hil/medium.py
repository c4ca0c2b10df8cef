"""A CAN bus as a medium: one frame on the wire at a time, lowest identifier wins arbitration.

Sans-IO like the nodes: the runtime tells it the time. Frames submitted while the bus is busy wait;
when the bus goes idle, the pending frame with the lowest arbitration priority value wins (identifier,
then, for equal base identifiers, standard before extended); frames of equal priority go in
submission order. A frame is delivered to every other node at its end-of-frame time, which is also
its timestamp. Statistics: frames and bits per identifier, busy time, queueing delay.
"""

from __future__ import annotations

import heapq
import math
from collections import Counter
from dataclasses import dataclass, field

import can

from hil.timing import frame_bits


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
    per_id: Counter = field(default_factory=Counter)
    max_wait: float = 0.0  # longest time a frame waited for the bus

    def load(self, duration: float) -> float:
        return self.busy_time / duration if duration > 0 else 0.0


class Medium:
    def __init__(self, name: str, bitrate: float) -> None:
        if bitrate <= 0:
            raise ValueError("bitrate must be positive")
        self.name = name
        self.bitrate = float(bitrate)
        self.stats = BusStats()
        self._pending: list[tuple[int, int, float, can.Message, object]] = []
        self._seq = 0
        self.current: tuple[float, float, can.Message, object] | None = None  # start, end, frame, sender
        self.last_end = -math.inf

    def submit(self, now: float, frame: can.Message, sender: object = None) -> None:
        heapq.heappush(self._pending, (priority(frame), self._seq, now, frame, sender))
        self._seq += 1

    @property
    def idle(self) -> bool:
        return self.current is None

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
        bits = frame_bits(frame)
        end = now + bits / self.bitrate
        self.current = (now, end, frame, sender)
        wait = now - ready
        st = self.stats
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
        frame.timestamp = end
        return frame, sender
