"""The python-can contract of the `hil` interface (hil.live.canbus) and of the `.mcap` writer, tested
with python-can's own tools where there are some (can.logger, can.detect_available_configs)."""

import os
import signal
import socket
import subprocess
import sys
import threading
import time

import can
import pytest

from hil.live.busserver import BusServer
from hil.live.wire import socket_path
from hil.logs.mcaplog import LogError, McapCanWriter, read_log


def frame(ident=0x123, data=b"\x01\x02"):
    return can.Message(arbitration_id=ident, data=data, is_extended_id=False)


@pytest.fixture
def served(bus_dir):
    """A bus at 250 kbit/s, served by a thread of this process."""
    servers = []

    def start(name="b", bitrate=250_000):
        server = BusServer(name, bitrate)
        server.open()
        thread = threading.Thread(target=server.serve, daemon=True)
        thread.start()
        servers.append((server, thread))
        return server

    yield start
    for server, thread in servers:
        server.stop()
        thread.join(2)
        server.close()


def bus_process(name, *args):
    """`hil bus` as a process of its own, returned once it serves (its first line)."""
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "bus", "--channel", name, "--priority", "none", *args],
                            stderr=subprocess.PIPE, text=True)
    line = proc.stderr.readline()
    assert f"bus {name!r} at" in line, line
    return proc


def test_a_bus_at_another_bitrate_is_refused(served):
    served("b", 250_000)
    with pytest.raises(can.CanInitializationError, match=r"runs at 250000 bit/s, not 500000 bit/s"):
        can.Bus(interface="hil", channel="b", bitrate=500_000)
    for ok in (250_000, None):
        with can.Bus(interface="hil", channel="b", bitrate=ok) as bus:
            assert bus.bus_bitrate == 250_000
            with can.Bus(interface="hil", channel="b", receive_own_messages=True) as rx:
                bus.send(frame(0x321))
                got = rx.recv(5.0)
            assert got is not None and got.arbitration_id == 0x321  # the greeting is never a frame


def test_the_hil_joint_command_names_the_mismatch(served):
    served("arm", 250_000)
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "joint", "--id", "1", "--channel", "arm", "--priority",
                           "none", "--bitrate", "500000"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("hil: error: cannot open CAN bus hil:arm")
    assert "runs at 250000 bit/s, not 500000 bit/s" in proc.stderr


def test_send_honours_its_timeout_on_a_stalled_bus(bus_dir):
    """A send that timed out sent nothing (no partial record, so nothing goes twice when the caller
    sends the frame again), and every send that returned reaches the other clients (in arbitration
    order: a client's pending frames compete by identifier, as in a controller's transmit mailboxes)."""
    proc = bus_process("st")
    try:
        with can.Bus(interface="hil", channel="st") as bus, can.Bus(interface="hil", channel="st") as rx:
            bus.send(frame(), timeout=5.0)
            os.kill(proc.pid, signal.SIGSTOP)  # the bus process stalls: its socket fills up
            raised = None
            for k in range(200_000):
                t0 = time.monotonic()
                try:
                    bus.send(frame(0x100 + k % 0x100), timeout=0.05)
                except can.CanOperationError as exc:
                    raised = exc, time.monotonic() - t0
                    break
            assert raised is not None, "send never timed out"
            assert "timed out after 0.05 s" in str(raised[0])
            assert raised[1] < 5.0  # it returned (a loose bound: the point is that it did not hang)
            with pytest.raises(can.CanOperationError):
                bus.send(frame(), timeout=0)
            os.kill(proc.pid, signal.SIGCONT)
            bus.send(frame(0x7FF), timeout=30.0)  # the bus reads again: the frame goes
            expected = [0x123] + [0x100 + j % 0x100 for j in range(k)] + [0x7FF]
            got = []
            while len(got) < len(expected):
                msg = rx.recv(30.0)
                assert msg is not None, f"{len(got)} of {len(expected)} frames arrived"
                got.append(msg.arbitration_id)
            assert sorted(got) == sorted(expected)
            assert rx.recv(0.2) is None  # and nothing after: the frames that timed out never went
    finally:
        os.kill(proc.pid, signal.SIGCONT)
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=30)


