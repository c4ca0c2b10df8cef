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
from hil.core.protocol import ArmCodec
from hil.live.busserver import BusServer
from hil.logs.mcaplog import LogError, McapCanReader, McapCanWriter, McapLog, read_log
from tests.canframes import recv_all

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
    try:
        with can.Bus(interface="hil", channel="rp") as capture:
            # slowed down 10x: the replay's own lateness (~0.1 ms) stays far below the gaps between frames
            proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "replay", str(tmp_path / "run" / "log.mcap"),
                                     "--bus", "arm", "--channel", "rp", "--speed", "0.1"],
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            captured = recv_all(capture, len(logged), timeout=30)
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

    from hil.logs.mcaplog import EVENT_MSGDEF, EVENT_TYPE, FRAME_MSGDEF, FRAME_TYPE, STATE_MSGDEF, STATE_TYPE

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


# -- damaged, unfinished and odd logs -------------------------------------------------------------

def sim_log(tmp_path, task="force", duration="0.3"):
    result = CliRunner().invoke(main, ["sim", "--task", task, "--scheme", "E", "--rate", "300", "--duration",
                                       duration, "--out", str(tmp_path / "run")])
    assert result.exit_code == 0, result.output
    return tmp_path / "run" / "log.mcap"


def test_a_truncated_log_keeps_its_metadata(tmp_path):
    """The metadata is the file's second record: a log cut anywhere after it still has it, and its
    report is the force run it was (not an RMSD in metres of a task None)."""
    data = sim_log(tmp_path).read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    got = read_log(cut)
    assert not got.complete and got.metadata == read_log(tmp_path / "run" / "log.mcap").metadata
    result = CliRunner().invoke(main, ["report", str(cut), "--out", str(tmp_path / "rep")])
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert report["task"] == "force" and report["scheme"] == "E" and report["rate"] == 300.0
    assert report["unit"] == "N" and not report["complete"] and "did not finish" in report["warning"]


def odd_log(path, metadata, extra_frames=()):
    log = McapLog(path, metadata, {"arm": CODEC.db})
    for m in frames(40):
        log.frame(m, "arm")
    for m in extra_frames:
        log.frame(m, "arm")
    log.master_state(int(1000.01e9), 0.01, 3, 0.25, 20.0, 0.001)
    log.close()
    return path


GOOD_META = {"task": "line", "scheme": "E", "rate": "300.0", "duration": "0.04", "joint_ids": "1,2,3,4,5,6,7",
             "bitrate_arm": "500000", "faults_arm": "[]", "task_time_zero_ns": str(int(1000e9))}


@pytest.mark.parametrize("key, value", [("rate", "fast"), ("rate", "nan"), ("joint_ids", "a,b"), ("joint_ids", ""),
                                        ("faults_arm", "{not json"), ("faults_arm", "5"), ("bitrate_arm", "0"),
                                        ("bitrate_arm", "1e9"), ("duration", "-1"), ("task_time_zero_ns", "soon"),
                                        ("force_target", "inf")])
def test_odd_metadata_is_a_named_warning(tmp_path, key, value):
    log = odd_log(tmp_path / "odd.mcap", {**GOOD_META, key: value})
    result = CliRunner().invoke(main, ["report", str(log), "--out", str(tmp_path / "rep")])
    assert result.exit_code == 0 and "Traceback" not in result.output, result.output
    assert f"warning: {log}: metadata {key}={value!r} is not" in result.output
    text = (tmp_path / "rep" / "report.json").read_text()
    report = json.loads(text, parse_constant=lambda c: pytest.fail(f"report.json has {c}"))  # strict JSON
    assert f"metadata {key}=" in report["warning"]
    result = CliRunner().invoke(main, ["log", "export", str(log), "--format", "csv", "--out", str(tmp_path / "x.csv")])
    assert result.exit_code == 0 and "Traceback" not in result.output, result.output
    from hil.live.replay import plan

    p = plan(log)
    assert len(p.frames) == 40 and (key != "bitrate_arm" or "arm" not in p.bitrates)
    assert any(f"metadata {key}=" in w for w in p.warnings)


