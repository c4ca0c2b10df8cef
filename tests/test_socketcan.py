"""SocketCAN: own frames told from received ones without python-can's `is_rx`, the bridge in both
directions, and the arm on a real kernel's vcan0.

python-can's socketcan interface marks every frame created on the host not is_rx (MSG_DONTROUTE),
another process's frames included (python-can issue #1274). The first tests (run everywhere) give
the runner and the bridge buses that do the same. The tests marked `socketcan` need AF_CAN and
vcan0 up; where the kernel has no SocketCAN they skip, saying so. `scripts/socketcan-vm.sh
.venv/bin/python -m pytest -m socketcan` runs them in a VM with a Debian kernel (docs/socketcan.md).

Under QEMU without KVM (TCG) the guest runs about 20 times slower than the host, and all its
processes share one or two CPUs: the VM tests are functional checks with generous timeouts
(VM_TIMEOUT), no real-time priority (`--priority none`: a SCHED_FIFO process on the only CPU would
starve the rest), no pinned master (`--no-pin-master`), low rates (50-100 msg/s), and the scenario's
heartbeat, watchdog and enable timeouts raised (SLOW_TIMEOUTS), so that a process descheduled for a
while is not taken for a dead one (and, for hil up, no slot skipped after a stall: NO_SKIPPED_SLOTS). Timing is not checked.
"""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import can
import pytest
from canframes import frame, recv_all

from hil.core.node import Node
from hil.live.busopen import ECHO_WINDOW, Loopbacks, marks_own_frames
from hil.live.busserver import BusServer, socketcan_status
from hil.live.runner import NodeRunner

REPO = Path(__file__).resolve().parents[1]



class LikeSocketcan:
    """A python-can bus whose every received frame is marked not is_rx, as python-can's socketcan
    interface marks every frame created on the same host (echoes and other processes' alike)."""

    def __init__(self, bus):
        self.bus = bus

    def fileno(self):
        return self.bus.fileno()

    def recv(self, timeout=None):
        msg = self.bus.recv(timeout)
        if msg is not None:
            msg.is_rx = False
        return msg

    def send(self, msg, timeout=None):
        self.bus.send(msg)

    def set_filters(self, filters=None):
        self.bus.set_filters(filters)

    def shutdown(self):
        self.bus.shutdown()


# -- the matcher and the runner, without AF_CAN ------------------------------------------------------

def test_an_echo_is_the_frame_sent_whatever_is_rx_says():
    own = Loopbacks(ECHO_WINDOW)
    sent = [frame(0x201, bytes([k])) for k in range(3)]
    for k, msg in enumerate(sent):
        own.sent(msg, 10.0 + k * 0.001)
    other = frame(0x181, b"\x00")
    other.is_rx = False  # what python-can's socketcan says of another process's frame
    assert not own.is_loopback(other, 10.01)
    assert own.is_loopback(frame(0x201, b"\x00"), 10.01)  # the first echo
    assert own.is_loopback(frame(0x201, b"\x02"), 10.02)  # the second's was lost: skipped
    assert len(own) == 0
    own.sent(sent[0], 20.0)
    assert own.is_loopback(frame(0x201, b"\x00"), 20.0 + ECHO_WINDOW * 0.9)  # read late, still an echo
    own.sent(sent[0], 30.0)
    assert not own.is_loopback(frame(0x201, b"\x00"), 30.0 + ECHO_WINDOW * 1.1)  # too late: another's


def test_only_the_emulated_bus_is_trusted_to_mark_its_echoes(bus_dir):
    server = BusServer("t", 500_000)
    server.open()
    serving = threading.Thread(target=server.serve, daemon=True)
    serving.start()
    try:
        with can.Bus(interface="hil", channel="t") as emulated, can.Bus(interface="virtual", channel="mk") as virtual:
            assert marks_own_frames(emulated) and not marks_own_frames(virtual)
            assert not marks_own_frames(LikeSocketcan(emulated))
    finally:
        server.stop()
        serving.join(5)
        server.close()


