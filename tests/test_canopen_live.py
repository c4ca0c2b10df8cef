"""The emulated arm driven by an independent CANopen master: the `canopen` package, connected through
python-can's `hil` interface to `hil up --master none`."""

import os
import queue
import signal
import struct
import subprocess
import sys
import threading
import time

import can
import canopen
import pytest
from canopen.profiles.p402 import BaseNode402

from hil.config.eds import SHIPPED

NID = 3
HB_STATES = {0x00: "INITIALISING", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL"}


class Arm:
    """`hil up --master none` in the background; its output lines in a queue."""

    def __init__(self, out):
        cmd = [sys.executable, "-m", "hil.cli", "up", "--master", "none", "--duration", "120", "--priority", "none",
               "--out", str(out)]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     env=os.environ.copy())
        self.lines: queue.Queue = queue.Queue()
        self.output: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.output.append(line)
            self.lines.put(line)
        self.lines.put(None)

    def wait_for(self, text, timeout=60.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                line = self.lines.get(timeout=max(0.0, end - time.monotonic()))
            except queue.Empty:
                break
            if line is None:
                break
            if text in line:
                return line
        raise AssertionError(f"{text!r} not printed; output: {''.join(self.output)}")

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        self.proc.wait(timeout=30)
        return self.proc.returncode


@pytest.fixture
def arm(bus_dir, tmp_path):
    arm = Arm(tmp_path / "run")
    try:
        arm.wait_for("is up with no master")
        network = canopen.Network()
        network.connect(interface="hil", channel="arm")
        try:
            yield arm, network
        finally:
            network.sync.stop()
            network.disconnect()
    finally:
        code = arm.stop()
    assert code == 0, "".join(arm.output)


def wait_until(predicate, timeout=5.0, what="condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(0.005)
    raise AssertionError(f"timed out waiting for {what}")


def heartbeats(network, node_id):
    """(bus timestamp, NMT state) of every heartbeat of a node, as they come."""
    seen = []
    network.subscribe(0x700 + node_id, lambda can_id, data, ts: seen.append((ts, data[0])))
    return seen


def test_sdo_nmt_heartbeat_and_a_sync_cyclic_tpdo(arm):
    _, network = arm
    node = network.add_node(NID, str(SHIPPED / f"joint{NID}.eds"))
    hb = heartbeats(network, NID)
    wait_until(lambda: any(state == 0x7F for _, state in hb), what="a pre-operational heartbeat")
    # identity, a segmented upload, and an abort for a missing object
    assert node.sdo[0x1018][4].raw == NID and node.sdo[0x1018][2].raw == 0x402
    assert node.sdo[0x1000].raw == 0x00020192
    assert node.sdo[0x1008].raw == "canarm-hil joint"
    with pytest.raises(canopen.SdoAbortedError) as exc:
        node.sdo.upload(0x1234, 0)
    assert exc.value.code == 0x06020000
    with pytest.raises(canopen.SdoAbortedError) as exc:
        node.sdo.download(0x1000, 0, b"\0\0\0\0")
    assert exc.value.code == 0x06010002
    # the heartbeat period, changed by SDO and measured on the bus
    assert HB_STATES[hb[-1][1]] == "PRE-OPERATIONAL"
    node.sdo[0x1017].raw = 20
    n0 = len(hb)
    wait_until(lambda: len(hb) >= n0 + 12, what="12 heartbeats")
    intervals = sorted(b[0] - a[0] for a, b in zip(hb[n0 + 1:], hb[n0 + 2:]))
    assert 0.015 < intervals[len(intervals) // 2] < 0.03, intervals
    # NMT state changes, seen in the heartbeats
    for command, state in (("OPERATIONAL", 0x05), ("STOPPED", 0x04), ("PRE-OPERATIONAL", 0x7F)):
        node.nmt.state = command
        n0 = len(hb)
        wait_until(lambda n0=n0, state=state: len(hb) > n0 + 1 and hb[-1][1] == state, what=f"heartbeat {command}")
    n0 = len(hb)
    node.nmt.state = "RESET COMMUNICATION"
    wait_until(lambda: any(s == 0x00 for _, s in hb[n0:]), what="a boot-up message")
    wait_until(lambda: hb[-1][1] == 0x7F, what="pre-operational after the reset")
    assert node.sdo[0x1017].raw == 100  # communication parameters back to their defaults
    # TPDO2 remapped to position actual + statusword, SYNC-cyclic, with the package's SYNC producer
    node.tpdo.read()
    tpdo = node.tpdo[2]
    tpdo.clear()
    tpdo.add_variable(0x6064)
    tpdo.add_variable(0x6041)
    tpdo.trans_type = 1
    tpdo.enabled = True
    tpdo.save()
    node.tpdo.read()
    assert [v.index for v in node.tpdo[2].map] == [0x6064, 0x6041] and node.tpdo[2].trans_type == 1
    frames = []
    node.tpdo[2].add_callback(lambda m: frames.append((m[0x6064].raw, m[0x6041].raw)))
    syncs = []
    network.subscribe(0x080, lambda can_id, data, ts: syncs.append(ts))  # (not echoed to the sender)
    node.nmt.state = "OPERATIONAL"
    network.sync.start(0.01)
    wait_until(lambda: len(frames) >= 20, what="20 SYNC-cyclic TPDOs")
    network.sync.stop()
    position = node.sdo[0x6064].raw
    assert all(p == position for p, _ in frames)
    assert all(s & 0x4F == 0x40 for _, s in frames)  # switch on disabled
    count = len(frames)
    _ = node.sdo[0x1017].raw  # a round trip: any TPDO of the last SYNC has arrived by now
    time.sleep(0.1)
    assert len(frames) <= count + 1  # no SYNC, no TPDO
    # RPDO2 (controlword, mode) given a COB-ID of its own and enabled: the joint hears it there
    node.nmt.state = "PRE-OPERATIONAL"
    node.rpdo.read()
    rpdo = node.rpdo[2]
    rpdo.cob_id = 0x400 + NID
    rpdo.enabled = True
    rpdo.save()
    node.nmt.state = "OPERATIONAL"
    assert node.sdo[0x6041].raw & 0x4F == 0x40  # switch on disabled
    rpdo[0x6040].raw = 0x06  # shutdown: to ready to switch on
    rpdo[0x6060].raw = 3
    rpdo.transmit()
    wait_until(lambda: node.sdo[0x6041].raw & 0x6F == 0x21, what="ready to switch on, by the remapped RPDO")


def test_base_node_402_enables_a_joint_and_moves_it_into_its_limit(arm):
    _, network = arm
    node = BaseNode402(NID, str(SHIPPED / f"joint{NID}.eds"))
    network.add_node(node)
    hb = heartbeats(network, NID)
    wait_until(lambda: any(state == 0x7F for _, state in hb), what="a pre-operational heartbeat")
    node.setup_402_state_machine()
    node.op_mode = "CYCLIC SYNCHRONOUS VELOCITY"
    assert node.op_mode == "CYCLIC SYNCHRONOUS VELOCITY"
    node.op_mode = "PROFILED VELOCITY"
    node.nmt.state = "OPERATIONAL"
    network.sync.start(0.02)  # the joint's watchdog listens to the master's frames
    node.state = "OPERATION ENABLED"
    assert node.state == "OPERATION ENABLED"
    # a target velocity moves the joint by velocity x time (the ramps up and down cancel)
    q0 = node.sdo[0x6064].raw
    rpdo, tpdo = node.rpdo[1], node.tpdo[1]
    answers = []  # bus timestamps of the joint's answers (TPDO1)
    tpdo.add_callback(lambda m: answers.append(m.timestamp))

    def command(raw):
        n = len(answers)
        rpdo[0x60FF].raw = raw
        rpdo.transmit()
        wait_until(lambda: len(answers) > n, what="the answer to a command")
        return answers[n]

    # the commands as the bus carried them, with its timestamps (the joint acts at a frame's end)
    with can.Bus(interface="hil", channel="arm", can_filters=[{"can_id": 0x200 + NID, "can_mask": 0x7FF}]) as tap:
        command(200_000)  # 0.2 rad/s
        wait_until(lambda: node.sdo[0x606C].raw == 2000, what="0.2 rad/s reached")
        time.sleep(0.2)  # how far it goes (measured on the bus's clock)
        command(0)
        seen = []
        end = time.monotonic() + 5.0
        while len(seen) < 2 and time.monotonic() < end:  # (the filter may start a little after the tap)
            m = tap.recv(0.5)
            if m is not None and m.arbitration_id == 0x200 + NID:
                seen.append(m)
    assert [struct.unpack_from("<l", m.data, 2)[0] for m in seen] == [200_000, 0]
    wait_until(lambda: node.sdo[0x606C].raw == 0, what="the joint at rest")
    moved = node.sdo[0x6064].raw - q0
    assert moved == pytest.approx(200_000 * (seen[1].timestamp - seen[0].timestamp), abs=5)
    # a software position limit 20 mrad ahead: quick stop, fault, EMCY 0x8612
    here = node.sdo[0x6064].raw
    node.sdo[0x607D][2].raw = here + 20_000
    command(200_000)
    emcy = node.emcy.wait(0x8612, timeout=2.0)
    assert emcy is not None and emcy.register & 0x01
    wait_until(lambda: node.state == "FAULT", what="FAULT")
    assert node.sdo[0x603F].raw == 0x8612
    stopped = node.sdo[0x6064].raw
    assert here + 20_000 <= stopped <= here + 20_000 + 2_000  # 1 mrad of braking at 20 rad/s^2
    # fault reset, enable again, and back away from the limit
    rpdo[0x60FF].raw = 0
    node.state = "OPERATION ENABLED"
    command(-100_000)
    wait_until(lambda: node.sdo[0x6064].raw < here, what="back inside the limit")
    assert node.state == "OPERATION ENABLED"


def test_master_less_arm_ends_after_its_duration_and_nobody_faults(bus_dir, tmp_path):
    """No master, no NMT start: the joints stay pre-operational, their watchdog unarmed, until --duration."""
    done = subprocess.run([sys.executable, "-m", "hil.cli", "up", "--master", "none", "--duration", "1",
                           "--priority", "none", "--out", str(tmp_path / "run")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "is up with no master" in done.stdout and "for 1 s" in done.stdout
    assert "Traceback" not in done.stderr
    for nid in range(1, 8):
        assert "Traceback" not in (tmp_path / "run" / "logs" / f"joint{nid}.log").read_text()
    import json

    carried = json.loads((tmp_path / "run" / "bus-arm.json").read_text())["per_id"]  # frames per identifier
    assert not [ident for ident in carried if 0x081 <= int(ident, 16) <= 0x0FF], carried  # no EMCY (0x80 + id)
    assert all(carried.get(f"0x{0x700 + nid:03x}", 0) >= 1 for nid in range(1, 8)), carried  # heartbeats
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["master"] is None and metrics["fault"] is None and metrics["frames"]["arm"] >= 7
    assert {f"joint{nid}" for nid in range(1, 8)} | {"bus-arm", "sensor"} <= set(metrics["cpu_percent_lifetime"])


def test_a_master_less_arm_whose_joint_is_killed_names_it_in_its_metrics(bus_dir, tmp_path):
    import json
    import re

    arm = Arm(tmp_path / "run")
    try:
        arm.wait_for("is up with no master")
        pid = int(re.search(r"started joint3 \(pid (\d+)\)", "".join(arm.output)).group(1))
        os.kill(pid, signal.SIGKILL)
        assert arm.proc.wait(timeout=60) == 1, "".join(arm.output)
    finally:
        arm.stop()
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["fault"].startswith("joint3 exited with code -9") and metrics["fault_process"] == "joint3"
    assert "Traceback" not in "".join(arm.output)


def test_the_projects_master_stops_the_arm_when_a_joint_reaches_its_limit(bus_dir, tmp_path):
    """The project's master running the arm; a CANopen SDO client narrows joint 7's software position
    limits (0x607D) to +-2 mrad around where it is: the joint stops, faults and sends EMCY 0x8612; the
    master stops the arm with a fault naming the joint and the reason, and hil up exits 1."""
    import json

    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "up", "--task", "line", "--scheme", "E", "--rate", "300",
                             "--duration", "6", "--priority", "none", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=os.environ.copy())
    arm = Arm.__new__(Arm)
    arm.proc, arm.lines, arm.output = proc, queue.Queue(), []
    threading.Thread(target=arm._read, daemon=True).start()
    try:
        arm.wait_for("every process is ready")
        network = canopen.Network()
        network.connect(interface="hil", channel="arm")
        try:
            node = network.add_node(7, str(SHIPPED / "joint7.eds"))
            hb = heartbeats(network, 7)
            wait_until(lambda: any(state == 0x05 for _, state in hb), timeout=10.0, what="joint 7 operational")
            here = node.sdo[0x6064].raw
            node.sdo[0x607D][1].raw = here - 2_000
            node.sdo[0x607D][2].raw = here + 2_000
            emcy = node.emcy.wait(0x8612, timeout=10.0)
            assert emcy is not None
        finally:
            network.disconnect()
        assert proc.wait(timeout=60) == 1, "".join(arm.output)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["fault"] == "joint 7: position limit (EMCY 0x8612)" and not metrics["stable"]
    assert "joint 7: position limit (EMCY 0x8612)" in "".join(arm.output)
