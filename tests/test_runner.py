"""The live runner's frame batching, on a virtual clock: which wake-ups happen and what the node sees."""

import math

import can
import pytest

import hil.live.runner as runner_module
from hil.live.runner import NodeRunner
from hil.node import Node

PERIOD = 0.001  # the node's timer
LEAD = 150e-6
OFFSETS = (0.00012, 0.00047, 0.00093)  # frame arrivals in each period; the last in the lead window


class Clock:
    """Stands in for the runner's `time` and `select` modules: time moves only when it sleeps, and
    every sleep ends 1 us late."""

    def __init__(self, bus, late=1e-6, tick=0.0):
        self.late = late  # how late a sleep ends
        self.tick = tick  # how far time moves at each reading of the clock (a CPU waiting on it)
        self.t = 100.0
        self.bus = bus
        self.sleeps = []  # (watched fds?, seconds), while the node runs
        self.draining_from = math.inf  # the runner's last wait for its echoes starts here
        self.order = []  # "frame" (given to the node), "log", "send", in the order they happened

    # time
    def monotonic(self):
        self.t += self.tick
        return self.t

    def time(self):
        return self.t + 1000.0

    def thread_time(self):
        return 0.0

    # select
    def select(self, rlist, wlist, xlist, timeout):
        if self.t < self.draining_from:
            self.sleeps.append((bool(rlist), timeout))
        wake = self.t + timeout + self.late  # a sleep ends a little late, as a real one does
        if rlist:  # woken early by the next frame on the bus
            arrival = self.bus.next_arrival()
            if arrival is not None and arrival < wake:
                self.t = max(self.t, arrival)
                return [self.bus.fileno()], [], []
        self.t = wake
        return [], [], []


class FakeBus:
    """Frames that arrive at given (virtual) times, stamped with their bus time 50 us earlier."""

    def __init__(self, arrivals):
        self.clock = None
        self.frames = [can.Message(arbitration_id=0x181 + k % 7, data=bytes(8), timestamp=t - 50e-6 + 1000.0)
                       for k, t in enumerate(arrivals)]
        self.arrivals = list(arrivals)
        self.sent = []

    def fileno(self):
        return 7

    def next_arrival(self):
        return self.arrivals[0] if self.arrivals else None

    def recv(self, timeout=None):
        if self.arrivals and self.arrivals[0] <= self.clock.t:
            self.arrivals.pop(0)
            msg = self.frames.pop(0)
            msg.is_rx = True
            return msg
        return None

    def send(self, msg):
        self.sent.append((self.clock.t, msg))
        self.clock.order.append("send")


class TimerNode(Node):
    """A timer every PERIOD; remembers what it saw, and when."""

    def __init__(self, batch):
        super().__init__()
        self.batch = batch
        self.next = 0.0
        self.seen = []  # ("frame", node time given, bus time) or ("timer", time)

    @property
    def batch_frames(self):
        return self.batch

    def next_wakeup(self):
        return self.next

    def on_frame(self, now, frame):
        self.seen.append(("frame", now))
        self.clock.order.append("frame")
        return []

    def on_timer(self, now):
        self.seen.append(("timer", self.next))
        self.next += PERIOD
        return [can.Message(arbitration_id=0x201, data=bytes(8), channel="arm")]


def run(monkeypatch, batch, batch_lead, wake_advance=None, late=1e-6, tick=0.0):
    epoch = 100.0
    # three frames per timer period, at uneven times, for 20 periods
    arrivals = [epoch + k * PERIOD + offset for k in range(20) for offset in OFFSETS]
    bus = FakeBus(arrivals)
    clock = Clock(bus, late, tick)
    bus.clock = clock
    monkeypatch.setattr(runner_module, "time", clock)
    monkeypatch.setattr(runner_module, "select", clock)
    frozen = []
    monkeypatch.setattr(runner_module, "freeze_heap", lambda: frozen.append(clock.t))  # not pytest's heap
    node = TimerNode(batch)
    node.clock = clock
    logged = []

    def frame_log(channel, msg):
        logged.append(msg.timestamp)
        clock.order.append("log")

    r = NodeRunner(node, {"arm": bus}, epoch, frame_log=frame_log, batch_lead=batch_lead,
                   wake_advance=wake_advance)
    end = 20 * PERIOD - 1e-9
    clock.draining_from = epoch + end
    r.run(until=end)
    assert frozen == [pytest.approx(epoch, abs=1e-5)]  # the start-up heap is frozen once, before the loop
    node.lateness = r.stats.lateness
    return node, clock, logged, bus


