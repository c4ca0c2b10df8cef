"""Live runtime tests: real OS processes on the local emulated medium (Unix sockets, no network).

They check behaviour, not timing: timing figures come from benchmarks/bench_live.py.
"""

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time

import can
import numpy as np
import pytest
from canframes import frame, recv_all

from hil.live.busserver import BusServer
from hil.live.supervisor import _task_cpu_percent, late_start
from hil.live.wire import socket_path


@pytest.fixture(params=[500_000])
def server(bus_dir, request):
    srv = BusServer("t", request.param)
    srv.open()
    thread = threading.Thread(target=srv.serve, daemon=True)
    thread.start()
    yield srv
    srv.stop()
    thread.join(2)
    srv.close()



def test_python_can_interface_is_registered():
    assert can.interfaces.BACKENDS["hil"] == ("hil.live.canbus", "EmulatedBus")


def test_no_bus_running_is_a_clear_error(bus_dir):
    with pytest.raises(can.CanInitializationError, match="hil bus --channel nothing"):
        can.Bus(interface="hil", channel="nothing")


# 1 kbit/s: a frame lasts 50-130 ms, far longer than any scheduling delay of a loaded machine
SLOW_BUS = pytest.mark.parametrize("server", [1_000], indirect=True)


def wait_on_wire(server, timeout=5.0):
    end = time.monotonic() + timeout
    while server.medium.current is None and time.monotonic() < end:
        time.sleep(0.001)
    assert server.medium.current is not None


@SLOW_BUS
def test_frames_arrive_in_arbitration_order_with_bus_timestamps(server):
    with can.Bus(interface="hil", channel="t") as tx, can.Bus(interface="hil", channel="t") as rx:
        time.sleep(0.05)
        tx.send(frame(0x300))  # starts alone on the idle bus
        wait_on_wire(server)  # ... and is still on the wire (~60 ms) when the rest arrive
        for ident in (0x700, 0x181, 0x080):
            tx.send(frame(ident))
        got = recv_all(rx, 4, timeout=5)
        ids = [m.arbitration_id for m in got]
        assert ids == [0x300, 0x080, 0x181, 0x700]  # then lowest identifier first
        stamps = [m.timestamp for m in got]
        assert stamps == sorted(stamps) and abs(stamps[0] - time.time()) < 5
        assert recv_all(tx, 1, timeout=0.2) == []  # no echo of its own frames by default
    assert server.medium.stats.frames == 4


@SLOW_BUS
def test_frames_sent_while_one_is_on_the_wire_are_read_when_it_ends(server):
    """The bus process does not wake for them (they carry their send time); they then go back to
    back in arbitration order, as if read as they came."""
    from hil.core.timing import frame_bits

    with can.Bus(interface="hil", channel="t") as tx, can.Bus(interface="hil", channel="t") as rx:
        time.sleep(0.05)
        tx.send(frame(0x300, bytes(8)))  # about 130 ms on the wire at 1 kbit/s
        wait_on_wire(server)
        first = server.medium.current
        tx.send(frame(0x200))
        tx.send(frame(0x100))
        time.sleep(0.02)
        assert server.medium.current is first and server.medium.queued == 0  # still in the socket
        got = recv_all(rx, 3, timeout=5)
    assert [m.arbitration_id for m in got] == [0x300, 0x100, 0x200]
    assert got[1].timestamp - got[0].timestamp == pytest.approx(frame_bits(got[1]) / 1_000, abs=1e-6)


@SLOW_BUS
def test_back_to_back_frames_are_spaced_by_their_duration(server):
    from hil.core.timing import frame_bits

    with can.Bus(interface="hil", channel="t") as tx, can.Bus(interface="hil", channel="t") as rx:
        time.sleep(0.05)
        frames = [frame(0x100 + i, bytes(2)) for i in range(3)]
        tx.send(frames[0])
        wait_on_wire(server)
        for f in frames[1:]:  # queued while the first is on the wire: they follow back to back
            tx.send(f)
        got = recv_all(rx, 3, timeout=5)
    gaps = [b.timestamp - a.timestamp for a, b in zip(got, got[1:])]
    for f, gap in zip(frames[1:], gaps):
        assert gap == pytest.approx(frame_bits(f) / 1_000, abs=1e-6)  # epoch timestamps: ~0.2 us resolution


