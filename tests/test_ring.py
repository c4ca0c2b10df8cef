"""The bus's delivery rings (hil/_cring.h): the records a bus process delivers to a client, in
shared memory, with an eventfd that wakes the client only where it waits.

Unit level: the two ends in one process and across a fork (a lost wake-up would hang the reader
until its timeout). Wire level: a client that asks for a ring gets the frames sent before its
answer on the socket and the rest in the ring; one that does not ask stays on its socket; a full
ring drops and counts. User level: python-can's `Bus(interface="hil")` on a live `hil bus`.
"""

from __future__ import annotations

import fcntl
import mmap
import os
import select
import socket
import struct
import subprocess
import sys
import threading
import time

import can
import pytest

from hil.core._cmedium import Ring
from hil.live import busserver
from hil.live._cring import Reader
from hil.live.busserver import BusServer
from hil.live.wire import FLAG_OWN, OP_BUS_INFO, OP_RING, RECORD, RING, bus_info, control, pack, unpack_control


def record(n: int) -> bytes:
    return RECORD.pack(float(n), 0x100 + n % 0x100, 0, 8, struct.pack("<Q", n))


def pair(capacity: int):
    """A ring's two ends, each with its own descriptors, as the bus and a client have them."""
    memfd = os.memfd_create("test-ring", os.MFD_CLOEXEC | os.MFD_ALLOW_SEALING)
    efd = os.eventfd(0, os.EFD_CLOEXEC | os.EFD_NONBLOCK)
    ring = Ring(memfd, efd, capacity)
    reader = Reader(memfd, os.dup(efd))
    os.close(memfd)
    return ring, reader


def readable(fd: int) -> bool:
    return bool(select.select([fd], [], [], 0)[0])


def test_records_come_out_in_order_across_the_end_of_the_ring():
    ring, reader = pair(8)
    sent = 0
    got = []
    for batch in (3, 8, 5, 7, 1, 8):
        for _ in range(batch):
            assert ring.put(record(sent))
            sent += 1
        data = reader.take()
        got += [data[i:i + RECORD.size] for i in range(0, len(data), RECORD.size)]
    assert got == [record(n) for n in range(sent)] and ring.queued == 0


def test_a_full_ring_takes_nothing_and_overwrites_nothing():
    ring, reader = pair(4)
    assert [ring.put(record(n)) for n in range(6)] == [True] * 4 + [False] * 2
    assert ring.queued == 4
    assert reader.take() == b"".join(record(n) for n in range(4))
    assert ring.put(record(9)) and reader.take() == record(9)


def test_the_reader_is_woken_once_for_what_comes_before_it_reads():
    """Armed from the start: the first record writes the eventfd, the next ones do not (the reader
    has not read yet); take() reads them all, clears the eventfd and waits again."""
    ring, reader = pair(16)
    assert not readable(reader.eventfd) and reader.take() == b""
    ring.put(record(0))
    assert readable(reader.eventfd)
    ring.put(record(1))
    ring.put(record(2))
    assert os.eventfd_read(ring.eventfd) == 1  # (one wake-up for the three; read from the bus's end)
    os.eventfd_write(ring.eventfd, 1)  # (put back, as the bus left it)
    assert len(reader.take()) == 3 * RECORD.size
    assert not readable(reader.eventfd)
    ring.put(record(3))
    assert readable(reader.eventfd) and reader.take() == record(3) and not readable(reader.eventfd)


def test_a_wake_up_that_lands_after_the_reader_armed_again_leaves_no_readable_descriptor():
    """The bus disarms, the reader takes the record and arms again, then the bus's eventfd write
    lands: the next take (finding nothing) clears it, or a select on it would never sleep."""
    ring, reader = pair(16)
    ring.put(record(0))
    os.eventfd_read(ring.eventfd)  # the bus's write, held back
    assert reader.take() == record(0)
    os.eventfd_write(ring.eventfd, 1)  # ... lands now
    assert readable(reader.eventfd)
    assert reader.take() == b"" and not readable(reader.eventfd)
    ring.put(record(1))
    assert readable(reader.eventfd) and reader.take() == record(1)


