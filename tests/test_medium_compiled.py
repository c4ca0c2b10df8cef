"""The compiled medium (hil/core/_cmedium.c) against its Python reference, frame by frame.

Random traffic goes through `Medium` (compiled: what the simulator and the live bus use) and
`ReferenceMedium` (Python) driven alike, as the simulator drives them and as the bus process does
(frames read late, with their send times: back to back); every delivery must agree exactly: order,
frame, sender and end-of-frame time (==, not approximately), and so must the statistics. Then the
bus process's own calls: wire records read into the queue, and a frame delivered to clients through
their acceptance filters, against hil.live.wire's reference functions.
"""

import math
import socket
import struct

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.core.faults import FaultInjector, parse_rule
from hil.core.medium import Medium, ReferenceMedium
from hil.core.timing import count_stuff_bits, frame_bits, frame_bits_unstuffed, reference_frame_bits
from hil.live.wire import RECORD, matches, pack, unpack

BOUNDED = settings(max_examples=150, deadline=None)

frames = st.builds(
    lambda ext, ident, remote, dlc, data: can.Message(
        arbitration_id=ident if ext else ident & 0x7FF, is_extended_id=ext, is_remote_frame=remote,
        dlc=dlc, data=None if remote else data[:dlc], check=False),
    st.booleans(), st.integers(0, 0x1FFFFFFF), st.booleans(), st.integers(0, 8), st.binary(min_size=8, max_size=8))


@BOUNDED
@given(frames)
def test_frame_length_is_the_bit_by_bit_definition(msg):
    data = b"" if msg.is_remote_frame else bytes(msg.data)
    bits = frame_bits_unstuffed(msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.dlc, data)
    exact = len(bits) + count_stuff_bits(bits) + 13
    assert frame_bits(msg) == reference_frame_bits(msg) == exact


def test_frame_length_refuses_what_is_not_classical_can():
    with pytest.raises(ValueError, match="DLC"):
        frame_bits(can.Message(arbitration_id=1, dlc=9, data=bytes(9), is_extended_id=False, check=False))
    with pytest.raises(ValueError, match="does not fit 11 bits"):
        frame_bits(can.Message(arbitration_id=0x800, is_extended_id=False, check=False))
    with pytest.raises(ValueError, match="does not fit"):
        Medium("arm", 1e6).submit(0.0, can.Message(arbitration_id=0x800, is_extended_id=False, check=False))


def copy(msg):
    return can.Message(arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                       is_remote_frame=msg.is_remote_frame, dlc=msg.dlc,
                       data=None if msg.is_remote_frame else bytes(msg.data), check=False)


# (send time, read delay: how much later the runtime learns of it, sender, frame)
traffic = st.lists(st.tuples(st.floats(0.0, 0.02), st.sampled_from([0.0, 0.0, 1e-5, 2e-4, 1e-3]),
                             st.integers(0, 3), frames), min_size=1, max_size=40)


def drive(medium, events, back_to_back):
    """Run `events` through `medium` as a runtime does; every delivery and every start, in order."""
    senders = ["a", "b", "c", "d"]
    queue = sorted(((sent + delay if back_to_back else sent), i, sent, senders[k], copy(f))
                   for i, (sent, delay, k, f) in enumerate(events))
    log, i, now = [], 0, 0.0
    while True:
        t_read = queue[i][0] if i < len(queue) else math.inf
        now = min(t_read, medium.next_event())
        if now == math.inf:
            return log
        while True:  # what has ended by now, then what starts (back to back: maybe in the past)
            delivered = medium.finish(now)
            if delivered is not None:
                f, sender = delivered
                log.append(("end", f.arbitration_id, f.is_extended_id, f.is_remote_frame, f.dlc, bytes(f.data),
                            sender, f.timestamp))
            if i < len(queue) and queue[i][0] <= now:
                while i < len(queue) and queue[i][0] <= now:
                    _, _, sent, sender, f = queue[i]
                    medium.submit(sent if back_to_back else now, f, sender)
                    i += 1
            if not medium.try_start(now, back_to_back):
                break
            start, end, f, sender = medium.current
            log.append(("start", start, end, f.arbitration_id, sender, medium.failing))
            if medium.next_event() > now:
                break


def stats_of(medium):
    st_ = medium.stats
    return (st_.frames, st_.bits, st_.busy_time, dict(st_.per_id), st_.max_wait, st_.error_frames,
            dict(st_.errors_per_id), dict(st_.dropped_per_id), st_.bus_off, dict(st_.lost_bus_off_per_id))


@BOUNDED
@given(traffic, st.booleans(), st.sampled_from([125_000, 500_000, 1_000_000]))
def test_compiled_and_reference_deliver_the_same_frames_at_the_same_times(events, back_to_back, bitrate):
    compiled = drive(Medium("arm", bitrate), events, back_to_back)
    reference = drive(ReferenceMedium("arm", bitrate), events, back_to_back)
    assert compiled == reference
    assert sum(1 for e in compiled if e[0] == "end") == len(events)


