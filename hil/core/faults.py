"""Fault injection on an emulated bus: frames hit by errors, frames that never reach the wire.

A rule is written ``KIND:IDS:PROBABILITY``:

- ``error``: each transmission of a matching frame fails with that probability, as a bit error does
  on a real bus: the bus is busy up to the error (a bit position drawn uniformly over the frame),
  then for an error frame (6-bit error flag, 8-bit delimiter) and the 3-bit intermission; no node
  receives the frame, and the sender's controller retransmits it at the next arbitration, as CAN
  controllers do on their own. The cost is bus time and delay, not a lost frame (unless its node
  goes bus-off, below).
- ``drop``: a matching frame never reaches the wire (the sending node's controller lost or aborted
  it): no node receives it, and the sender gets no echo of it.

A node whose transmissions keep failing goes bus-off, as ISO 11898-1 has it (simplified to the
transmit error counter): +8 for each failed transmission, -1 for each good one; above 255 the node
leaves the bus, the frames it has waiting are lost, and what it sends is lost until 128 x 11 bit
times have passed; then it starts again with a counter of 0 (a controller set to recover on its
own, as SocketCAN's restart-ms does). Error-passive signalling is not modelled. With an error
probability above 1/9 on all of a node's frames, its counter climbs on average.

IDS is ``*`` (every identifier) or a comma-separated list of identifiers and ranges, decimal or hex
(``0x181-0x187,0x080``). PROBABILITY is in (0, 1]. A rule may end in ``@START-END``: it applies only
from START to END, in s of task time (``drop:0x183,0x703:1@2-2.4``: joint 3 silent for 0.4 s at
t = 2 s); live, a bus learns task time 0 from `hil up`'s start signal, and a windowed rule applies
only once it has. The draws come from a generator seeded by the scenario's seed and the bus's
name, so a simulation stays bit-for-bit reproducible; live, they follow the frames' order on the bus.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

import can

KINDS = ("error", "drop")
ERROR_FRAME_BITS = 6 + 8 + 3  # error flag, error delimiter, intermission
END_OF_FRAME_BITS = 7 + 3  # an error is drawn before the end-of-frame field and intermission
TEC_ERROR, TEC_SUCCESS, BUS_OFF_ABOVE = 8, 1, 255  # transmit error counter (ISO 11898-1)
BUS_OFF_RECOVERY_BITS = 128 * 11  # 128 occurrences of 11 recessive bits


class FaultError(ValueError):
    """A fault rule that cannot be read."""


@dataclass(frozen=True)
class FaultRule:
    kind: str
    ids: frozenset[int] | None  # None: every identifier
    probability: float
    spec: str
    window: tuple[float, float] | None = None  # (start, end) in s of task time; None: always

    def matches(self, frame: can.Message) -> bool:
        return self.ids is None or frame.arbitration_id in self.ids


def _ident(text: str, spec: str) -> int:
    try:
        value = int(text, 0)
    except ValueError:
        raise FaultError(f"fault {spec!r}: {text!r} is not an identifier (decimal or 0x hex)") from None
    if not 0 <= value <= 0x1FFFFFFF:
        raise FaultError(f"fault {spec!r}: identifier {text} is out of range (0 .. 0x1FFFFFFF)")
    return value


def parse_rule(spec: str) -> FaultRule:
    """A rule from its text, ``KIND:IDS:PROBABILITY[@START-END]``; FaultError saying what is wrong."""
    body, at, window_text = spec.partition("@")
    window = _window(window_text.strip(), spec) if at else None
    parts = body.split(":")
    if len(parts) != 3:
        raise FaultError(f"fault {spec!r}: expected KIND:IDS:PROBABILITY[@START-END], e.g. error:0x181-0x187:0.01")
    kind, ids_text, p_text = (part.strip() for part in parts)
    if kind not in KINDS:
        raise FaultError(f"fault {spec!r}: unknown kind {kind!r} (expected {' or '.join(KINDS)})")
    ids: set[int] | None = None
    if ids_text != "*":
        ids = set()
        for item in ids_text.split(","):
            first, dash, last = item.strip().partition("-")
            lo = _ident(first.strip(), spec)
            hi = _ident(last.strip(), spec) if dash else lo
            if hi < lo:
                raise FaultError(f"fault {spec!r}: range {item.strip()!r} ends before it starts")
            if hi - lo > 0x7FF:
                raise FaultError(f"fault {spec!r}: range {item.strip()!r} spans more than 2048 identifiers")
            ids.update(range(lo, hi + 1))
    try:
        probability = float(p_text)
    except ValueError:
        raise FaultError(f"fault {spec!r}: probability {p_text!r} is not a number") from None
    if not 0.0 < probability <= 1.0:
        raise FaultError(f"fault {spec!r}: probability must be in (0, 1], got {p_text}")
    return FaultRule(kind, None if ids is None else frozenset(ids), probability, spec, window)


def _window(text: str, spec: str) -> tuple[float, float]:
    start, dash, end = text.partition("-")
    try:
        window = (float(start), float(end)) if dash else None
    except ValueError:
        window = None
    if window is None or not all(math.isfinite(t) for t in window) or window[1] <= window[0]:
        raise FaultError(f"fault {spec!r}: expected @START-END in s of task time with END after START, e.g. @2-2.5")
    return window


class FaultInjector:
    """The rules of one bus and the draws for them."""

    def __init__(self, rules: list[FaultRule], seed: int | str = 0, task_zero: float | None = 0.0) -> None:
        """`task_zero`: the bus's time at task time 0 (None: not known yet, and windowed rules do
        not apply); the simulator's time is task time."""
        self.rules = list(rules)
        self._errors = [r for r in self.rules if r.kind == "error"]
        self._drops = [r for r in self.rules if r.kind == "drop"]
        self.rng = random.Random(str(seed))
        self.task_zero = task_zero

    def _applies(self, rule: FaultRule, frame: can.Message, now: float) -> bool:
        if not rule.matches(frame):
            return False
        if rule.window is not None:
            if self.task_zero is None or not rule.window[0] <= now - self.task_zero < rule.window[1]:
                return False
        return self.rng.random() < rule.probability

    @classmethod
    def from_specs(cls, specs: list[str], seed: int | str = 0, task_zero: float | None = 0.0) -> FaultInjector | None:
        """None when there are no rules (the bus then draws nothing and is exactly as without)."""
        return cls([parse_rule(spec) for spec in specs], seed, task_zero) if specs else None

    def drops(self, frame: can.Message, now: float) -> bool:
        """Whether `frame`, sent at `now` (the bus's time), never reaches the wire."""
        return any(self._applies(rule, frame, now) for rule in self._drops)

    def error_bits(self, frame: can.Message, bits: int, now: float) -> int | None:
        """For a transmission of `frame` (`bits` long) starting at `now`: None if it succeeds, else how
        many bits the failed attempt holds the bus (up to the error, then the error frame and
        intermission)."""
        for rule in self._errors:
            if self._applies(rule, frame, now):
                return self.rng.randint(1, max(1, bits - END_OF_FRAME_BITS)) + ERROR_FRAME_BITS
        return None