def test_the_bus_wakes_before_a_frame_ends_but_never_delivers_early(server):
    """The timer for a frame's end is set `wake_advance` before it; the rest is waited out. With an
    advance far longer than the frames, every delivery still comes at or after its end."""
    from hil.live.realtime import WakeAdvance

    server.wake_advance = WakeAdvance(initial=0.005, limit=0.005, window=10**9)
    with can.Bus(interface="hil", channel="t") as tx, can.Bus(interface="hil", channel="t") as rx:
        time.sleep(0.05)
        for k in range(20):
            tx.send(frame(0x100 + k))
        got = []
        end = time.monotonic() + 5
        while len(got) < 20 and time.monotonic() < end:
            if (msg := rx.recv(0.1)) is not None:
                got.append((time.monotonic(), msg.timestamp - server.wall_offset))  # received, model end
    assert len(got) == 20 and all(received >= frame_end for received, frame_end in got)
    assert server.errors.n >= 20 and server.errors.min >= 0.0


def test_wake_advance_is_the_lower_quartile_of_recent_lateness():
    from hil.live.realtime import WakeAdvance

    adv = WakeAdvance(initial=30e-6, window=100, limit=100e-6)
    for k in range(99):
        adv.record(k * 1e-6)
    assert adv.value == 30e-6  # until a window is full
    adv.record(99e-6)
    assert adv.value == pytest.approx(25e-6)  # 0..99 us: the 25th value
    for _ in range(100):
        adv.record(1.0)  # a stalled machine: capped
    assert adv.value == 100e-6
    for _ in range(100):
        adv.record(-5e-6)  # a timer that fired early: no negative advance
    assert adv.value == 0.0


def test_a_frame_arrives_when_its_client_sent_it(bus_dir):
    """The bus takes a record's send stamp as the frame's arrival (if recent), so that reading it late
    shows as timing error instead of moving the frame; an implausible stamp is replaced."""
    from hil.live.busserver import Client
    from hil.live.wire import pack

    srv = BusServer("t", 500_000)
    srv.open()
    ours, theirs = socket.socketpair()
    try:
        client = Client(ours)
        now = time.monotonic()  # client stamps are on CLOCK_MONOTONIC, like the bus's own time
        theirs.sendall(pack(frame(0x101), now - 0.02) + pack(frame(0x102), now - 10.0)
                       + pack(frame(0x103), now + 5.0) + pack(frame(0x104), 0.0))
        srv._read(client, now)
        arrivals = {entry[3].arbitration_id: entry[2] for entry in srv.medium._pending}
        assert arrivals[0x101] == pytest.approx(now - 0.02, abs=1e-6)
        assert arrivals[0x102] == arrivals[0x103] == arrivals[0x104] == now
    finally:
        ours.close()
        theirs.close()
        srv.close()


def test_acceptance_filters_and_own_echo(server):
    with can.Bus(interface="hil", channel="t", receive_own_messages=True) as tx, \
            can.Bus(interface="hil", channel="t", can_filters=[{"can_id": 0x203, "can_mask": 0x7FF}]) as rx:
        time.sleep(0.05)
        for ident in (0x201, 0x203, 0x204):
            tx.send(frame(ident))
        assert [m.arbitration_id for m in recv_all(rx, 3, timeout=0.5)] == [0x203]
        echoed = recv_all(tx, 3, timeout=0.5)
        assert [m.arbitration_id for m in echoed] == [0x201, 0x203, 0x204] and not echoed[0].is_rx


def _filtered_traffic(read):
    """Frames a receiver with a filter and its own echoes gets, read with `read(bus)`, once the
    sender of the last frame has its echo (so everything has been delivered)."""
    only_203 = [{"can_id": 0x203, "can_mask": 0x7FF}]
    with can.Bus(interface="hil", channel="t", receive_own_messages=True, can_filters=only_203) as rx, \
            can.Bus(interface="hil", channel="t", receive_own_messages=True) as other:
        time.sleep(0.05)
        for ident in (0x201, 0x203):
            rx.send(frame(ident))
        for ident in (0x203, 0x204):
            other.send(frame(ident))
        assert len(recv_all(other, 4)) == 4  # its two echoes and rx's two frames
        return [(m.arbitration_id, m.is_rx) for m in read(rx)]


def test_recv_ready_gives_what_recv_gives(server):
    """The runner's one-read path: the same frames as recv(), the bus's filters on other clients'
    frames and the software filter on the own echoes included."""
    def by_recv(bus):  # recv(0) gives None at a frame that fails the software filter: go on while buffered
        got = []
        while (msg := bus.recv(0)) is not None or bus.pending():
            got += [msg] if msg is not None else []
        return got

    expected = [(0x203, False), (0x203, True)]  # own 0x201 filtered out, 0x204 not for it
    assert sorted(_filtered_traffic(by_recv)) == expected
    assert sorted(_filtered_traffic(lambda bus: bus.recv_ready())) == expected