@settings(max_examples=80, deadline=None)
@given(traffic, st.booleans(), st.floats(0.05, 0.8), st.floats(0.0, 0.3), st.integers(0, 1000))
def test_with_injected_faults_both_draw_alike_and_agree(events, back_to_back, p_error, p_drop, seed):
    def injector():
        rules = [parse_rule(f"error:*:{p_error}")] + ([parse_rule(f"drop:*:{p_drop}")] if p_drop > 0 else [])
        return FaultInjector(rules, seed)

    a, b = Medium("arm", 500_000, injector()), ReferenceMedium("arm", 500_000, injector())
    assert drive(a, events, back_to_back) == drive(b, events, back_to_back)
    assert stats_of(a) == stats_of(b)


@BOUNDED
@given(traffic, st.booleans())
def test_the_statistics_agree(events, back_to_back):
    a, b = Medium("arm", 250_000), ReferenceMedium("arm", 250_000)
    drive(a, events, back_to_back)
    drive(b, events, back_to_back)
    assert stats_of(a) == stats_of(b)
    assert a.last_end == b.last_end and a.idle and a.queued == 0


# -- the bus process's calls ------------------------------------------------------------------------

records = st.lists(st.tuples(st.floats(-0.2, 1.2), frames, st.booleans()), max_size=30)


@BOUNDED
@given(records, st.integers(0, 23))
def test_records_are_read_into_the_queue_as_the_reference_reads_them(items, cut):
    """BusServer's rule: a record arrives at its stamp if within [earliest, now], else at now, never
    before the client's previous one; control records come back to the caller."""
    now, earliest = 1.0, 0.0
    data = b"".join(RECORD.pack(0.0, 1, 16, 1, bytes(8)) if control else pack(f, stamp)
                    for stamp, f, control in items)
    data += b"\x00" * cut  # a partial record stays for the next read
    compiled, reference = Medium("arm", 1e6), ReferenceMedium("arm", 1e6)
    used, last, controls, taken = compiled.read_records(data, "c", now, earliest, -math.inf)
    assert used == len(data) - cut and taken == sum(not c for _, _, c in items) == compiled.queued_of("c")
    assert controls == ([RECORD.pack(0.0, 1, 16, 1, bytes(8))] * sum(c for _, _, c in items) or None)
    ref_last = -math.inf
    for stamp, f, control in items:
        if control:
            continue
        msg, _ = unpack(pack(f, stamp))
        arrival = max(msg.timestamp if earliest <= msg.timestamp <= now else now, ref_last)
        ref_last = arrival
        reference.submit(arrival, msg, "c")
    if any(not c for _, _, c in items):
        assert last == ref_last
    out = []
    for medium in (compiled, reference):
        got, t = [], now
        while medium.try_start(t, back_to_back=True):
            start, end = medium.current[0], medium.current[1]
            t = max(t, end)
            f, _ = medium.finish(t)
            got.append((start, end, f.arbitration_id, f.is_extended_id, f.is_remote_frame, bytes(f.data), f.dlc))
        out.append(got)
    assert out[0] == out[1]


def test_records_beyond_the_limit_stay_unread():
    data = b"".join(pack(can.Message(arbitration_id=0x100 + n, data=b"", is_extended_id=False), 0.5)
                    for n in range(5))
    medium = Medium("arm", 1e6)
    used, last, controls, taken = medium.read_records(data, "c", 1.0, 0.0, 0.7, 3)
    assert (used, last, controls, taken) == (3 * RECORD.size, 0.7, None, 3)  # none before 0.7
    assert medium.queued_of("c") == 3 and medium.queued_of("d") == 0
    assert medium.try_start(1.0, back_to_back=True) and medium.current[0] == 0.7
    assert medium.queued_of("c") == 3  # (on the wire: still its)


class FakeClient:
    def __init__(self, sock, filters=(), echo=False):
        self.sock, self.fd = sock, sock.fileno()
        self.filters, self.echo, self.outbox, self.dropped = list(filters), echo, bytearray(), 0
        self.ring = None  # (delivered to its socket)


filters = st.lists(st.tuples(st.integers(0, 0x7FF), st.sampled_from([0x7FF, 0x700, 0x0F0, 0]), st.booleans(),
                             st.booleans()), max_size=2)


@settings(max_examples=60, deadline=None)
@given(st.lists(filters, min_size=1, max_size=5), st.lists(st.tuples(frames, st.integers(0, 4)), min_size=1,
                                                           max_size=12), st.booleans())
