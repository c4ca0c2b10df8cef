"""Bad scenario and DBC input: one error naming the file and the key, before any work starts."""

import ast
import math
import string
from pathlib import Path

import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.cli import main
from hil.config import scenario
from hil.config.assemble import RateError, check_scenario
from hil.config.scenario import ScenarioError, tomllib
from hil.sim.run import simulate

ROOT = Path(__file__).parents[1]
SHIPPED = scenario.resolve("paper-sim").read_text()
DBC = (ROOT / "dbc" / "arm.dbc").read_text()


def load_with(tmp_path, old, new, dbc=None, protocol=""):
    """paper-sim with one edit (and a DBC of our own beside it, a [protocol] table); checked as every
    command checks it."""
    assert old in SHIPPED, old
    text = SHIPPED.replace(old, new, 1)
    if dbc is not None:
        (tmp_path / "mine.dbc").write_text(dbc)
        protocol += '\ndbc = "mine.dbc"'
    if protocol:
        text += f"\n[protocol]\n{protocol}\n"
    path = tmp_path / "s.toml"
    path.write_text(text)
    s = scenario.load(path)
    check_scenario(s)
    return s


@pytest.mark.parametrize("old, new, text", [
    ("seed = 0", "seed = -5", "seed: -5 is out of range (must be >= 0"),
    ("heartbeat_period = 0.1", "heartbeat_period = 0", "joints.heartbeat_period: 0.0 is out of range"),
    ("heartbeat_period = 0.1", "heartbeat_period = -1", "joints.heartbeat_period: -1.0 is out of range"),
    ("bringup_period = 0.0005", "bringup_period = -1", "master.bringup_period: -1.0 is out of range"),
    ("rate = 1000.0", "rate = 1e9", "sensor.rate: 1000000000.0 is out of range"),
    ("rate = 1000.0", "rate = 15000.0", "sensor.rate: 15000 force frames/s need"),
    ("sample_period = 0.001", "sample_period = 1e-9", "sample_period: 1e-09 is out of range"),
    ("watchdog_timeout = 0.5", "watchdog_timeout = 0", "joints.watchdog_timeout: 0.0 is out of range"),
    ("watchdog_timeout = 0.5", "watchdog_timeout = 0.05", "joints.watchdog_timeout: must be longer than"),
    ("heartbeat_timeout = 0.35", "heartbeat_timeout = 0", "master.heartbeat_timeout: 0.0 is out of range"),
    ("heartbeat_timeout = 0.35", "heartbeat_timeout = 0.05", "master.heartbeat_timeout: must be longer"),
    ("noise = 0.0", "noise = -1.0", "sensor.noise: -1.0 is out of range"),
    ("stiffness = 10000.0", "stiffness = 1e300", "world.stiffness: 1e+300 is out of range"),
    ("max_velocity = 2.0", "max_velocity = 1e4", "joints.max_velocity: 10000.0 is out of range"),
    ("max_velocity = 2.0", "max_velocity = 100", "joints.max_velocity: 100 is more than the DBC"),
    ("max_velocity = 2.0", "max_velocity = 5", "joints.max_velocity: 5 is more than the DBC's command signal"),
    ("node_ids = [1, 2, 3, 4, 5, 6, 7]", "node_ids = [1, 2, 3, 4, 5, 6, 6]", "node ids must be distinct"),
    ("node_ids = [1, 2, 3, 4, 5, 6, 7]", "node_ids = [1, 2, 3, 4, 5, 6, 127]", "joints.node_ids: 127 is out of range"),
    ('state = "ideal"', 'state = "psychic"', "master.state: must be one of 'ideal', 'frames'"),
    ("settle = 0.0", "settle = 9.0", "stability.settle: must be before the end"),
])
def test_bad_values_are_refused_before_the_run(tmp_path, old, new, text):
    with pytest.raises(ScenarioError) as err:
        load_with(tmp_path, old, new)
    assert text in str(err.value) and str(tmp_path / "s.toml") in str(err.value)


@pytest.mark.parametrize("dbc, text", [
    (DBC.replace("TargetVelocity : 16|32@1- (1e-06,0) [-3.2|3.2]", "TargetVelocity : 16|8@1- (0.01,0) [-1.28|1.27]"),
     "joints.max_velocity: 2 is more than the DBC's command signal"),
    (DBC.replace("BO_ 1793 HB_J1: 1 Joint1", "BO_ 1793 HB_J1: 64 Joint1"), "has 64 data bytes"),
    (DBC.replace("BO_ 514 RPDO1_J2: 6 Master", "BO_ 513 RPDO1_J2: 6 Master"), "have the same identifier 0x201"),
])
def test_bad_dbc_files_are_refused(tmp_path, dbc, text):
    assert dbc != DBC
    with pytest.raises(ScenarioError, match="protocol|joints.max_velocity") as err:
        load_with(tmp_path, "seed = 0", "seed = 0", dbc=dbc)
    assert text in str(err.value)


