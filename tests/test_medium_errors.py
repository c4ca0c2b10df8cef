"""The compiled medium's error paths and boundaries (hil/core/_cmedium.c, docs/compiled-core.md,
"Review findings"): an exception from the Python it calls, or from the medium's own bookkeeping,
leaves every frame in one place and the medium usable; what it hands out is a copy; bad arguments
are refused naming the argument; the error counters keep nothing for a node back at 0 or gone.
"""

import math
import socket
import subprocess
import sys
import textwrap

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.core.faults import BUS_OFF_ABOVE, TEC_ERROR, TEC_SUCCESS, ErrorCounters, FaultInjector, parse_rule
from hil.core.medium import Medium, _record_frame
from hil.core.timing import _cmedium, frame_bits
from hil.live.wire import RECORD

BITRATE = 500_000.0


class Boom(Exception):
    pass


def frame(ident, data=b"\x01\x02"):
    return can.Message(arbitration_id=ident, data=data, is_extended_id=False)


class Injector:
    """A fault injector that draws nothing: `error_bits` returns `bits` (None: success) and raises
    Boom while `boom` is set."""

    def __init__(self, bits=None):
        self.bits, self.boom, self.calls = bits, False, 0

    def drops(self, frame, now):
        return False

    def error_bits(self, frame, bits, now):
        self.calls += 1
        if self.boom:
            raise Boom("error_bits")
        return self.bits


class Counters(ErrorCounters):
    """The real error counters, whose `failed` or `succeeded` raises Boom while `boom` names it."""

    boom = None

    def failed(self, sender, end):
        if self.boom == "failed":
            raise Boom("failed")
        return super().failed(sender, end)

    def succeeded(self, sender):
        if self.boom == "succeeded":
            raise Boom("succeeded")
        return super().succeeded(sender)


def medium_with(faults, counters):
    """A Medium with the fault injector and error counters given (Medium makes its own counters)."""
    medium = Medium.__new__(Medium)
    _cmedium.Medium.__init__(medium, "arm", BITRATE, faults, counters, _record_frame)
    return medium


def run_out(medium, now=0.0):
    """Carry everything queued, as the simulator drives the medium: [(ident, sender, end)]."""
    out = []
    for _ in range(1000):
        medium.try_start(now)
        if medium.idle:
            return out
        now = medium.next_event()
        done = medium.finish(now)
        if done is not None:
            out.append((done[0].arbitration_id, done[1], done[0].timestamp))
    raise AssertionError("the medium never went idle")


def snapshot(medium):
    st = medium.stats
    return (medium.idle, medium.current, medium.queued, sorted((p[0], p[1], p[2]) for p in medium.pending()),
            st.frames, st.bits, st.busy_time, st.error_frames, dict(st.errors_per_id), dict(st.per_id), st.max_wait)


# -- 1. a callback that raises while the winner starts ----------------------------------------------

@pytest.mark.parametrize("where", ["error_bits", "failed", "succeeded"])
def test_a_fault_callback_that_raises_at_the_start_leaves_the_frame_queued(where):
    """The exception propagates and the medium is as it was: the frame still waits (with its arrival
    and order), nothing is counted, the bus is idle; the next try_start starts it as if nothing had
    happened."""
    faults = Injector(bits=None if where == "succeeded" else 30)
    counters = Counters(BITRATE)
    medium = medium_with(faults, counters)
    medium.submit(0.0, frame(0x200), "a")
    medium.submit(0.0, frame(0x100), "b")
    before = snapshot(medium)
    faults.boom = where == "error_bits"
    counters.boom = where
    with pytest.raises(Boom, match=where):
        medium.try_start(1e-3)
    assert snapshot(medium) == before
    assert medium.idle and medium.current is None and medium.queued == 2
    assert counters.tec == {} and counters.off_until == {}
    faults.boom, counters.boom = False, None
    assert medium.try_start(1e-3)
    start, end, started, sender = medium.current
    assert (start, started.arbitration_id, sender) == (1e-3, 0x100, "b")
    if where == "succeeded":
        assert end == 1e-3 + frame_bits(started) / BITRATE and not medium.failing
    else:
        assert end == 1e-3 + 30 / BITRATE and medium.failing and counters.tec == {"b": TEC_ERROR}