def test_a_frame_goes_to_the_clients_whose_filters_pass_it(client_filters, sent, echo):
    pairs = [socket.socketpair() for _ in client_filters]
    try:
        clients = [FakeClient(a, fl, echo) for (a, _), fl in zip(pairs, client_filters)]
        for _, b in pairs:
            b.setblocking(False)
        medium, cache, expected = Medium("arm", 1e6), {}, [[] for _ in clients]
        t = 0.0
        for f, k in sent:
            sender = clients[k % len(clients)]
            medium.submit(t, copy(f), sender)
            assert medium.try_start(t)
            t = medium.next_event()
            sender_out, end, record, backlog, drops = medium.deliver(t, 100.0, cache, clients, 1 << 20)
            assert sender_out is sender and end == t and not backlog and drops is None
            assert struct.unpack_from("<d", record)[0] == t + 100.0
            msg, _ = unpack(record)
            assert (msg.arbitration_id, msg.is_extended_id, msg.dlc) == (f.arbitration_id, f.is_extended_id, f.dlc)
            for j, c in enumerate(clients):
                if c is sender:
                    if echo:
                        expected[j].append(record[:12] + bytes((record[12] | 8,)) + record[13:])
                elif matches(c.filters, f.arbitration_id, f.is_extended_id):
                    expected[j].append(record)
        assert medium.deliver(t + 1, 0.0, cache, clients, 1 << 20) is None  # nothing on the wire
        for (_, b), want in zip(pairs, expected):
            got = b""
            while True:
                try:
                    got += b.recv(65536)
                except BlockingIOError:
                    break
            assert got == b"".join(want)
    finally:
        for a, b in pairs:
            a.close()
            b.close()


def test_a_client_whose_socket_is_full_gets_the_rest_from_its_outbox_and_a_gone_one_is_reported():
    full_a, full_b = socket.socketpair()
    gone_a, gone_b = socket.socketpair()
    full_a.setblocking(False)
    try:
        while True:  # fill the socket
            try:
                full_a.send(bytes(4096))
            except BlockingIOError:
                break
        full, gone = FakeClient(full_a), FakeClient(gone_a)
        gone_b.close()
        medium = Medium("arm", 1e6)
        limit = 2 * RECORD.size
        for n in range(4):
            medium.submit(0.0, can.Message(arbitration_id=0x100 + n, data=b"\x01", is_extended_id=False), "bridge")
            medium.try_start(medium.last_end if n else 0.0)
            _, _, record, backlog, drops = medium.deliver(medium.next_event(), 0.0, {}, [full, gone], limit)
            assert backlog == (n < 2)  # queued in its outbox up to the limit
            assert drops == [gone]  # (the caller drops it; here it stays in the list)
        assert bytes(full.outbox[:RECORD.size])[8:12] == struct.pack("<I", 0x100)
        assert len(full.outbox) == limit and full.dropped == 2  # beyond the limit: dropped and counted
    finally:
        for s in (full_a, full_b, gone_a):
            s.close()


# -- the bus process's loop: compiled and in Python ---------------------------------------------------

