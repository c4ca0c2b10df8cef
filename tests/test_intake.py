"""A live node's batched frames taken as records (hil/live/_cintake.c) against the runner's message
path for the same records: a master fed records through `intake` and one given the messages the bus
interface makes of them (EmulatedBus.message_of, as recv_ready would) must send the same frames and
end in the same state after each record, to the bit, and the log must get the same bytes."""

from __future__ import annotations

import math
import threading
import time

import can
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from hil.live._cintake import intake, log_record
from hil.live.wire import FLAG_CONTROL, FLAG_OWN, RECORD, control, pack, unpack
from tests.test_master_compiled import _key, _outcome, _pair, _state, actions, step_frame

EPOCH, WALL = 1000.0, 1.7e9  # the node's epoch on CLOCK_MONOTONIC, the wall clock's offset from it
PREFIX = b"F\x00"


def _record(frame: can.Message, t: float, own: bool = False) -> bytes:
    """The bus's record of a frame that ended at node time t (hil.live.wire: the wall clock)."""
    record = pack(frame, t + EPOCH + WALL)
    return record[:12] + bytes((record[12] | (FLAG_OWN if own else 0),)) + record[13:] if own else record


def _message(record: bytes, channel: str) -> can.Message:
    msg, own = unpack(record, channel)
    msg.is_rx = not own
    return msg


def _frame_time(record: bytes, now: float) -> float:
    """hil.live.runner.NodeRunner.frame_time, for the record's message."""
    t = (_message(record, "x").timestamp or 0.0) - WALL - EPOCH
    return min(t, now) if now - 1.0 < t else now


def _steps_to_frames(nodes, steps):
    """The frames of the property test's actions (tests/test_master_compiled.py), with their times."""
    now = 0.01
    for kind, index, a, x, y, how in steps:
        if kind == "advance":
            now += x
            continue
        if kind in ("sent", "phase"):
            yield kind, index, a, x, now
            continue
        yield "frame", step_frame(nodes, kind, index, a, x, y, how), how, index % 3 == 0, now


def _run(task: str, estimator: str, steps, late: float) -> dict:
    """Each frame goes as a record (one in three an echo of the master's own frame) to one master
    through intake and, as its message, to the other through on_frame (steady state first, as the
    runner's deliver does); `late`: how long after the frame the read is (beyond a second: the
    frame's time is the read's)."""
    nodes, (by_records, reference) = _pair(task, estimator)
    counts = {"taken": 0, "echoes": 0, "handed": 0}
    for kind, *rest in _steps_to_frames(nodes, steps):
        if kind == "sent":
            index, _, x, now = rest
            for m in (by_records, reference):
                m._unanswered[index] = (x, now + 0.002)
            continue
        if kind == "phase":
            _, a, _, _ = rest
            for m in (by_records, reference):
                m.phase = a
            continue
        frame, how, own, now = rest
        channel = frame.channel
        record = _record(frame, now, own)
        read_at = now + late
        log = bytearray()
        pos, taken, echoes, answer = intake(record, 0, by_records, channel, read_at, EPOCH, WALL, log, PREFIX)
        msg = _message(record, channel)
        if own:  # an echo: logged, not an input (hil.live.runner)
            assert (pos, taken, echoes, answer) == (RECORD.size, 0, 1, None)
            assert bytes(log) == PREFIX + pack(msg)
            counts["echoes"] += 1
            continue
        t = _frame_time(record, read_at)
        if pos == 0:  # not taken: nothing done, the runner hands the message over
            assert (taken, echoes, answer, bytes(log)) == (0, 0, None, b"")
            out_a = _outcome(by_records.on_frame, t, _message(record, channel))
            counts["handed"] += 1
        else:
            assert (pos, taken, echoes) == (RECORD.size, 1, 0)
            assert bytes(log) == PREFIX + pack(msg)  # what ProcessLog.frame writes for the message
            out_a = answer if answer is not None else []
            counts["taken"] += 1
        out_r = _outcome(reference.on_frame, t, msg)
        if isinstance(out_r, Exception):
            assert repr(out_a) == repr(out_r)
        else:
            assert [_key(f) for f in out_a] == [_key(f) for f in out_r]
        assert _state(by_records) == _state(reference)
    return counts


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(["force", "line"]), st.sampled_from(["ideal", "frames"]), st.lists(actions, max_size=60),
       st.sampled_from([0.0, 2e-4, 1.5]))