class Talker(Node):
    """Sends `count` frames 0x201, one per ms; finished when they are sent and `expect` others seen."""

    def __init__(self, count, expect):
        super().__init__()
        self.count, self.expect = count, expect
        self.sent = 0
        self.seen = []

    @property
    def finished(self):
        return self.sent >= self.count and len(self.seen) >= self.expect

    def next_wakeup(self):
        return self.sent * 0.001 if self.sent < self.count else self.sent * 0.001 + 0.01

    def on_timer(self, now):
        if self.sent >= self.count:
            return []
        self.sent += 1
        return [can.Message(arbitration_id=0x201, data=bytes([self.sent]), channel="arm")]

    def on_frame(self, now, msg):
        self.seen.append((msg.arbitration_id, bytes(msg.data)))
        return []


@pytest.mark.parametrize("echo", [True, False])
def test_the_runner_hears_other_processes_on_a_bus_that_marks_every_frame_not_rx(echo):
    """The bug of SocketCAN on one host: every frame arrives marked not is_rx. The other process's
    frames reach the node (and are logged as received); the node's own echoes are logged as its
    own and not given to it; without echoes (receive_own_messages off) nothing is taken for one."""
    with (can.Bus(interface="virtual", channel="sc-runner", receive_own_messages=echo) as raw,
          can.Bus(interface="virtual", channel="sc-runner") as other):
        bus = LikeSocketcan(raw)
        node = Talker(count=3, expect=3)
        logged = []
        runner = NodeRunner(node, {"arm": bus}, time.monotonic(), frame_log=lambda ch, msg: logged.append(msg))
        for k in range(3):
            other.send(frame(0x181, bytes([k])))
        runner.run(until=30.0)
    assert node.finished
    assert node.seen == [(0x181, bytes([k])) for k in range(3)]
    received = [(m.arbitration_id, bytes(m.data)) for m in logged if m.is_rx]
    own = [(m.arbitration_id, bytes(m.data)) for m in logged if not m.is_rx]
    assert received == node.seen and runner.stats.received == 3
    assert own == ([(0x201, bytes([k])) for k in (1, 2, 3)] if echo else [])
    assert runner.missing_echoes() == ({} if echo else {"arm": (3, 0)})


@pytest.fixture
def near_and_far(bus_dir):
    servers = [BusServer(name, 500_000) for name in ("near", "far")]
    threads = []
    for srv in servers:
        srv.open()
        threads.append(threading.Thread(target=srv.serve, daemon=True))
        threads[-1].start()
    yield servers
    for srv, thread in zip(servers, threads):
        srv.stop()
        thread.join(2)
        srv.close()
        if srv.bridge is not None:
            srv.bridge.shutdown()


def test_the_bridge_takes_in_frames_marked_not_rx_and_never_its_own(near_and_far):
    """A bridged bus that marks every frame not is_rx (SocketCAN on one host): another program's
    frames still enter the medium and reach every client once; what the bridge mirrors out is not
    taken back in."""
    near, _ = near_and_far
    near.bridge = LikeSocketcan(can.Bus(interface="hil", channel="far"))  # no echo, as without RECV_OWN_MSGS
    near._clients_changed()
    with (can.Bus(interface="hil", channel="near") as node, can.Bus(interface="hil", channel="near") as tool,
          can.Bus(interface="hil", channel="far") as other_program):
        time.sleep(0.1)  # the clients are accepted
        other_program.send(frame(0x181, b"\x07"))
        for client in (node, tool):
            got = recv_all(client, 2, timeout=1.0)
            assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x181, b"\x07")]
        node.send(frame(0x201, b"\x05"))
        assert [m.arbitration_id for m in recv_all(other_program, 2, timeout=1.0)] == [0x201]  # mirrored once
        assert [m.arbitration_id for m in recv_all(tool, 2, timeout=1.0)] == [0x201]  # and not carried back in
    assert near.bridged_in == 1 and near.bridged_out == 1


# -- on a kernel with SocketCAN (scripts/socketcan-vm.sh runs these in a VM) --------------------------

VM_TIMEOUT = 300  # s for any one process's step: the guest is slow, and its processes share one CPU
SLOW_TIMEOUTS = ("--set", "master.heartbeat_timeout=10", "--set", "master.enable_timeout=60",
                 "--set", "joints.watchdog_timeout=10")
