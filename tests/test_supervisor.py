"""`hil up` as a supervisor: what happens when it, a child or a bus dies, when two start at once,
and the statistics that long runs keep. Live runs use the `bus_dir` fixture (private sockets) and
wait on lines and files, each wait bounded."""

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from hil.live.supervisor import BusClaimed, claim_buses, die_with_parent, lost_heartbeats, process_alive
from hil.live.wire import socket_path

HIL = [sys.executable, "-m", "hil.cli"]
STARTED = re.compile(r"started (\S+) \(pid (\d+)\)")


def run_up(out, *args):
    return subprocess.Popen([*HIL, "up", "--out", str(out), "--priority", "none", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def read_until(proc, pattern, pids=None, timeout=120.0):
    """Read hil up's stdout until a line matches `pattern` (collecting the children's pids)."""
    found = threading.Event()
    lines = []

    def reader():
        for line in proc.stdout:
            lines.append(line)
            if pids is not None and (m := STARTED.search(line)):
                pids[m.group(1)] = int(m.group(2))
            if re.search(pattern, line):
                found.set()
                return

    thread = threading.Thread(target=reader, daemon=True)
    thread.start()
    assert found.wait(timeout), "".join(lines)
    return lines


def descendants(pids):
    """The processes' own children too (the master's log writer)."""
    out = set(pids)
    for pid in pids:
        try:
            out.update(int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split())
        except OSError:
            pass
    return out


def wait_gone(pids, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        alive = [pid for pid in pids if process_alive(pid)]
        if not alive:
            return []
        time.sleep(0.02)
    return [pid for pid in pids if process_alive(pid)]


# -- children die with their supervisor ----------------------------------------------------------

def test_a_child_whose_parent_is_gone_before_it_asks_ends_at_once():
    """The race: the parent died between fork and prctl; the child's check of its parent's pid
    (here a pid that is not its parent) ends it before it runs."""
    child = subprocess.Popen(["sleep", "30"], preexec_fn=die_with_parent(os.getpid() + 10**6))
    assert child.wait(timeout=10) == -signal.SIGTERM


def test_a_child_gets_sigterm_when_its_parent_is_killed():
    code = ("import os, subprocess, sys\nfrom hil.live.supervisor import die_with_parent\n"
            "p = subprocess.Popen(['sleep', '30'], preexec_fn=die_with_parent(os.getpid()))\n"
            "print(p.pid, flush=True)\nsys.stdin.read()\n")
    parent = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        pid = int(parent.stdout.readline())
        assert process_alive(pid)
        parent.kill()
        parent.wait(timeout=10)
        assert wait_gone([pid], 5.0) == []
    finally:
        parent.kill()


def test_sigkill_of_hil_up_leaves_no_child(bus_dir, tmp_path):
    pids = {}
    proc = run_up(tmp_path / "run", "--task", "line", "--rate", "300", "--duration", "30")
    try:
        read_until(proc, r"t =\s+[0-9.]+ s", pids)
        assert {"bus-arm", "bus-sensor", "joint1", "joint7", "sensor", "master"} <= set(pids)
        everyone = descendants(pids.values())  # with the master's log writer
        assert len(everyone) > len(pids)
        proc.kill()
        proc.wait(timeout=10)
        assert wait_gone(everyone, 2.0) == [], "left running 2 s after hil up was killed"
    finally:
        proc.kill()
        for pid in pids.values():
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
    assert not socket_path("arm").exists() and not socket_path("sensor").exists()  # the buses removed them
    again = subprocess.run([*HIL, "up", "--duration", "0.5", "--task", "line", "--rate", "300", "--priority", "none",
                            "--out", str(tmp_path / "again")], capture_output=True, text=True, timeout=180)
    assert again.returncode == 0, again.stdout + again.stderr  # the next hil up starts


# -- two hil up at once ---------------------------------------------------------------------------

def test_the_bus_claim_is_taken_once(bus_dir):
    first = claim_buses(("arm", "sensor"))
    try:
        with pytest.raises(BusClaimed, match=rf"'arm' is in use by another hil up \(pid {os.getpid()}\)"):
            claim_buses(("arm", "sensor"))
        with pytest.raises(BusClaimed, match="'sensor'"):
            claim_buses(("sensor",))
    finally:
        for fd in first:
            os.close(fd)
    for fd in claim_buses(("arm", "sensor")):  # free again once the holder closed it
        os.close(fd)


def test_two_hil_up_started_at_once_one_runs_the_other_exits_2_touching_nothing(bus_dir, tmp_path):
    out = tmp_path / "run"
    # (a longer start-up and generous timeouts: the loser's start competes with the winner's for the CPU)
    args = ["--task", "line", "--rate", "300", "--duration", "1", "--startup", "3",
            "--set", "master.heartbeat_timeout=3", "--set", "joints.watchdog_timeout=4"]
    a, b = run_up(out, *args), run_up(out, *args)
    results = [p.communicate(timeout=180) + (p.returncode,) for p in (a, b)]
    codes = sorted(code for _, _, code in results)
    assert codes == [0, 2], results
    (w_out, w_err, _), (l_out, l_err, _) = sorted(results, key=lambda r: r[2])
    assert l_out == "" and len(l_err.strip().splitlines()) == 1, l_err  # one line, nothing started
    assert re.match(r"hil: error: the emulated bus '(arm|sensor)' is in use by another hil up \(pid \d+\)", l_err)
    winner = int(STARTED.search(w_out).group(2))  # the winner's bus-arm pid, in its own log
    assert f"started bus-arm (pid {winner})" in w_out
    bus_log = (out / "logs" / "bus-arm.log").read_text()
    assert "bus arm:" in bus_log and bus_log.count("bus 'arm' at") == 1  # the winner's, whole
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["fault"] is None and metrics["achieved_rate"] > 0


# -- a bus lost -------------------------------------------------------------------------------------

def test_sigkill_of_the_arm_bus_is_a_named_fault_and_keeps_what_was_recorded(bus_dir, tmp_path):
    out = tmp_path / "run"
    pids = {}
    proc = run_up(out, "--task", "line", "--rate", "300", "--duration", "30")
    try:
        read_until(proc, r"t =\s+[1-9][0-9.]* s", pids)
        os.kill(pids["bus-arm"], signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 1, stdout + stderr
    assert "hil up: bus-arm exited with code -9 (killed by SIGKILL)" in stderr
    assert "Traceback" not in stdout + stderr
    for log in (out / "logs").glob("*.log"):
        assert "Traceback" not in log.read_text(), log
    assert "master: fault: bus arm lost: connection" in (out / "logs" / "master.log").read_text()
    assert "joint 3: fault: bus arm lost: connection" in (out / "logs" / "joint3.log").read_text()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["fault"] == "bus arm lost: bus-arm exited with code -9 (killed by SIGKILL)"
    assert metrics["fault_process"] == "bus-arm" and metrics["stable"] is False
    assert metrics["master_fault"].startswith("bus arm lost: connection")
    master = json.loads((out / "master.json").read_text())
    assert master["fault"].startswith("bus arm lost: connection") and master["scheduled"] > 0
    assert list(master["lost_buses"]) == ["arm"]
    choices = (out / "choices.csv").read_text().splitlines()
    assert choices[0] == "t,joint,command" and len(choices) > 100  # what the master decided, kept
    from hil.logs.mcaplog import read_log

    assert len(read_log(out / "log.mcap").frames) > 100


def test_a_node_runner_turns_a_lost_bus_into_a_named_fault(bus_dir):
    from hil.core.node import Node
    from hil.live.busserver import BusServer
    from hil.live.runner import NodeRunner

    class Ticker(Node):  # sends a frame every millisecond
        def __init__(self):
            super().__init__()
            self.t = 0.0

        def next_wakeup(self):
            return self.t

        def on_timer(self, now):
            self.t = now + 0.001
            return [can.Message(arbitration_id=0x123, data=b"\1", is_extended_id=False, channel="t")]

    srv = BusServer("t", 500_000)
    srv.open()
    thread = threading.Thread(target=srv.serve, daemon=True)
    thread.start()
    bus = can.Bus(interface="hil", channel="t")
    lost = []
    runner = NodeRunner(Ticker(), {"t": bus}, time.monotonic(), on_bus_lost=lambda now, ch, fault: lost.append(fault))
    done = threading.Event()

    def run():
        try:
            runner.run(until=30.0)
        finally:
            done.set()

    threading.Thread(target=run, daemon=True).start()
    end = time.monotonic() + 10
    while srv.medium.stats.frames < 5 and time.monotonic() < end:
        time.sleep(0.005)
    srv.stop()
    thread.join(5)
    srv.close()  # the bus process goes: its clients' connections close
    end = time.monotonic() + 10
    while not lost and time.monotonic() < end:
        time.sleep(0.005)
    assert lost and lost[0].startswith("bus t lost: connection")
    assert runner.fault == lost[0] and list(runner.lost) == ["t"]
    runner.interrupted = True  # (the master would stop; the ticker does not)
    assert done.wait(10)
    bus.shutdown()
    # without on_bus_lost the runner stops by itself, and says why
    srv = BusServer("t", 500_000)
    srv.open()
    thread = threading.Thread(target=srv.serve, daemon=True)
    thread.start()
    bus = can.Bus(interface="hil", channel="t")  # returns once the bus has taken it in
    srv.stop()
    thread.join(5)
    srv.close()
    runner = NodeRunner(Ticker(), {"t": bus}, time.monotonic())
    runner.run(until=30.0)
    bus.shutdown()
    assert runner.fault is not None and runner.fault.startswith("bus t lost: connection")


# -- a child that dies ------------------------------------------------------------------------------

def test_a_dead_child_is_named_from_its_exit():
    from hil.live.supervisor import Child

    class Log:
        def read_text(self, errors=None):
            return "joint 3: priority unchanged\n"

    child = Child("joint3", [], Log())
    child.returncode = -9
    assert child.exit_message() == "joint3 exited with code -9 (killed by SIGKILL)"
    bus = Child("bus-arm", [], Log())
    bus.returncode = 1
    assert bus.fault() == "bus arm lost: bus-arm exited with code 1: joint 3: priority unchanged"


# -- user errors ----------------------------------------------------------------------------------

@pytest.mark.parametrize("args, message", [
    (["master", "--task", "force", "--no-sensor", "--duration", "1"],
     "hil: error: --no-sensor: the force task needs the sensor bus"),
    (["bus", "--window", "10", "5", "--duration", "1"], "hil: error: --window 10 5: the window must end after it starts"),
    (["bus", "--window", "5", "5", "--duration", "1"], "hil: error: --window 5 5:"),
])
def test_contradictory_arguments_are_refused(bus_dir, args, message):
    result = subprocess.run([*HIL, *args], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and result.stderr.startswith(message), result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and not list(bus_dir.iterdir())


# -- what the faults did --------------------------------------------------------------------------

def test_every_joint_silent_after_a_bus_stall_is_named():
    from hil.cli import with_arm_faults
    from hil.config import scenario
    from hil.sim.run import simulate

    s = with_arm_faults(scenario.load("paper-sim"), ["drop:0x701-0x707:1@1-1.6"])  # a stall of the heartbeats
    result = simulate(s, "line", "E", 130.0, 3.0)
    assert result.metrics["fault"] == "heartbeat lost from joint(s) 1, 2, 3, 4, 5, 6, 7"


def test_bus_offs_and_lost_heartbeats_are_in_the_metrics(tmp_path, monkeypatch):
    from hil.config import scenario
    from hil.live.supervisor import Supervisor, _metrics

    faults = {"rules": ["drop:0x703:1"], "error_frames": 500, "bus_off": 168, "dropped": 12,
              "dropped_per_id": {"0x183": 2, "0x703": 10}, "lost_bus_off_per_id": {"0x203": 7, "0x705": 10}}
    assert lost_heartbeats(faults, {0x703, 0x705}) == 20
    assert lost_heartbeats(faults, {0x703}) == 10
    (tmp_path / "bus-arm.json").write_text(json.dumps({"injected_faults": faults}))
    (tmp_path / "master.json").write_text(json.dumps({"fault": None}))
    s = scenario.load("paper-robot")
    metrics = _metrics(s, "line", "E", 450.0, 1.0, tmp_path, {"unit": "m", "rmsd": 0.1}, 0, Supervisor())
    assert metrics["bus_off"] == {"arm": 168} and metrics["lost_heartbeats"] == {"arm": 20}
    # the heartbeats are the DBC's: a message set with heartbeats elsewhere counts those
    moved = {**faults, "dropped_per_id": {"0x183": 2}, "lost_bus_off_per_id": {"0x705": 10}}
    (tmp_path / "bus-arm.json").write_text(json.dumps({"injected_faults": moved}))
    import hil.live.supervisor as supervisor

    class Codec:
        def __init__(self, ids):
            self.ids = ids

        def heartbeat_ids(self):
            return self.ids

    monkeypatch.setattr(supervisor, "arm_codec", lambda s: Codec({0x183}))
    monkeypatch.setattr(supervisor, "sensor_codec", lambda s: Codec(set()))
    metrics = _metrics(s, "line", "E", 450.0, 1.0, tmp_path, {"unit": "m", "rmsd": 0.1}, 0, Supervisor())
    assert metrics["lost_heartbeats"] == {"arm": 2}


# -- long runs: fixed-size statistics ---------------------------------------------------------------

def test_the_histogram_gives_percentiles_to_a_bin_in_fixed_memory():
    from hil.results.percentiles import Histogram

    rng = np.random.default_rng(7)
    samples = rng.lognormal(np.log(80e-6), 1.2, 50_000)
    h = Histogram()
    size = len(h.counts)
    for x in samples:
        h.add(float(x))
    assert len(h.counts) == size and h.n == len(samples)
    us = samples * 1e6
    for q in (50, 99):
        exact = np.percentile(us, q)
        assert abs(h.percentile_us(q) - exact) <= max(1.0, 0.01 * exact)
    summary = h.summary_us()
    assert summary["max"] == pytest.approx(us.max()) and h.min == pytest.approx(samples.min())
    assert Histogram().summary_us() == {"p50": 0.0, "p99": 0.0, "max": 0.0}
    h.add(-1e-6)  # (a negative duration is counted, its value kept as the minimum)
    assert h.min == -1e-6 and h.n == len(samples) + 1


def test_the_master_stream_writes_every_choice_and_keeps_none(tmp_path):
    from hil.live.processes import MasterStream
    from master.node import Choice, MasterLog

    class Config:
        duration = 1.0

    class Master:
        n, t0, config = 3, 0.25, Config()
        log = MasterLog()

    class Log:
        def __init__(self):
            self.states, self.events = [], []

        def master_state(self, *args):
            self.states.append(args)

        def event(self, *args):
            self.events.append(args)

    master, log = Master(), Log()
    stream = MasterStream(master, log, lambda t: int(t * 1e9), tmp_path)
    reference = MasterLog()
    for k in range(2000):
        c = Choice((k - 50) / 1000, k % 4 - 1, 0.5 * k, 1.0, 0.0)
        master.log.choices.append(c)
        reference.choices.append(c)
        master.log.forces.append((k * 0.001, 2.0))
        if k % 500 == 0 or k >= 1700:
            master.log.events.append((c.t, f"event {k}"))
        stream.update()
        assert len(master.log.choices) == 0 and len(master.log.forces) == 0  # nothing kept in memory
    stream.close()
    assert stream.summary() == reference.summary(3, 1.0, 0.25)
    assert stream.first_slot == pytest.approx(0.0)
    rows = (tmp_path / "choices.csv").read_text().splitlines()
    assert rows[0] == "t,joint,command" and len(rows) == 2001 and rows[1] == "-0.05,0,0"
    assert len((tmp_path / "forces.csv").read_text().splitlines()) == 2001
    every = [f"event {k}" for k in range(2000) if k % 500 == 0 or k >= 1700]
    assert len(log.states) == 2000 and [e[2] for e in log.events] == every  # all of them to the log
    assert stream.events_total == len(every) == 304 and master.log.events == []
    kept = stream.events()  # for master.json: the first and last 100
    assert len(kept) == 201 and kept[100] == "... 104 more event(s), every one in the log"
    assert kept[0].endswith("event 0") and kept[-1].endswith("event 1999")


@pytest.mark.parametrize("task", ["line", "force"])
def test_the_truth_evaluated_as_the_run_goes_is_the_truth_evaluated_after_it(task):
    """The streaming recorder (segments dropped once no sample needs them) gives the RMSDs that the
    whole history gives, evaluated after the run (hil.results.metrics.rmsd), on segments published out of
    order by microseconds as live joints do."""
    from hil.config import scenario
    from hil.config.assemble import arm_model, make_task, start_configuration, surface
    from hil.core.plant import Segment
    from hil.live.shmplant import SharedPlant
    from hil.live.truth import TruthAccumulator, TruthRecorder
    from hil.results.metrics import rmsd, sample_times, truth_series

    s = scenario.load("paper-robot")
    arm, t = arm_model(s), make_task(s, task)
    q0 = start_configuration(s, arm)
    rng = np.random.default_rng(3)
    plant = SharedPlant(f"canarm-hil-test-stream-{os.getpid()}", 7, create=True)
    now = [0.0]
    try:
        acc = TruthAccumulator(arm, t, surface(s), settle=0.5)
        streaming = TruthRecorder(plant, sample_period=0.001, on_samples=acc.add, clock=lambda: now[0], margin=0.2,
                                  batch=0.05)
        history = [[] for _ in range(7)]
        starts = np.zeros(7)
        for step in range(400):  # 2 s of segments, read every 5 ms
            now[0] = step * 0.005
            for i in range(7):
                if rng.random() < 0.6:
                    t0 = max(0.0, now[0] - rng.uniform(0, 0.004)) - (2e-6 if rng.random() < 0.1 else 0.0)
                    starts[i] = t0
                    row = (t0, q0[i] + rng.normal(0, 0.01), rng.normal(0, 0.05), rng.normal(0, 0.05), 5.0)
                    plant.publish(i, Segment(*row))
                    history[i].append(row)
            streaming._read_safely()
            final = now[0] - streaming.margin
            if final - streaming.samples * 0.001 >= streaming.batch:
                streaming._evaluate(final)
        kept = sum(len(c) for chunks in streaming._chunks for c in chunks)
        assert kept < 7 * 100  # the old segments are gone (about 1700 were published)
        streaming.stop()
        streaming.finish(2.0)
        times = sample_times(2.0, 0.001)
        from hil.core.plant import positions_from_history

        q = positions_from_history([np.array(h) for h in history], times)
        expected = rmsd(t, truth_series(arm, t, surface(s), times, q), settle=0.5)
        assert acc.n == len(times) == 2000
        got = acc.rmsd()
        assert set(got) == set(expected)
        for key, value in expected.items():
            assert got[key] == (value if isinstance(value, str) else pytest.approx(value, rel=1e-9)), key
    finally:
        plant.close()