def test_report_json_has_no_nan_without_metadata(tmp_path):
    """A python-can logger's log: no metadata at all; unknown values are null, not NaN."""
    with can.Logger(str(tmp_path / "p.mcap")) as writer:
        for m in frames(10):
            m.channel = "arm"
            writer.on_message_received(m)
    result = CliRunner().invoke(main, ["report", str(tmp_path / "p.mcap"), "--out", str(tmp_path / "rep")])
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "rep" / "report.json").read_text(),
                        parse_constant=lambda c: pytest.fail(f"report.json has {c}"))
    assert report["rate"] is None and report["task"] is None


@pytest.mark.parametrize("bad", [can.Message(arbitration_id=0x201, dlc=64, data=b"\1" * 8, check=False),
                                 can.Message(arbitration_id=0xFFFFFFFF, data=b"\1", is_extended_id=True, check=False),
                                 can.Message(arbitration_id=0x900, data=b"\1", is_extended_id=False, check=False)])
def test_frames_that_are_not_classical_can_are_skipped_with_a_warning(tmp_path, bad):
    bad.timestamp = 1000.5
    log = odd_log(tmp_path / "odd.mcap", GOOD_META, [bad])
    got = read_log(log)
    assert len(got.frames) == 40 and "not classical CAN frames" in got.warning
    assert f"id 0x{bad.arbitration_id:X}, dlc {bad.dlc}" in got.warning
    for args in (["report", str(log), "--out", str(tmp_path / "rep")],
                 ["log", "export", str(log), "--format", "blf", "--out", str(tmp_path / "x.blf")],
                 ["log", "export", str(log), "--format", "asc", "--out", str(tmp_path / "x.asc")]):
        result = CliRunner().invoke(main, args)
        assert result.exit_code == 0 and "not classical CAN frames" in result.output, result.output
    assert len(list(can.LogReader(str(tmp_path / "x.blf")))) == 40


def test_export_of_an_unknown_bus_names_it_and_the_buses_present(tmp_path):
    log = sim_log(tmp_path, duration="0.1")
    result = CliRunner().invoke(main, ["log", "export", str(log), "--format", "candump", "--bus", "nosuch",
                                       "--out", str(tmp_path / "x.log")])
    assert result.exit_code == 2, result.output
    assert result.output.strip() == f"hil: error: --bus nosuch: {log} has no such bus; its buses: arm, sensor"
    assert not (tmp_path / "x.log").exists() and not list(tmp_path.glob(".x.log*"))
    result = CliRunner().invoke(main, ["replay", str(log), "--bus", "nosuch"])
    assert result.exit_code == 2 and "--bus nosuch" in result.output and "arm, sensor" in result.output


def test_a_damaged_chunk_is_skipped_and_the_rest_is_read(tmp_path):
    path = tmp_path / "many.mcap"
    log = write(path, frames(3000), flush_interval=0.0, chunk_size=1 << 30)  # a chunk per write
    log.close()
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x10  # one bit, inside a chunk near the middle
    (tmp_path / "flipped.mcap").write_bytes(bytes(data))
    got = read_log(tmp_path / "flipped.mcap")
    assert got.complete and "skipped 1 damaged record" in got.warning
    assert 2990 <= len(got.frames) < 3000


def test_the_python_can_reader_streams(tmp_path, monkeypatch):
    """Frames are handed out as chunks are read (held back only to put them in log-time order)."""
    import hil.logs.mcaplog as mcaplog

    path = tmp_path / "long.mcap"
    msgs = frames(3000)
    write(path, msgs[::-1][:50] + msgs[50:], flush_interval=0.0, chunk_size=1 << 30).close()  # 50 out of order
    chunks = []
    real = mcaplog._chunk_data
    monkeypatch.setattr(mcaplog, "_chunk_data", lambda c: chunks.append(1) or real(c))
    ordered = mcaplog.iter_frames(mcaplog.LogStream(path), hold=100)
    next(ordered)
    assert len(chunks) < 200  # of 3000: the first frame comes before the file is read through
    reader = can.LogReader(str(path))
    assert isinstance(reader, McapCanReader)
    got = list(reader)
    assert [m.timestamp for m in got] == sorted(m.timestamp for m in msgs[50:] + msgs[::-1][:50])


