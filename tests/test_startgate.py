"""The start handshake of hil up (hil.live.startgate): ready, then task time 0 for everybody."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from hil.live.startgate import StartError, StartGate, StartSignal, task_epoch, wait_all_ready


def child_end(gate: StartGate, name: str) -> int:
    """What a spawned child would hold: a copy of its end (the gate then closes its own)."""
    fd = os.dup(gate.child_fd(name))
    gate.spawned(name)
    return fd


def waiting_thread(fd: int, results: dict, name: str) -> threading.Thread:
    def run():
        try:
            results[name] = StartSignal(fd).wait()
        except StartError as exc:
            results[name] = exc

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def test_every_child_gets_the_same_start_once_all_are_ready():
    gate = StartGate()
    results: dict = {}
    threads = [waiting_thread(child_end(gate, name), results, name) for name in ("bus", "joint1", "master")]
    try:
        assert wait_all_ready(gate, timeout=10, keep_going=lambda: True) == []
        assert gate.ready == {"bus", "joint1", "master"}
        gate.release(1234.5, 30.0)
        for t in threads:
            t.join(5)
    finally:
        gate.close()
    assert results == {name: (1234.5, 30.0) for name in ("bus", "joint1", "master")}


def test_a_child_not_ready_in_time_is_named():
    gate = StartGate()
    fd = child_end(gate, "slow")  # never says ready
    results: dict = {}
    waiting_thread(child_end(gate, "fast"), results, "fast")
    try:
        assert wait_all_ready(gate, timeout=0.3, keep_going=lambda: True) == ["slow"]
        assert gate.ready == {"fast"}
    finally:
        gate.close()
        os.close(fd)


def test_waiting_stops_when_the_supervisor_says_so():
    gate = StartGate()
    fd = child_end(gate, "joint1")
    answers = iter([True, True, False])  # e.g. Ctrl-C on the third look
    try:
        assert wait_all_ready(gate, timeout=30, keep_going=lambda: next(answers)) == ["joint1"]
    finally:
        gate.close()
        os.close(fd)


def test_a_child_that_exits_before_it_is_ready_is_not_waited_for():
    gate = StartGate()
    os.close(child_end(gate, "joint3"))  # it died while importing
    try:
        assert wait_all_ready(gate, timeout=5, keep_going=lambda: True) == []
        assert gate.gone == {"joint3"} and not gate.ready
    finally:
        gate.close()


def test_a_child_whose_supervisor_is_gone_stops_with_an_error():
    gate = StartGate()
    results: dict = {}
    thread = waiting_thread(child_end(gate, "joint1"), results, "joint1")
    wait_all_ready(gate, timeout=10, keep_going=lambda: True)
    gate.close()  # hil up ended (or was killed) before the start
    thread.join(5)
    assert isinstance(results["joint1"], StartError) and "ended before the task started" in str(results["joint1"])


def test_a_garbled_start_is_an_error():
    ours, theirs = socket.socketpair()
    with ours:
        ours.sendall(b"go now\n")
        with pytest.raises(StartError, match="not a start message"):
            StartSignal(theirs.detach()).wait()


def test_a_fixed_epoch_needs_no_handshake():
    assert task_epoch(12.5) == 12.5


def test_a_bad_start_fd_on_the_command_line_is_a_clear_error():
    result = subprocess.run([sys.executable, "-m", "hil.cli", "joint", "--id", "1", "--start-fd", "987"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stderr
    assert "hil: error: --start-fd 987: Bad file descriptor" in result.stderr
    assert "Traceback" not in result.stderr


def test_a_child_that_dies_while_setting_up_stops_the_run(tmp_path, bus_dir, monkeypatch):
    """hil up waits for every process to be ready; one that exits meanwhile is named and the rest stopped."""
    from hil.config.scenario import load as load_scenario
    from hil.live import supervisor as supervisor_module

    fake = tmp_path / "fake_hil.py"
    fake.write_text("import sys\n"
                    "if sys.argv[1:4] == ['joint', '--id', '3']:\n"
                    "    print('joint 3: cannot open its drive model', flush=True)\n"
                    "    sys.exit(1)\n"
                    "from hil.cli import entry\n"
                    "entry()\n")
    monkeypatch.setattr(supervisor_module, "HIL", [sys.executable, str(fake)])
    lines: list[str] = []
    result = supervisor_module.run_arm(load_scenario("paper-robot"), "paper-robot", "force", "E", 300.0, 2.0,
                                      tmp_path / "run", echo=lines.append, priority="none", pin_master=False)
    assert result.exit_code == 1
    assert result.message == "joint3 exited with code 1: joint 3: cannot open its drive model"
    assert not any("every process is ready" in line for line in lines)
    from hil.live.wire import socket_path

    assert not socket_path("arm").exists()  # the buses were stopped
    for name in ("joint1", "master", "bus-arm"):
        assert Path(tmp_path / "run" / "logs" / f"{name}.log").exists()