@pytest.mark.parametrize("batch", [False, True])
def test_every_frame_reaches_the_node_before_the_next_timer_with_its_bus_time(monkeypatch, batch):
    node, clock, logged, _ = run(monkeypatch, batch, LEAD)
    frames = [t for kind, t in node.seen if kind == "frame"]
    assert len(frames) == 60 and frames == sorted(frames)
    expected = [k * PERIOD + offset - 50e-6 for k in range(20) for offset in OFFSETS]
    assert frames == pytest.approx(expected, abs=1e-9)  # bus times, not the time of reading
    timers = [t for kind, t in node.seen if kind == "timer"]
    assert timers == pytest.approx([k * PERIOD for k in range(20)])
    for index, (kind, t) in enumerate(node.seen):  # each timer comes after all frames that ended before it
        if kind == "timer":
            assert all(ft < t for k, ft in node.seen[:index] if k == "frame")
            assert all(ft > t for k, ft in node.seen[index:] if k == "frame")
    assert len(logged) == 60


def test_batching_wakes_twice_per_timer_instead_of_once_per_frame(monkeypatch):
    _, plain, _, _ = run(monkeypatch, False, LEAD)
    node, batched, logged, bus = run(monkeypatch, True, LEAD)
    plain_sleeps, batched_sleeps = plain.sleeps, batched.sleeps
    assert len(plain_sleeps) >= 4 * 19  # a wake-up for every frame and every timer
    assert all(watched for watched, _ in plain_sleeps)
    assert len(batched_sleeps) <= 2 * 20 + 1  # two per timer
    assert not any(watched for watched, _ in batched_sleeps)  # the buses are only polled
    # the first sleep of each period ends LEAD before the timer
    lead_wakes = [s for _, s in batched_sleeps if s > LEAD + 1e-5]
    assert len(lead_wakes) >= 19 and all(math.isclose(s, PERIOD - LEAD, abs_tol=5e-6) for s in lead_wakes[1:])
    # frames are logged only after the timer's frame went out, and none is lost
    text = " ".join(batched.order)
    assert "frame log" not in text[:text.rindex("send")] and len(logged) == 60  # (the run's end logs the rest)
    assert "frame log" in " ".join(plain.order)  # without batching each frame is logged as it comes


def test_a_node_that_answers_frames_is_never_batched(monkeypatch):
    _, clock, _, _ = run(monkeypatch, False, LEAD)
    assert all(watched for watched, _ in clock.sleeps) and len(clock.sleeps) > 70
    _, clock, _, _ = run(monkeypatch, True, None)  # and a runner without batch_lead never batches
    assert all(watched for watched, _ in clock.sleeps) and len(clock.sleeps) > 70


@pytest.mark.parametrize("batch", [False, True])
def test_a_wake_advance_makes_the_timer_fire_on_time(monkeypatch, batch):
    """Sleeps that end 30 us late: the timer fires 30 us late, unless the runner sets it early by a
    wake advance and waits out the rest (on a clock that moves 0.1 us per reading)."""
    from hil.live.realtime import WakeAdvance

    node, *_ = run(monkeypatch, batch, LEAD, late=30e-6, tick=1e-7)
    assert min(node.lateness[1:]) > 29e-6  # the first timer is due at once
    for advance in (40e-6, 20e-6):
        node, *_ = run(monkeypatch, batch, LEAD, WakeAdvance(initial=advance, window=10**9), late=30e-6,
                       tick=1e-7)
        frames = [t for kind, t in node.seen if kind == "frame"]
        assert len(frames) == 60  # every frame still reaches the node
        late = node.lateness[1:]
        assert min(late) >= 0.0  # never early
        if advance > 30e-6:  # early enough: on time, to the clock's tick
            assert max(late) < 2e-6
        else:  # 10 us late instead of 30
            assert all(math.isclose(t, 10e-6, abs_tol=2e-6) for t in late)
