"""`hil replay`: put a log's frames back on a bus with their original timing.

All frames are scheduled on one monotonic clock: frame i is to start at
start + (its original start-of-frame time - the first frame's) / speed, its start-of-frame time
being its end-of-frame timestamp minus its duration at the log's bitrate, so that on the emulated
medium it ends when it ended in the log. Reported: how late each frame was handed to the bus (the
replay's own timing error) and, where the bus echoes frames with their end-of-frame time (the
emulated medium), how far those end times were from the log's.

Onto the emulated bus (`hil`, a bus process that takes timed frames), every frame is handed over
LEAD s ahead of its start time, with that time (`EmulatedBus.send_at`): the bus process enters it
into arbitration at that time, so that where it lands on the wire is the bus's timing, not this
process's wake-ups'. The frames are handed over in batches (a wake-up every BATCH s, not one per
frame). A frame handed over after its start time (this process stalled for more than LEAD - BATCH)
goes at once and is counted late (by the bus: `timed_late` in its statistics; here: the send
lateness). The bus keeps a timed sender's frames in the order they were handed over.

Onto other interfaces (SocketCAN, ...), each frame is sent at its time. Where the bus echoes frames,
at most one replayed frame per bus is in flight: a frame is sent only after the previous one's echo
came back. On schedule this changes nothing (the echo arrives by the next frame's start time); when
the replay runs late, it keeps the log's order instead of letting frames that queue up together be
reordered by arbitration.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path

import can

from hil.core.timing import frame_bits
from hil.live.busopen import ECHO_WINDOW, Loopbacks, marks_own_frames, open_bus
from hil.live.realtime import freeze_heap, tighten_timer_slack
from hil.logs.mcaplog import LogError, read_log, run_values
from hil.results.percentiles import percentiles_us
from hil.results.timebase import wall_clock_offset

DEFAULT_BITRATE = 500_000  # of a bus the log gives no (valid) bitrate for
LEAD = 0.05  # s: how long before its start time a frame is handed to a bus that takes timed frames
BATCH = 0.01  # s: the frames due within this much after the first are handed over at one wake-up


@dataclass
class ReplayPlan:
    frames: list[tuple[str, can.Message, float]]  # bus, frame, send offset (s from the first, at speed 1)
    bitrates: dict[str, int]
    warnings: list[str]  # what the log lacks or has that is odd, for the user


def plan(log: Path, buses=None, ids=None) -> ReplayPlan:
    contents = read_log(log)
    meta, warned = run_values(contents, log)
    missing = sorted(set(buses or ()) - set(contents.buses))
    if missing:
        raise LogError(f"--bus {', '.join(missing)}: {log} has no such bus; its buses: "
                       f"{', '.join(sorted(contents.buses)) or 'none (no frames)'}")
    # the log's bitrates where it has them: a bus opened at another is refused (see hil.live.canbus)
    bitrates = {key[len("bitrate_"):]: value for key, value in meta.items() if key.startswith("bitrate_")}
    chosen = [(bus, msg) for bus, msg in contents.frames
              if (not buses or bus in buses) and (not ids or msg.arbitration_id in ids) and not msg.is_error_frame]
    if not chosen:
        raise LogError(f"{log}: no frames to replay (buses {', '.join(sorted(contents.buses)) or 'none'}"
                       + (f", identifiers {', '.join(f'0x{i:X}' for i in sorted(ids))}" if ids else "") + ")")
    starts = [msg.timestamp - frame_bits(msg) / bitrates.get(bus, DEFAULT_BITRATE) for bus, msg in chosen]
    t0 = min(starts)
    return ReplayPlan([(bus, msg, start - t0) for (bus, msg), start in zip(chosen, starts)], bitrates,
                      contents.warnings + warned)


def replay(log: Path, interface: str = "hil", channel: str | None = None, buses=None, ids=None,
           speed: float = 1.0, loop: int = 1, echo=print) -> dict:
    """Replay `log` (only `buses`, only identifiers `ids`) `loop` times at `speed` onto `interface`
    (each logged bus onto the channel of its name, or all onto `channel`); the replay's statistics."""
    if speed <= 0:
        raise ValueError("--speed must be > 0")
    replay_plan = plan(log, buses, ids)
    for text in replay_plan.warnings:
        echo(f"warning: {text}")
    bus_names = sorted({bus for bus, _, _ in replay_plan.frames})
    if channel is not None and len(bus_names) > 1:
        raise LogError(f"{log}: frames of {len(bus_names)} buses ({', '.join(bus_names)}): choose one with --bus "
                       f"to replay onto --channel {channel}")
    tighten_timer_slack()
    targets, echoing = open_targets(bus_names, interface, channel, replay_plan.bitrates)
    collector = EchoCollector(targets)
    freeze_heap()  # the plan's frames: a full collection while pacing them would stall the replay
    collector.start()
    timed = all(getattr(target, "timed_sends", False) for target in targets.values())
    try:
        if timed:
            paced = send_timed(replay_plan, targets, speed, loop)
        else:
            paced = send_paced(replay_plan, targets, echoing, collector, speed, loop)
    finally:
        collector.stop()
        for target in targets.values():
            target.shutdown()
    end_errors = []
    for name in bus_names:
        got, want = collector.echoes[name], paced.scheduled_end[name]
        if len(got) == len(want):  # only where the bus echoed every frame
            end_errors += [g - w for g, w in zip(got, want)]
    return {"frames": paced.sent, "buses": bus_names, "speed": speed, "loops": loop, "timed": timed,
            "late": sum(late > 0 for late in paced.lateness) if timed else None, "least_ahead_s": paced.least_ahead,
            "send_lateness_us": percentiles_us(paced.lateness),
            "end_of_frame_error_us": percentiles_us(end_errors) if end_errors else None}