# hil up fails a run whose first slot came later than 2 slots (the task behind the emulated world):
# there the master sends every slot, late, instead of skipping those a stall passed. Not on SocketCAN:
# a master catching up reads nothing meanwhile, and the socket's queue (about 200 frames) overflows.
NO_SKIPPED_SLOTS = ("--set", "master.max_catch_up=10")
# the sensor's 500 frames/s keep the sensor, its bus and the master busy: a tenth of that is enough here
SLOW_SENSOR = ("--set", "sensor.rate=50")
SLOW = ("--priority", "none")  # no SCHED_FIFO on the VM's one CPU


def _socketcan_or_skip():
    ok, reason = socketcan_status("vcan0")
    if not ok:
        if os.environ.get("SOCKETCAN_VM"):  # scripts/socketcan-vm.sh: there they must run
            pytest.fail(reason)
        pytest.skip(reason)


socketcan = pytest.mark.socketcan


def hil(*args, **kwargs):
    return subprocess.Popen([sys.executable, "-m", "hil.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kwargs)


def key(msg):
    return msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, bytes(msg.data)


class Candump:
    """can-utils' candump capturing vcan0 (log format) from when it is ready to `stop()`."""

    MARK = can.Message(arbitration_id=0x5A5, data=b"candump", is_extended_id=False)

    def __init__(self):
        self.proc = subprocess.Popen(["candump", "-L", "vcan0"], stdout=subprocess.PIPE, text=True)
        self.frames: list[tuple] = []
        self.stamps: list[float] = []
        self._marked = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        with can.Bus(interface="socketcan", channel="vcan0") as bus:
            # candump is listening once it shows a frame sent after it started (not kept)
            end = time.monotonic() + VM_TIMEOUT
            while not self._marked.wait(1.0):
                assert time.monotonic() < end and self.proc.poll() is None, "candump did not start"
                bus.send(self.MARK)

    def _read(self):
        for line in self.proc.stdout:
            parts = line.split()
            if len(parts) != 3:
                continue
            ident, _, data = parts[2].partition("#")
            remote = data.startswith("R")
            msg = (int(ident, 16), len(ident) > 3, remote, b"" if remote else bytes.fromhex(data))
            if not self._marked.is_set():
                if msg == key(self.MARK):
                    self._marked.set()
                continue
            if msg != key(self.MARK):
                self.frames.append(msg)
                self.stamps.append(float(parts[0].strip("()")))  # the kernel's receive time, in us

    def stop(self):
        self.proc.send_signal(signal.SIGINT)
        self.proc.wait(30)
        self._reader.join(30)
        return self.frames


def contiguous_in(part, whole):
    """Whether `part` is a contiguous run of `whole` (and where)."""
    for start in range(len(whole) - len(part) + 1):
        if whole[start:start + len(part)] == part:
            return True
    return False


def wait_for_line(stream, text, timeout=VM_TIMEOUT):
    lines = []
    end = time.monotonic() + timeout
    for line in stream:
        lines.append(line)
        if text in line:
            return lines
        assert time.monotonic() < end, "".join(lines)
    raise AssertionError(f"no {text!r} in:\n" + "".join(lines))


def stop(proc):
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        return proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()


def master_ids():
    import cantools

    db = cantools.database.load_file(str(REPO / "dbc" / "arm.dbc"))
    return {m.frame_id for m in db.messages if m.senders == ["Master"]}


@socketcan
def test_seven_joints_and_the_master_directly_on_vcan0_complete_a_run(tmp_path):
    """7 `hil joint` and `hil master` on vcan0, every process on this host: each hears the others
    (python-can marks their frames not is_rx); the master's log has every frame candump saw while it
    ran, its own once (from their echoes), and only the others' frames were its input."""
    _socketcan_or_skip()
    from hil.logs.mcaplog import read_log

    dump = Candump()
    epoch = str(time.monotonic() + 1.0)
    bus = ("--interface", "socketcan", "--channel", "vcan0")
    joints = [hil("joint", "--id", str(i), "--scenario", "paper-robot", *bus, "--epoch", epoch, *SLOW, *SLOW_TIMEOUTS)
              for i in range(1, 8)]
    out = tmp_path / "run"
    try:
        master = hil("master", "--scenario", "paper-robot", "--task", "line", "--no-sensor", "--scheme", "E",
                     "--rate", "100", "--duration", "1", *bus, "--boot-timeout", str(VM_TIMEOUT), "--epoch", epoch,
                     "--out", str(out), *SLOW_TIMEOUTS)
        stdout, stderr = master.communicate(timeout=2 * VM_TIMEOUT)
    finally:
        for j in joints:
            stop(j)
        captured = dump.stop()
    assert master.returncode == 0, stdout + stderr
    assert "master: done" in stdout and "warning" not in stderr, stdout + stderr
    report = json.loads((out / "master.json").read_text())
    assert report["fault"] is None and all(n > 0 for n in report["commands_per_joint"])
    log = [msg for bus_name, msg in read_log(out / "log.mcap").frames if bus_name == "arm"]
    logged = [key(msg) for msg in log]
    # the log is in timestamp order, candump's in the order of arrival: with two CPUs sending, a frame
    # stamped first may arrive second. Both have the kernel's timestamps: the same frames in the log's span.
    first, last = log[0].timestamp - 2e-6, log[-1].timestamp + 2e-6
    seen = [f for f, t in zip(captured, dump.stamps) if first <= t <= last]
    assert len(logged) == len(seen) and Counter(logged) == Counter(seen), (len(logged), len(seen))
    ours = master_ids()
    assert report["received"] == sum(1 for f in logged if f[0] not in ours)  # echoes were not input
    assert report["sent"] == sum(1 for f in logged if f[0] in ours)  # ... and each is logged once
    assert {f[0] for f in logged} >= {0x181, 0x187, 0x701, 0x707, 0x201, 0x207, 0x000}


@socketcan
def test_hil_up_bridged_onto_vcan0_shows_candump_the_frames_of_the_log(tmp_path):
    """`hil up --bridge socketcan:vcan0`: what candump captured on vcan0 is the arm bus's frames
    of the master's log, in order; nothing mirrored out came back in."""
    _socketcan_or_skip()
    from hil.logs.mcaplog import read_log

    dump = Candump()
    out = tmp_path / "run"
    try:
        proc = hil("up", "--scenario", "paper-robot", "--task", "line", "--scheme", "E", "--rate", "50",
                   "--duration", "1", "--startup", "30", "--bridge", "socketcan:vcan0", "--no-pin-master",
                   "--ready-timeout", str(2 * VM_TIMEOUT), *NO_SKIPPED_SLOTS, *SLOW_SENSOR,
                   *SLOW, *SLOW_TIMEOUTS, "--out", str(out))
        stdout, stderr = proc.communicate(timeout=3 * VM_TIMEOUT)
    finally:
        captured = dump.stop()
    assert proc.returncode == 0, stdout + stderr
    logged = [key(msg) for bus_name, msg in read_log(out / "log.mcap").frames if bus_name == "arm"]
    assert len(logged) > 100 and contiguous_in(logged, captured)
    stats = json.loads((out / "bus-arm.json").read_text())
    assert stats["bridged_out"] == stats["frames"] == len(captured)
    assert stats["bridged_in"] == 0 and stats["bridge_error"] is None


def run_bus(tmp_path, bus_dir):
    stats = tmp_path / "bus.json"
    proc = hil("bus", "--channel", "arm", "--bridge", "socketcan:vcan0", "--stats", str(stats), *SLOW)
    wait_for_line(proc.stderr, "bus 'arm' at")
    return proc, stats


@socketcan
def test_frames_cangen_sends_on_vcan0_reach_every_client_of_the_emulated_bus(tmp_path, bus_dir):
    """can-utils' cangen on vcan0, into the bridged emulated bus: every frame reaches both clients,
    in order, once; none goes back onto vcan0."""
    _socketcan_or_skip()
    dump = Candump()  # (before the bridge: its start marks would enter the emulated bus)
    bus, stats_path = run_bus(tmp_path, bus_dir)
    try:
        with can.Bus(interface="hil", channel="arm") as a, can.Bus(interface="hil", channel="arm") as b:
            time.sleep(0.5)  # both clients accepted before the first frame
            gen = subprocess.run(["cangen", "vcan0", "-n", "100", "-g", "2", "-I", "123", "-L", "8", "-D", "i"],
                                 capture_output=True, text=True, timeout=VM_TIMEOUT)
            assert gen.returncode == 0, gen.stderr
            got = {}
            for name, client in (("a", a), ("b", b)):
                got[name] = recv_all(client, 100, timeout=60)
                got[name] += recv_all(client, 1, timeout=1.0)  # and no more
                assert [m.arbitration_id for m in got[name]] == [0x123] * 100
                assert all(m.is_rx for m in got[name])
    finally:
        stop(bus)
        on_vcan0 = dump.stop()
    assert [key(m) for m in got["a"]] == [key(m) for m in got["b"]] == on_vcan0  # in order; none mirrored back
    assert len({f[3] for f in on_vcan0}) == 100  # (cangen's counter in the data: 100 different frames)
    stats = json.loads(stats_path.read_text())
    assert stats["bridged_in"] == 100 and stats["bridged_out"] == 0 and stats["frames"] == 100


@socketcan
def test_a_python_can_socketcan_bus_drives_an_emulated_joint_through_the_bridge(tmp_path, bus_dir):
    """An external master (a python-can socketcan Bus on vcan0, frames encoded with cantools from
    the DBC) starts an emulated joint on the bridged emulated bus, enables it (CiA 402) and drives
    it: the joint's answers come back on vcan0."""
    _socketcan_or_skip()
    import cantools

    db = cantools.database.load_file(str(REPO / "dbc" / "arm.dbc"))
    bus, _ = run_bus(tmp_path, bus_dir)
    joint = hil("joint", "--id", "1", "--scenario", "paper-robot", "--channel", "arm", *SLOW, *SLOW_TIMEOUTS)
    try:
        with can.Bus(interface="socketcan", channel="vcan0") as master:
            def wait(ident, ok=lambda decoded: True, timeout=VM_TIMEOUT, send=None):
                end = time.monotonic() + timeout
                while time.monotonic() < end:
                    if send is not None:
                        master.send(send)
                    msg = master.recv(0.05 if send is not None else 1.0)
                    while msg is not None:
                        if msg.arbitration_id == ident and ok(db.decode_message(ident, msg.data, decode_choices=False)):
                            return db.decode_message(ident, msg.data, decode_choices=False)
                        msg = master.recv(0)
                raise AssertionError(f"no frame 0x{ident:x} as expected within {timeout} s")

            def message(name, **signals):
                m = db.get_message_by_name(name)
                return can.Message(arbitration_id=m.frame_id, data=m.encode(signals), is_extended_id=False)

            wait(0x701)  # the joint's heartbeat: it is up
            wait(0x701, lambda d: d["NMTState"] == 0x05, timeout=30,
                 send=message("NMT", NMT_Command=1, NMT_NodeId=1))  # start: operational
            for controlword in (0x06, 0x07):  # shutdown, switch on: each answered by a state frame
                wait(0x181, send=message("RPDO1_J1", Controlword=controlword, TargetVelocity=0.0), timeout=30)
            wait(0x181, lambda d: d["Statusword"] & 0x6F == 0x27, timeout=30,  # enable operation: enabled
                 send=message("RPDO1_J1", Controlword=0x0F, TargetVelocity=0.0))
            state = wait(0x181, lambda d: d["VelocityActual"] > 0.2, timeout=60,
                         send=message("RPDO1_J1", Controlword=0x0F, TargetVelocity=0.5))
            assert state["Statusword"] & 0x6F == 0x27
            wait(0x181, lambda d: abs(d["VelocityActual"]) < 1e-3, timeout=60,
                 send=message("RPDO1_J1", Controlword=0x0F, TargetVelocity=0.0))
    finally:
        stop(joint)
        stop(bus)


@socketcan
def test_hil_replay_onto_vcan0(tmp_path):
    """A log replayed onto vcan0: candump sees its frames, in order."""
    _socketcan_or_skip()
    path = tmp_path / "capture.mcap"
    frames = [can.Message(arbitration_id=0x201 + k % 7, data=bytes([k, 0, 1, 2, 3, 4]), is_extended_id=False,
                          timestamp=1000.0 + 0.005 * k, channel="arm") for k in range(60)]
    with can.Logger(str(path)) as writer:  # the project's .mcap writer, through python-can
        for msg in frames:
            writer.on_message_received(msg)
    dump = Candump()
    try:
        result = subprocess.run([sys.executable, "-m", "hil.cli", "replay", str(path), "--bus", "arm",
                                 "--interface", "socketcan", "--channel", "vcan0"],
                                capture_output=True, text=True, timeout=VM_TIMEOUT)
    finally:
        captured = dump.stop()
    assert result.returncode == 0, result.stdout + result.stderr
    assert captured == [key(msg) for msg in frames]