def test_two_buses_started_at_once_on_one_channel(bus_dir):
    """Of two `hil bus` started at the same moment on one channel, one serves and the other is
    refused with one line, exit 2 (neither takes the other's socket)."""
    cmd = [sys.executable, "-m", "hil.cli", "bus", "--channel", "twice", "--priority", "none"]
    procs = [subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    try:
        first = [p.stderr.readline() for p in procs]
        winners = [p for p, line in zip(procs, first) if "bus 'twice' at" in line]
        assert len(winners) == 1, first
        loser = next(p for p in procs if p is not winners[0])
        rest = loser.stderr.read()
        assert loser.wait(60) == 2, first + [rest]
        lines = (first[procs.index(loser)] + rest).strip().splitlines()
        assert lines == [lines[0]] and lines[0].startswith("hil: error: a bus is already running on"), lines
        with can.Bus(interface="hil", channel="twice", receive_own_messages=True) as bus:  # the winner serves
            bus.send(frame(0x55))
            assert bus.recv(10.0).arbitration_id == 0x55
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
            p.communicate(timeout=30)


def test_only_buses_that_answer_are_detected(served, bus_dir):
    served("live")
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(socket_path("dead")))  # a socket file a killed bus left behind
    stale.close()
    assert (bus_dir / "dead.sock").exists()
    configs = can.detect_available_configs(interfaces=["hil"])
    assert [c["channel"] for c in configs] == ["live"]


def test_the_mcap_writer_is_a_sized_writer():
    assert issubclass(McapCanWriter, can.io.generic.SizedMessageWriter)


def test_can_logger_rotates_mcap_files(bus_dir, tmp_path):
    """python-can's own logger, with --file-size, on a running emulated bus: every file it leaves is a
    finished MCAP log, and together they hold the frames in the order sent, none lost at a rotation
    (the last few may not have reached the logger when it is stopped)."""
    bus = bus_process("rot")
    base = tmp_path / "x.mcap"
    # python-can's logger stops on Ctrl-C (KeyboardInterrupt); Python takes SIGINT as that only if
    # it was not ignored when it started (it is, under a shell that runs this in the background)
    logger = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "hil", "-c", "rot", "-s", "3000",
                               "-f", str(base)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        for line in logger.stdout:
            if line.startswith("Can Logger"):
                break  # connected (the line before) and writing
        sent = 0
        end = time.monotonic() + 60
        with can.Bus(interface="hil", channel="rot") as tx:
            # until two files are full and the third is begun (not stopped inside a rollover)
            while (len(list(tmp_path.glob("x_*.mcap"))) < 2 or not base.exists()) and time.monotonic() < end:
                tx.send(frame(0x123, sent.to_bytes(4, "little")), timeout=5.0)  # one id: no reordering by arbitration
                sent += 1
                # at most ~2000 frames/s: the bus carries them at the wire's rate (its transmit queue
                # holds the sender to it), and a logger on a loaded machine must keep up with them
                time.sleep(0.0005)
        assert len(list(tmp_path.glob("x_*.mcap"))) >= 2, f"no rotation after {sent} frames"
    finally:
        logger.send_signal(signal.SIGINT)
        _, err = logger.communicate(timeout=30)
        bus.send_signal(signal.SIGINT)
        bus.communicate(timeout=30)
    assert "Traceback" not in err, err
    # python-can renames the full file, then opens the next: stopped (Ctrl-C) in between, there is
    # no next, or an empty one (it was stopped before the writer had started it), or one whose first
    # records were being written when the KeyboardInterrupt came (it holds no frame: the reader says
    # so in one LogError, and no frame sent is missing from the files before it)
    files = sorted(tmp_path.glob("x_*.mcap")) + ([base] if base.exists() and base.stat().st_size else [])
    total = []
    for path in files:
        try:
            contents = read_log(path)
        except LogError as exc:
            assert path == base and "no readable messages" in str(exc) and path.stat().st_size < 4096, exc
            continue
        assert contents.complete and contents.warning is None, path
        got = [int.from_bytes(m.data, "little") for m in can.LogReader(str(path))]
        assert got or path == base, f"{path} is empty"
        assert contents.metadata == {"writer": "python-can logger"}
        total += got
    assert total == list(range(len(total))) and len(total) > 0.5 * sent


def test_the_frames_of_one_sender_keep_their_order(bus_dir):
    """A frame read too late for its stamp to be trusted arrives when read; the frames its sender sent
    after it must not arrive before it (the bus would carry them first: a sender's TX FIFO reordered)."""
    from hil.live.busserver import Client
    from hil.live.wire import pack

    srv = BusServer("o", 500_000)
    srv.open()
    ours, theirs = socket.socketpair()
    try:
        client = Client(ours)
        now = time.monotonic()
        theirs.sendall(pack(frame(0x123, b"\1"), now - 10.0) + pack(frame(0x123, b"\2"), now - 0.02))
        srv._read(client, now)
        arrivals = [(entry[3].data[0], entry[2]) for entry in sorted(srv.medium._pending, key=lambda e: e[1])]
        assert arrivals[0] == (1, now) and arrivals[1][1] >= now
    finally:
        ours.close()
        theirs.close()
        srv.close()