def test_ready_records_are_what_recv_ready_gives_and_end_with_the_bus(bus_dir):
    """The batching runner's records (EmulatedBus.ready_records): the frames recv_ready gives, the
    echoes marked, in order; none (recv_ready's turn) for a bus with filters; and the bus's end
    seen through the socket (read at most every SOCKET_EVERY s) once its ring is empty."""
    from hil.live import canbus
    from hil.live.busserver import BusServer

    srv = BusServer("t", 1_000_000)
    srv.open()
    thread = threading.Thread(target=srv.serve, daemon=True)
    thread.start()
    try:
        with can.Bus(interface="hil", channel="t", receive_own_messages=True) as a, \
                can.Bus(interface="hil", channel="t", receive_own_messages=True) as b, \
                can.Bus(interface="hil", channel="t", receive_own_messages=True,
                        can_filters=[{"can_id": 0x300, "can_mask": 0x700}]) as filtered:
            assert a._ring is not None  # (the path under test: the bus delivers through rings)
            for k in range(20):
                (a if k % 3 else b).send(frame(0x300 + k, bytes([k])))
            assert len(recv_all(b, 20)) == 20  # everything delivered
            got, records = [], b""
            while len(records) < 20 * 24:
                chunk = a.ready_records()
                records += chunk
            pos = 0
            while pos < len(records):
                msg, pos = a.message_of(records, pos)
                got.append((msg.arbitration_id, bytes(msg.data), msg.is_rx))
            assert got == [(0x300 + k, bytes([k]), k % 3 == 0) for k in range(20)]  # a's own: not is_rx
            assert a.ready_records() == b""
            assert filtered.ready_records() is None and len(filtered.recv_ready()) == 20
            srv.stop()
            thread.join(2)
            srv.close()
            deadline = time.monotonic() + 5
            with pytest.raises(can.CanOperationError, match="closed"):
                while time.monotonic() < deadline:
                    a.ready_records()
                    time.sleep(canbus.SOCKET_EVERY / 4)
    finally:
        srv.stop()
        thread.join(2)
        srv.close()


def test_recv_ready_reads_until_the_socket_is_empty(server):
    """More records than one 64 KiB read holds: recv_ready reads on until the socket has no more,
    and keeps a partial record for the next call."""
    from hil.live.wire import pack

    records = b"".join(pack(frame(0x300, k.to_bytes(2, "little")), 1.0) for k in range(3000))
    chunks = [records[:65536], records[65536:-5]]  # the last record's tail comes later

    class Socket:
        def recv(self, size, flags=0):
            if not chunks:
                raise BlockingIOError
            return chunks.pop(0)

    with can.Bus(interface="hil", channel="t") as rx:
        real, rx._sock = rx._sock, Socket()
        try:
            assert [int.from_bytes(m.data, "little") for m in rx.recv_ready()] == list(range(2999))
            chunks.append(records[-5:])
            assert [int.from_bytes(m.data, "little") for m in rx.recv_ready()] == [2999]
            assert rx.recv_ready() == []
        finally:
            rx._sock = real


def test_a_bus_gone_behind_a_full_read_gives_its_records_first(server, monkeypatch):
    """The bus's end right after a full read: the records read before it are returned (recv_ready
    and ready_records alike), and the end is raised at the next read."""
    from hil.live import canbus
    from hil.live.wire import pack

    monkeypatch.setattr(canbus, "SOCKET_EVERY", 0.0)  # (ready_records: the socket read at every call)

    records = b"".join(pack(frame(0x300, k.to_bytes(2, "little")), 1.0) for k in range(3000))

    class Socket:  # a full read, then the bus's end
        def __init__(self):
            self.chunks = [records, b""]

        def recv(self, size, flags=0):
            if not self.chunks:
                raise BlockingIOError
            return self.chunks.pop(0)

    for read in ("recv_ready", "ready_records"):
        with can.Bus(interface="hil", channel="t", receive_own_messages=True) as rx:
            rx.ready_records()  # (the connection's answers)
            real, rx._sock = rx._sock, Socket()
            try:
                got = getattr(rx, read)()
                count = len(got) if read == "recv_ready" else len(got) // 24
                assert count == 3000
                with pytest.raises(can.CanOperationError, match="closed"):
                    getattr(rx, read)()
            finally:
                rx._sock = real


def test_recipients_follow_filter_changes_and_new_clients(server):
    """The bus caches who receives each identifier; a filter change or a new client must show at once."""
    with can.Bus(interface="hil", channel="t") as tx, \
            can.Bus(interface="hil", channel="t", can_filters=[{"can_id": 0x203, "can_mask": 0x7FF}]) as rx:
        time.sleep(0.05)
        tx.send(frame(0x203))
        assert [m.arbitration_id for m in recv_all(rx, 1)] == [0x203]
        rx.set_filters([{"can_id": 0x204, "can_mask": 0x7FF}])
        with can.Bus(interface="hil", channel="t") as late:
            time.sleep(0.05)
            for ident in (0x203, 0x204):
                tx.send(frame(ident))
            assert [m.arbitration_id for m in recv_all(rx, 2, timeout=0.5)] == [0x204]
            assert [m.arbitration_id for m in recv_all(late, 2)] == [0x203, 0x204]