class ErrorCounters:
    """Each sending node's transmit error counter, and which nodes are bus-off until when.

    Only what differs from a fresh node is kept: a counter that is back at 0 has no entry (nor has a
    node that just went bus-off: it starts again at 0), and a node that has recovered has no
    bus-off time, so a bus whose clients come and go keeps no entry per client that ever failed a
    frame. `forget` drops a node that has left."""

    def __init__(self, bitrate: float) -> None:
        self.tec: dict[object, int] = {}  # the nodes whose counter is above 0
        self.off_until: dict[object, float] = {}
        self.recovery = BUS_OFF_RECOVERY_BITS / bitrate

    def failed(self, sender: object, end: float) -> bool:
        """A transmission of `sender`'s failed (its error frame ends at `end`): True if that sent
        it bus-off."""
        tec = self.tec.get(sender, 0) + TEC_ERROR
        if tec > BUS_OFF_ABOVE:
            self.tec.pop(sender, None)  # back at 0 when it recovers
            self.off_until[sender] = end + self.recovery
            return True
        self.tec[sender] = tec
        return False

    def succeeded(self, sender: object) -> None:
        tec = self.tec.get(sender, 0)
        if tec > TEC_SUCCESS:
            self.tec[sender] = tec - TEC_SUCCESS
        elif tec:
            del self.tec[sender]

    def off(self, sender: object, now: float) -> bool:
        """Whether `sender` is bus-off at `now` (it recovers once the time has passed)."""
        until = self.off_until.get(sender)
        if until is None:
            return False
        if now >= until:
            del self.off_until[sender]
            return False
        return True

    def forget(self, sender: object) -> None:
        """`sender` has left the bus for good (nothing of it waits or is on the wire): its counter
        and bus-off time go (were it to come back, it would start as a fresh node)."""
        self.tec.pop(sender, None)
        self.off_until.pop(sender, None)


def bus_faults(specs: list[str], seed: int, channel: str, task_zero: float | None = 0.0) -> FaultInjector | None:
    """The injector of one bus of a run: its rules, draws seeded by the run's seed and the bus's name."""
    return FaultInjector.from_specs(list(specs), f"{seed}:{channel}", task_zero)
