"""The arm's processes on a python-can interface other than the emulated medium.

python-can's udp_multicast carries frames between processes as IP multicast. It runs here only in
a network namespace of the test's own, with nothing but its loopback, so no traffic leaves the
machine. It has no timing model and does not echo a process's frames (it hands them back as
received ones instead), which is what the master's logging must cope with on such an interface.
"""

import csv
import json
import os
import shutil
import subprocess
import sys
import time
from collections import Counter

import can
import pytest

import hil.live.busopen as busopen
from hil.logs.mcaplog import read_log

GROUP = "239.74.163.2"  # an administratively scoped IPv4 group, routed to lo in the namespace
NETNS_SETUP = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"


def _no_private_netns() -> str | None:
    """Why a private network namespace cannot be made here, or None if it can."""
    if not (shutil.which("unshare") and shutil.which("ip")):
        return "needs unshare (util-linux) and ip (iproute2) for a private network namespace"
    try:
        done = subprocess.run(["unshare", "-n", "sh", "-c", NETNS_SETUP], capture_output=True, text=True, timeout=20)
    except subprocess.TimeoutExpired:
        return "unshare -n did not finish"
    if done.returncode != 0:
        return f"cannot make a private network namespace (unshare -n, needs root): {done.stderr.strip()}"
    return None


def test_a_bus_that_cannot_echo_is_opened_without_it(monkeypatch):
    opened = []

    def bus(**kwargs):
        if kwargs.get("receive_own_messages"):
            raise can.CanInterfaceNotImplementedError("receiving own messages is not yet implemented")
        opened.append(kwargs)
        return "bus"

    monkeypatch.setattr(busopen.can, "Bus", bus)
    assert busopen.open_bus({"interface": "x", "channel": "c"}, receive_own=True) == ("bus", False)
    assert opened == [{"interface": "x", "channel": "c"}]


def test_an_interface_that_cannot_be_opened_still_raises(monkeypatch):
    def bus(**kwargs):
        raise can.CanInterfaceNotImplementedError("no such driver")

    monkeypatch.setattr(busopen.can, "Bus", bus)
    with pytest.raises(can.CanInterfaceNotImplementedError, match="no such driver"):
        busopen.open_bus({"interface": "x"}, receive_own=True)