def test_the_medium_refuses_to_be_driven_from_inside_its_callbacks():
    """A callback that calls back into the medium gets RuntimeError (start_next holds the winner
    across the callbacks); the medium is unchanged."""
    medium = None

    class Reentrant(Injector):
        def error_bits(self, frame, bits, now):
            medium.submit(now, frame, "again")

    medium = medium_with(Reentrant(), Counters(BITRATE))
    medium.submit(0.0, frame(0x100), "a")
    with pytest.raises(RuntimeError, match="inside its fault injector"):
        medium.try_start(0.0)
    assert medium.idle and medium.queued == 1
    with pytest.raises(RuntimeError, match="__init__ has not been called"):
        _cmedium.Medium.__new__(_cmedium.Medium).submit(0.0, frame(0x100))


def test_fault_rules_come_with_error_counters():
    with pytest.raises(ValueError, match="both or neither"):
        _cmedium.Medium("arm", BITRATE, Injector(), None)
    with pytest.raises(ValueError, match="both or neither"):
        _cmedium.Medium("arm", BITRATE, None, ErrorCounters(BITRATE))


def test_error_bits_must_be_a_positive_number_of_bits():
    faults = Injector(bits=0)
    medium = medium_with(faults, Counters(BITRATE))
    medium.submit(0.0, frame(0x100), "a")
    with pytest.raises(ValueError, match="positive number of bits, got 0"):
        medium.try_start(0.0)
    faults.bits = -5
    with pytest.raises(ValueError, match="got -5"):
        medium.try_start(0.0)
    assert medium.idle and medium.queued == 1 and medium.stats.error_frames == 0


def test_a_frame_that_cannot_be_made_at_its_end_stays_on_the_wire():
    """finish makes the can.Message of a frame read as a record (make_frame) before the frame
    leaves the wire: if that raises, a later finish delivers it."""
    fail = [True]

    def make_frame(*args):
        if fail[0]:
            raise Boom("make_frame")
        return _record_frame(*args)

    medium = _cmedium.Medium("arm", BITRATE, None, None, make_frame)
    medium.read_records(RECORD.pack(0.0, 0x123, 0, 2, b"\x01\x02".ljust(8, b"\0")), "a", 0.0, 0.0, -math.inf)
    assert medium.try_start(0.0)
    end = medium.next_event()
    with pytest.raises(Boom):
        medium.finish(end)
    assert medium.current is not None and medium.next_event() == end
    fail[0] = False
    got, sender = medium.finish(end)
    assert (got.arbitration_id, bytes(got.data), got.timestamp, sender) == (0x123, b"\x01\x02", end, "a")
    assert medium.idle and medium.finish(end) is None


# -- 2. the statistics are copies ---------------------------------------------------------------

def test_the_counts_handed_out_are_copies():
    """Changing what _counts (and so stats) returns changes nothing in the medium; a bad value put in
    it cannot reach the medium's own counting."""
    medium = Medium("arm", BITRATE, FaultInjector([parse_rule("drop:0x123:1"), parse_rule("error:0x124:1")]))
    medium.submit(0.0, frame(0x123), "a")
    medium.submit(0.0, frame(0x124), "a")
    medium.try_start(0.0)
    counts = medium._counts()
    for key in ("per_id", "errors_per_id", "dropped_per_id", "lost_bus_off_per_id"):
        counts[key][0x123] = "not a count"
        counts[key][0x124] = "not a count"
    medium.submit(0.0, frame(0x123), "a")
    st = medium.stats
    assert dict(st.dropped_per_id) == {0x123: 2} and dict(st.errors_per_id) == {0x124: 1}
    assert dict(st.per_id) == {} and dict(st.lost_bus_off_per_id) == {}


# -- 3. MemoryError anywhere in start_next, finish and submit ------------------------------------------

