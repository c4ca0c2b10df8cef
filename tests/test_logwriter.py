"""The live master's log writer process: same log as an in-process McapLog, survives a killed master."""

import os
import random
import signal
import socket
import time

import pytest

from hil.live.logwriter import ProcessLog, _RecordReader
from hil.logs.mcaplog import LogError, McapLog, read_log
from tests.test_mcap import CODEC, frames, same

META = {"task": "force", "scheme": "E"}


def feed(log, msgs):
    for k, m in enumerate(msgs):
        log.frame(m, "arm" if k % 3 else "sensor")
        if k % 10 == 0:
            log.master_state(int((1000 + k * 1e-3) * 1e9), k * 1e-3, k % 7 + 1, 0.01 * k, 20.0 + k, 1e-3 * k)
        if k % 97 == 0:
            log.event(int((1000 + k * 1e-3) * 1e9), k * 1e-3, f"event {k} \u00b5s")
        log.maybe_flush()


def contents(path):
    got = read_log(path)
    return got, [(bus, m) for bus, m in got.frames]


def test_the_process_log_equals_an_in_process_log(tmp_path):
    msgs = frames(2000)
    direct = McapLog(tmp_path / "direct.mcap", META, {"arm": CODEC.db})
    feed(direct, msgs)
    direct.close()
    child = ProcessLog(tmp_path / "child.mcap", META, {"arm": CODEC.db}, batch_bytes=1000)
    feed(child, msgs)
    child.close()
    assert child.error is None and child.frames == 2000
    a, fa = contents(tmp_path / "direct.mcap")
    b, fb = contents(tmp_path / "child.mcap")
    assert b.complete and b.metadata == META
    assert [bus for bus, _ in fb] == [bus for bus, _ in fa]
    assert all(same(x, y) for (_, x), (_, y) in zip(fa, fb)) and len(fb) == 2000
    assert b.states == a.states and len(b.states) == 200
    assert b.events == a.events and b.events[1] == (0.097, "event 97 \u00b5s")


def test_records_split_anywhere_between_reads_parse_the_same():
    class Sink:
        def __init__(self):
            self.calls = []

        def frame_fields(self, timestamp, bus, ident, extended, remote, error, dlc, data):
            self.calls.append(("F", bus, ident, b"" if remote else data[:dlc], timestamp))

        def master_state(self, *args):
            self.calls.append(("S", *args))

        def event(self, *args):
            self.calls.append(("E", *args))

    class Capture(ProcessLog):  # the parent's packing, without a child
        def __init__(self):
            self._buffer = bytearray()
            self._channels = {}
            self.frames = 0

        def maybe_flush(self):
            pass

    packed = Capture()
    feed(packed, frames(300))
    data = bytes(packed._buffer)
    whole = Sink()
    _RecordReader(whole).feed(data)
    assert len([c for c in whole.calls if c[0] == "F"]) == 300
    rng = random.Random(1)
    for _ in range(20):
        split, reader = Sink(), None
        reader = _RecordReader(split)
        pos = 0
        while pos < len(data):
            step = rng.randint(1, 60)
            reader.feed(data[pos:pos + step])
            pos += step
        assert split.calls == whole.calls and reader.pending == b""


def test_a_killed_master_leaves_a_finished_log(tmp_path):
    """The writer ends with its pipe: when the process that fed it dies, the file is still finished."""
    path = tmp_path / "killed.mcap"
    pid = os.fork()
    if pid == 0:  # the "master": logs, hands its records over, dies without closing
        try:
            log = ProcessLog(path, META, {"arm": CODEC.db})
            feed(log, frames(500))
            log._write()
            os.kill(os.getpid(), signal.SIGKILL)
        finally:
            os._exit(3)
    _, status = os.waitpid(pid, 0)
    assert os.WIFSIGNALED(status)
    got = None
    for _ in range(1000):  # the orphaned writer finishes on its own
        try:
            got = read_log(path)
        except LogError:  # not written yet
            got = None
        if got is not None and got.complete:
            break
        time.sleep(0.01)
    assert got.complete and got.warning is None and len(got.frames) == 500


def test_the_writer_does_not_keep_the_masters_bus_connections(tmp_path):
    ours, theirs = socket.socketpair()
    log = ProcessLog(tmp_path / "a.mcap", META, {})
    ours.close()  # the master closes its bus: the peer must see the connection end
    theirs.settimeout(5.0)
    assert theirs.recv(1) == b""
    log.close()
    theirs.close()