def open_targets(bus_names: list[str], interface: str, channel: str | None,
                 bitrates: dict[str, int]) -> tuple[dict[str, can.BusABC], dict[str, bool]]:
    """A bus for every logged bus (at the log's bitrate where it has one), and whether to wait for
    each frame's echo before the next on it (see the module's doc). LogError if one cannot be opened
    (the others are shut down)."""
    targets: dict[str, can.BusABC] = {}
    echoing: dict[str, bool] = {}
    try:
        for name in bus_names:
            config = {"interface": interface, "channel": channel or name}
            if name in bitrates:
                config["bitrate"] = bitrates[name]
            targets[name], echoes_own = open_bus(config, receive_own=True)
            echoing[name] = echoes_own and interface in ("hil", "socketcan")
    except (can.CanError, OSError, ValueError, RuntimeError) as exc:
        for target in targets.values():
            target.shutdown()
        raise LogError(f"cannot open {interface} bus {channel or name}: {exc}") from exc
    return targets, echoing


class EchoCollector:
    """One thread per bus that keeps the bus timestamps of the echoes of the replay's own frames.
    Own frames are told by what was sent, not by is_rx (on SocketCAN every frame of this host comes
    marked not is_rx), except on the emulated bus, which marks them itself."""

    def __init__(self, targets: dict[str, can.BusABC]) -> None:
        self.targets = targets
        self.echoes: dict[str, list[float]] = {name: [] for name in targets}
        self._sent_frames = {name: Loopbacks(ECHO_WINDOW) for name in targets}
        self._sent_lock = threading.Lock()
        self._stop = threading.Event()
        self._readers = [threading.Thread(target=self._collect, args=(name, bus), daemon=True)
                         for name, bus in targets.items()]

    def start(self) -> None:
        for reader in self._readers:
            reader.start()

    def sent(self, name: str, frame: can.Message) -> None:
        """Note a frame about to be sent on bus `name` (before the send: its echo may be read before
        send returns)."""
        with self._sent_lock:
            self._sent_frames[name].sent(frame, time.monotonic())

    def _collect(self, name: str, bus: can.BusABC) -> None:
        while not self._stop.is_set():
            try:
                msg = bus.recv(0.05)
            except can.CanError:
                return
            if msg is None:
                continue
            if marks_own_frames(bus):
                own = not msg.is_rx
            else:
                with self._sent_lock:
                    own = self._sent_frames[name].is_loopback(msg, time.monotonic())
            if own:
                self.echoes[name].append(msg.timestamp)

    def stop(self) -> None:
        self._stop.set()
        for reader in self._readers:
            reader.join(1.0)