SWEEP = textwrap.dedent("""
    import gc, sys, _testcapi, can
    from hil.core.medium import Medium

    class Sender:
        def __init__(self, name): self.name = name

    class FailA:  # every transmission of A's identifiers fails (with `once`: the first of each only)
        def __init__(self, once=False): self.once, self.failed = once, set()
        def drops(self, frame, now): return False
        def error_bits(self, frame, bits, now):
            ident = frame.arbitration_id
            if ident not in (0x300, 0x302, 0x304) or (self.once and ident in self.failed):
                return None
            self.failed.add(ident)
            return 20

    def msg(ident): return can.Message(arbitration_id=ident, data=b"\\x01", is_extended_id=False)

    def bus_off():  # A's next failure sends it bus-off, with two more frames waiting between B's
        m = Medium("arm", 1e6, FailA())
        m._counters.tec[A] = 248
        for ident, s in ((0x300, A), (0x302, A), (0x301, B), (0x304, A), (0x303, B)):
            m.submit(0.0, msg(ident), s)
        return m, lambda: m.try_start(0.0), [(0x301, "b"), (0x303, "b")]

    def full_queue():  # a failed attempt whose frame finds the queue it left full at its end
        m = Medium("arm", 1e6, FailA(once=True))
        m.submit(0.0, msg(0x300), A)
        for n in range(63):
            m.submit(0.0, msg(0x400 + n), B)
        m.try_start(0.0)
        m.submit(0.0, msg(0x500), B)
        end = m.next_event()
        return m, lambda: m.finish(end), sorted([(0x300, "a"), (0x500, "b")] + [(0x400 + n, "b") for n in range(63)])

    def run_out(m):
        got, now = [], 0.0
        for _ in range(10000):
            m.try_start(now)
            if m.idle:
                return got
            now = m.next_event()
            done = m.finish(now)
            if done is not None:
                got.append((done[0].arbitration_id, done[1].name))
        raise AssertionError("never idle")

    A, B = Sender("a"), Sender("b")
    base = sys.getrefcount(A), sys.getrefcount(B)
    for name, scenario in (("bus_off", bus_off), ("full_queue", full_queue)):
        raised = done = 0
        for k in range(1000):
            m, call, want = scenario()
            _testcapi.set_nomemory(k, 0)
            try:
                call()
                done += 1
            except MemoryError:
                raised += 1
            finally:
                _testcapi.remove_mem_hooks()
            got = run_out(m)
            assert sorted(got) == want, (name, k, got)  # each once, none lost (but to bus-off)
            lost = sum(m.stats.lost_bus_off_per_id.values())
            assert lost <= 3, (name, k, lost)
            del m, call, got
            gc.collect()
            assert (sys.getrefcount(A), sys.getrefcount(B)) == base, (name, k)
            if done >= 3:  # the call makes fewer allocations than k: so it does for every k after
                break
        assert raised >= 1, (name, raised)
        print(name, raised)

    from hil.core import _cmedium
    from hil.core.faults import ErrorCounters
    raised = 0
    for k in range(40):  # __init__: a medium half made is not used (a count into a NULL dict crashed)
        m = Medium.__new__(Medium)
        _testcapi.set_nomemory(k, 0)
        try:
            _cmedium.Medium.__init__(m, "arm", 1e6, FailA(), ErrorCounters(1e6))
        except MemoryError:
            raised += 1
        finally:
            _testcapi.remove_mem_hooks()
        try:
            m.submit(0.0, msg(0x300), A)
            m.try_start(0.0)
            assert m.stats.error_frames == 1, k
        except RuntimeError as e:
            assert "__init__" in str(e), k
        del m
        gc.collect()
        assert (sys.getrefcount(A), sys.getrefcount(B)) == base, ("init", k)
    assert raised >= 4, raised
    print("ok")
""")


