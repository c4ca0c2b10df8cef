"""The live runner's frame batching, on a virtual clock: which wake-ups happen and what the node sees."""

import bisect
import math
import time

import can
import pytest

import hil.live.runner as runner_module
import hil.results.timebase as timebase
from hil.core.node import Node
from hil.live.runner import NodeRunner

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
        now = self.t
        self.t += self.tick
        return now

    def time(self):
        return self.t + 1000.0

    def thread_time(self):
        self.cpu_reads = getattr(self, "cpu_reads", 0) + 1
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

    def __init__(self, arrivals, loopback=False):
        self.clock = None
        self.frames = [can.Message(arbitration_id=0x181 + k % 7, data=bytes(8), timestamp=t - 50e-6 + 1000.0)
                       for k, t in enumerate(arrivals)]
        self.arrivals = list(arrivals)
        self.sent = []
        self.loopback = loopback  # hand every frame sent back as a received one 30 us later (udp_multicast)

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
        if self.loopback:
            t = self.clock.t + 30e-6
            at = bisect.bisect(self.arrivals, t)
            self.arrivals.insert(at, t)
            self.frames.insert(at, can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data),
                                               timestamp=t + 1000.0))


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


def run(monkeypatch, batch, batch_lead, wake_advance=None, late=1e-6, tick=1e-8, log_when_sent=(), loopback=False,
        measure_cpu=True):
    epoch = 100.0
    # three frames per timer period, at uneven times, for 20 periods
    arrivals = [epoch + k * PERIOD + offset for k in range(20) for offset in OFFSETS]
    bus = FakeBus(arrivals, loopback)
    clock = Clock(bus, late, tick)
    bus.clock = clock
    monkeypatch.setattr(runner_module, "time", clock)
    monkeypatch.setattr(timebase, "time", clock)  # the wall clock's offset (hil.results.timebase)
    monkeypatch.setattr(runner_module, "select", clock)
    frozen = []
    monkeypatch.setattr(runner_module, "freeze_heap", lambda: frozen.append(clock.t))  # not pytest's heap
    node = TimerNode(batch)
    node.clock = clock
    logged = []

    def frame_log(channel, msg):
        logged.append(msg)
        clock.order.append("log")

    r = NodeRunner(node, {"arm": bus}, epoch, frame_log=frame_log, batch_lead=batch_lead,
                   wake_advance=wake_advance, log_when_sent=set(log_when_sent), measure_cpu=measure_cpu)
    r.stats.lateness = []  # every sample, here (a run keeps them in a fixed-size histogram)
    end = 20 * PERIOD - 1e-9
    clock.draining_from = epoch + end
    r.run(until=end)
    assert frozen == [pytest.approx(epoch, abs=1e-5)]  # the start-up heap is frozen once, before the loop
    node.lateness = r.stats.lateness
    node.stats_of_run = r.stats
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


def test_batching_wakes_once_per_timer_instead_of_once_per_frame(monkeypatch):
    _, plain, _, _ = run(monkeypatch, False, LEAD)
    node, batched, logged, bus = run(monkeypatch, True, LEAD)
    plain_sleeps, batched_sleeps = plain.sleeps, batched.sleeps
    assert len(plain_sleeps) >= 4 * 19  # a wake-up for every frame and every timer
    assert all(watched for watched, _ in plain_sleeps)
    assert len(batched_sleeps) <= 20 + 1  # one per timer: the rest of the lead is waited out on the CPU
    assert not any(watched for watched, _ in batched_sleeps)  # the buses are only polled
    # each sleep ends the lead (batch_lead until the first window of batches is full) before the timer
    lead_wakes = [s for _, s in batched_sleeps if s > LEAD + 1e-5]
    assert len(lead_wakes) >= 19 and all(math.isclose(s, PERIOD - LEAD, abs_tol=5e-6) for s in lead_wakes[1:])
    timers = [t for kind, t in node.seen if kind == "timer"]
    assert timers == pytest.approx([k * PERIOD for k in range(20)])
    assert max(node.lateness[1:]) < 1e-6  # on time: the lead was waited out, not slept
    # frames are logged only after the timer's frame went out, and none is lost
    text = " ".join(batched.order)
    assert "frame log" not in text[:text.rindex("send")] and len(logged) == 60  # (the run's end logs the rest)
    assert "frame log" in " ".join(plain.order)  # without batching each frame is logged as it comes


def test_the_batch_lead_becomes_what_handing_over_the_batch_takes(monkeypatch):
    """After a window of batches the lead is their handling time's upper decile plus BATCH_MARGIN:
    on a clock that moves 1 us per reading (a batch takes some microseconds), the sleeps end that
    much before the timer instead of batch_lead, and the timers still fire on time."""
    monkeypatch.setattr(runner_module, "BATCH_WINDOW", 8)
    node, clock, logged, _ = run(monkeypatch, True, LEAD, tick=1e-6)
    leads = [PERIOD - s for _, s in clock.sleeps if s > 1e-4][10:]  # after the first window (8 batches)
    handled = max(leads) - runner_module.BATCH_MARGIN
    assert leads and all(lead < LEAD / 2 for lead in leads) and 0 < handled < 40e-6
    late = node.lateness[1:]
    assert min(late) >= 0.0 and max(late) < 10e-6  # a few of the clock's ticks
    assert len([kind for kind, _ in node.seen if kind == "frame"]) == 60 and len(logged) == 60


