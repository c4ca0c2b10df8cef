"""Scenarios: every parameter of a run, in one TOML file.

A scenario is named (``paper-sim``: a file shipped in ``hil/config/scenarios/``) or given as a path. Every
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

import hil.arm.models
from hil.core.faults import FaultError, parse_rule

SCENARIO_DIR = Path(__file__).parent / "scenarios"
MODEL_DIR = Path(hil.arm.models.__file__).parent  # the shipped URDF arms


class ScenarioError(ValueError):
    pass


def value(default=dataclasses.MISSING, *, doc: str, unit: str = "", min=None, max=None, min_open: bool = False,
          max_open: bool = False, choices: tuple = (), factory=None):
    """A scenario key: its default, meaning, unit and range (the one table `validate` checks and the
    docs' scenario reference shows). `min`/`max` bound a number, or every number of a list;
    `min_open`/`max_open` exclude the bound itself."""
    meta = {"doc": doc, "unit": unit, "min": min, "max": max, "min_open": min_open, "max_open": max_open,
            "choices": tuple(choices)}
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class ArmSection:
    urdf: str = value(doc="URDF file of the arm: a path relative to the scenario file, or a shipped model")
    q_seed: list[float] = value(doc="joint configuration the inverse kinematics of task.start starts from, "
                                    "one value per actuated joint (rad or m)")
    tool_frame: str = value("tool", doc="frame of the tool (its origin is the controlled point)")
    joints: list[str] = value(factory=list, doc="actuated joints, base to tool (default: every movable joint on "
                                                "the chain from the root to the tool frame)")
    locked: dict = value(factory=dict, doc="joints fixed at a value, JOINT = VALUE (grippers, fingers, joints "
                                           "the arm does not drive); other joints off the chain are fixed at 0")
    shoulder_frame: str = value("link1", doc="shoulder frame of the elbow angle phi (pose+elbow only)")
    elbow_frame: str = value("link4", doc="elbow frame of phi (pose+elbow only)")
    wrist_frame: str = value("link5", doc="wrist frame of phi (pose+elbow only)")
    orientation_reference_rpy: list[float] = value(factory=lambda: [0.0, 0.0, 0.0], unit="rad",
                                                   doc="roll, pitch, yaw of the orientation the Euler angles "
                                                       "alpha, beta, gamma are measured from")
    elbow_reference: list[float] = value(factory=lambda: [0.0, 0.0, 1.0],
                                         doc="direction (base frame) from which phi is measured")


@dataclass(frozen=True)
class JointsSection:
    node_ids: list[int] = value(doc="CANopen node id of each actuated joint, base to tool", min=1, max=126)
    acceleration: float = value(doc="acceleration of every joint toward its target velocity", unit="rad/s^2",
                                min=0, min_open=True, max=1e6)
    max_velocity: float = value(doc="velocity limit of every joint's firmware", unit="rad/s",
                                min=0, min_open=True, max=1e3)
    turnaround: float = value(doc="firmware time from a command received to its state frame queued", unit="s",
                              min=0, max=1.0)
    heartbeat_period: float = value(0.1, doc="period of the joints' heartbeats", unit="s", min=1e-3, max=60)
    watchdog_timeout: float = value(0.5, doc="a joint that hears nothing from the master this long ramps to zero",
                                    unit="s", min=0, min_open=True, max=60)
    respond: bool = value(True, doc="every command is answered by a state frame")
    position_limits: list[list[float]] = value(factory=list, unit="rad or m",
                                               doc="[lower, upper] of each joint (default: the URDF's limits)")
    over_velocity: str = value("reject", choices=("reject", "clamp"),
                               doc="a command above max_velocity: rejected with an EMCY, or clamped to it")


@dataclass(frozen=True)
class BusSection:
    bitrate: int = value(doc="bit rate of the bus", unit="bit/s", min=1_000, max=1_000_000)
    faults: list[str] = value(factory=list, doc='injected faults, "KIND:IDS:PROBABILITY[@START-END]" (hil/core/faults.py)')


@dataclass(frozen=True)
class SensorSection:
    rate: float = value(1000.0, doc="F/T samples per second on the sensor bus", unit="1/s", min=0, min_open=True,
                        max=20_000)
    noise: float = value(0.0, doc="standard deviation of the measured force", unit="N", min=0, max=1e4)
    heartbeat_period: float = value(0.1, doc="period of the sensor's heartbeat", unit="s", min=1e-3, max=60)


@dataclass(frozen=True)
class MasterSection:
    state: str = value("ideal", choices=("ideal", "frames"),
                       doc='"ideal": the master reads the plant truth (simulation only); "frames": only what '
                           "state frames tell it")
    a: float = value(5.0, doc="position gain of eq. 12", unit="1/s", min=0, max=1e4)
    kp: float = value(0.002, doc="proportional force gain of eq. 15", unit="(m/s)/N", min=0, max=10)
    ki: float = value(0.01, doc="integral force gain of eq. 15", unit="(m/s)/(N s)", min=0, max=100)
    integral_limit: float = value(50.0, doc="anti-windup bound of the force error integral", unit="N s",
                                  min=0, min_open=True, max=1e6)
    damping: float = value(0.01, doc="damping of the least-squares inverse where J is not square", min=0, max=10)
    null_gain: float = value(1.0, doc="pull of a redundant arm's null-space motion toward its start pose",
                             unit="1/s", min=0, max=1e3)
    heartbeat_period: float = value(0.1, doc="period of the master's heartbeat (the joints' watchdogs hear it)",
                                    unit="s", min=1e-3, max=60)
    heartbeat_timeout: float = value(0.35, doc="a joint silent this long stops the arm", unit="s",
                                     min=0, min_open=True, max=60)
    bringup_period: float = value(0.001, doc="time between bring-up and stop frames", unit="s",
                                  min=1e-5, max=1.0)
    enable_timeout: float = value(1.0, doc="every joint must reach operation enabled this long after NMT start",
                                  unit="s", min=0, min_open=True, max=3600)
    max_catch_up: float = value(0.005, doc="live: a slot due longer ago than this (a stall) is skipped",
                                unit="s", min=0, max=10)
    answer_timeout: float = value(0.002, doc="scheme F takes a command not answered by then for lost", unit="s",
                                  min=0, min_open=True, max=10)


@dataclass(frozen=True)
class WorldSection:
    surface_height: float = value(0.05, doc="height of the contact surface (base frame z)", unit="m",
                                  min=-1e3, max=1e3)
    step: float = value(0.001, doc="height of the surface's steps (eq. 16)", unit="m", min=0, max=1)
    omega: float = value(5.0, doc="angular frequency of the steps (eq. 16)", unit="rad/s", min=0, max=1e4)
    stiffness: float = value(10_000.0, doc="contact stiffness", unit="N/m", min=0, min_open=True, max=1e9)
    profile: str = value("steps", choices=("steps", "bump"),
                         doc='"steps" (eq. 16) or "bump" (a raised section between bump_start and bump_end)')
    bump_start: float = value(0.0, doc="start of the bump", unit="s", min=0, max=1e6)
    bump_end: float = value(0.0, doc="end of the bump", unit="s", min=0, max=1e6)


@dataclass(frozen=True)
class TaskSection:
    start: list[float] = value(doc="start pose p_d(0), one value per task coordinate (pose+elbow: x, y, z, "
                                   "alpha, beta, gamma, phi)")
    space: str = value("pose+elbow", choices=("pose+elbow", "pose", "position", "joint"),
                       doc="task coordinates: pose+elbow (7, the paper's), pose (6), position (3), joint (n)")
    duration: float = value(5.0, doc="task time of a run", unit="s", min=0, min_open=True, max=86_400)
    line_length: float = value(0.2, doc="length of the line along +y (joint space: every joint moves this much)",
                               unit="m", min=-100, max=100)
    line_time: float = value(5.0, doc="time the line takes", unit="s", min=0, min_open=True, max=86_400)
    osc_amplitude: float = value(0.005, doc="amplitude of the osc task's oscillation of gamma", unit="rad",
                                 min=0, max=10)
    osc_omega: float = value(20.0, doc="angular frequency of that oscillation", unit="rad/s", min=0, max=1e4)
    force_target: float = value(20.0, doc="contact force of the force task", unit="N", min=0, max=1e5)


@dataclass(frozen=True)
class StabilitySection:
    line: float = value(0.001, doc="RMSD at or below which a line run is stable", unit="m", min=0, min_open=True)
    osc: float = value(0.001, doc="the same for osc", unit="m", min=0, min_open=True)
    force: float = value(2.0, doc="the same for force", unit="N", min=0, min_open=True)
    settle: float = value(0.0, doc="> 0: stability is judged on the RMSD from this time on", unit="s", min=0)


@dataclass(frozen=True)
class Scenario:
    name: str = value(doc="name of the scenario (default: the file's name)")
    arm: ArmSection = value(doc="the arm: URDF, joints, frames")
    joints: JointsSection = value(doc="the emulated joint drives")
    arm_bus: BusSection = value(doc="[bus.arm]: the bus of the joints and the master")
    sensor_bus: BusSection = value(doc="[bus.sensor]: the bus of the F/T sensor")
    task: TaskSection = value(doc="the task and its space")
    seed: int = value(0, doc="seed of every random draw (sensor noise, fault draws)", min=0, max=2 ** 63 - 1)
    sensor: SensorSection = value(SensorSection(), doc="the F/T sensor emulator")
    master: MasterSection = value(MasterSection(), doc="the master's control law and protocol")
    world: WorldSection = value(WorldSection(), doc="the contact surface")
    stability: StabilitySection = value(StabilitySection(), doc="when a run counts as stable")
    protocol: dict = value(factory=dict, doc="role -> DBC message/signal names (hil/core/protocol.py ArmMapping)")
    sample_period: float = value(0.001, doc="period of the truth samples for the metrics", unit="s",
                                 min=1e-5, max=1.0)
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
        key = f"{where}.{name}" if where else FILE_KEYS.get(name, name)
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


FILE_KEYS = {"arm_bus": "bus.arm", "sensor_bus": "bus.sensor"}  # a section's name in the file


def _ranges(section, where: str, file: Path) -> None:
    """Every key of a section against its declared range and choices (see `value`)."""
    for f in dataclasses.fields(section):
        meta = f.metadata
        if not meta:
            continue
        key = f"{where}.{f.name}" if where else FILE_KEYS.get(f.name, f.name)
        v = getattr(section, f.name)
        if dataclasses.is_dataclass(v):
            _ranges(v, key, file)
            continue
        if meta["choices"] and v not in meta["choices"]:
            raise ScenarioError(f"{file}: {key}: must be one of {', '.join(map(repr, meta['choices']))}, got {v!r}")
        lo, hi = meta["min"], meta["max"]
        if lo is None and hi is None:
            continue
        numbers = v if isinstance(v, list) else [v]
        while numbers and isinstance(numbers[0], list):
            numbers = [x for row in numbers for x in row]
        for x in numbers:
            below = lo is not None and (x <= lo if meta["min_open"] else x < lo)
            above = hi is not None and (x >= hi if meta["max_open"] else x > hi)
            if below or above:
                low = "" if lo is None else f"{'>' if meta['min_open'] else '>='} {lo:g}"
                high = "" if hi is None else f"{'<' if meta['max_open'] else '<='} {hi:g}"
                unit = f" {meta['unit']}" if meta["unit"] else ""
                raise ScenarioError(f"{file}: {key}: {x!r} is out of range (must be {' and '.join(filter(None, (low, high)))}"
                                    f"{unit})")


MAX_SAMPLES = 20_000_000  # truth samples of one run (n floats each): about 1 GiB for 7 joints


def validate(s: Scenario, file: Path) -> None:
    """Range and cross-field checks of a loaded (or overridden) scenario; ScenarioError on the first.
    What needs the URDF or the DBC (the number of joints, frames, limits, signal ranges) is checked
    when the arm is built (hil.config.assemble.check_scenario)."""
    def need(cond: bool, key: str, what: str) -> None:
        if not cond:
            raise ScenarioError(f"{file}: {key}: {what}")

    _ranges(s, "", file)
    need(len(s.arm.orientation_reference_rpy) == 3, "arm.orientation_reference_rpy", "needs 3 angles")
    need(len(s.arm.elbow_reference) == 3, "arm.elbow_reference", "needs a 3-vector")
    need(any(s.arm.elbow_reference), "arm.elbow_reference", "must not be zero")
    for name, v in s.arm.locked.items():
        need(not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v), f"arm.locked.{name}",
             f"expected a finite number (rad or m), got {v!r}")
    ids = s.joints.node_ids
    need(1 <= len(ids) <= 32, "joints.node_ids", f"needs 1 to 32 node ids, got {len(ids)}")
    need(len(set(ids)) == len(ids), "joints.node_ids", "node ids must be distinct")
    for i, pair in enumerate(s.joints.position_limits):
        need(len(pair) == 2 and pair[0] < pair[1], f"joints.position_limits[{i}]", "needs [lower, upper], lower < upper")
    for key, bus in (("bus.arm", s.arm_bus), ("bus.sensor", s.sensor_bus)):
        for i, spec in enumerate(bus.faults):
            try:
                parse_rule(spec)
            except FaultError as exc:
                need(False, f"{key}.faults[{i}]", str(exc))
    for key, v in s.protocol.items():
        need(isinstance(v, str), f"protocol.{key}", f"expected a string, got {v!r}")
    m, j = s.master, s.joints
    need(m.heartbeat_timeout > j.heartbeat_period, "master.heartbeat_timeout",
         f"must be longer than joints.heartbeat_period ({j.heartbeat_period:g} s), or every joint is lost")
    need(j.watchdog_timeout > m.heartbeat_period, "joints.watchdog_timeout",
         f"must be longer than master.heartbeat_period ({m.heartbeat_period:g} s), or the joints stop between "
         "the master's heartbeats")
    need(s.world.profile != "bump" or s.world.bump_end > s.world.bump_start, "world.bump_end",
         "must be after world.bump_start")
    need(s.stability.settle < s.task.duration, "stability.settle", "must be before the end of the task")
    need(s.task.duration / s.sample_period <= MAX_SAMPLES, "sample_period",
         f"{s.task.duration / s.sample_period:.3g} samples of task.duration: at most {MAX_SAMPLES:.0e} "
         "(make it longer, or the task shorter)")
