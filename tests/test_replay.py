"""`hil replay` onto the emulated bus, and the timed frames it hands over (hil.live.wire FLAG_AT): the
bus enters a frame into arbitration at its start time, not before, keeps a timed sender's order, and
sends at once (counted late) a frame whose time has passed. No timing is asserted: the medium's own
times are exact, and the live tests synchronise on the frames they see."""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time

import can
import pytest
from click.testing import CliRunner

from hil.cli import main
from hil.core.medium import Medium
from hil.core.timing import frame_bits
from hil.live.busserver import BusServer
from hil.live.wire import RECORD, pack
from hil.logs.mcaplog import read_log
from tests.canframes import recv_all


def frame(ident: int, data: bytes = b"\x01\x02") -> can.Message:
    return can.Message(arbitration_id=ident, data=data, is_extended_id=False)


def timed(msg: can.Message, start: float) -> bytes:
    return pack(msg, start, at=True)


def run_all(medium: Medium, now: float) -> list[tuple[float, float, int]]:
    """(start, end, id) of every frame the medium carries from `now` on, back to back."""
    out, t = [], now
    while medium.try_start(t, back_to_back=True):
        start, end = medium.current[0], medium.current[1]
        t = max(t, end)
        f, _ = medium.finish(t)
        out.append((start, end, f.arbitration_id))
    return out


# -- the medium: records with a start time -------------------------------------------------------------

def test_a_timed_frame_does_not_start_before_its_time():
    medium = Medium("arm", 1e6)
    used, last, controls, taken = medium.read_records(timed(frame(0x100), 1.5), "c", 1.0, 0.9, -float("inf"))
    assert (used, last, controls, taken) == (RECORD.size, 1.5, None, 1)
    assert medium.timed_late == 0 and medium.queued_of("c") == 1  # it waits in the sender's transmit queue
    assert medium.next_ready() == 1.5  # when the bus process sets its timer for
    assert not medium.try_start(1.0, back_to_back=True) and not medium.try_start(1.4999, back_to_back=True)
    # the bus process may look later than 1.5: the frame still starts at 1.5 in the medium's time
    assert medium.try_start(1.6, back_to_back=True)
    assert medium.current[0] == 1.5 and medium.current[1] == 1.5 + frame_bits(frame(0x100)) / 1e6


def test_timed_frames_keep_their_senders_order_when_they_wait_together():
    """Two frames handed over late enough that both wait for the bus: the lower identifier would win
    arbitration, but a timed sender's frames go in the order it handed them over."""
    medium = Medium("arm", 1e6)
    # 10 us apart, shorter than a frame: the second and third both wait for the first to end
    medium.read_records(timed(frame(0x300), 1.1) + timed(frame(0x200), 1.10001) + timed(frame(0x100), 1.10002),
                        "c", 1.0, 0.9, -float("inf"))
    carried = run_all(medium, 1.5)
    assert [ident for _, _, ident in carried] == [0x300, 0x200, 0x100]
    assert carried[0][0] == 1.1 and carried[1][0] == carried[0][1] and carried[2][0] == carried[1][1]  # back to back


def test_other_senders_frames_still_arbitrate_against_timed_ones():
    medium = Medium("arm", 1e6)
    medium.read_records(timed(frame(0x300), 1.1), "replay", 1.0, 0.9, -float("inf"))
    medium.read_records(pack(frame(0x100), 1.05), "node", 1.2, 0.9, -float("inf"))
    medium.read_records(pack(frame(0x080), 1.1), "node2", 1.2, 0.9, -float("inf"))
    carried = run_all(medium, 1.2)
    # 0x100 was waiting first and goes at 1.05; then 0x080 wins over the timed 0x300 (both waiting)
    assert [ident for _, _, ident in carried] == [0x100, 0x080, 0x300]


def test_a_timed_frame_whose_time_has_passed_goes_at_once_and_is_counted_late():
    """Not at its time (the bus had not got it then: it would be on the wire before it was sent), and
    not lost: when the bus reads it."""
    medium = Medium("arm", 1e6)
    medium.read_records(timed(frame(0x100), 1.95), "c", 2.0, 1.9, -float("inf"))
    assert medium.timed_late == 1
    assert run_all(medium, 2.0) == [(2.0, 2.0 + frame_bits(frame(0x100)) / 1e6, 0x100)]
    medium.read_records(timed(frame(0x101), 0.5) + timed(frame(0x102), 3.5), "c", 3.0, 2.9, -float("inf"))
    assert medium.timed_late == 2  # (the second is on time)
    assert [(start, ident) for start, _, ident in run_all(medium, 3.6)] == [(3.0, 0x101), (3.5, 0x102)]


def test_a_start_time_too_far_ahead_is_not_trusted():
    medium = Medium("arm", 1e6)
    medium.read_records(timed(frame(0x100), 1000.0), "c", 1.0, 0.9, -float("inf"))
    assert run_all(medium, 1.0)[0][0] == 1.0


def test_ordinary_records_are_not_timed():
    """A record stamped in the future without the timed flag arrives when read, as before."""
    medium = Medium("arm", 1e6)
    medium.read_records(pack(frame(0x100), 1.5), "c", 1.0, 0.9, -float("inf"))
    assert run_all(medium, 1.0)[0][0] == 1.0 and medium.timed_late == 0


# -- the bus process and the python-can interface ---------------------------------------------------------