def test_freeze_heap_leaves_the_collector_only_new_objects():
    import gc

    from hil.live.realtime import freeze_heap

    code = ("import gc, hil.cli\nfrom hil.live.realtime import freeze_heap\n"
            "before = len(gc.get_objects())\nfreeze_heap()\n"
            "print(before, gc.get_freeze_count(), len(gc.get_objects()))\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    before, frozen, left = map(int, result.stdout.split())
    assert before > 10_000 and frozen >= before * 0.9 and left < 100
    assert callable(freeze_heap) and gc.isenabled()  # this process (pytest) is left alone


def test_priority_falls_back_where_the_os_refuses(monkeypatch):
    from hil.live import realtime

    def refuse(*args):
        raise PermissionError

    monkeypatch.setattr(realtime.os, "sched_setscheduler", refuse)
    monkeypatch.setattr(realtime.os, "setpriority", lambda *args: None)
    assert realtime.raise_priority("bus") == "priority raised (nice -10)"
    monkeypatch.setattr(realtime.os, "setpriority", refuse)
    assert realtime.raise_priority("device").startswith("priority unchanged (raising it needs root")
    assert realtime.raise_priority("bus", "none") == "priority unchanged"
    with pytest.raises(ValueError, match="realtime, nice, none"):
        realtime.raise_priority("bus", "fast")


def test_poll_idle_holds_the_cpu_latency_at_zero_while_the_process_lives(monkeypatch, tmp_path):
    from hil.live import realtime

    device = tmp_path / "cpu_dma_latency"
    device.write_bytes(b"")
    monkeypatch.setattr(realtime, "CPU_LATENCY_DEVICE", str(device))
    monkeypatch.setattr(realtime, "_latency_fd", None)
    monkeypatch.setattr(realtime.os, "sched_setscheduler", lambda *args: None)
    assert realtime.raise_priority("bus") == "real-time priority (SCHED_FIFO 30)"  # not asked for: left alone
    assert realtime._latency_fd is None and device.read_bytes() == b""
    try:
        assert realtime.raise_priority("bus", poll_idle=True) == ("real-time priority (SCHED_FIFO 30); idle CPUs "
                                                                  "poll (CPU wake-up latency held at 0)")
        assert device.read_bytes() == b"\0\0\0\0"  # a 32-bit 0, and the file stays open
        assert realtime._latency_fd is not None and realtime.hold_cpu_latency()  # held once
        assert device.read_bytes() == b"\0\0\0\0"
    finally:
        realtime.release_cpu_latency()
    assert realtime._latency_fd is None
    device.unlink()  # no access (as without root): the priority still applies, and it says so
    assert realtime.raise_priority("device", "none", poll_idle=True) == (
        "priority unchanged; idle CPUs not kept polling (no access to /dev/cpu_dma_latency: it needs root)")


def test_the_master_gets_the_last_cpu_to_itself(monkeypatch):
    from hil.live import realtime

    monkeypatch.setattr(realtime.os, "sched_getaffinity", lambda pid: {0, 1, 2, 3})
    assert realtime.master_cpu_split() == ({0, 1, 2}, {3})
    monkeypatch.setattr(realtime.os, "sched_getaffinity", lambda pid: {5})
    assert realtime.master_cpu_split() is None  # one CPU: nothing to split


def test_a_client_gone_while_a_frame_is_delivered_to_it_does_not_kill_the_bus(bus_dir):
    """A client that hung up is dropped when the delivery to it fails, and again seen readable (EOF)
    in the same round: the bus must carry on."""
    srv = BusServer("t", 500_000)
    srv.open()
    try:
        gone = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        gone.connect(str(srv.path))
        srv._accept()
        gone.close()
        now = time.monotonic()
        srv.medium.submit(now, frame(0x201), None)
        srv.medium.try_start(now)
        time.sleep(0.002)  # the frame has ended; the hung-up client is readable
        srv.serve(duration=0.01)
        assert srv.clients == [] and srv.medium.stats.frames == 1
    finally:
        srv.close()


def test_garbage_from_a_client_does_not_kill_the_bus(server):
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    raw.connect(str(socket_path("t")))
    raw.sendall(b"\xff" * 50)  # not records, not aligned
    raw.close()
    with can.Bus(interface="hil", channel="t") as tx, can.Bus(interface="hil", channel="t") as rx:
        time.sleep(0.05)
        tx.send(frame(0x123))
        assert [m.arbitration_id for m in recv_all(rx, 1)] == [0x123]


def run_up(out, *args, **kwargs):
    cmd = [sys.executable, "-m", "hil.cli", "up", "--out", str(out), *args]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=os.environ.copy(),
                            **kwargs)