@pytest.mark.parametrize("compiled", [True, False], ids=["compiled loop", "python loop"])
def test_both_loops_carry_frames_alike_through_a_full_transmit_queue(bus_dir, monkeypatch, compiled):
    """At 1 kbit/s (a frame lasts 50-130 ms) with transmit queues of 2 frames: the bus reads a client's
    socket only as far as its queue has room, so a frame it sent later may go before one it sent
    earlier with a higher identifier, as on a bus whose controller has two transmit buffers."""
    import threading
    import time

    from hil.live import busserver

    monkeypatch.setattr(busserver, "TX_QUEUE", 2)
    srv = busserver.BusServer("q", 1_000)
    srv.compiled_loop = compiled
    srv.open()
    thread = threading.Thread(target=srv.serve, daemon=True)
    thread.start()
    try:
        with can.Bus(interface="hil", channel="q", receive_own_messages=True) as tx, \
                can.Bus(interface="hil", channel="q", can_filters=[{"can_id": 0x100, "can_mask": 0x700}]) as rx:
            tx.send(can.Message(arbitration_id=0x300, data=bytes(8), is_extended_id=False))
            end = time.monotonic() + 5
            while srv.medium.current is None and time.monotonic() < end:
                time.sleep(0.001)
            assert srv.medium.current is not None  # on the wire for ~130 ms: the rest wait in the socket
            for ident in (0x1FF, 0x180, 0x120, 0x700):
                tx.send(can.Message(arbitration_id=ident, data=b"", is_extended_id=False))

            def take(bus, n):
                got, until = [], time.monotonic() + 10
                while len(got) < n and time.monotonic() < until:
                    msg = bus.recv(0.1)
                    if msg is not None:
                        got.append(msg)
                return got

            echoed, received = take(tx, 5), take(rx, 3)
        # 0x300 on the wire, 0x1FF and 0x180 read when it ends (0x180 wins), then 0x120 (wins over 0x1FF)
        assert [m.arbitration_id for m in echoed] == [0x300, 0x180, 0x120, 0x1FF, 0x700]
        assert [m.arbitration_id for m in received] == [0x180, 0x120, 0x1FF]
        for a, b in zip(echoed, echoed[1:]):  # back to back: each frame ends its length after the last
            assert b.timestamp - a.timestamp == pytest.approx(frame_bits(b) / 1_000, abs=1e-6)
        assert srv.medium.stats.frames == 5
    finally:
        srv.stop()
        thread.join(5)
        srv.close()


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled loop", "python loop"])
def test_what_a_client_sent_before_it_went_away_is_carried(bus_dir, compiled):
    """A sender that exits with frames still in its socket (its transmit queue full): the bus's next
    write to it fails, and the bus still reads what it sent, to the end."""
    import threading
    import time

    from hil.live import busserver

    srv = busserver.BusServer("g", 125_000)
    srv.compiled_loop = compiled
    srv.open()
    thread = threading.Thread(target=srv.serve, daemon=True)
    thread.start()
    try:
        with can.Bus(interface="hil", channel="g") as rx:
            tx = can.Bus(interface="hil", channel="g")  # receives every frame, never reads one
            for n in range(300):
                tx.send(can.Message(arbitration_id=0x100, data=n.to_bytes(2, "little"), is_extended_id=False),
                        timeout=10)
            tx.shutdown()  # with most of them not yet on the wire (~0.3 s of frames)
            got, until = [], time.monotonic() + 20
            while len(got) < 300 and time.monotonic() < until:
                msg = rx.recv(0.2)
                if msg is not None:
                    got.append(int.from_bytes(msg.data, "little"))
        assert got == list(range(300))
    finally:
        srv.stop()
        thread.join(5)
        srv.close()


@pytest.mark.parametrize("compiled", [True, False])
def test_a_sender_whose_frames_a_fault_drops_keeps_sending(tmp_path, compiled):
    """Frames a fault drops take no room in the sender's transmit queue: after more of them than the
    queue holds, its next frame is still read and carried (it was held for good before)."""
    from hil.live.busserver import TX_QUEUE, BusServer

    path = tmp_path / "d.sock"
    server = BusServer(str(path), 500_000.0, path=path, faults=FaultInjector([parse_rule("drop:0x100:1.0")]))
    server.compiled_loop = compiled
    server.open()
    try:
        client = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        client.connect(str(path))
        now = 0.0
        client.sendall(b"".join(RECORD.pack(now, 0x100, 0, 1, b"a".ljust(8, b"\0")) for _ in range(TX_QUEUE + 6)))
        client.sendall(RECORD.pack(now, 0x200, 0, 1, b"b".ljust(8, b"\0")))
        server.serve(0.5)
        sender = server.readers[0]
        assert not sender.held and server.medium.queued_of(sender) == 0
        assert server.medium.stats.frames == 1 and dict(server.medium.stats.dropped_per_id) == {0x100: TX_QUEUE + 6}
        client.close()
    finally:
        server.close()


def test_a_bus_refuses_clients_beyond_its_limit(tmp_path):
    """The bus serves at most MAX_CLIENTS clients at a time; one more is closed at once (its can.Bus
    fails), not left unread."""
    from hil.live.busserver import MAX_CLIENTS, BusServer

    path = tmp_path / "m.sock"
    server = BusServer(str(path), 500_000.0, path=path)
    server.open()
    socks = []
    try:
        for _ in range(MAX_CLIENTS + 1):
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            sock.connect(str(path))
            socks.append(sock)
            server._accept()
        assert len(server.clients) == MAX_CLIENTS and server.refused_clients == 1
        socks[-1].settimeout(5.0)
        assert socks[-1].recv(64) == b""  # closed before any greeting
    finally:
        for sock in socks:
            sock.close()
        server.close()


def test_submit_and_try_start_take_keywords_and_refuse_bad_arguments():
    """The positional calls of a run take a fast path; the keyword forms and the errors are Python's."""
    medium = Medium("a", 1e6)
    medium.submit(now=0, frame=can.Message(arbitration_id=1, data=b"1", is_extended_id=False), sender="x")
    medium.submit(0.0, can.Message(arbitration_id=2, data=b"1", is_extended_id=False))
    assert medium.try_start(now=0, back_to_back=False) and medium.queued == 1
    assert medium.finish(1.0)[1] == "x"
    with pytest.raises(TypeError, match="real number"):
        medium.submit("0", can.Message())
    with pytest.raises(TypeError, match="now"):
        medium.try_start()
    with pytest.raises(TypeError):
        medium.submit(0.0, can.Message(), None, "extra")