def test_records_written_from_another_process_all_arrive_and_no_wake_up_is_lost():
    """The producer in a forked child writes as fast as it can (full ring: it retries); the reader
    waits on the eventfd only (a wake-up lost between its last look and its sleep would stall it
    until the 10 s timeout: the test fails instead of hanging)."""
    count = 200_000
    ring, reader = pair(1024)
    pid = os.fork()
    if pid == 0:  # the producer
        try:
            n = 0
            while n < count:
                if ring.put(record(n)):
                    n += 1
            os._exit(0)
        except BaseException:
            os._exit(1)
    got = 0
    try:
        while got < count:
            data = reader.take()
            for i in range(0, len(data), RECORD.size):
                assert struct.unpack_from("<Q", data, i + 14)[0] == got
                got += 1
            if not data:
                assert select.select([reader.eventfd], [], [], 10.0)[0], f"no wake-up after {got} records"
    finally:
        _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0 and got == count


def test_a_reader_refuses_what_is_not_a_sealed_ring_of_this_version():
    unsealed = os.memfd_create("unsealed")
    os.ftruncate(unsealed, 4096)
    with pytest.raises(ValueError, match="not sealed against shrinking"):
        Reader(unsealed, os.eventfd(0))
    os.close(unsealed)
    for size, message in ((4096, "not a ring of this version"), (16, "smaller than its header")):
        memfd = os.memfd_create("not-a-ring", os.MFD_ALLOW_SEALING)
        os.ftruncate(memfd, size)
        fcntl.fcntl(memfd, fcntl.F_ADD_SEALS, fcntl.F_SEAL_SHRINK | fcntl.F_SEAL_GROW)
        with pytest.raises(ValueError, match=message):
            Reader(memfd, os.eventfd(0))
        os.close(memfd)


def test_the_bus_s_memfd_cannot_be_shrunk_or_grown_by_its_client():
    memfd = os.memfd_create("ring", os.MFD_ALLOW_SEALING)
    Ring(memfd, os.eventfd(0), 4)
    for size in (0, 1 << 20):
        with pytest.raises(PermissionError):
            os.ftruncate(memfd, size)
    os.close(memfd)


def test_neither_end_writes_or_reads_outside_the_ring_whatever_the_other_writes_in_its_header():
    """The header is shared: a client that spoils the capacity or its read index makes the bus see
    a full ring, a bus that spoils its write index makes the client refuse the ring; neither
    writes or reads outside it (each keeps its own capacity and index)."""
    memfd = os.memfd_create("ring", os.MFD_ALLOW_SEALING)
    ring = Ring(memfd, os.eventfd(0, os.EFD_NONBLOCK), 4)
    reader = Reader(memfd, os.dup(ring.eventfd))
    header = mmap.mmap(memfd, 256)
    os.close(memfd)
    struct.pack_into("<I", header, 8, 1 << 30)  # capacity
    assert [ring.put(record(n)) for n in range(5)] == [True] * 4 + [False]
    assert reader.take() == b"".join(record(n) for n in range(4))  # (its own capacity, 4)
    struct.pack_into("<Q", header, 128, 10**9)  # the client's read index, ahead of the bus's write
    assert not ring.put(record(9))  # (seen as full)
    struct.pack_into("<Q", header, 128, 4)
    struct.pack_into("<Q", header, 64, 10**6)  # the bus's write index
    with pytest.raises(ValueError, match="more records than it holds"):
        reader.take()
    header.close()


@pytest.mark.parametrize("capacity", [0, 3, 1 << 25])
def test_a_ring_wants_a_power_of_two(capacity):
    memfd = os.memfd_create("ring")
    with pytest.raises(ValueError, match="power of two"):
        Ring(memfd, os.eventfd(0), capacity)
    os.close(memfd)


# -- the wire ---------------------------------------------------------------------------------------