def test_hil_up_runs_the_arm_as_processes_and_a_python_can_bus_can_listen(bus_dir, tmp_path):
    out = tmp_path / "run"
    proc = run_up(out, "--task", "force", "--scheme", "C", "--rate", "400", "--duration", "1.5")
    # attach an ordinary python-can Bus, from this (another) process, once the bus exists
    end = time.monotonic() + 20
    listener = None
    while listener is None and time.monotonic() < end:  # until the bus takes us in
        try:
            listener = can.Bus(interface="hil", channel="arm")
        except can.CanInitializationError:
            time.sleep(0.05)
    assert listener is not None, "the arm bus never came up"
    captured = []
    with listener:
        end = time.monotonic() + 30
        while time.monotonic() < end:  # until hil up closes the bus
            try:
                msg = listener.recv(0.2)
            except can.CanOperationError:
                break
            if msg is not None:
                captured.append(msg)
            elif proc.poll() is not None:
                break
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stdout + stderr
    if len(os.sched_getaffinity(0)) >= 2:  # the master was given a CPU of its own
        assert re.search(r"CPUs: master on \[\d+\], buses, devices, supervisor and the master's log writer on \[",
                         stdout), stdout
    seen = {m.arbitration_id for m in captured}
    assert {*range(0x201, 0x208), *range(0x181, 0x188), 0x080, 0x77F} <= seen  # every joint, SYNC, heartbeat
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("task", "scheme", "rate", "achieved_rate", "rmsd", "unit", "stable", "bus_load", "frames",
                "deadline_misses", "timing_error_us"):
        assert key in metrics, key
    assert metrics["fault"] is None and metrics["unit"] == "N"
    assert isinstance(metrics["skipped_slots"], int)
    assert metrics["task_start"] == 0.0  # every process was set up before task time 0 (the start handshake)
    assert all(n > 0 for n in metrics["commands_per_joint"])
    assert metrics["sync_frames"] > 0 and metrics["frames"]["arm"] > 0 and metrics["frames"]["sensor"] > 0
    assert set(metrics["timing_error_us"]) == {"p50", "p99", "max"}
    if os.path.exists(f"/proc/{os.getpid()}/task/{os.getpid()}/children"):  # the log writer is measured too
        assert metrics["cpu_percent"]["master-mcap-log"] is not None
    per_id = json.loads((out / "bus-arm.json").read_text())["per_id"]
    for joint in range(1, 8):
        assert per_id[f"0x{0x200 + joint:03X}"] > 0 and per_id[f"0x{0x180 + joint:03X}"] > 0
    assert per_id["0x080"] == metrics["sync_frames"] or per_id["0x080"] >= metrics["sync_frames"]
    assert not socket_path("arm").exists()  # buses closed and cleaned up
    # the master's MCAP log has, in order and content, the frames this process captured from the bus
    from hil.logs.mcaplog import read_log

    logged = [m for b, m in read_log(out / "log.mcap").frames if b == "arm"]
    lo, hi = logged[0].timestamp, logged[-1].timestamp
    window = [m for m in captured if lo - 1e-6 <= m.timestamp <= hi + 1e-6]
    assert len(window) == len(logged) > 1000
    for a, b in zip(window, logged):
        assert (a.arbitration_id, bytes(a.data), a.dlc) == (b.arbitration_id, bytes(b.data), b.dlc)
        assert abs(a.timestamp - b.timestamp) < 1e-6


def test_a_child_that_dies_stops_the_run(bus_dir, tmp_path):
    proc = run_up(tmp_path / "run", "--task", "line", "--scheme", "B", "--rate", "300", "--duration", "6",
                  "--priority", "none", "--poll-idle")
    pid = None
    for line in proc.stdout:
        m = re.search(r"started joint3 \(pid (\d+)\)", line)
        if m:
            pid = int(m.group(1))
        if "t =" in line and pid:
            break
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode not in (0, None)
    assert "joint3 exited with code -9" in stderr + stdout
    assert not socket_path("arm").exists()
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())  # written, with the fault named
    assert metrics["fault"] == "joint3 exited with code -9 (killed by SIGKILL)" and metrics["fault_process"] == "joint3"
    assert metrics["stable"] is False
    master_log = (tmp_path / "run" / "logs" / "master.log").read_text()
    assert re.search(r"master: fault: (interrupted|heartbeat lost from joint\(s\) 3)", master_log), master_log
    # --priority and --poll-idle reach every emulated device and bus (held, or refused without root)
    for name in ("bus-arm", "bus-sensor", "joint1", "sensor"):
        log = (tmp_path / "run" / "logs" / f"{name}.log").read_text()
        assert re.search(r"priority unchanged; idle CPUs (poll|not kept polling)", log), log


