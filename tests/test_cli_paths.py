"""Output paths are checked before any work starts (hil.config.outputs), and no output replaces an input:
each case is one `hil: error:` line naming the option and the path, exit code 2, nothing written."""

import os
import subprocess
import sys

import pytest
from click.testing import CliRunner

from hil.cli import main
from hil.config.outputs import OutputError, check_dir, check_file, check_socket


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    result = CliRunner().invoke(main, ["sim", "--task", "force", "--rate", "300", "--duration", "0.2", "--out",
                                       str(out)])
    assert result.exit_code == 0, result.output
    return out / "log.mcap"


def fails_at_once(args, *needles):
    result = CliRunner().invoke(main, [str(a) for a in args])
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output and lines[-1].startswith("hil: error: "), result.output
    for needle in needles:
        assert needle in lines[-1]
    return lines[-1]


def test_export_onto_its_own_input_is_refused_and_the_log_kept(log, tmp_path):
    before = log.read_bytes()
    fails_at_once(["log", "export", log, "--format", "candump", "--out", log], "--out", "is the input")
    # the same file by another name: a relative path, a symbolic link, a hard link
    link = tmp_path / "link.mcap"
    link.symlink_to(log)
    fails_at_once(["log", "export", log, "--format", "csv", "--out", link], "is the input")
    fails_at_once(["log", "export", link, "--format", "csv", "--out", log], "is the input")
    hard = tmp_path / "hard.log"
    os.link(log, hard)
    fails_at_once(["log", "export", log, "--format", "candump", "--out", hard], "is the input")
    cwd = os.getcwd()
    try:
        os.chdir(log.parent)
        fails_at_once(["log", "export", "log.mcap", "--format", "blf", "--out", f"../{log.parent.name}/log.mcap"],
                      "is the input")
    finally:
        os.chdir(cwd)
    # the default output (the log's name with the format's suffix) is the input, if the log is so named
    named = tmp_path / "x.csv"
    named.write_bytes(before)
    fails_at_once(["log", "export", named, "--format", "csv"], "is the input")
    assert log.read_bytes() == before and named.read_bytes() == before


def test_report_into_the_directory_of_its_input_under_an_output_name(log, tmp_path):
    victim = tmp_path / "report.json"
    victim.write_bytes(log.read_bytes())
    fails_at_once(["report", victim, "--out", tmp_path], "is the input")
    assert victim.read_bytes() == log.read_bytes()


def test_sweep_under_a_regular_file_fails_before_running(tmp_path):
    (tmp_path / "afile").write_text("x")
    # a grid that would take minutes: the check must come first
    line = fails_at_once(["sweep", "--rates", ",".join(str(50 + 10 * i) for i in range(200)), "--duration", "5",
                          "--out", tmp_path / "afile" / "sub"], "--out", "is not a directory")
    assert "afile" in line


@pytest.mark.parametrize("args, needle", [
    (["sim", "--duration", "0.1", "--out", "/proc/x"], "--out /proc/x"),
    (["log", "export", "{log}", "--format", "candump", "--out", "/proc/x.log"], "--out /proc/x.log"),
    (["log", "export", "{log}", "--format", "candump", "--out", "{tmp}/no/such/dir/x.log"], "does not exist"),
    (["report", "{log}", "--out", "/proc/rep"], "--out /proc/rep"),
    (["bus", "--channel", "/nonexistent/dir/x.sock", "--duration", "0.1"], "--channel /nonexistent/dir/x.sock"),
    (["bus", "--channel", "{tmp}/" + "s" * 120 + ".sock", "--duration", "0.1"], "longer than"),
    (["bus", "--channel", "pathcheck", "--duration", "0.1", "--stats", "/proc/x.json"], "--stats /proc/x.json"),
    (["master", "--out", "/proc/m", "--duration", "0.1"], "--out /proc/m"),
    (["up", "--out", "/proc/u", "--duration", "0.1"], "--out /proc/u"),
    (["paper", "--out", "/proc/p", "--rates", "100"], "--out /proc/p"),
    (["eds", "--out", "/proc/e"], "--out /proc/e"),
    (["init", "--urdf", "{log}", "--out", "{log}"], "is the input"),
])
def test_unwritable_outputs_fail_before_work(args, needle, log, tmp_path, bus_dir):
    args = [a.format(log=log, tmp=tmp_path) for a in args]
    needle = needle.format(tmp=tmp_path)
    fails_at_once(args, needle)


def test_the_bus_is_not_started_when_its_statistics_cannot_be_written(bus_dir):
    """`hil bus --stats` writes at the end of the run; checked first, the bus never opens."""
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "bus", "--channel", "st", "--duration", "30",
                           "--priority", "none", "--stats", "/proc/nope/stats.json"],
                          capture_output=True, text=True, timeout=20)
    assert proc.returncode == 2 and proc.stderr.strip().startswith("hil: error: --stats"), proc.stderr
    assert "Traceback" not in proc.stderr and not (bus_dir / "st.sock").exists()


def test_the_helper(tmp_path):
    (tmp_path / "f").write_text("x")
    assert check_dir(tmp_path / "new" / "deeper") == tmp_path / "new" / "deeper"
    assert not (tmp_path / "new").exists()  # checked, not made
    assert check_file(tmp_path / "f") == tmp_path / "f" and (tmp_path / "f").read_text() == "x"
    assert check_socket(tmp_path / "b.sock")
    for call, match in [(lambda: check_dir(tmp_path / "f"), "not a directory"),
                        (lambda: check_dir(tmp_path / "f" / "sub"), "is not a directory"),
                        (lambda: check_file(tmp_path / "f", inputs=[tmp_path / "f"]), "is the input"),
                        (lambda: check_dir(tmp_path, inputs=[tmp_path / "f"], files=["f"]), "is the input"),
                        (lambda: check_file(tmp_path / "missing" / "x"), "does not exist")]:
        with pytest.raises(OutputError, match=match):
            call()
    leftovers = [p.name for p in tmp_path.iterdir() if p.name.startswith(".hil-write-check")]
    assert leftovers == []


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes anywhere: permissions do not stop it")
def test_a_read_only_directory(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        with pytest.raises(OutputError, match="cannot create a file"):
            check_dir(ro / "out")
    finally:
        ro.chmod(0o700)
