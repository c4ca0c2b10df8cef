"""Random frames on the live arm bus during `hil up`: the joints and the master take them as bad or
foreign input and run on; the run ends as a run does (exit 0, or 1 with a named fault, never a
traceback or a crashed process); the master's log has every injected frame.

Seeded (the same frames every run), one `hil up` of 4 s, bounded waits."""

import json
import random
import re
import subprocess
import sys
import threading
import time

import can

from hil.live.wire import socket_path

SEED = 20261215
COUNT = 300


def random_frames(seed: int, count: int) -> list[can.Message]:
    """Any identifier but NMT's (0x000), standard or extended, any DLC 0-8, any data; a few remote."""
    rng = random.Random(seed)
    frames = []
    for _ in range(count):
        extended = rng.random() < 0.2
        ident = rng.randrange(1, 1 << 29) if extended else rng.randrange(1, 0x800)
        dlc = rng.randrange(0, 9)
        remote = rng.random() < 0.05
        frames.append(can.Message(arbitration_id=ident, is_extended_id=extended, is_remote_frame=remote, dlc=dlc,
                                  data=None if remote else bytes(rng.randrange(256) for _ in range(dlc))))
    return frames


def key(msg: can.Message):
    return (msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.dlc,
            b"" if msg.is_remote_frame else bytes(msg.data))


def test_random_frames_on_the_live_arm_bus_are_survived_and_logged(bus_dir, tmp_path):
    from hil.logs.mcaplog import read_log

    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "up", "--out", str(out), "--priority", "none",
                             "--task", "line", "--scheme", "E", "--rate", "300", "--duration", "4"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines, running = [], threading.Event()

    def reader():
        for line in proc.stdout:
            lines.append(line)
            if re.search(r"t =\s+[0-9.]+ s", line):  # the task runs: the master's bus and log are open
                running.set()

    thread = threading.Thread(target=reader, daemon=True)
    thread.start()
    frames = random_frames(SEED, COUNT)
    echoes = []
    try:
        assert running.wait(120), "".join(lines)
        with can.Bus(interface="hil", channel="arm", receive_own_messages=True) as bus:
            for frame in frames:
                bus.send(frame)
                end = time.monotonic() + 0.004  # ~250 frames/s among the arm's own
                while (msg := bus.recv(max(0.0, end - time.monotonic()))) is not None or time.monotonic() < end:
                    if msg is not None and not msg.is_rx:
                        echoes.append(msg)
            end = time.monotonic() + 10
            while len(echoes) < COUNT and time.monotonic() < end:
                msg = bus.recv(0.1)
                if msg is not None and not msg.is_rx:
                    echoes.append(msg)
        proc.wait(timeout=120)
    finally:
        proc.kill()
    thread.join(10)
    stderr = proc.stderr.read()
    assert [key(m) for m in echoes] == [key(f) for f in frames]  # all carried, in order
    assert "Traceback" not in "".join(lines) + stderr
    for log in (out / "logs").glob("*.log"):
        assert "Traceback" not in log.read_text(), log
    metrics = json.loads((out / "metrics.json").read_text())
    assert proc.returncode in (0, 1), stderr
    assert metrics["fault_process"] is None, metrics["fault"]  # no process died of them
    if proc.returncode == 1:
        assert metrics["fault"], stderr  # a named fault (the master may stop the arm on nonsense)
    assert not socket_path("arm").exists()
    # every injected frame the bus carried while the master logged is in its log, with its bus time
    logged = [m for bus, m in read_log(out / "log.mcap").frames if bus == "arm"]
    last = logged[-1].timestamp
    carried: dict = {}
    for m in logged:
        carried.setdefault(key(m), []).append(m.timestamp)
    expected = [m for m in echoes if m.timestamp <= last]
    assert len(expected) > COUNT // 2
    missing = [(m, carried.get(key(m))) for m in expected
               if not any(abs(t - m.timestamp) < 2e-6 for t in carried.get(key(m), ()))]
    assert missing == [], (last, len(logged))