def test_report_of_a_log_with_a_clock_jump(tmp_path):
    """Commands at t = 1000 s and at t = 1.7e9 s (a clock set in between): the joint-rate plot keeps
    a bounded number of points instead of one every 25 ms over 54 years."""
    log = McapLog(tmp_path / "jump.mcap", {"joint_ids": "1,2"})
    for k, t in enumerate((1000.0, 1000.01, 1.7e9, 1.7e9 + 0.01)):
        msg = CODEC.command(k % 2, 0x0F, 0.0)
        msg.timestamp = t
        log.frame(msg, "arm")
    log.close()
    result = CliRunner().invoke(main, ["report", str(tmp_path / "jump.mcap"), "--out", str(tmp_path / "rep")])
    assert result.exit_code == 0, result.output
    assert sum(json.loads((tmp_path / "rep" / "report.json").read_text())["commands_per_joint"]) >= 3
    assert (tmp_path / "rep" / "joint_rates.png").stat().st_size


@pytest.mark.parametrize("memory_bytes", [None, 1000])
def test_the_chunk_indexes_wait_on_disk_and_the_summary_is_the_libraries(tmp_path, monkeypatch, memory_bytes):
    """A long log keeps one chunk index per chunk for its summary; they wait in a spool file as the
    records they will be, not in memory, and the file is byte for byte what mcap's Writer alone
    writes (read back by mcap's own seeking reader through those indexes). With a small memory
    bound the records move to the spool's file."""
    from mcap.reader import make_reader

    from hil.logs.mcaplog import _ChunkIndexSpool

    if memory_bytes is not None:
        monkeypatch.setattr(_ChunkIndexSpool, "MEMORY_BYTES", memory_bytes)
    msgs = frames(3000)
    spooled = write(tmp_path / "spooled.mcap", msgs, chunk_size=2048)
    assert spooled._index_spool is not None and list.__len__(spooled._index_spool) == 0  # no objects kept
    assert (spooled._index_spool._file is not None) == (memory_bytes is not None)
    spooled.close()
    monkeypatch.setattr(McapLog, "spool_chunk_indexes", False)  # the Writer's own list
    plain = write(tmp_path / "plain.mcap", msgs, chunk_size=2048)
    assert plain._index_spool is None
    plain.close()
    assert (tmp_path / "spooled.mcap").read_bytes() == (tmp_path / "plain.mcap").read_bytes()
    with open(tmp_path / "spooled.mcap", "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert len(summary.chunk_indexes) > 50 and summary.statistics.chunk_count == len(summary.chunk_indexes)
        times = [m.log_time for _, _, m in reader.iter_messages(topics=["/can/arm"])]
    assert times == [round(m.timestamp * 1e9) for m in msgs]


def _mixed_frames(n):
    """Commands and state answers (decoded channels), with remote, error, extended and unknown frames."""
    msgs = frames(n)
    for k in range(7, n, 50):
        msgs[k] = can.Message(timestamp=msgs[k].timestamp, arbitration_id=0x701, is_remote_frame=True, dlc=1,
                              is_extended_id=False)
    for k in range(17, n, 50):
        msgs[k] = can.Message(timestamp=msgs[k].timestamp, arbitration_id=0x1ABCDE, data=b"\x01\x02",
                              is_extended_id=True)
    for k in range(27, n, 50):
        msgs[k] = can.Message(timestamp=msgs[k].timestamp, arbitration_id=0x123, is_error_frame=True, dlc=0)
    for k in range(37, n, 50):  # a known id with a wrong length: logged raw, not decoded
        msgs[k] = can.Message(timestamp=msgs[k].timestamp, arbitration_id=msgs[k].arbitration_id, data=b"\x01",
                              is_extended_id=False)
    return msgs


def test_messages_added_directly_give_the_writers_file_byte_for_byte(tmp_path, monkeypatch):
    """McapLog adds its messages to the chunk itself (McapLog._add); the file is what mcap's
    Writer.add_message writes, over many chunks, with decoded channels, states and events."""
    msgs = _mixed_frames(3000)

    def log_all(path):
        log = write(path, msgs, chunk_size=4096)
        for k in range(50):  # out of order in time, as the master's state records can be
            log.master_state(int((1002 - k * 1e-3) * 1e9), 2.0 - k * 1e-3, k % 7, 0.1 * k, 20.0, 0.0)
        log.close()
        return log

    fast = log_all(tmp_path / "fast.mcap")
    assert fast._fast is not None
    monkeypatch.setattr(McapLog, "fast_messages", False)
    plain = log_all(tmp_path / "plain.mcap")
    assert plain._fast is None
    assert (tmp_path / "fast.mcap").read_bytes() == (tmp_path / "plain.mcap").read_bytes()
    got = read_log(tmp_path / "fast.mcap")
    assert got.complete and len(got.frames) == 3000 and len(got.states) == 51


def test_frame_fields_log_what_frame_logs(tmp_path):
    """The live log writer logs a wire record's fields (McapLog.frame_fields) without making a
    can.Message; the log is the one McapLog.frame writes for hil.live.wire.unpack's message."""
    from hil.live.wire import RECORD, pack, unpack

    msgs = _mixed_frames(500)
    records = [pack(m) for m in msgs]
    by_message = McapLog(tmp_path / "message.mcap", {"task": "line"}, {"arm": CODEC.db})
    by_fields = McapLog(tmp_path / "fields.mcap", {"task": "line"}, {"arm": CODEC.db})
    for record in records:
        by_message.frame(unpack(record)[0], "arm")
        ts, ident, flags, dlc, data = RECORD.unpack(record)
        by_fields.frame_fields(ts, "arm", ident, bool(flags & 1), bool(flags & 2), bool(flags & 4), dlc, data)
    by_message.close()
    by_fields.close()
    assert (tmp_path / "message.mcap").read_bytes() == (tmp_path / "fields.mcap").read_bytes()


def test_the_decoded_channels_hold_cantools_values(tmp_path):
    """The log decodes known frames with FastMessage; every decoded value is cantools' own."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from hil.logs.mcaplog import snake

    msgs = _mixed_frames(700)
    write(tmp_path / "a.mcap", msgs).close()
    expected = []
    for m in msgs:
        if m.is_remote_frame or m.is_error_frame or m.is_extended_id:
            continue
        dbc = CODEC.db.get_message_by_frame_id(m.arbitration_id)
        if len(m.data) != dbc.length:
            continue
        values = dbc.decode(bytes(m.data), decode_choices=False)  # cantools itself
        expected.append((dbc.name, {snake(s.name): float(values[s.name]) for s in dbc.signals}))
    got = []
    with open(tmp_path / "a.mcap", "rb") as fh:
        for _, channel, message, decoded in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            if channel.topic.count("/") == 3:
                fields = {k: getattr(decoded, k) for k in decoded.__slots__ if k != "stamp"}
                got.append((message.log_time, channel.topic.rsplit("/", 1)[1], fields))
    got.sort(key=lambda row: row[0])
    assert len(got) == len(expected) > 600
    assert [(name, fields) for _, name, fields in got] == expected


def test_a_log_interrupted_while_it_starts_is_a_finished_empty_log(tmp_path, monkeypatch):
    """Ctrl-C while python-can's logger opens its next file (a rotation) lands in McapLog's
    constructor: the file is left finished, with its metadata and no messages, not cut after its
    header; a log dropped without close() is finished when collected."""
    schema = McapLog._schema
    calls = []

    def interrupted(self, *args):
        calls.append(args)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return schema(self, *args)

    monkeypatch.setattr(McapLog, "_schema", interrupted)
    path = tmp_path / "next.mcap"
    with pytest.raises(KeyboardInterrupt):
        McapLog(path, metadata={"writer": "python-can logger"})
    monkeypatch.setattr(McapLog, "_schema", schema)
    contents = read_log(path)
    assert contents.complete and contents.metadata == {"writer": "python-can logger"} and not contents.frames

    dropped = tmp_path / "dropped.mcap"
    log = McapLog(dropped, metadata={"writer": "test"})
    log.frame(can.Message(arbitration_id=0x123, data=b"\x01", timestamp=1.0), "arm")
    del log
    contents = read_log(dropped)
    assert contents.complete and len(contents.frames) == 1