@pytest.mark.parametrize("compiled", [True, False], ids=["compiled-loop", "python-loop"])
def test_send_at_frames_are_carried_at_their_time_in_order(bus_dir, compiled):
    server = BusServer("ta", 1_000_000)
    server.compiled_loop = compiled
    server.open()
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    try:
        with can.Bus(interface="hil", channel="ta", receive_own_messages=True) as bus, \
                can.Bus(interface="hil", channel="ta") as listener:
            assert bus.timed_sends
            start = time.monotonic() + 0.2
            frames = [frame(0x700 - 0x100 * k, bytes([k])) for k in range(5)]  # falling ids: arbitration would reverse
            for k, f in enumerate(frames):
                bus.send_at(f, start + k * 1e-5)  # closer than a frame's length: each waits for the one before
            got = []
            deadline = time.monotonic() + 10
            while len(got) < len(frames) and time.monotonic() < deadline:
                msg = listener.recv(0.5)
                if msg is not None:
                    got.append((msg, time.monotonic()))
    finally:
        server.stop()
        thread.join(2)
        late = server.stats()["timed_late"]
        server.close()
    assert [(m.arbitration_id, bytes(m.data)) for m, _ in got] == [(f.arbitration_id, bytes(f.data)) for f in frames]
    first_end = start + frame_bits(frames[0]) / 1e6
    assert got[0][1] >= first_end  # not delivered before its end on CLOCK_MONOTONIC
    if late == 0:  # (the bus read them ahead of their time, as on any machine not stalled for 0.2 s)
        assert got[0][0].timestamp - server.wall_offset == pytest.approx(first_end, abs=1e-6)  # the medium's time


# -- hil replay -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("speed", ["1", "20"])
def test_replay_onto_live_buses_delivers_every_frame_in_the_logs_order(tmp_path, bus_dir, speed):
    """Both logged buses, at the log's speed and 20 times faster (frames then overlap and wait for
    the bus: they still go in the log's order, with its data)."""
    result = CliRunner().invoke(main, ["sim", "--task", "force", "--scheme", "E", "--rate", "450", "--duration",
                                       "0.2", "--out", str(tmp_path / "run")])
    assert result.exit_code == 0, result.output
    logged = read_log(tmp_path / "run" / "log.mcap").frames
    servers = [BusServer(name, 1_000_000) for name in ("arm", "sensor")]
    threads = []
    for server in servers:
        server.open()
        threads.append(threading.Thread(target=server.serve, daemon=True))
        threads[-1].start()
    captured: dict[str, list[can.Message]] = {"arm": [], "sensor": []}
    try:
        with can.Bus(interface="hil", channel="arm") as arm, can.Bus(interface="hil", channel="sensor") as sensor:
            proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "replay", str(tmp_path / "run" / "log.mcap"),
                                     "--speed", speed], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            end = time.monotonic() + 60
            while sum(map(len, captured.values())) < len(logged) and time.monotonic() < end:
                for name, bus in (("arm", arm), ("sensor", sensor)):
                    msg = bus.recv(0.01)
                    if msg is not None:
                        captured[name].append(msg)
            stdout, stderr = proc.communicate(timeout=60)
    finally:
        for server, thread in zip(servers, threads):
            server.stop()
            thread.join(2)
            server.close()
    assert proc.returncode == 0, stderr
    for name in ("arm", "sensor"):
        want = [(m.arbitration_id, bytes(m.data)) for b, m in logged if b == name]
        assert [(m.arbitration_id, bytes(m.data)) for m in captured[name]] == want
    assert re.search(rf"replayed {len(logged)} frames of arm, sensor at x{speed}; send lateness p50 \d+ us.*"
                     r"; end-of-frame error vs log p50 \d+ us.*; timed: handed over at least -?[\d.]+ ms ahead, \d+ late",
                     stdout), stdout


def test_onto_a_bus_without_timed_frames_the_replay_sends_each_when_due(tmp_path, bus_dir, monkeypatch):
    """A bus process that does not say it takes timed frames (an older one: a greeting without the
    features byte) gets each frame when it is due, as every other interface does; every frame (its
    order there rests on the echoes' timing: tests/test_mcap.py replays at x0.1 for it)."""
    import hil.live.busserver as busserver
    from hil.live.wire import BUS_INFO, OP_BUS_INFO, control

    monkeypatch.setattr(busserver, "bus_info", lambda bitrate: control(OP_BUS_INFO, BUS_INFO.pack(int(bitrate))))
    result = CliRunner().invoke(main, ["sim", "--task", "line", "--scheme", "B", "--rate", "300", "--duration", "0.2",
                                       "--out", str(tmp_path / "run")])
    assert result.exit_code == 0, result.output
    logged = [m for b, m in read_log(tmp_path / "run" / "log.mcap").frames if b == "arm"]
    server = BusServer("old", 1_000_000)
    server.open()
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    try:
        with can.Bus(interface="hil", channel="old") as capture:
            assert not capture.timed_sends
            with pytest.raises(can.CanOperationError, match="takes no timed frames"):
                capture.send_at(frame(0x100), time.monotonic())
            proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "replay", str(tmp_path / "run" / "log.mcap"),
                                     "--bus", "arm", "--channel", "old"],
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            captured = recv_all(capture, len(logged), timeout=30)
            stdout, stderr = proc.communicate(timeout=30)
    finally:
        server.stop()
        thread.join(2)
        server.close()
    assert proc.returncode == 0, stderr
    assert sorted((m.arbitration_id, bytes(m.data)) for m in captured) == \
        sorted((m.arbitration_id, bytes(m.data)) for m in logged)
    assert "end-of-frame error vs log" in stdout and "timed:" not in stdout