def test_the_arm_runs_on_udp_multicast_in_a_private_network_namespace(tmp_path):
    """7 joint processes and the master (line task, no sensor) on udp_multicast: every joint is
    commanded and answers, and the master's log has each of its frames once."""
    reason = _no_private_netns()
    if reason:
        pytest.skip(reason)
    out = tmp_path / "run"
    epoch = time.monotonic() + 6.0  # every process is set up by then (task time 0, CLOCK_MONOTONIC)
    hil = f"{sys.executable} -m hil.cli"
    bus = f"--interface udp_multicast --channel {GROUP} --epoch {epoch:.6f}"
    script = f"""
set -e
{NETNS_SETUP}
pids=""
for id in 1 2 3 4 5 6 7; do
  {hil} joint --id $id {bus} --priority none > {tmp_path}/joint$id.txt 2>&1 &
  pids="$pids $!"
done
set +e
{hil} master --task line --no-sensor --duration 1 {bus} --out {out}
code=$?
kill $pids 2>/dev/null
wait
exit $code
"""
    done = subprocess.run(["unshare", "-n", "bash", "-c", script], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert done.returncode == 0, done.stdout + done.stderr
    assert "does not echo the frames it sends" in done.stdout
    report = json.loads((out / "master.json").read_text())
    assert report["fault"] is None
    assert all(n > 0 for n in report["commands_per_joint"]), report["commands_per_joint"]
    assert report["achieved_rate"] > 0  # (how close to 450 msg/s is a timing figure: benchmarks/bench_live.py)
    with open(out / "choices.csv") as fh:
        slots = len(list(csv.DictReader(fh)))
    ids = Counter(msg.arbitration_id for _, msg in read_log(out / "log.mcap").frames)
    commands = sum(n for ident, n in ids.items() if 0x201 <= ident <= 0x207)
    assert commands == slots + 3 * 7 + 7  # the slots, the enable sequence, the stop: each once
    assert all(ids[0x180 + node] > 0 and ids[0x700 + node] > 0 for node in range(1, 8))  # answers, heartbeats


LISTENER = """
import collections, json, pathlib, sys, can
done, out = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
counts = collections.Counter()
with can.Bus(interface="udp_multicast", channel=sys.argv[3]) as bus:
    pathlib.Path(sys.argv[4]).touch()  # listening
    while not done.exists():
        msg = bus.recv(0.05)
        if msg is not None:
            counts[f"0x{msg.arbitration_id:03X}"] += 1
    while (msg := bus.recv(0.2)) is not None:
        counts[f"0x{msg.arbitration_id:03X}"] += 1
out.write_text(json.dumps(counts))
"""


def test_hil_up_bridged_onto_udp_multicast_shows_every_frame_once(tmp_path):
    """`hil up --bridge udp_multicast:GROUP`: an ordinary python-can Bus on that group sees the frames
    the emulated arm bus carried, none twice, and the bus does not take its own mirrored frames back in."""
    reason = _no_private_netns()
    if reason:
        pytest.skip(reason)
    listener = tmp_path / "listen.py"
    listener.write_text(LISTENER)
    done, counts, ready, out = tmp_path / "done", tmp_path / "counts.json", tmp_path / "ready", tmp_path / "run"
    script = f"""
{NETNS_SETUP}
{sys.executable} {listener} {done} {counts} {GROUP} {ready} &
listener=$!
for _ in $(seq 400); do [ -e {ready} ] && break; sleep 0.05; done
{sys.executable} -m hil.cli up --duration 1 --task line --bridge udp_multicast:{GROUP} --out {out}
code=$?
touch {done}
wait $listener
exit $code
"""
    done_run = subprocess.run(["unshare", "-n", "bash", "-c", script], capture_output=True, text=True, timeout=120)
    assert done_run.returncode == 0, done_run.stdout + done_run.stderr
    bus = json.loads((out / "bus-arm.json").read_text())
    carried = {ident: n for ident, n in bus["per_id"].items() if n}
    assert bus["bridged_in"] == 0 and bus["bridged_out"] == sum(carried.values())
    seen = json.loads(counts.read_text())
    assert set(seen) == set(carried) and all(seen[ident] <= carried[ident] for ident in seen)  # none twice
    # (UDP may drop a datagram when the listener is starved for long: nearly all, not all, is required)
    assert sum(seen.values()) >= 0.99 * sum(carried.values())


def test_loopbacks_are_matched_in_order_and_forgotten_after_the_window():
    first, second = can.Message(arbitration_id=0x201, data=b"\x01"), can.Message(arbitration_id=0x201, data=b"\x02")
    seen = busopen.Loopbacks(window=0.1)
    other = can.Message(arbitration_id=0x181, data=b"\x01")
    seen.sent(first, 0.0)
    seen.sent(second, 0.01)
    assert not seen.is_loopback(other, 0.02)  # another node's frame
    assert seen.is_loopback(first, 0.02) and seen.is_loopback(second, 0.03) and len(seen) == 0
    assert not seen.is_loopback(first, 0.04)  # each copy once
    seen.sent(first, 0.05)
    seen.sent(second, 0.05)
    assert seen.is_loopback(second, 0.06) and len(seen) == 0  # first's copy was lost: forgotten
    for k in range(1000):  # an interface that loops nothing back: what is kept stays bounded
        seen.sent(first, 1.0 + k * 0.001)
    assert len(seen) <= 101
    assert not seen.is_loopback(first, 10.0)  # sent too long ago
