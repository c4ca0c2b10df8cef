import json
import subprocess
import sys

import pytest
from click.testing import CliRunner

from hil.cli import main
from hil.config import scenario
from hil.config.assemble import check_scenario
from hil.config.scenario import ScenarioError


def shipped_text(name="paper-sim"):
    return scenario.resolve(name).read_text()


def write(tmp_path, text, name="s.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_shipped_scenarios_load():
    assert {"paper-sim", "paper-robot"} <= set(scenario.available())
    sim = scenario.load("paper-sim")
    assert sim.arm_bus.bitrate == 1_000_000 and sim.master.state == "ideal"
    robot = scenario.load("paper-robot")
    assert robot.arm_bus.bitrate == 500_000 and robot.master.state == "frames"
    assert (robot.master.a, robot.master.kp, robot.master.ki, robot.task.force_target) == (1.0, 0.03, 0.01, 5.0)
    assert robot.world.stiffness == 1730.0


def test_scenario_by_path(tmp_path):
    path = write(tmp_path, shipped_text().replace('name = "paper-sim"', 'name = "mine"'))
    assert scenario.load(str(path)).name == "mine"


@pytest.mark.parametrize("edit, key", [
    (("acceleration = 20.0", "acceleration = 20.0\nacceleraton = 3"), "joints.acceleraton: unknown key"),
    (("acceleration = 20.0", 'acceleration = "fast"'), "joints.acceleration: expected a number"),
    (("max_velocity = 2.0", "# max_velocity = 2.0"), "joints.max_velocity: missing"),
    (("bitrate = 1000000", "bitrate = 5000000"), "bus.arm.bitrate"),
    (('state = "ideal"', 'state = "psychic"'), "master.state"),
    (("node_ids = [1, 2, 3, 4, 5, 6, 7]", "node_ids = [1, 2, 3]"), "joints.node_ids"),
    (("respond = true", "respond = 1"), "joints.respond: expected true or false"),
])
def test_bad_values_name_file_and_key(tmp_path, edit, key):
    text = shipped_text()
    assert edit[0] in text
    path = write(tmp_path, text.replace(edit[0], edit[1], 1))
    with pytest.raises(ScenarioError) as err:
        check_scenario(scenario.load(path))  # what every command checks before it starts
    assert str(path) in str(err.value) and key in str(err.value)


def test_not_toml_and_missing_file(tmp_path):
    with pytest.raises(ScenarioError, match="not valid TOML"):
        scenario.load(write(tmp_path, "[arm\nurdf = 3"))
    with pytest.raises(ScenarioError, match="scenario not found"):
        scenario.load("no-such-scenario")


def test_cli_bad_scenario_exits_2_with_one_clear_line(tmp_path):
    path = write(tmp_path, shipped_text().replace("[joints]", "[joints]\nspeed = 1"))
    result = CliRunner().invoke(main, ["sim", "--scenario", str(path), "--duration", "0.1"])
    assert result.exit_code == 2
    assert "joints.speed: unknown key" in result.output and str(path) in result.output
    assert "Traceback" not in result.output


def test_cli_rate_the_bus_cannot_carry():
    result = CliRunner().invoke(main, ["sim", "--rate", "5000", "--duration", "0.1"])
    assert result.exit_code == 2
    assert "more than the arm bus carries" in result.output


def test_cli_sim_writes_metrics_and_is_byte_identical(tmp_path):
    args = ["sim", "--scenario", "paper-sim", "--task", "force", "--scheme", "C", "--rate", "400",
            "--duration", "0.4"]
    for out in ("a", "b"):
        result = CliRunner().invoke(main, args + ["--out", str(tmp_path / out)])
        assert result.exit_code == 0, result.output
    metrics = json.loads((tmp_path / "a" / "metrics.json").read_text())
    for key in ("task", "scheme", "rate", "rmsd", "unit", "stable", "bus_load", "commands_per_joint"):
        assert key in metrics
    assert metrics["unit"] == "N" and isinstance(metrics["stable"], bool)
    assert len(metrics["commands_per_joint"]) == 7 and 0 < metrics["bus_load"] < 1
    for name in ("metrics.json", "timeseries.csv", "choices.csv"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()


def test_console_script_runs():
    result = subprocess.run([sys.executable, "-m", "hil.cli", "scenarios"], capture_output=True, text=True,
                            check=True)
    assert "paper-sim" in result.stdout


def test_cli_set_overrides_are_checked():
    ok = CliRunner().invoke(main, ["sim", "--set", "master.kp=0.004", "--set", "joints.acceleration=30",
                                   "--duration", "0.2"])
    assert ok.exit_code == 0, ok.output
    for bad, text in (("master.kpp=1", "--set master.kpp: unknown key"),
                      ("master.kp=\"x\"", "--set master.kp: expected a number"),
                      ("nosuch.kp=1", "no section"),
                      ("master.max_catch_up=-1",
                       "master.max_catch_up: -1.0 is out of range (must be >= 0 and <= 10 s) (with --set master.max_catch_up)"),
                      ("joints.acceleration=0", "joints.acceleration: 0.0 is out of range (must be > 0")):
        result = CliRunner().invoke(main, ["sim", "--set", bad, "--duration", "0.2"])
        assert result.exit_code == 2 and text in result.output, result.output


@pytest.mark.parametrize("args", [["sim", "--duration", "0"], ["sim", "--duration", "nan"], ["sim", "--duration", "inf"],
                                  ["sweep", "--duration", "-1"], ["up", "--duration", "-1"],
                                  ["up", "--startup", "-0.5"], ["up", "--startup", "nan"],
                                  ["master", "--duration", "0"], ["bus", "--duration", "0"],
                                  ["replay", "--speed", "0", "x.mcap"], ["replay", "--speed", "nan", "x.mcap"],
                                  ["replay", "--loop", "0", "x.mcap"], ["bus", "--bitrate", "0"],
                                  ["master", "--bitrate", "2000000"], ["joint", "--id", "0"],
                                  ["sweep", "--jobs", "-2", "--out", "x"], ["master", "--boot-timeout", "0"]])
def test_cli_out_of_range_numbers_are_refused(args):
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 2 and "Invalid value for '--" in result.output, result.output
    assert "Traceback" not in result.output


def test_cli_show_prints_the_scenario_as_run():
    result = CliRunner().invoke(main, ["show", "--scenario", "paper-robot", "--set", "joints.turnaround=0.0005",
                                       "--set", 'arm_bus.faults=["error:*:0.1"]'])
    assert result.exit_code == 0, result.output
    shown = json.loads(result.output)
    assert shown["joints"]["turnaround"] == 0.0005 and shown["arm_bus"]["faults"] == ["error:*:0.1"]
    missing = CliRunner().invoke(main, ["show", "--scenario", "no-such-scenario"])
    assert missing.exit_code == 2 and "scenario not found" in missing.output and "Traceback" not in missing.output
