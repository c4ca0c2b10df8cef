import json
import os
import re
import signal
import subprocess
import sys
import threading
import time

import can
import pytest
from click.testing import CliRunner

from hil.cli import main
from hil.live.busserver import BusServer
from hil.mcaplog import LogError, McapCanReader, McapCanWriter, McapLog, read_log
from hil.protocol import ArmCodec

CODEC = ArmCodec(range(1, 8))


def frames(n, t0=1000.0):
    out = []
    for i in range(n):
        msg = CODEC.command(i % 7, 0x0F, 0.001 * i) if i % 2 else CODEC.state(i % 7, 0x27, 0.1 * i, -0.01)
        msg.timestamp = t0 + i * 1e-3
        out.append(msg)
    return out


def write(path, msgs, **kw):
    log = McapLog(path, {"task": "line", "scheme": "E"}, {"arm": CODEC.db}, **kw)
    for m in msgs:
        log.frame(m, "arm")
    log.master_state(int(1000.5e9), 0.5, 3, 0.25, 20.0, 0.001)
    log.event(int(1000.6e9), 0.6, "stopping the arm: test")
    return log


def same(a: can.Message, b: can.Message) -> bool:
    return (a.arbitration_id == b.arbitration_id and bytes(a.data) == bytes(b.data) and a.dlc == b.dlc
            and a.is_extended_id == b.is_extended_id and a.is_remote_frame == b.is_remote_frame
            and abs(a.timestamp - b.timestamp) < 1e-6)


def test_round_trip_frames_state_events_metadata(tmp_path):
    msgs = frames(50)
    write(tmp_path / "a.mcap", msgs).close()
    got = read_log(tmp_path / "a.mcap")
    assert got.complete and got.warning is None
    assert [b for b, _ in got.frames] == ["arm"] * 50
    assert all(same(a, b) for a, (_, b) in zip(msgs, got.frames))
    assert got.states == [{"t": 0.5, "joint": 3, "command": 0.25, "force": 20.0, "task_error": 0.001}]
    assert got.events == [(0.6, "stopping the arm: test")]
    assert got.metadata == {"task": "line", "scheme": "E"}


