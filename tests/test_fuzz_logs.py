"""Fuzz: a real log, truncated and bit-flipped at random offsets, read by `hil report`, `hil log export`,
`hil replay` (its reading part, and a few replays onto an emulated bus) and python-can's reader.

Each must end with a result (exit 0, warnings allowed) or one `hil: error:` line with exit code 2
(python-can's reader: frames, or ValueError), never a traceback. Bounded: the whole file runs in
well under 30 s (max_examples per test; a deadline catches a hang)."""

import tempfile
import threading
import warnings
from datetime import timedelta
from pathlib import Path

import can
import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.cli import main
from hil.live.busserver import BusServer
from hil.logs.mcaplog import LogError

FUZZ = dict(deadline=timedelta(seconds=20), derandomize=False, suppress_health_check=[HealthCheck.too_slow],
            database=None)


@pytest.fixture(scope="module")
def log_bytes(tmp_path_factory):
    """One small real log, made once: 1 s of the force task in simulation (both buses, the master's
    state and events, metadata; about 170 KB in a few chunks)."""
    out = tmp_path_factory.mktemp("fuzzlog")
    result = CliRunner().invoke(main, ["sim", "--task", "force", "--scheme", "E", "--rate", "300", "--duration", "1",
                                       "--out", str(out)])
    assert result.exit_code == 0, result.output
    return (out / "log.mcap").read_bytes()


@st.composite
def damage(draw, size):
    """(cut, flips): the file cut to `cut` bytes (size: not cut) and bits flipped at (offset, bit),
    offsets uniform over the file (hypothesis's own integers favour the ends)."""
    rnd = draw(st.randoms(use_true_random=False))
    cut = size if rnd.random() < 0.5 else (rnd.randrange(0, 16) if rnd.random() < 0.05 else rnd.randrange(16, size))
    flips = [(rnd.randrange(size), rnd.randrange(8)) for _ in range(rnd.randint(0 if cut < size else 1, 3))]
    return cut, flips


def damaged(data: bytes, cut: int, flips) -> bytes:
    out = bytearray(data)
    for offset, bit in flips:
        out[offset] ^= 1 << bit
    return bytes(out[:cut])


def a_result_or_one_error_line(result, allowed=(0,)):
    """A clean end: exit 0 (or another allowed code), or 2 with one `hil: error:` line; no traceback."""
    assert result.exception is None or isinstance(result.exception, SystemExit), (
        f"{type(result.exception).__name__}: {result.exception}\n{result.output}")
    assert "Traceback" not in result.output, result.output
    if result.exit_code == 2:
        errors = [line for line in result.output.splitlines() if line.startswith("hil: error: ")]
        assert len(errors) == 1 and result.output.strip().splitlines()[-1] == errors[0], result.output
    else:
        assert result.exit_code in allowed, result.output


def check_with(data: bytes, case, fn):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "f.mcap"
        path.write_bytes(damaged(data, *case))
        return fn(path, Path(tmp))


def test_damage_strategy_changes_the_file(log_bytes):
    @given(damage(len(log_bytes)))
    @settings(max_examples=20, **FUZZ)
    def run(case):
        assert damaged(log_bytes, *case) != log_bytes

    run()


def test_fuzz_report(log_bytes):
    @given(damage(len(log_bytes)))
    @settings(max_examples=8, **FUZZ)
    def run(case):
        check_with(log_bytes, case, lambda path, tmp: a_result_or_one_error_line(
            CliRunner().invoke(main, ["report", str(path), "--out", str(tmp / "rep")])))

    run()


def test_fuzz_log_export(log_bytes):
    @given(damage(len(log_bytes)), st.sampled_from(["candump", "asc", "blf", "csv"]))
    @settings(max_examples=30, **FUZZ)
    def run(case, fmt):
        check_with(log_bytes, case, lambda path, tmp: a_result_or_one_error_line(
            CliRunner().invoke(main, ["log", "export", str(path), "--format", fmt, "--out", str(tmp / "x.out")])))

    run()


def test_fuzz_replay_reading(log_bytes):
    """What `hil replay` reads and schedules before it opens any bus."""
    from hil.live.replay import plan

    @given(damage(len(log_bytes)))
    @settings(max_examples=40, **FUZZ)
    def run(case):
        def read(path, tmp):
            try:
                p = plan(path)
            except LogError as exc:
                assert str(exc).startswith(str(path))
                return
            assert all(offset >= 0 for _, _, offset in p.frames)

        check_with(log_bytes, case, read)

    run()