def test_records_taken_by_the_steady_state_are_the_messages_handed_over(task, estimator, steps, late):
    _run(task, estimator, steps, late)


def test_run_phase_records_are_taken_and_the_rest_handed_over():
    steps = [("sent", 2, 0, 0.3, 0.0, ""), ("state", 2, 0x0627, 0.1, 0.2, "ok"), ("advance", 0, 0, 0.001, 0.0, ""),
             ("force", 0, 1, 9.5, 0.0, "ok"), ("state", 1, 0x0627, 0.1, 0.2, "ok"),
             ("state", 4, 0x0627, 0.1, 0.2, "remote"), ("other", 2, "emcy", 0.0, 0.0, "")]
    counts = _run("force", "frames", steps, 2e-4)  # (the force frame's index is 0: it comes as an echo)
    assert counts == {"taken": 2, "echoes": 1, "handed": 2}


def test_a_batch_stops_at_what_must_be_handed_over_and_goes_on_after_it():
    nodes, (master, _) = _pair("force", "frames")
    codec = nodes.codec
    ok = [_record(codec.state(i, 0x0627, 0.1 * i, 0.0), 0.01) for i in range(3)]
    emcy = _record(codec.emcy(1, 0x8400, 1, 3.0), 0.01)
    echo = _record(codec.command(0, 0x0F, 0.5), 0.01, own=True)
    records = ok[0] + echo + ok[1] + emcy + ok[2]
    log = bytearray()
    pos, taken, echoes, answer = intake(records, 0, master, codec.channel, 0.02, EPOCH, WALL, log, PREFIX)
    assert (pos, taken, echoes, answer) == (3 * RECORD.size, 2, 1, None)  # stopped at the EMCY
    assert len(log) == 3 * (len(PREFIX) + RECORD.size)
    pos, taken, echoes, answer = intake(records, pos + RECORD.size, master, codec.channel, 0.02, EPOCH, WALL, log,
                                        PREFIX)
    assert (pos, taken, echoes, answer) == (len(records), 1, 0, None)
    assert len(log) == 4 * (len(PREFIX) + RECORD.size)
    # a control record stops a batch too; so does a node without a steady state
    control_record = control(1)
    assert control_record[12] & FLAG_CONTROL
    assert intake(control_record + ok[0], 0, master, codec.channel, 0.02, EPOCH, WALL, None, b"")[:3] == (0, 0, 0)
    master.steady = None
    assert intake(ok[0], 0, master, codec.channel, 0.02, EPOCH, WALL, None, b"")[:3] == (0, 0, 0)
    assert intake(echo, 0, master, codec.channel, 0.02, EPOCH, WALL, None, b"")[:3] == (RECORD.size, 0, 1)


@given(st.binary(min_size=RECORD.size, max_size=RECORD.size))
def test_the_log_gets_the_record_pack_makes_of_the_records_message(record):
    record = record[:12] + bytes((record[12] & ~FLAG_CONTROL & 0xFF,)) + record[13:]
    stamp = RECORD.unpack(record)[0]
    assume(not math.isnan(stamp))  # (a NaN's bits need not survive a Python float)
    assert log_record(record) == pack(_message(record, "arm"))


class RecordLog:
    """Stands in for hil.live.logwriter.ProcessLog: what the runner hands over, and when; `taken`
    is set each time a batch of frames comes."""

    def __init__(self):
        self.batches: list[bytes] = []
        self.messages: list[tuple[str, can.Message]] = []
        self.taken = threading.Event()

    def frame(self, msg, bus):  # (the runner's frame_log, outside batches)
        self.messages.append((bus, msg))

    def prefix(self, bus):
        return PREFIX

    def frame_record(self, msg, bus):
        return PREFIX + pack(msg)

    def records(self, data):
        self.batches.append(data)
        self.taken.set()