def test_decoded_signals_have_their_own_channels(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    write(tmp_path / "a.mcap", frames(14)).close()
    with open(tmp_path / "a.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        topics = {c.topic for c in reader.get_summary().channels.values()}
        assert {"/can/arm", "/can/arm/RPDO1_J2", "/can/arm/TPDO1_J1", "/master/state", "/master/events"} <= topics
        decoded = [m for _, c, _, m in reader.iter_decoded_messages(topics=["/can/arm/RPDO1_J2"])]
    assert decoded[0].controlword == 15 and decoded[0].target_velocity == pytest.approx(0.001)


def test_a_killed_writer_leaves_a_readable_log(tmp_path):
    path = tmp_path / "killed.mcap"
    log = write(path, frames(3000), flush_interval=0.0, chunk_size=1 << 30)  # a chunk per write
    log._file.flush()  # the process dies here: no finish(), no summary, no footer
    got = read_log(path)
    assert not got.complete and "did not finish" in got.warning and "3000 frames" in got.warning
    assert len(got.frames) == 3000
    data = path.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) * 2 // 3])  # and the last chunk is torn
    cut = read_log(tmp_path / "cut.mcap")
    assert 1500 < len(cut.frames) < 3000 and "recovered" in cut.warning


def test_not_mcap_and_damaged_files_are_errors(tmp_path):
    (tmp_path / "text.mcap").write_text("not a log\n")
    with pytest.raises(LogError, match="not an MCAP file"):
        read_log(tmp_path / "text.mcap")
    (tmp_path / "junk.mcap").write_bytes(b"\x89MCAP0\r\n" + os.urandom(300))
    with pytest.raises(LogError, match="no readable messages"):
        read_log(tmp_path / "junk.mcap")


@pytest.mark.parametrize("args", [["report", "{f}", "--out", "{d}"], ["replay", "{f}"],
                                  ["log", "export", "{f}", "--format", "csv"]])
def test_cli_bad_log_exits_2_with_one_line(tmp_path, args):
    bad = tmp_path / "bad.mcap"
    bad.write_text("hello")
    result = CliRunner().invoke(main, [a.format(f=bad, d=tmp_path / "r") for a in args])
    assert result.exit_code == 2 and "not an MCAP file" in result.output and "Traceback" not in result.output


def test_python_can_plugins(tmp_path):
    assert isinstance(can.Logger(str(tmp_path / "x.mcap")), McapCanWriter)
    with can.Logger(str(tmp_path / "p.mcap")) as writer:
        for m in frames(10):
            m.channel = "arm"
            writer.on_message_received(m)
    reader = can.LogReader(str(tmp_path / "p.mcap"))
    assert isinstance(reader, McapCanReader)
    assert [m.arbitration_id for m in reader] == [m.arbitration_id for m in frames(10)]
    # python -m can.logconvert x.mcap x.blf works through the same plugins
    subprocess.run([sys.executable, "-m", "can.logconvert", str(tmp_path / "p.mcap"), str(tmp_path / "p.blf")],
                   check=True, capture_output=True)
    assert len(list(can.LogReader(str(tmp_path / "p.blf")))) == 10


def test_export_formats(tmp_path):
    write(tmp_path / "a.mcap", frames(20)).close()
    for fmt, suffix in (("candump", ".log"), ("asc", ".asc"), ("blf", ".blf"), ("csv", ".csv")):
        result = CliRunner().invoke(main, ["log", "export", str(tmp_path / "a.mcap"), "--format", fmt])
        assert result.exit_code == 0, result.output
        back = list(can.LogReader(str(tmp_path / f"a{suffix}")))
        assert [m.arbitration_id for m in back] == [m.arbitration_id for m in frames(20)]


def test_sim_writes_a_log_and_report_reads_it(tmp_path):
    result = CliRunner().invoke(main, ["sim", "--task", "force", "--scheme", "E", "--rate", "300", "--duration",
                                       "0.5", "--out", str(tmp_path / "run")])
    assert result.exit_code == 0, result.output
    log = read_log(tmp_path / "run" / "log.mcap")
    assert log.metadata["runtime"] == "simulation" and "scenario_toml" in log.metadata
    assert {b for b, _ in log.frames} == {"arm", "sensor"}
    assert len(log.states) == 150  # every slot of 0.5 s at 300 msg/s
    result = CliRunner().invoke(main, ["report", str(tmp_path / "run" / "log.mcap"), "--out", str(tmp_path / "rep")])
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "rep" / "report.json").read_text())
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert report["commands_per_joint"] == metrics["commands_per_joint"]
    assert report["unit"] == "N" and report["rmsd"] > 0
    assert (tmp_path / "rep" / "task.png").stat().st_size and (tmp_path / "rep" / "joint_rates.png").stat().st_size


def test_replay_onto_the_emulated_bus_matches_the_log(tmp_path, bus_dir):
    CliRunner().invoke(main, ["sim", "--task", "line", "--scheme", "B", "--rate", "300", "--duration", "0.2",
                              "--out", str(tmp_path / "run")])
    logged = [m for b, m in read_log(tmp_path / "run" / "log.mcap").frames if b == "arm"]
    server = BusServer("rp", 1_000_000)
    server.open()
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    captured = []
    try:
        with can.Bus(interface="hil", channel="rp") as capture:
            # slowed down 10x: the replay's own lateness (~0.1 ms) stays far below the gaps between frames
            proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "replay", str(tmp_path / "run" / "log.mcap"),
                                     "--bus", "arm", "--channel", "rp", "--speed", "0.1"],
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            end = time.monotonic() + 30
            while len(captured) < len(logged) and time.monotonic() < end:
                msg = capture.recv(0.2)
                if msg is not None:
                    captured.append(msg)
            stdout, stderr = proc.communicate(timeout=30)
    finally:
        server.stop()
        thread.join(2)
        server.close()
    assert proc.returncode == 0, stderr
    assert [(m.arbitration_id, bytes(m.data)) for m in captured] == [(m.arbitration_id, bytes(m.data)) for m in logged]
    assert re.search(r"replayed \d+ frames of arm at x0.1; send lateness p50 \d+ us", stdout)
    assert "end-of-frame error vs log" in stdout