def test_bad_protocol_mappings_are_refused(tmp_path):
    with pytest.raises(ScenarioError, match=r"protocol.dbc: expected a string, got 5"):
        load_with(tmp_path, "seed = 0", "seed = 0", protocol="dbc = 5")
    with pytest.raises(ScenarioError, match=r"the only placeholder is \{id\}"):
        load_with(tmp_path, "seed = 0", "seed = 0", protocol='command_message = "RPDO1_J{idx}"')
    with pytest.raises(ScenarioError, match="serves two roles"):
        load_with(tmp_path, "seed = 0", "seed = 0", protocol='command_message = "RPDO1_J1"')


def test_cli_gives_one_line_and_exit_2(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(SHIPPED.replace("seed = 0", "seed = -5", 1))
    for args in (["sim"], ["show"], ["sweep", "--rates", "100", "--out", str(tmp_path / "o")]):
        result = CliRunner().invoke(main, [*args, "--scenario", str(path)])
        assert result.exit_code == 2 and result.output.startswith("hil: error: "), result.output
        assert result.output.count("\n") == 1 and "seed: -5" in result.output
    assert not (tmp_path / "o").exists()


def test_tomllib_is_imported_only_where_python_3_10_has_tomli():
    """pyproject promises Python 3.10, which has no tomllib: one guarded import, in hil/config/scenario.py."""
    for path in [*ROOT.glob("hil/**/*.py"), *ROOT.glob("master/*.py"), *ROOT.glob("firmware_emu/*.py")]:
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import) and any(a.name == "tomllib" for a in node.names):
                assert path.name == "scenario.py" and isinstance(tree.body, list), path
                guarded = [n for n in tree.body if isinstance(n, ast.If) and "version_info" in ast.unparse(n.test)]
                assert guarded and any(node in ast.walk(g) for g in guarded), path


# -- fuzz: every key of the scenario, random values and types ----------------------------------

def _keys(table, prefix=()):
    for key, value in table.items():
        if isinstance(value, dict):
            yield from _keys(value, (*prefix, key))
        else:
            yield (*prefix, key)


KEYS = sorted(_keys(tomllib.loads(SHIPPED)))
toml_scalars = st.one_of(
    st.integers(min_value=-(2 ** 63), max_value=2 ** 63 - 1), st.floats(allow_nan=True, allow_infinity=True),
    st.booleans(), st.text(alphabet=string.ascii_letters + "{}_ ./", max_size=12),
    st.sampled_from([0, 1, -1, 1e-12, 1e12, 0.0, 1e300, -1e-300]))
toml_values = st.one_of(toml_scalars, st.lists(toml_scalars, max_size=9),
                        st.lists(st.lists(st.floats(-10, 10), max_size=3), max_size=3),
                        st.dictionaries(st.sampled_from(["a", "dbc", "x"]), toml_scalars, max_size=2))


def _set(table, key, value):
    for part in key[:-1]:
        table = table[part]
    table[key[-1]] = value


def _toml(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf") if math.isinf(value) else repr(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return "{" + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + "}"


def _dump(table, prefix="") -> str:
    plain = "".join(f"{k} = {_toml(v)}\n" for k, v in table.items() if not isinstance(v, dict))
    subs = "".join(f"\n[{prefix}{k}]\n" + _dump(v, f"{prefix}{k}.") for k, v in table.items() if isinstance(v, dict))
    return plain + subs


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(key=st.sampled_from(KEYS), value=toml_values)
def test_fuzz_any_value_of_any_key_is_an_error_or_a_run(tmp_path, key, value):
    data = tomllib.loads(SHIPPED)
    _set(data, key, value)
    data["arm"]["urdf"] = str(ROOT / "hil" / "arm" / "models" / "paper_arm7.urdf") if key != ("arm", "urdf") else value
    path = tmp_path / "fuzz.toml"
    path.write_text(_dump(data))
    try:
        s = scenario.load(path)
        check_scenario(s)
        simulate(s, "force", "E", 300, duration=0.02)
    except (ScenarioError, RateError) as exc:
        assert str(path) in str(exc) or "msg/s" in str(exc), exc


def test_the_command_line_gives_click_usage_errors_as_one_line_too():
    """An unknown option or a value click refuses: one `hil: error:` line, exit 2 (the console entry)."""
    import subprocess
    import sys

    for args, text in ((["sim", "--rate", "abc"], "Invalid value for '--rate'"),
                       (["sim", "--no-such-option"], "No such option '--no-such-option'"),
                       (["init", "--urdf", "/nonexistent.urdf", "--out", "x.toml"], "no file /nonexistent.urdf"),
                       (["sim", "--rate", "-5"], "--rate: a rate must be > 0 msg/s, got -5"),
                       (["sweep", "--rates", "-5,100", "--out", "x"], "--rates: a rate must be > 0 msg/s, got -5"),
                       (["sweep", "--rates", "abc", "--out", "x"], "Invalid value for --rates: not a comma-separated"),
                       (["sweep", "--schemes", "", "--rates", "100", "--out", "x"], "Invalid value for --schemes: empty list")):
        done = subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True, timeout=60)
        assert done.returncode == 2, done.stderr
        assert done.stderr.startswith("hil: error: ") and text in done.stderr and done.stderr.count("\n") == 1, \
            done.stderr