def test_bridge_mirrors_frames_both_ways(server, bus_dir):
    """The bridge that puts the emulated bus on vcan0, tested against a second emulated bus."""
    far = BusServer("far", 500_000)
    far.open()
    far_thread = threading.Thread(target=far.serve, daemon=True)
    far_thread.start()
    server.bridge = can.Bus(interface="hil", channel="far")
    try:
        with can.Bus(interface="hil", channel="t") as near_node, can.Bus(interface="hil", channel="far") as far_tool:
            time.sleep(0.1)
            near_node.send(frame(0x201))
            assert [m.arbitration_id for m in recv_all(far_tool, 1)] == [0x201]  # mirrored out
            far_tool.send(frame(0x181))
            assert [m.arbitration_id for m in recv_all(near_node, 1)] == [0x181]  # carried in
            assert recv_all(far_tool, 1, timeout=0.3) == []  # ... and not mirrored back
    finally:
        far.stop()
        far_thread.join(2)
        far.close()


class LoopingBus:
    """A python-can bus that hands its own frames back as received ones, as udp_multicast does."""

    def __init__(self, channel):
        self.bus = can.Bus(interface="hil", channel=channel, receive_own_messages=True)

    def fileno(self):
        return self.bus.fileno()

    def recv(self, timeout=None):
        msg = self.bus.recv(timeout)
        if msg is not None:
            msg.is_rx = True
        return msg

    def send(self, msg):
        self.bus.send(msg)

    def shutdown(self):
        self.bus.shutdown()


def test_a_bridged_bus_that_loops_frames_back_does_not_double_them(server, bus_dir):
    far = BusServer("far", 500_000)
    far.open()
    far_thread = threading.Thread(target=far.serve, daemon=True)
    far_thread.start()
    server.bridge = LoopingBus("far")
    try:
        with (can.Bus(interface="hil", channel="t") as near_node, can.Bus(interface="hil", channel="t") as near_tool,
              can.Bus(interface="hil", channel="far") as far_tool):
            time.sleep(0.1)
            near_node.send(frame(0x201, b"\x05"))
            assert [m.arbitration_id for m in recv_all(far_tool, 2, timeout=0.5)] == [0x201]  # mirrored once
            assert [m.arbitration_id for m in recv_all(near_tool, 2, timeout=0.5)] == [0x201]  # not carried back in
            far_tool.send(frame(0x181))
            assert [m.arbitration_id for m in recv_all(near_tool, 2, timeout=0.5)] == [0x181]  # carried in once
    finally:
        far.stop()
        far_thread.join(2)
        far.close()
    assert server.bridged_in == 1 and server.bridged_out == 1


def test_ctrl_c_while_the_processes_set_up_stops_them_all(bus_dir, tmp_path):
    proc = run_up(tmp_path / "run", "--task", "line", "--duration", "5")
    for line in proc.stdout:
        if "started master" in line:  # the children are importing: nobody is ready yet
            break
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stdout + stderr
    assert "hil up: interrupted before the task started" in stderr
    assert "every process is ready" not in stdout
    assert not socket_path("arm").exists() and not socket_path("sensor").exists()
    assert not [f for f in os.listdir("/dev/shm") if f.startswith(f"canarm-hil-{proc.pid}")]


def test_ctrl_c_stops_everything_commands_zero_and_closes_the_log(bus_dir, tmp_path):
    from hil.core.protocol import ArmCodec
    from hil.logs.mcaplog import read_log

    out = tmp_path / "run"
    proc = run_up(out, "--task", "line", "--scheme", "E", "--rate", "300", "--duration", "20")
    for line in proc.stdout:
        if re.search(r"t =\s+[1-9]", line):
            break
    proc.send_signal(signal.SIGINT)  # what Ctrl-C in the terminal sends to hil up
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stdout + stderr
    assert "interrupted: stopping the arm" in stdout
    log = read_log(out / "log.mcap")
    assert log.complete  # closed cleanly, not recovered
    codec = ArmCodec(range(1, 8))
    last = {}
    for bus, msg in log.frames:
        decoded = codec.decode(msg) if bus == "arm" else None
        if decoded and decoded[0] == "command":
            last[decoded[1]] = codec.command_fields(decoded[2])[1]
    assert last == {i: 0.0 for i in range(7)}  # the last command to every joint is zero velocity
    assert any("interrupted" in text for _, text in log.events)
    assert not socket_path("arm").exists()
    master = json.loads((out / "master.json").read_text())  # the rate over the task time it ran, not the 20 s asked
    assert 1.0 <= master["task_time_s"] < 20.0
    assert master["achieved_rate"] == pytest.approx(master["scheduled"] / master["task_time_s"])
    assert master["achieved_rate"] > 100, master