def test_a_memory_error_anywhere_in_start_or_finish_loses_no_frame_and_releases_nothing_twice():
    """Every allocation of try_start (a sender going bus-off with frames waiting) and of finish (a
    failed attempt whose frame finds the queue full) made to fail in turn (_testcapi.set_nomemory):
    every other sender's frame is still carried exactly once, none of the bus-off sender's, and
    every reference the medium held is released exactly once (a double release crashed, or left the
    sender's reference count low). In a subprocess: a crash is a failure, not the end of the run."""
    pytest.importorskip("_testcapi")
    done = subprocess.run([sys.executable, "-c", SWEEP], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and done.stdout.split()[-1:] == ["ok"], done.stdout + done.stderr[-3000:]


# -- 4. arguments refused at the boundary --------------------------------------------------------

class Advance:
    value = 0.0

    def record(self, late):
        pass


class Errors:
    def add(self, x):
        pass


class Server:
    window = None


def serve(medium, listener, deadline=math.inf, slice=0.05, tx_queue=64, clients=(), limit=1 << 16):
    return medium.serve(Server(), deadline, listener.fileno(), list(clients), list(clients), {}, limit, tx_queue,
                        1e-3, Advance(), Errors(), 0.0, slice)


@pytest.mark.parametrize("kwargs, message", [
    ({"deadline": math.nan}, "deadline must be a time or \\+inf, got nan"),
    ({"deadline": -math.inf}, "deadline must be a time or \\+inf, got -inf"),
    ({"slice": math.nan}, "slice must be"),
    ({"slice": -1.0}, "slice must be"),
    ({"tx_queue": 0}, "tx_queue must be 1 .. 65536, got 0"),
    ({"tx_queue": 1 << 62}, "tx_queue must be"),
    ({"limit": -1}, "limit must be >= 0"),
])
def test_serve_refuses_a_bad_argument_naming_it(listener, kwargs, message):
    medium = Medium("arm", BITRATE)
    with pytest.raises(ValueError, match=message):
        serve(medium, listener, **kwargs)
    events, *_ = serve(medium, listener, deadline=math.inf)  # what is fine is served
    assert [kind for kind, _, _ in events] == ["accept"]


def test_a_nan_time_is_refused_and_changes_nothing():
    medium = Medium("arm", BITRATE)
    with pytest.raises(ValueError, match="submit: now must be a number"):
        medium.submit(math.nan, frame(0x100))
    medium.submit(0.0, frame(0x100), "a")
    with pytest.raises(ValueError, match="try_start: now"):
        medium.try_start(math.nan)
    assert medium.try_start(0.0)
    with pytest.raises(ValueError, match="finish: now"):
        medium.finish(math.nan)  # (every comparison with nan is false: it ended the frame at once)
    assert medium.current is not None
    with pytest.raises(ValueError, match="read_records: earliest"):
        medium.read_records(b"", "a", 0.0, math.nan, 0.0)
    with pytest.raises(ValueError, match="deliver: now"):
        medium.deliver(math.nan, 0.0, {}, [], 1 << 16)
    end = medium.next_event()
    assert medium.finish(end)[0].timestamp == end


# -- the serve loop's read: nothing lost or taken twice when a record fails --------------------------

def test_a_record_that_fails_in_the_serve_loop_stays_unread_with_the_rest():
    """A fault rule that raises on a client's second frame: serve raises; the first frame is queued,
    and the control record read before the failure, the failing frame and the one after it are in
    the client's buffer, in that order, to be read again."""

    class Raising(Injector):
        def drops(self, frame, now):
            if frame.arbitration_id == 0x222:
                raise Boom("drops")
            return False

    a, b = socket.socketpair()
    try:
        client = type("Client", (), {})()
        client.fd, client.buffer, client.outbox, client.dropped = a.fileno(), b"", bytearray(), 0
        client.filters, client.echo, client.last_arrival, client.held, client.ring = [], False, -math.inf, False, None
        control = RECORD.pack(0.0, 0, 16, 0, bytes(8))
        records = [RECORD.pack(0.0, 0x111, 0, 1, bytes(8)), control, RECORD.pack(0.0, 0x222, 0, 1, bytes(8)),
                   RECORD.pack(0.0, 0x333, 0, 1, bytes(8))]
        b.sendall(b"".join(records))
        medium = medium_with(Raising(), ErrorCounters(BITRATE))
        path_listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)  # (never readable)
        path_listener.bind("\0cfix-" + str(id(client)))
        path_listener.listen()
        try:
            with pytest.raises(Boom, match="drops"):
                serve(medium, path_listener, deadline=math.inf, clients=[client])
        finally:
            path_listener.close()
        assert [p[3].arbitration_id for p in medium.pending()] == [0x111]
        assert client.buffer == control + records[2] + records[3]
        assert client.last_arrival > -math.inf
    finally:
        a.close()
        b.close()


# -- 5. the error counters keep only what differs from a fresh node --------------------------------

