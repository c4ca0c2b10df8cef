"""Scenarios: every parameter of a run, in one TOML file.

A scenario is named (``paper-sim``: a file shipped in ``hil/scenarios/``) or given as a path. Every
table and key is checked against the dataclasses below: an unknown key, a missing required key or
a value of the wrong type is a `ScenarioError` naming the file and the key.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import typing
from dataclasses import dataclass, field
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from hil.faults import FaultError, parse_rule

SCENARIO_DIR = Path(__file__).parent / "scenarios"
MODEL_DIR = Path(__file__).parent / "models"


class ScenarioError(ValueError):
    pass


@dataclass(frozen=True)
class ArmSection:
    urdf: str
    q_seed: list[float]
    tool_frame: str = "tool"
    shoulder_frame: str = "link1"
    elbow_frame: str = "link4"
    wrist_frame: str = "link5"
    orientation_reference_rpy: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    elbow_reference: list[float] = field(default_factory=lambda: [0.0, 0.0, 1.0])


@dataclass(frozen=True)
class JointsSection:
    node_ids: list[int]
    acceleration: float  # rad/s^2
    max_velocity: float  # rad/s
    turnaround: float  # s
    heartbeat_period: float = 0.1
    watchdog_timeout: float = 0.5
    respond: bool = True


@dataclass(frozen=True)
class BusSection:
    bitrate: int
    faults: list[str] = field(default_factory=list)  # injected faults, hil.faults: "KIND:IDS:PROBABILITY"


@dataclass(frozen=True)
class SensorSection:
    rate: float = 1000.0
    noise: float = 0.0
    heartbeat_period: float = 0.1


@dataclass(frozen=True)
class MasterSection:
    state: str = "ideal"  # "ideal" (reads the plant truth, simulation only) or "frames"
    a: float = 5.0
    kp: float = 0.002
    ki: float = 0.01
    integral_limit: float = 50.0
    heartbeat_period: float = 0.1
    heartbeat_timeout: float = 0.35
    bringup_period: float = 0.001
    max_catch_up: float = 0.005  # s: live, a slot due longer ago than this is skipped (after a stall)
    answer_timeout: float = 0.002  # s: scheme F takes a command not answered by then for lost


@dataclass(frozen=True)
class WorldSection:
    surface_height: float = 0.05
    step: float = 0.001
    omega: float = 5.0
    stiffness: float = 10_000.0
    profile: str = "steps"  # "steps" (eq. 16) or "bump" (a raised section between bump_start and bump_end)
    bump_start: float = 0.0
    bump_end: float = 0.0


@dataclass(frozen=True)
class TaskSection:
    start: list[float]
    duration: float = 5.0
    line_length: float = 0.2
    line_time: float = 5.0
    osc_amplitude: float = 0.005
    osc_omega: float = 20.0
    force_target: float = 20.0


@dataclass(frozen=True)
class StabilitySection:
    line: float = 0.001
    osc: float = 0.001
    force: float = 2.0
    settle: float = 0.0  # s: > 0 judges stability on the RMSD from this time on (rmsd_settled)


@dataclass(frozen=True)
class Scenario:
    name: str
    arm: ArmSection
    joints: JointsSection
    arm_bus: BusSection
    sensor_bus: BusSection
    task: TaskSection
    seed: int = 0
    sensor: SensorSection = SensorSection()
    master: MasterSection = MasterSection()
    world: WorldSection = WorldSection()
    stability: StabilitySection = StabilitySection()
    protocol: dict = field(default_factory=dict)
    sample_period: float = 0.001
    path: Path | None = None

    def urdf_path(self) -> Path:
        given = Path(self.arm.urdf)
        for candidate in ([given] if given.is_absolute() else
                          [self.path.parent / given if self.path else given, MODEL_DIR / given]):
            if candidate.is_file():
                return candidate
        raise ScenarioError(f"{self.path}: arm.urdf: no file {self.arm.urdf!r}")


def check_type(value, annotation, where: str, file: Path):
    origin = typing.get_origin(annotation)
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ScenarioError(f"{file}: {where}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ScenarioError(f"{file}: {where}: expected a finite number, got {value!r}")
        return float(value)
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{file}: {where}: expected an integer, got {value!r}")
        return value
    if annotation is bool:
        if not isinstance(value, bool):
            raise ScenarioError(f"{file}: {where}: expected true or false, got {value!r}")
        return value
    if annotation is str:
        if not isinstance(value, str):
            raise ScenarioError(f"{file}: {where}: expected a string, got {value!r}")
        return value
    if origin is list:
        if not isinstance(value, list):
            raise ScenarioError(f"{file}: {where}: expected a list, got {value!r}")
        (item,) = typing.get_args(annotation)
        return [check_type(v, item, f"{where}[{i}]", file) for i, v in enumerate(value)]
    if annotation is dict:
        if not isinstance(value, dict):
            raise ScenarioError(f"{file}: {where}: expected a table, got {value!r}")
        return value
    raise TypeError(annotation)  # pragma: no cover


def _build(cls, table, where: str, file: Path):
    if not isinstance(table, dict):
        raise ScenarioError(f"{file}: {where}: expected a table")
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in dataclasses.fields(cls) if f.name != "path"}
    for key in table:
        if key not in known:
            raise ScenarioError(f"{file}: {where + '.' if where else ''}{key}: unknown key")
    values = {}
    for name, f in known.items():
        key = f"{where + '.' if where else ''}{name}"
        if name not in table:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ScenarioError(f"{file}: {key}: missing")
            continue
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            values[name] = _build(hint, table[name], key, file)
        else:
            values[name] = check_type(table[name], hint, key, file)
    return cls(**values)


def resolve(name_or_path: str | Path) -> Path:
    candidate = Path(name_or_path)
    if candidate.suffix == ".toml" or candidate.exists() or "/" in str(name_or_path):
        return candidate
    return SCENARIO_DIR / f"{name_or_path}.toml"


def available() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def load(name_or_path: str | Path) -> Scenario:
    """Load and validate a scenario by name or path."""
    file = resolve(name_or_path)
    if not file.is_file():
        raise ScenarioError(f"{file}: scenario not found (shipped scenarios: {', '.join(available())})")
    try:
        data = tomllib.loads(file.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{file}: not valid TOML: {exc}") from exc
    bus = data.pop("bus", None)
    if not isinstance(bus, dict):
        raise ScenarioError(f"{file}: bus: missing (needs [bus.arm] and [bus.sensor])")
    for key in bus:
        if key not in ("arm", "sensor"):
            raise ScenarioError(f"{file}: bus.{key}: unknown bus (expected arm, sensor)")
    for key in ("arm", "sensor"):
        if key not in bus:
            raise ScenarioError(f"{file}: bus.{key}: missing")
        data[f"{key}_bus"] = bus[key]
    data.setdefault("name", file.stem)
    scenario = _build(Scenario, data, "", file)
    scenario = dataclasses.replace(scenario, path=file)
    validate(scenario, file)
    return scenario


def validate(s: Scenario, file: Path) -> None:
    """Cross-field and range checks of a loaded (or overridden) scenario; ScenarioError on the first."""
    def need(cond: bool, key: str, what: str) -> None:
        if not cond:
            raise ScenarioError(f"{file}: {key}: {what}")

    need(len(s.arm.q_seed) == 7, "arm.q_seed", "needs 7 joint angles")
    need(len(s.arm.orientation_reference_rpy) == 3, "arm.orientation_reference_rpy", "needs 3 angles")
    need(len(s.arm.elbow_reference) == 3, "arm.elbow_reference", "needs a 3-vector")
    need(len(s.joints.node_ids) == 7, "joints.node_ids", "needs 7 node ids")
    need(len(set(s.joints.node_ids)) == 7 and all(1 <= i <= 127 for i in s.joints.node_ids),
         "joints.node_ids", "must be 7 distinct CANopen node ids in 1..127")
    need(s.joints.acceleration > 0, "joints.acceleration", "must be > 0")
    need(s.joints.max_velocity > 0, "joints.max_velocity", "must be > 0")
    need(s.joints.turnaround >= 0, "joints.turnaround", "must be >= 0")
    for key, bus in (("bus.arm", s.arm_bus), ("bus.sensor", s.sensor_bus)):
        need(1_000 <= bus.bitrate <= 1_000_000, f"{key}.bitrate", "classical CAN runs at 1 kbit/s .. 1 Mbit/s")
        for i, spec in enumerate(bus.faults):
            try:
                parse_rule(spec)
            except FaultError as exc:
                need(False, f"{key}.faults[{i}]", str(exc))
    need(s.sensor.rate > 0, "sensor.rate", "must be > 0")
    need(s.master.state in ("ideal", "frames"), "master.state", 'must be "ideal" or "frames"')
    need(s.master.max_catch_up >= 0, "master.max_catch_up", "must be >= 0")
    need(s.master.answer_timeout > 0, "master.answer_timeout", "must be > 0")
    need(len(s.task.start) == 7, "task.start", "needs 7 task coordinates (x, y, z, alpha, beta, gamma, phi)")
    need(s.task.duration > 0, "task.duration", "must be > 0")
    need(s.task.line_time > 0, "task.line_time", "must be > 0")
    need(s.world.stiffness > 0, "world.stiffness", "must be > 0")
    need(s.world.profile in ("steps", "bump"), "world.profile", 'must be "steps" or "bump"')
    need(s.world.profile != "bump" or s.world.bump_end > s.world.bump_start, "world.bump_end",
         "must be after world.bump_start")
    need(s.sample_period > 0, "sample_period", "must be > 0")