@pytest.mark.parametrize("with_log", [False, True])
def test_master_with_an_unknown_interface_is_a_clear_error(bus_dir, tmp_path, with_log):
    out = ["--out", str(tmp_path / "run")] if with_log else []
    result = subprocess.run([sys.executable, "-m", "hil.cli", "master", "--interface", "nosuchcan",
                             "--channel", "x", "--duration", "1", *out], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "cannot open CAN bus nosuchcan:x" in result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "run" / "log.mcap").exists()  # the log writer was stopped, its empty file removed


def test_hil_up_with_a_bridge_that_cannot_be_opened_is_a_clear_error(bus_dir, tmp_path):
    result = subprocess.run([sys.executable, "-m", "hil.cli", "up", "--duration", "1", "--bridge", "nosuchcan:x",
                             "--out", str(tmp_path / "run")], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stdout + result.stderr
    assert ("the bus processes did not start: bus-arm exited with code 2: cannot open the bridge bus "
            "nosuchcan:x") in result.stderr
    assert result.stderr.count("hil: error:") == 1  # the bus's own line quoted without its prefix
    assert "bus-sensor" not in result.stderr  # it was running: not a cause
    assert not socket_path("arm").exists() and not socket_path("sensor").exists()  # nothing left running


def test_a_childs_last_error_is_its_error_line_not_a_later_warning(tmp_path):
    from hil.live.supervisor import Child

    log = tmp_path / "bus-arm.log"
    log.write_text("bus 'arm' ...\nhil: error: cannot open the bridge bus x:y: no\nSomeBus was not properly shut down\n")
    assert Child("bus-arm", [], log).last_error() == "hil: error: cannot open the bridge bus x:y: no"
    log.write_text("starting\nTraceback (most recent call last):\nValueError: boom\n\n")
    assert Child("bus-arm", [], log).last_error() == "ValueError: boom"


def test_a_received_frame_gets_its_bus_time_as_node_time():
    """Live, as in the simulator, a node sees a frame at its end-of-frame time, not when it was read."""
    from hil.core.node import Node
    from hil.live.runner import NodeRunner

    epoch = time.monotonic() - 10.0
    runner = NodeRunner(Node(), {}, epoch)
    now = runner.now()
    wall = lambda node_t: node_t + epoch + (time.time() - time.monotonic())  # noqa: E731
    assert runner.frame_time(can.Message(timestamp=wall(now - 0.0003)), now) == pytest.approx(now - 0.0003, abs=5e-5)
    assert runner.frame_time(can.Message(timestamp=wall(now + 0.5)), now) == now  # not in the future
    assert runner.frame_time(can.Message(timestamp=wall(now - 5.0)), now) == now  # stale or another clock
    assert runner.frame_time(can.Message(timestamp=0.0), now) == now  # no timestamp


def _segments(seed, count):
    from hil.core.plant import Segment

    rng = np.random.default_rng(seed)
    t0 = np.cumsum(rng.uniform(1e-4, 3e-3, count)) - 0.1
    return [Segment(float(t), float(q), float(v), float(g), float(a)) for t, q, v, g, a in
            zip(t0, rng.normal(0, 1, count), rng.normal(0, 0.3, count), rng.normal(0, 0.3, count),
                rng.uniform(1, 20, count))]


def test_shared_plant_crosses_processes_and_the_recorder_keeps_every_segment():
    """Joints publish from another process (starting no resource tracker); the recorder's history
    gives the positions the simulator's plant store gives for the same segments."""
    from hil.core.plant import PlantState
    from hil.live.shmplant import SharedPlant
    from hil.live.truth import TruthRecorder
    from hil.results.metrics import sample_times

    name = f"canarm-hil-test-{os.getpid()}"
    owner = SharedPlant(name, 7, create=True)
    reference = PlantState(7, history=True)
    try:
        recorder = TruthRecorder(owner)
        code = (f"import os, sys\nsys.path.insert(0, {os.path.dirname(__file__)!r})  # (tests/canframes.py)\n"
                "from hil.live.shmplant import SharedPlant\nfrom tests.test_live import _segments\n"
                f"p = SharedPlant({name!r}, 7)\n"
                "for i in range(7):\n    for seg in _segments(i, 500):\n        p.publish(i, seg)\n"
                "children = open(f'/proc/{os.getpid()}/task/{os.getpid()}/children').read().split()\n"
                "p.close()\nprint(len(children))\n")
        result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
        assert result.returncode == 0, result.stderr
        assert result.stdout.strip() == "0" and result.stderr == ""  # no tracker child, no leak warning
        for i in range(7):
            for seg in _segments(i, 500):
                reference.publish(i, seg)
        recorder.stop()  # reads everything published
        assert recorder.error is None and recorder.segments == 7 * 500
        times = sample_times(1.0, 0.001)
        assert len(times) == 1000 and times[-1] == pytest.approx(0.999)
        positions = recorder.positions(times)
        assert np.array_equal(positions, reference.positions_many(times))
        for k in range(0, 1000, 37):  # each is the segment in force at that time, evaluated there
            t = times[k]
            for i, segs in enumerate(reference.history):
                seg = [x for x in segs if x.t0 <= t][-1]
                assert positions[k, i] == pytest.approx(seg.at(t)[0], abs=1e-12)
        assert owner.segments == [segs[-1] for segs in reference.history]
        late = max(seg.t0 for seg in owner.segments) + 0.01
        assert owner.positions(late) == pytest.approx(reference.positions(late), abs=1e-15)
    finally:
        owner.close()
    assert not os.path.exists(f"/dev/shm/{name}")  # the creator unlinked it


def test_a_recorder_that_falls_a_ring_behind_says_so():
    from hil.live.shmplant import RING, HistoryLost, SharedPlant
    from hil.live.truth import TruthRecorder

    plant = SharedPlant(f"canarm-hil-test-lost-{os.getpid()}", 2, create=True)
    try:
        for seg in _segments(0, RING + 5):
            plant.publish(0, seg)
        with pytest.raises(HistoryLost, match="joint 1"):
            plant.history(0, 0)
        recorder = TruthRecorder(plant)
        recorder.stop()
        assert recorder.error is not None and "truth recorder: joint 1" in recorder.error
    finally:
        plant.close()


@pytest.mark.parametrize("start, fault, late", [(0.0, None, False), (0.004, None, False), (0.25, None, True),
                                                (None, None, True), (None, "no heartbeat from joint(s) 3", False)])
def test_a_master_late_for_the_task_fails_the_run(start, fault, late):
    message = late_start({"task_start": start, "fault": fault}, rate=450.0)
    assert bool(message) is late
    if late:
        assert "give a longer --startup" in message


def test_cpu_of_a_process_first_seen_at_the_end_mark_counts_from_zero():
    """A master late to fork its log writer must not lose the writer's CPU figure."""
    marks = [(10.0, {"master": 1.0, "supervisor": 0.5}), (20.0, {"master": 3.0, "supervisor": 0.6,
                                                               "master-mcap-log": 1.5})]
    assert _task_cpu_percent(marks) == {"master": 20.0, "supervisor": 1.0, "master-mcap-log": 15.0}


def test_hil_up_hands_set_overrides_to_every_process(bus_dir, tmp_path):
    """`hil up --set joints.turnaround=0.002`: the joint processes answer 2 ms after a command's end
    (300 us without), the rate check uses it, and a bad value is refused before anything starts."""
    from hil.logs.mcaplog import read_log

    def up(*args):
        return subprocess.run([sys.executable, "-m", "hil.cli", "up", "--duration", "1", "--task", "line",
                               "--out", str(tmp_path / "run"), *args], capture_output=True, text=True, timeout=120)

    too_fast = up("--set", "joints.turnaround=0.002")  # 450 msg/s no longer fits the bus
    assert too_fast.returncode == 2 and "at most 396 msg/s" in too_fast.stderr
    bad = up("--set", "joints.turnaround=-1")
    assert bad.returncode == 2 and "joints.turnaround: -1.0 is out of range" in bad.stderr
    assert bad.stderr.rstrip().endswith("(with --set joints.turnaround)")
    # (generous heartbeat and watchdog timeouts: a stall of a loaded machine is not what this tests)
    done = up("--rate", "300", "--set", "joints.turnaround=0.002", "--set", "master.heartbeat_timeout=3",
              "--set", "joints.watchdog_timeout=4")
    assert done.returncode == 0, done.stdout + done.stderr
    sent, gaps = {}, []
    for bus, msg in read_log(tmp_path / "run" / "log.mcap").frames:
        ident = msg.arbitration_id
        if bus == "arm" and 0x201 <= ident <= 0x207:
            sent[ident - 0x200] = msg.timestamp
        elif bus == "arm" and 0x181 <= ident <= 0x187 and ident - 0x180 in sent:
            gaps.append(msg.timestamp - sent.pop(ident - 0x180))
    assert len(gaps) > 100 and np.median(gaps) > 0.002  # a command's end to its answer's end