class OldCounters:
    """The error counters as they were (an entry per node that ever failed a frame): the reference."""

    def __init__(self, bitrate):
        self.tec, self.off_until, self.recovery = {}, {}, 128 * 11 / bitrate

    def failed(self, sender, end):
        tec = self.tec.get(sender, 0) + TEC_ERROR
        if tec > BUS_OFF_ABOVE:
            self.tec[sender] = 0
            self.off_until[sender] = end + self.recovery
            return True
        self.tec[sender] = tec
        return False

    def succeeded(self, sender):
        tec = self.tec.get(sender, 0)
        if tec:
            self.tec[sender] = tec - TEC_SUCCESS

    def off(self, sender, now):
        until = self.off_until.get(sender)
        if until is None:
            return False
        if now >= until:
            del self.off_until[sender]
            return False
        return True


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["failed", "failed", "failed", "succeeded", "off"]), st.integers(0, 3),
                          st.floats(0.0, 0.01)), max_size=400))
def test_the_counters_count_as_before_and_keep_no_zero(calls):
    new, old = ErrorCounters(BITRATE), OldCounters(BITRATE)
    now = 0.0
    for op, sender, dt in calls:
        now += dt
        args = (sender, now) if op != "succeeded" else (sender,)
        assert getattr(new, op)(*args) == getattr(old, op)(*args)
        assert new.tec == {s: n for s, n in old.tec.items() if n} and 0 not in new.tec.values()
        assert new.off_until == old.off_until


def test_a_node_back_at_zero_or_gone_leaves_no_entry():
    counters = ErrorCounters(BITRATE)
    counters.failed("a", 0.0)
    for _ in range(TEC_ERROR):
        counters.succeeded("a")
    assert counters.tec == {}
    while not counters.failed("b", 1.0):
        pass
    assert counters.tec == {} and "b" in counters.off_until  # bus-off: it starts again at 0
    counters.failed("c", 1.0)
    counters.forget("b")
    counters.forget("c")
    assert counters.tec == {} and counters.off_until == {}


def test_the_medium_forgets_a_sender_once_its_last_frame_is_carried():
    medium = Medium("arm", BITRATE, FaultInjector([parse_rule("error:0x100:1")]))
    medium.submit(0.0, frame(0x100), "gone")
    medium.submit(0.0, frame(0x200), "gone")
    medium.try_start(0.0)  # 0x100 fails: "gone" has a counter of 8, and two frames still to go
    assert medium._counters.tec == {"gone": TEC_ERROR}
    medium.forget("gone")  # it has left, but what it sent is still carried and counted
    assert medium._counters.tec == {"gone": TEC_ERROR} and medium._leaving == {"gone"}
    medium.finish(medium.next_event())
    assert medium._counters.tec == {"gone": TEC_ERROR}
    medium.faults.rules.clear()
    medium.faults._errors.clear()
    run_out(medium, medium.last_end)
    assert medium.stats.frames == 2 and medium._counters.tec == {"gone": TEC_ERROR - 2 * TEC_SUCCESS}
    medium.forget("other")  # the next client to leave: the one before has nothing left on the bus
    assert medium._counters.tec == {} and medium._leaving == set()


def serve_until(server, done, timeout=10.0):
    import time

    until = time.monotonic() + timeout
    while not done() and time.monotonic() < until:
        server.serve(0.02)


def test_a_bus_forgets_a_client_that_went_bus_off_and_left(tmp_path):
    """A live bus: a client whose frames all fail goes bus-off and leaves; its socket ends and the
    bus drops it: its error counter and bus-off time go with it."""
    from hil.live.busserver import BusServer

    path = tmp_path / "f.sock"
    server = BusServer(str(path), 500_000.0, path=path, faults=FaultInjector([parse_rule("error:0x100:1.0")]))
    server.open()
    try:
        client = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        client.connect(str(path))
        client.sendall(RECORD.pack(0.0, 0x100, 0, 1, b"a".ljust(8, b"\0")))
        serve_until(server, lambda: server.medium.stats.bus_off)
        assert server.medium.stats.bus_off == 1 and len(server.medium._counters.off_until) == 1
        client.close()
        serve_until(server, lambda: not server.readers)
        assert server.readers == [] and server.clients == []
        assert server.medium._counters.tec == {} and server.medium._counters.off_until == {}
    finally:
        server.close()