@pytest.mark.parametrize("batch", [False, True])
def test_a_runner_told_not_to_measure_cpu_reads_no_cpu_clock_and_runs_the_same(monkeypatch, batch):
    """The emulated devices' runners (measure_cpu=False) read no CPU clock; the node sees what it
    sees with the figures kept, and the timers' lateness is still counted. A runner that measures
    reads the clock around one handling in CPU_SAMPLED of each kind (the 20 timers' first, 9th and
    17th; one frame in 8 of the 60)."""
    assert runner_module.CPU_SAMPLED == 8
    measured, clock, logged, _ = run(monkeypatch, batch, LEAD)
    stats = measured.stats_of_run
    assert (stats.timer_cpu.n, stats.frame_cpu.n, clock.cpu_reads) == (3, 8, 2 * (3 + 8))
    plain, clock, plain_logged, _ = run(monkeypatch, batch, LEAD, measure_cpu=False)
    assert getattr(clock, "cpu_reads", 0) == 0
    assert plain.stats_of_run.frame_cpu.n == plain.stats_of_run.timer_cpu.n == 0
    assert plain.seen == measured.seen and len(plain_logged) == len(logged) == 60
    assert len(plain.lateness) == len(measured.lateness) == 20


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
    if batch:  # the lead's rest is waited out on the CPU: on time even without an advance
        assert 0.0 <= min(node.lateness[1:]) and max(node.lateness[1:]) < 2e-6
    else:
        assert min(node.lateness[1:]) > 29e-6  # the first timer is due at once
    for advance in (40e-6, 20e-6):
        node, *_ = run(monkeypatch, batch, LEAD, WakeAdvance(initial=advance, window=10**9), late=30e-6,
                       tick=1e-7)
        frames = [t for kind, t in node.seen if kind == "frame"]
        assert len(frames) == 60  # every frame still reaches the node
        late = node.lateness[1:]
        assert min(late) >= 0.0  # never early
        if advance > 30e-6 or batch:  # early enough (or the lead's rest waited out): on time, to the tick
            assert max(late) < 2e-6
        else:  # 10 us late instead of 30
            assert all(math.isclose(t, 10e-6, abs_tol=2e-6) for t in late)


@pytest.mark.parametrize("batch", [False, True])
@pytest.mark.parametrize("loopback", [False, True])
def test_on_a_bus_without_echo_sent_frames_are_logged_when_sent_and_loopbacks_dropped(monkeypatch, batch, loopback):
    """An interface that does not echo (log_when_sent): every frame sent is logged once, as sent
    (not is_rx, the time of sending); where the interface hands it back as a received frame
    (udp_multicast) that copy is neither logged nor given to the node; the run ends without
    waiting for echoes."""
    node, clock, logged, bus = run(monkeypatch, batch, LEAD, log_when_sent=["arm"], loopback=loopback)
    frames = [t for kind, t in node.seen if kind == "frame"]
    expected = [k * PERIOD + offset - 50e-6 for k in range(20) for offset in OFFSETS]
    # the other nodes' frames only (batching, the last comes after the last timer: not read)
    assert len(frames) >= 59 and frames == pytest.approx(expected[:len(frames)], abs=1e-9)
    own = [m for m in logged if not m.is_rx]
    assert len(own) == len(bus.sent) == 20 and len(logged) == len(frames) + 20
    assert [m.timestamp for m in own] == pytest.approx([t + 1000.0 for t, _ in bus.sent])
    assert all(m.channel == "arm" and m.arbitration_id == 0x201 for m in own)
    assert clock.t < 100.0 + 20 * PERIOD + 0.01  # no wait for echoes at the end


def test_a_frame_like_one_sent_is_not_a_loopback_after_the_window(monkeypatch):
    """A received frame equal to one sent longer than LOOPBACK_WINDOW ago reaches the node."""
    monkeypatch.setattr(runner_module, "LOOPBACK_WINDOW", 10e-6)  # shorter than the loopback's 30 us
    node, _, logged, bus = run(monkeypatch, False, LEAD, log_when_sent=["arm"], loopback=True)
    assert len([kind for kind, _ in node.seen if kind == "frame"]) == 60 + len(bus.sent) == 80
    assert len(logged) == 60 + 2 * len(bus.sent)


class BurstNode(Node):
    """Sends one frame per timer, 1 ms apart, `count` of them, then is finished."""

    def __init__(self, count):
        super().__init__()
        self.count = count
        self.sent = 0

    @property
    def finished(self):
        return self.sent >= self.count

    def next_wakeup(self):
        return self.sent * 0.001

    def on_timer(self, now):
        self.sent += 1
        return [can.Message(arbitration_id=0x201, data=bytes([self.sent]), channel="arm")]


@pytest.mark.parametrize("echo", [True, False])
def test_the_last_frames_echoes_are_awaited_on_a_bus_read_by_a_thread(echo):
    """python-can's virtual bus has no file descriptor (a reader thread feeds the runner): the run
    still ends with every echo logged, even the last frame's; a bus that does not echo is reported."""
    with can.Bus(interface="virtual", channel="runner-echo", receive_own_messages=echo) as bus:
        logged = []
        r = NodeRunner(BurstNode(5), {"arm": bus}, time.monotonic(), frame_log=lambda ch, msg: logged.append(msg))
        r.run()
    assert [m.data[0] for m in logged if not m.is_rx] == ([1, 2, 3, 4, 5] if echo else [])
    assert r.missing_echoes() == ({} if echo else {"arm": (5, 0)})