@pytest.fixture
def server(tmp_path):
    srv = BusServer("ringtest", 1e6, path=tmp_path / "ringtest.sock")
    srv.open()
    yield srv
    srv.close()


def serve_until(srv: BusServer, done, timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not done():
        assert time.monotonic() < deadline, "the bus did not get there"
        srv.serve(duration=0.005)


def raw_client(srv: BusServer) -> socket.socket:
    """A client speaking the wire by hand, taken in by the bus."""
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    raw.connect(str(srv.path))
    serve_until(srv, lambda: srv.clients)
    return raw


def send_and_carry(srv: BusServer, raw: socket.socket, ident: int) -> None:
    """A frame from `raw`, carried to its end."""
    frames = srv.medium.stats.frames + 1
    raw.sendall(pack(can.Message(arbitration_id=ident, data=b"a"), time.monotonic()))
    serve_until(srv, lambda: srv.medium.stats.frames == frames and srv.medium.current is None)


def read_socket(sock: socket.socket) -> tuple[list[bytes], list[int]]:
    data, fds, _, _ = socket.recv_fds(sock, 65536, 2)
    return [data[i:i + RECORD.size] for i in range(0, len(data), RECORD.size)], fds


def test_a_client_gets_the_frames_before_its_answer_on_the_socket_and_the_rest_in_its_ring(server):
    raw = raw_client(server)
    send_and_carry(server, raw, 0x101)
    raw.sendall(control(OP_RING))
    client = server.clients[0]
    serve_until(server, lambda: client.ring is not None)
    send_and_carry(server, raw, 0x102)
    records, fds = read_socket(raw)
    ops = [unpack_control(r)[0] if r[12] & 16 else RECORD.unpack(r)[1] for r in records]
    assert ops == [OP_BUS_INFO, 0x101, OP_RING] and len(fds) == 2  # the greeting, the echo, the answer
    assert RING.unpack_from(unpack_control(records[2])[3])[0] == busserver.RING_RECORDS
    reader = Reader(*fds)
    os.close(fds[0])
    taken = reader.take()
    assert len(taken) == RECORD.size and RECORD.unpack(taken)[1] == 0x102 and taken[12] & FLAG_OWN
    raw.setblocking(False)
    with pytest.raises(BlockingIOError):  # nothing more on the socket
        raw.recv(1)
    reader.close()
    raw.close()


def test_a_client_that_asks_for_no_ring_stays_on_its_socket(server):
    raw = raw_client(server)
    send_and_carry(server, raw, 0x103)
    records, fds = read_socket(raw)
    assert [RECORD.unpack(r)[1] for r in records[1:]] == [0x103] and fds == [] and server.clients[0].ring is None
    raw.close()


def test_a_client_with_an_outbox_is_answered_no_ring_behind_it(server):
    raw = raw_client(server)
    client = server.clients[0]
    client.outbox += record(7)  # (as if its socket had been full)
    server._control(client, control(OP_RING))
    assert client.ring is None and len(client.outbox) == 2 * RECORD.size
    assert RING.unpack_from(unpack_control(bytes(client.outbox[RECORD.size:]))[3])[0] == 0
    raw.close()


def test_a_full_ring_drops_and_counts_what_it_cannot_take(server, monkeypatch):
    monkeypatch.setattr(busserver, "RING_RECORDS", 4)
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    raw.connect(str(server.path))
    raw.sendall(control(OP_RING))
    serve_until(server, lambda: server.clients and server.clients[0].ring is not None)
    for n in range(6):
        raw.sendall(pack(can.Message(arbitration_id=0x110 + n, data=b"x"), time.monotonic()))
    serve_until(server, lambda: server.medium.stats.frames == 6 and server.medium.current is None)
    assert server.stats()["dropped_deliveries"] == 2
    _, fds = read_socket(raw)
    reader = Reader(*fds)
    os.close(fds[0])
    taken = reader.take()
    assert [RECORD.unpack_from(taken, i)[1] for i in range(0, len(taken), RECORD.size)] == [0x110, 0x111, 0x112, 0x113]
    reader.close()
    raw.close()


# -- the user's view --------------------------------------------------------------------------------

def test_python_can_clients_of_a_live_bus_read_through_rings_and_learn_when_it_is_gone(bus_dir):
    bus = subprocess.Popen([sys.executable, "-m", "hil.cli", "bus", "--channel", "ringlive"],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 30
        while not (bus_dir / "ringlive.sock").exists():
            assert bus.poll() is None and time.monotonic() < deadline
            time.sleep(0.02)
        with can.Bus(interface="hil", channel="ringlive") as rx, can.Bus(interface="hil", channel="ringlive") as tx:
            assert rx._ring is not None and tx._ring is not None and rx.fileno() != rx._sock.fileno()
            for n in range(50):
                tx.send(can.Message(arbitration_id=0x200 + n, data=bytes([n])))
            got = []
            while len(got) < 50:
                assert select.select([rx], [], [], 10.0)[0], f"{len(got)} frames came"
                got += [m.arbitration_id for m in rx.recv_ready()]
            assert got == [0x200 + n for n in range(50)] and rx.recv(0) is None
            bus.kill()
            bus.wait()
            assert select.select([rx], [], [], 10.0)[0]  # (its end of the socket)
            with pytest.raises(can.CanOperationError, match="closed"):
                rx.recv(1.0)
    finally:
        if bus.poll() is None:
            bus.kill()
        bus.wait()


class FirstTakeEmpty:
    """A ring whose first take finds nothing (as when the bus puts its last records between the
    client's look at the ring and its look at the socket)."""

    def __init__(self, reader):
        self.reader, self.first = reader, True
        self.eventfd = reader.eventfd

    def take(self):
        if self.first:
            self.first = False
            return b""
        return self.reader.take()

    def close(self):
        self.reader.close()


def test_the_records_a_bus_put_in_the_ring_before_it_went_are_read_before_its_end(tmp_path):
    srv = BusServer("last", 1e6, path=tmp_path / "last.sock")
    srv.open()
    thread = threading.Thread(target=srv.serve, daemon=True)
    thread.start()
    try:
        rx = can.Bus(interface="hil", channel=str(srv.path))
        tx = can.Bus(interface="hil", channel=str(srv.path))
        for n in range(3):
            tx.send(can.Message(arbitration_id=0x300 + n, data=b"z"))
        deadline = time.monotonic() + 10
        while srv.medium.stats.frames < 3 or srv.medium.current is not None:
            assert time.monotonic() < deadline
            time.sleep(0.001)
    finally:
        srv.stop()
        thread.join(timeout=10)
        srv.close()
    rx._ring = FirstTakeEmpty(rx._ring)
    got = [rx.recv(1.0).arbitration_id for _ in range(3)]
    assert got == [0x300, 0x301, 0x302]
    with pytest.raises(can.CanOperationError, match="closed"):
        rx.recv(1.0)
    rx.shutdown()
    tx.shutdown()


def test_a_ring_answer_without_its_descriptors_is_refused_at_once(tmp_path):
    """A bus that says it delivers to a ring but whose descriptors did not arrive (refused, or the
    client out of them) would leave the client deaf: can.Bus fails, naming why."""
    path = tmp_path / "fake.sock"
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(str(path))
    listener.listen()

    def fake_bus():
        conn, _ = listener.accept()
        conn.sendall(bus_info(1e6))
        conn.recv(RECORD.size)  # its OP_RING
        conn.sendall(control(OP_RING, RING.pack(1024)))  # ... answered without the memfd and eventfd
        conn.recv(1)  # (until the client closes)
        conn.close()

    thread = threading.Thread(target=fake_bus, daemon=True)
    thread.start()
    with pytest.raises(can.CanInitializationError, match="came without its descriptors"):
        can.Bus(interface="hil", channel=str(path))
    thread.join(timeout=10)
    listener.close()