def test_an_unwritable_log_is_an_error_with_the_reason(tmp_path):
    with pytest.raises(OSError, match="MCAP log writer for .*(No such file|not a directory)"):
        ProcessLog(tmp_path / "missing" / "dir" / "a.mcap", META, {})
    (tmp_path / "file").write_text("x")
    with pytest.raises(OSError, match="MCAP log writer"):
        ProcessLog(tmp_path / "file" / "a.mcap", META, {})


def test_a_writer_that_dies_is_reported_and_the_master_runs_on(tmp_path):
    log = ProcessLog(tmp_path / "a.mcap", META, {"arm": CODEC.db}, batch_bytes=1)
    os.kill(log.pid, signal.SIGKILL)
    feed(log, frames(50))  # writes into a pipe nobody reads fail with EPIPE: noted, not raised
    log.close()
    assert log.error is not None and ("stopped" in log.error or "exited with code -9" in log.error)


def _pipe(rng: random.Random, count: int) -> bytes:
    """The pipe's records of `count` frames on two buses (the arm's with its DBC), every kind the wire
    has: known and unknown identifiers, short and long data, dlc beyond 8, remote, error and extended
    frames, with state and event records and a third bus named midway."""
    from hil.live.logwriter import _CHANNEL, _EVENT, _STATE
    from hil.live.wire import RECORD

    out = bytearray()
    for index, name in ((0, "arm"), (1, "sensor")):
        out += b"C" + _CHANNEL.pack(index, len(name)) + name.encode()
    known = [m for m in frames(40)]
    t = 1000.0
    for k in range(count):
        t += rng.choice([1e-4, 2.5e-4, 1e-3, 0.0])
        if k == count // 2:
            out += b"C" + _CHANNEL.pack(2, 5) + b"extra"
        msg = rng.choice(known)
        ident, data, dlc, flags = msg.arbitration_id, bytes(msg.data), msg.dlc, 0
        roll = rng.random()
        if roll < 0.1:
            ident = rng.randrange(0x800)
        elif roll < 0.15:
            dlc = rng.randrange(0, 16)
        elif roll < 0.2:
            flags = rng.choice([1, 2, 4, 3])
        elif roll < 0.25:
            data = bytes(rng.randrange(256) for _ in range(8))
        bus = rng.choice([0, 0, 0, 1] + ([2] if k > count // 2 else []))
        out += b"F" + bytes((bus,)) + RECORD.pack(t, ident, flags, dlc, data.ljust(8, b"\0")[:8])
        if rng.random() < 0.3:
            out += b"S" + _STATE.pack(int(t * 1e9), t - 1000, k % 7, 0.1, 2.0, 0.003)
        if rng.random() < 0.01:
            text = f"event {k}".encode()
            out += b"E" + _EVENT.pack(int(t * 1e9), t - 1000, len(text)) + text
    return bytes(out)


@pytest.mark.parametrize("chunk_size", [256 * 1024, 600, 97])
def test_the_compiled_frames_make_the_same_file_as_python(tmp_path, chunk_size):
    """The pipe's records through the compiled encoder (hil/live/_clogwriter.c) and through Python
    alone give the same MCAP file, byte for byte: chunks (small ones: a chunk that fills between a
    frame and its decoded signals), message indexes, statistics, summary."""
    rng = random.Random(chunk_size)
    data = _pipe(rng, 3000)
    paths = []
    for compiled in (True, False):
        path = tmp_path / f"{compiled}.mcap"
        log = McapLog(path, META, {"arm": CODEC.db}, flush_interval=1e9, chunk_size=chunk_size)
        reader = _RecordReader(log, compiled=compiled)
        assert (reader.encoder is not None) == compiled
        by_c = {"frames": 0, "halves": 0}
        if compiled:
            class Counted:  # the encoder, its frames and chunk splits counted
                def __init__(self, encoder, counts):
                    self.bus, self.decoded, self.state, self._feed = encoder.bus, encoder.decoded, encoder.state, encoder.feed
                    self.counts = counts

                def feed(self, *args):
                    out = self._feed(*args)
                    self.counts["frames"] += out[3]
                    self.counts["halves"] += out[1]
                    return out

            reader.encoder = Counted(reader.encoder, by_c)
        pos = 0
        while pos < len(data):  # in reads of any size, as the pipe hands them over
            step = rng.randint(1, 5000)
            reader.feed(data[pos:pos + step])
            pos += step
        assert reader.pending == b""
        log.close()
        paths.append(path)
        if compiled:
            assert log.frames == 3000
            assert by_c["frames"] > 1500  # (the rest: the first of each identifier, unknown ones, the third bus's first)
            assert by_c["halves"] > 0 or chunk_size > 1000  # chunks that fill between a frame and its signals
    assert paths[0].read_bytes() == paths[1].read_bytes()
    got = read_log(paths[0])
    assert got.complete and len(got.frames) == 3000
