"""The documentation: the site builds with warnings as errors, the README's links resolve, and the
layering stated as import-linter contracts in pyproject.toml holds."""

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
BUILD_TIMEOUT = 300  # s; the build takes seconds


@pytest.mark.docs
@pytest.mark.slow
def test_the_site_builds_with_warnings_as_errors(tmp_path):
    pytest.importorskip("sphinx", reason="the docs extra is not installed (pip install -e '.[test]' installs it)")
    result = subprocess.run(
        [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html", "-d", str(tmp_path / "doctrees"),
         str(ROOT / "docs"), str(tmp_path / "html")],
        capture_output=True, text=True, timeout=BUILD_TIMEOUT, cwd=ROOT)
    assert result.returncode == 0, result.stdout + result.stderr
    html = tmp_path / "html"
    cli = (html / "cli.html").read_text(encoding="utf-8")
    assert ".. option::" not in cli and ".. click::" not in cli, "the CLI reference was not rendered"
    for command in ("hil-up", "hil-sim", "hil-replay", "hil-log-export"):
        assert f'id="{command}"' in cli, f"the CLI reference lacks {command}"
    assert cli.count('<dl class="std option">') > 20, "the CLI reference lacks the commands' options"
    assert "--scheme" in cli and "--fault" in cli
    scenario = (html / "scenario-reference.html").read_text(encoding="utf-8")
    for key in ("bus.arm", "node_ids", "max_catch_up", "settle"):
        assert key in scenario, f"the scenario reference lacks {key!r}"


def test_the_readme_is_short_and_its_links_resolve():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    lines = text.splitlines()
    assert len(lines) <= 250
    assert "```" in "\n".join(lines[:40]), "the set-up commands belong in a code block at the top"
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue
        path = target.split("#")[0]
        assert (ROOT / path).exists(), f"README links to {target}, which does not exist"


def test_the_import_contracts_hold():
    lint_imports = shutil.which("lint-imports", path=str(Path(sys.executable).parent)) or shutil.which("lint-imports")
    if lint_imports is None:
        pytest.skip("import-linter is not installed (pip install -e '.[test]' installs it)")
    result = subprocess.run([lint_imports, "--no-cache"],  # reads the contracts from pyproject.toml in cwd
                            capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert result.returncode == 0, result.stdout + result.stderr
    assert " broken" in result.stdout and "0 broken" in result.stdout


def _reference():
    sys.path.insert(0, str(ROOT / "docs" / "_ext"))
    try:
        import scenario_reference
    finally:
        sys.path.pop(0)
    return scenario_reference


def test_the_scenario_reference_lists_every_key_of_the_schema():
    """Every field of hil.config.scenario's dataclasses, followed from Scenario, is a row of the reference."""
    import dataclasses
    import typing

    from hil.config import scenario

    text = _reference().reference_markdown()
    pending = [scenario.Scenario]
    while pending:
        cls = pending.pop()
        for f in dataclasses.fields(cls):
            hint = typing.get_type_hints(cls)[f.name]
            if dataclasses.is_dataclass(hint):
                pending.append(hint)
            elif f.name != "path":
                assert f"| `{f.name}` |" in text, f"{cls.__name__}.{f.name} is missing from the scenario reference"
    assert "`[bus.arm]`" in text and "`[master]`" in text


def test_the_scenario_reference_reads_metadata_ranges_and_arrays_of_tables(tmp_path, monkeypatch):
    """The generator copes with the schema growing: field metadata, a table of ranges, arrays of tables."""
    (tmp_path / "toy_scenario.py").write_text('''
from dataclasses import dataclass, field
RANGES = {"joint.acceleration": (0.1, 100.0)}

@dataclass
class Joint:
    acceleration: float = field(default=20.0, metadata={"doc": "rad/s^2, the drive's ramp"})
    name: str = "j"  # the joint's name in the URDF
    mode: str = field(default="a", metadata={"doc": "the mode", "unit": "", "choices": ("a", "b")})
    rate: float = field(default=1.0, metadata={"doc": "how often", "unit": "1/s", "min": 0, "min_open": True,
                                               "max": 10})

@dataclass
class Toy:
    joint: list[Joint]
    seed: int = 0
''')
    monkeypatch.syspath_prepend(str(tmp_path))
    text = _reference().reference_markdown("toy_scenario", "Toy")
    assert "`[[joint]]`" in text
    assert "| `acceleration` | float | `20.0` |  | rad/s^2, the drive's ramp | 0.1 .. 100.0 |" in text
    assert "| `name` | str | `\"j\"` |  | the joint's name in the URDF |  |" in text
    assert "| `mode` | str | `\"a\"` |  | the mode | one of `\"a\"`, `\"b\"` |" in text
    assert "| `rate` | float | `1.0` | 1/s | how often | > 0 and <= 10 |" in text