@dataclass
class Paced:
    sent: int  # frames sent
    lateness: list[float]  # s, each send after its time (timed: after its start time, 0 if before)
    scheduled_end: dict[str, list[float]]  # bus -> UNIX time each frame should have ended on the wire
    least_ahead: float | None = None  # s, timed: the shortest time a frame was handed over before its start


def send_timed(replay_plan: ReplayPlan, targets: dict[str, can.BusABC], speed: float, loop: int) -> Paced:
    """Hand the plan's frames to buses that take timed frames, each LEAD s before its start time (the
    module's doc), `loop` times over. LogError if a send fails."""
    paced = Paced(0, [], {name: [] for name in targets})
    period = (replay_plan.frames[-1][2] + 0.001)
    start = time.monotonic() + LEAD  # (the first frames are handed over at once)
    unix_start = wall_clock_offset() + start
    bitrates = replay_plan.bitrates
    frames = replay_plan.frames
    count = len(frames)
    lateness, scheduled_end = paced.lateness, paced.scheduled_end
    for k in range(loop):
        i = 0
        while i < count:
            first = start + (k * period + frames[i][2]) / speed  # the next frame's start time
            while (delay := first - LEAD + BATCH - time.monotonic()) > 0:
                time.sleep(delay)
            horizon = time.monotonic() + LEAD  # every frame to start before then, now
            while i < count:
                bus, msg, offset = frames[i]
                at = start + (k * period + offset) / speed
                if at > horizon and at > first:
                    break
                out = can.Message(arbitration_id=msg.arbitration_id, data=msg.data, dlc=msg.dlc,
                                  is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame)
                try:
                    targets[bus].send_at(out, at)
                except can.CanError as exc:
                    raise LogError(f"replay stopped after {paced.sent} frames: {exc}") from exc
                ahead = at - time.monotonic()
                lateness.append(max(0.0, -ahead))
                if paced.least_ahead is None or ahead < paced.least_ahead:
                    paced.least_ahead = ahead
                duration = frame_bits(msg) / bitrates.get(bus, DEFAULT_BITRATE)
                scheduled_end[bus].append(unix_start + (k * period + offset) / speed + duration)
                paced.sent += 1
                i += 1
    last = start + (loop - 1) * period / speed + frames[-1][2] / speed
    while (delay := last - time.monotonic()) > 0:  # the frames handed ahead go out
        time.sleep(delay)
    time.sleep(0.2)  # the last echoes
    return paced


def send_paced(replay_plan: ReplayPlan, targets: dict[str, can.BusABC], echoing: dict[str, bool],
               collector: EchoCollector, speed: float, loop: int) -> Paced:
    """Send the plan's frames at their times on one monotonic clock (see the module's doc), `loop`
    times over; where a bus echoes, each after the previous one's echo. LogError if a send fails."""
    bus_names = list(targets)
    sent_on: dict[str, int] = {name: 0 for name in bus_names}
    echoes = collector.echoes
    paced = Paced(0, [], {name: [] for name in bus_names})
    period = (replay_plan.frames[-1][2] + 0.001)
    start = time.monotonic() + 0.05
    unix_start = wall_clock_offset() + start
    for k in range(loop):
        for bus, msg, offset in replay_plan.frames:
            target = start + (k * period + offset) / speed
            while (delay := target - time.monotonic()) > 0:
                time.sleep(delay)
            if echoing[bus] and sent_on[bus]:
                wait_until = time.monotonic() + 0.05
                while len(echoes[bus]) < sent_on[bus] and time.monotonic() < wait_until:
                    time.sleep(0.0001)
                if len(echoes[bus]) < sent_on[bus]:
                    echoing[bus] = False  # this bus does not echo after all: stop waiting
            out = can.Message(arbitration_id=msg.arbitration_id, data=msg.data, dlc=msg.dlc,
                              is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame)
            collector.sent(bus, out)
            try:
                targets[bus].send(out)
            except can.CanError as exc:
                raise LogError(f"replay stopped after {paced.sent} frames: {exc}") from exc
            sent_on[bus] += 1
            paced.lateness.append(time.monotonic() - target)
            duration = frame_bits(msg) / replay_plan.bitrates.get(bus, DEFAULT_BITRATE)
            paced.scheduled_end[bus].append(unix_start + (k * period + offset) / speed + duration)
            paced.sent += 1
    time.sleep(0.2)  # the last echoes
    return paced