def test_a_master_killed_with_sigkill_leaves_a_finished_log(tmp_path, bus_dir):
    """The log writer process outlives the master and finishes the file; hil up waits for it."""
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "up", "--task", "force", "--scheme", "E", "--rate",
                             "300", "--duration", "8", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pid = None
    for line in proc.stdout:
        m = re.search(r"started master \(pid (\d+)\)", line)
        if m:
            pid = int(m.group(1))
        m = re.search(r"t =\s+([\d.]+) s", line)
        if m and float(m.group(1)) >= 2.0:
            break
    kill_time = time.time()
    os.kill(pid, signal.SIGKILL)
    proc.communicate(timeout=60)
    assert proc.returncode != 0
    result = subprocess.run([sys.executable, "-m", "hil.cli", "report", str(out / "log.mcap"), "--out",
                             str(tmp_path / "rep")], capture_output=True, text=True)
    assert result.returncode == 0 and result.stderr == "", result.stderr
    log = read_log(out / "log.mcap")
    assert log.complete and log.warning is None
    last = max(m.timestamp for _, m in log.frames)
    assert last >= kill_time - 0.5  # all but the master's last batch (about 50 ms)


def test_fast_cdr_encoding_equals_the_libraries_encoder(tmp_path):
    """McapLog packs its CDR by hand (fast); the bytes must be what mcap-ros2-support would write."""
    from mcap.reader import make_reader
    from mcap_ros2.writer import Writer as Ros2Writer

    from hil.mcaplog import EVENT_MSGDEF, EVENT_TYPE, FRAME_MSGDEF, FRAME_TYPE, STATE_MSGDEF, STATE_TYPE

    cases = [("arm", can.Message(arbitration_id=0x203, data=b"\x0f\x00\x01\x02\x03\x04", is_extended_id=False)),
             ("sensor", can.Message(arbitration_id=0x1ABCDE, data=b"\xff" * 8, is_extended_id=True)),
             ("a", can.Message(arbitration_id=0x701, is_remote_frame=True, dlc=1, is_extended_id=False)),
             ("abcd", can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))]
    ns = 1_797_000_000_123_456_789
    ours = McapLog(tmp_path / "ours.mcap")
    with open(tmp_path / "lib.mcap", "wb") as fh:
        lib = Ros2Writer(fh)
        frame_schema = lib.register_msgdef(FRAME_TYPE, FRAME_MSGDEF)
        stamp = {"sec": ns // 10**9, "nanosec": ns % 10**9}
        for bus, msg in cases:
            ours.frame(msg, bus, log_time_ns=ns)
            data = b"" if msg.is_remote_frame else bytes(msg.data)
            lib.write_message(f"/can/{bus}", frame_schema, {
                "header": {"stamp": stamp, "frame_id": bus}, "id": msg.arbitration_id,
                "is_rtr": msg.is_remote_frame, "is_extended": msg.is_extended_id, "is_error": False,
                "dlc": msg.dlc, "data": list(data.ljust(8, b"\0"))}, log_time=ns)
        ours.master_state(ns, 1.25, 4, -0.5, 19.5, 0.002)
        lib.write_message("/master/state", lib.register_msgdef(STATE_TYPE, STATE_MSGDEF), {
            "stamp": stamp, "task_time": 1.25, "joint": 4, "command": -0.5, "force": 19.5, "task_error": 0.002},
            log_time=ns)
        ours.event(ns, 2.0, "heartbeat lost from joint(s) 3")
        lib.write_message("/master/events", lib.register_msgdef(EVENT_TYPE, EVENT_MSGDEF), {
            "stamp": stamp, "task_time": 2.0, "text": "heartbeat lost from joint(s) 3"}, log_time=ns)
        lib.finish()
    ours.close()

    def payloads(path):
        with open(path, "rb") as fh:
            return sorted((c.topic, m.data) for _, c, m in make_reader(fh).iter_messages()
                          if c.topic.count("/") <= 2)

    assert payloads(tmp_path / "ours.mcap") == payloads(tmp_path / "lib.mcap")