def test_fuzz_python_can_reader(log_bytes):
    @given(damage(len(log_bytes)))
    @settings(max_examples=40, **FUZZ)
    def run(case):
        def read(path, tmp):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # a damaged log says so as a warning
                try:
                    frames = list(can.LogReader(str(path)))
                except ValueError as exc:  # not an MCAP file (python-can's readers raise ValueError)
                    assert str(path) in str(exc)
                    return
            assert all(isinstance(m, can.Message) and 0 <= m.dlc <= 8 for m in frames)

        check_with(log_bytes, case, read)

    run()


def test_damaged_logs_replay_onto_an_emulated_bus(log_bytes, bus_dir):
    """A few damaged logs replayed for real (fast) onto a running emulated bus."""
    server = BusServer("fz", 1_000_000)  # the arm bus of paper-sim
    server.open()
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    try:
        @given(damage(len(log_bytes)))
        @settings(max_examples=4, **FUZZ)
        def run(case):
            check_with(log_bytes, case, lambda path, tmp: a_result_or_one_error_line(CliRunner().invoke(
                main, ["replay", str(path), "--bus", "arm", "--channel", "fz", "--speed", "20"])))

        run()
    finally:
        server.stop()
        thread.join(2)
        server.close()


METADATA_KEYS = ["task", "scheme", "rate", "duration", "seed", "bitrate_arm", "bitrate_sensor", "joint_ids",
                 "force_target", "faults_arm", "faults_sensor", "task_time_zero_ns", "runtime"]
odd_text = st.one_of(st.sampled_from(["", "0", "-1", "nan", "inf", "1e400", "fast", "a,b", "1,,2", "[]", "[1]", "{",
                                      '["error:*:0.5"]', "force", "line", "300.0", "1000000", "4294967296"]),
                     st.text(max_size=12))
odd_frame = st.builds(
    lambda ident, ext, rtr, err, dlc, data, t, bus: (bus, can.Message(
        timestamp=t, arbitration_id=ident, is_extended_id=ext, is_remote_frame=rtr, is_error_frame=err, dlc=dlc,
        data=data, check=False)),
    st.integers(0, 0xFFFFFFFF), st.booleans(), st.booleans(), st.booleans(), st.integers(0, 255),
    st.binary(max_size=8), st.floats(0, 2e9, allow_nan=False), st.sampled_from(["arm", "sensor", "x"]))


def test_fuzz_valid_logs_with_odd_content(tmp_path_factory):
    """Valid MCAP files whose metadata and frames are anything the format lets through: every reader
    ends with a result (odd parts named in warnings) or one error line."""
    from hil.live.replay import plan
    from hil.logs.mcaplog import McapLog

    @given(st.dictionaries(st.sampled_from(METADATA_KEYS), odd_text), st.lists(odd_frame, max_size=30),
           st.lists(st.tuples(st.floats(allow_nan=True), st.integers(-5, 200), st.floats(allow_nan=True)), max_size=5))
    @settings(max_examples=20, **FUZZ)
    def run(metadata, frames, states):
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "odd.mcap"
            log = McapLog(path, metadata)
            for bus, msg in frames:
                log.frame(msg, bus)
            for t, joint, value in states:
                log.master_state(10**9, t, joint, value, value, value)
            log.close()
            a_result_or_one_error_line(CliRunner().invoke(main, ["report", str(path), "--out", f"{tmp}/rep"]))
            a_result_or_one_error_line(CliRunner().invoke(main, ["log", "export", str(path), "--format", "blf",
                                                                 "--out", f"{tmp}/x.blf"]))
            try:
                plan(path)
            except LogError:
                pass
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                assert all(0 <= m.dlc <= 8 for m in can.LogReader(str(path)))

    run()


def test_a_log_whose_values_no_plot_can_span_is_reported_with_a_warning(tmp_path):
    """(found by the fuzz test above: master states of 1e298 and -1.8e308 made matplotlib's ticker
    raise.) The report's numbers are written; the figure it cannot draw is named in a warning."""
    from hil.logs.mcaplog import McapLog

    path = tmp_path / "odd.mcap"
    log = McapLog(path, {})
    for t, joint, value in ((0.0, 0, 1.280382452494416e298), (0.0, 0, -1.7976931347342776e308)):
        log.master_state(10**9, t, joint, value, value, value)
    log.close()
    result = CliRunner().invoke(main, ["report", str(path), "--out", str(tmp_path / "rep")])
    a_result_or_one_error_line(result)
    assert result.exit_code == 0 and "task.png not drawn" in result.output
    assert (tmp_path / "rep" / "report.json").exists()