def test_a_batching_master_on_the_emulated_bus_takes_its_frames_as_records_and_logs_them_at_each_timer(
        bus_dir, monkeypatch):
    """A live run's steady phase: a compiled master on an emulated bus (its timer: the heartbeat every
    0.1 s) is sent one state frame after another by a python-can client, each after the runner has
    logged the one before; each goes through intake, is in the master's state and reaches the log
    at the next timer, with the echoes of the master's heartbeats, in the bus's order."""
    from hil.live import runner as runner_module
    from hil.live.busserver import BusServer
    from hil.live.runner import NodeRunner

    srv = BusServer("arm", 1_000_000)
    srv.open()
    serving = threading.Thread(target=srv.serve, daemon=True)
    serving.start()
    taken = []

    def counted(*args):
        out = intake(*args)
        taken.append(out[1])
        return out

    monkeypatch.setattr(runner_module, "intake", counted)
    nodes, (master, _) = _pair("force", "frames")
    master.start = lambda now: []  # (already in its run phase)
    codec = nodes.codec
    log = RecordLog()
    bus = can.Bus(interface="hil", channel="arm", receive_own_messages=True)
    sender = can.Bus(interface="hil", channel="arm")
    runner = NodeRunner(master, {codec.channel: bus}, time.monotonic(), frame_log=lambda ch, m: log.frame(m, ch),
                        record_log=log, batch_lead=150e-6)
    sent = [codec.state(i, 0x0627, 0.1 * i, 0.0) for i in range(5)]

    def feed():
        try:
            # the first batch: the echo of the heartbeat of its first timer, after which it batches
            assert log.taken.wait(10), "the runner logged no batch"
            for frame in sent:
                log.taken.clear()
                sender.send(frame)
                assert log.taken.wait(10), "the runner logged no batch"
        finally:
            master.phase = "done"  # (the runner ends at its next look)

    try:
        thread = threading.Thread(target=feed)
        thread.start()
        runner.run(until=30.0)
        thread.join(10)
    finally:
        sender.shutdown()
        bus.shutdown()
        srv.stop()
        serving.join(2)
        srv.close()
    assert runner.stats.received == master.stats.rx == sum(taken) == 5  # every one taken as a record
    logged = [bytes(batch[k:k + 26]) for batch in log.batches for k in range(0, len(batch), 26)]
    assert all(record[:2] == PREFIX for record in logged)
    frames = [_message(record[2:], codec.channel) for record in logged]
    states = [f for f in frames if f.arbitration_id != codec.master_heartbeat(0x05).arbitration_id]
    assert [(f.arbitration_id, bytes(f.data)) for f in states] == [(f.arbitration_id, bytes(f.data)) for f in sent]
    state_ids = {f.arbitration_id for f in sent}
    batches_with_a_state = [batch for batch in log.batches
                            if any(_message(batch[k + 2:k + 26], "x").arbitration_id in state_ids
                                   for k in range(0, len(batch), 26))]
    assert len(batches_with_a_state) == 5  # one each: logged at the timer after it came, not at the end
    assert list(master.estimator.reported) == [True] * 5 + [False] * 2


def test_a_batch_with_frames_the_steady_state_does_not_take_keeps_the_bus_order():
    """The runner's batch (NodeRunner._read_frames while batching) of a state frame, an echo, a frame
    the master's steady state leaves to Python, and another state frame: the first and last taken as
    records, the third handed over as its message, every one in the log in the bus's order."""
    from hil.live.canbus import EmulatedBus
    from hil.live.runner import NodeRunner

    nodes, (master, _) = _pair("force", "frames")
    codec = nodes.codec
    unknown = can.Message(arbitration_id=0x6F0, data=b"\1\2", is_extended_id=False, channel=codec.channel)
    batch = [_record(codec.state(1, 0x0627, 0.1, 0.0), 0.01), _record(codec.master_heartbeat(0x05), 0.01, own=True),
             _record(unknown, 0.011), _record(codec.state(2, 0x0627, 0.2, 0.0), 0.012)]

    class Bus(EmulatedBus):  # the records path of the emulated bus, without a bus process
        def __init__(self):
            self._channel, self._batches = codec.channel, [b"".join(batch)]

        def fileno(self):
            return 99

        def ready_records(self):
            return self._batches.pop(0) if self._batches else b""

        def set_filters(self, filters=None):
            pass

    log = RecordLog()
    epoch = time.monotonic() - 0.02  # (the frames' times lie in the last second)
    runner = NodeRunner(master, {codec.channel: Bus()}, epoch, frame_log=lambda ch, m: log.frame(m, ch),
                        record_log=log, batch_lead=150e-6)
    runner._start_readers()
    runner._batching = True
    rx, unknown_before = master.stats.rx, master.stats.unknown
    runner._read_frames({99})
    runner._log_unlogged()
    assert master.stats.unknown == unknown_before + 1 and master.stats.rx == rx + 3  # (on_frame counts the unknown)
    assert runner.stats.received == 3 and runner._echoed_on[codec.channel] == 1
    assert log.batches == [b"".join(PREFIX + pack(_message(record, codec.channel)) for record in batch)]
    assert list(master.estimator.reported) == [False, True, True] + [False] * 4