# -- the rest of the review ----------------------------------------------------------------------

@pytest.mark.parametrize("ident", [2**64 + 5, -1, 2**11])
def test_frame_bits_refuses_an_identifier_beyond_its_format_not_wrapped(ident):
    with pytest.raises(ValueError, match="out of range"):
        _cmedium.frame_bits(ident, False, False, 0, b"")
    assert _cmedium.frame_bits(5, False, False, 0, b"") == frame_bits(frame(5, b""))


def fake_client(sock, **attrs):
    client = type("Client", (), {})()
    client.fd, client.buffer, client.outbox, client.dropped = sock.fileno(), b"", bytearray(), 0
    client.filters, client.echo, client.last_arrival, client.held, client.ring = [], False, -math.inf, False, None
    client.__dict__.update(attrs)
    return client


@pytest.mark.parametrize("fd", [2**40, -1])
def test_serve_refuses_a_client_fd_that_is_no_file_descriptor(listener, fd):
    """(It was read as a double and cast to int: 2**40 was undefined, -1 silently never polled.)"""
    a, b = socket.socketpair()
    try:
        with pytest.raises(ValueError, match=f"client.fd must be a file descriptor, got {fd}"):
            serve(Medium("arm", BITRATE), listener, clients=[fake_client(a, fd=fd)])
    finally:
        a.close()
        b.close()


def test_serve_says_what_is_wrong_with_a_client_outbox_that_is_no_bytearray(listener):
    """A client's outbox replaced by bytes while serve waits for room in its socket (here by the
    timing error's histogram, called as the frame on the wire is delivered): TypeError (flush
    returned an error with no exception set: SystemError)."""
    import time

    a, b = socket.socketpair()
    try:
        client = fake_client(a)
        client.outbox = bytearray(RECORD.size)  # a backlog: serve waits for room in its socket

        class Swapping(Errors):
            def add(self, x):
                client.outbox = bytes(RECORD.size)

        medium = Medium("arm", 1e6)
        medium.submit(0.0, frame(0x100), "other")
        medium.try_start(time.monotonic() - 1.0)  # on the wire, ended a second ago
        with pytest.raises(TypeError, match="outbox must be a bytearray"):
            medium.serve(Server(), math.inf, listener.fileno(), [client], [client], {}, 1 << 16, 64, 1e-3, Advance(),
                         Swapping(), 0.0, 0.05)
    finally:
        a.close()
        b.close()


@pytest.mark.parametrize("value", [math.nan, math.inf])
def test_serve_refuses_a_wake_advance_that_is_not_finite(listener, value):
    advance = Advance()
    advance.value = value
    medium = Medium("arm", BITRATE)
    with pytest.raises(ValueError, match=f"wake_advance.value must be finite, got {value}"):
        medium.serve(Server(), math.inf, listener.fileno(), [], [], {}, 1 << 16, 64, 1e-3, advance, Errors(), 0.0,
                     0.05)


def test_serve_refuses_a_listener_that_is_no_file_descriptor(listener):
    with pytest.raises(ValueError, match="listener must be a file descriptor"):
        Medium("arm", BITRATE).serve(Server(), math.inf, 2**40, [], [], {}, 1 << 16, 64, 1e-3, Advance(), Errors(),
                                     0.0, 0.05)


def test_a_frame_whose_recipients_cannot_be_worked_out_stays_on_the_wire():
    """deliver reads the clients' filters before the frame leaves the wire: a client whose filters
    are not a list gets TypeError, and once they are, a later deliver carries the frame."""
    a, b = socket.socketpair()
    try:
        client = fake_client(a, filters="not a list")
        medium = Medium("arm", 1e6)
        medium.submit(0.0, frame(0x100), "other")
        medium.try_start(0.0)
        end = medium.next_event()
        with pytest.raises(TypeError, match="filters"):
            medium.deliver(end, 0.0, {}, [client], 1 << 16)
        assert medium.current is not None and medium.next_event() == end
        client.filters = []
        sender, stamp, record, backlog, drops = medium.deliver(end, 0.0, {}, [client], 1 << 16)
        assert (sender, stamp, backlog, drops) == ("other", end, False, None)
        assert b.recv(64) == record and medium.idle
    finally:
        a.close()
        b.close()
