"""`hil init`: a scenario for the user's own arm, from its URDF, that runs without edits.

It reads the URDF, takes the chain from the root to the tool frame (the chain's last link unless
named), locks the joints the user names (grippers), picks the task space from the number of joints,
and searches a start pose:

- inside every joint's limits with a margin (`LIMIT_MARGIN` of each joint's range, on the whole line);
- away from singularities: the candidate whose worst inverse condition number of J along the whole
  line task (the start, and points along the 0.2 m line, solved by inverse kinematics from the
  previous one) is largest;
- where an arm on a table works: the tool above the base (z > `MIN_HEIGHT`) and away from the base's
  axis (`MIN_RADIUS`), where any candidate is (a small arm may have none: then anywhere);
- deterministic: candidates are drawn from a fixed seed.

The orientation reference is the tool's orientation at the start pose, so the Euler angles start at
0, far from their singularity and from the +-pi wrap. The surface of the force task is placed so that
the tool presses into it with the target force at the start. Beside the scenario it writes the DBC of
the arm bus for the arm's n joints (the project's CANopen layout, node ids 1..n).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dbc.generate import arm_dbc, velocity_range
from hil.arm.kinematics import (
    SPACES,
    ArmModel,
    KinematicsError,
    condition_number,
    default_tool_frame,
    manipulability,
    read_urdf,
)

LIMIT_MARGIN = 0.1  # of each bounded joint's range, kept free at both ends along the whole line
CANDIDATES = 4000  # random joint configurations scored for the start pose
REFINED = 60  # best candidates whose whole line is checked
LINE_POINTS = 9  # poses along the line solved and checked per refined candidate
SEED = 12345
MIN_HEIGHT = 0.05  # m above the base frame's origin
MIN_RADIUS = 0.15  # m from the base's z axis
DEFAULT_VELOCITY = 2.0  # rad/s, where the URDF gives no velocity limit
SIM_DEFAULTS = {"acceleration": 20.0, "turnaround": 0.0001, "stiffness": 10_000.0, "force_target": 20.0,
                "line_length": 0.2, "joint_line_length": 0.2}


class InitError(ValueError):
    """A URDF or option `hil init` cannot make a scenario from (the CLI prints it, exit 2)."""


@dataclass
class StartPose:
    q: np.ndarray
    p: np.ndarray  # task coordinates at q (angles relative to the orientation reference)
    manipulability: float
    condition_number: float  # at the start
    worst_condition_number: float  # along the whole line
    reference_rpy: tuple[float, float, float]


def default_space(n: int) -> str:
    """pose for 6 or more joints (a redundant arm holds its extra motion near the start pose),
    position for 3 to 5, joint for 1 or 2."""
    return "pose" if n >= 6 else "position" if n >= 3 else "joint"


def _search_box(arm: ArmModel) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = arm.lower.copy(), arm.upper.copy()
    span = np.pi * np.where(arm.prismatic, 0.0, 1.0) + np.where(arm.prismatic, 1.0, 0.0)
    lo = np.where(np.isfinite(lo), lo, -span)
    hi = np.where(np.isfinite(hi), hi, span)
    lo, hi = np.maximum(lo, -np.pi - 1e-9), np.minimum(hi, np.pi + 1e-9)  # one turn is enough to search
    margin = LIMIT_MARGIN * (hi - lo)
    return lo + margin, hi - margin


def _inside(arm: ArmModel, q: np.ndarray) -> bool:
    lo, hi = arm.lower, arm.upper
    margin = np.where(np.isfinite(hi - lo), LIMIT_MARGIN * (hi - lo), 0.0)
    return bool(np.all(q >= lo + margin - 1e-12) and np.all(q <= hi - margin + 1e-12))


def _line_targets(arm: ArmModel, p0: np.ndarray, length: float) -> list[np.ndarray]:
    out = []
    for s in np.linspace(0.0, 1.0, LINE_POINTS):
        p = p0.copy()
        if arm.space == "joint":
            p += s * length
        else:
            p[1] += s * length
        out.append(p)
    return out


def _worst_along_line(arm: ArmModel, q0: np.ndarray, length: float) -> float:
    """The largest condition number of J along the line from q0 (inf where a pose is unreachable or
    leaves the limits' margin)."""
    p0 = arm.task(q0)
    q, worst = q0, 0.0
    for target in _line_targets(arm, p0, length):
        try:
            q = arm.inverse(target, q, tol=1e-9, max_iter=50)
        except KinematicsError:
            return math.inf
        if not _inside(arm, q) or np.max(np.abs(q - q0)) > 1.5:  # no flip to another branch
            return math.inf
        worst = max(worst, condition_number(arm.jacobian(q)[1]))
    return worst


def find_start_pose(arm: ArmModel, line_length: float) -> StartPose:
    """The best-conditioned start pose whose whole line stays inside the limits (see the module)."""
    lo, hi = _search_box(arm)
    if np.any(hi <= lo):
        raise InitError("a joint's range is too small to keep a margin of "
                        f"{LIMIT_MARGIN:.0%} from its limits: {', '.join(arm.joint_names)}")
    rng = np.random.default_rng(SEED)
    candidates = rng.uniform(lo, hi, (CANDIDATES, arm.n))
    scores = np.array([1.0 / condition_number(arm.jacobian(q)[1]) for q in candidates])
    tool = np.array([arm.tool_position(q) for q in candidates])
    usable = (tool[:, 2] > MIN_HEIGHT) & (np.hypot(tool[:, 0], tool[:, 1]) > MIN_RADIUS)
    if usable.any():
        scores = np.where(usable, scores, 0.0)
    best: tuple[float, np.ndarray] | None = None
    for i in np.argsort(-scores)[:REFINED]:
        worst = _worst_along_line(arm, candidates[i], line_length)
        if math.isfinite(worst) and (best is None or worst < best[0]):
            best = (worst, candidates[i])
    if best is None:
        raise InitError(f"no start pose found whose {line_length:g} m line along +y stays inside the joints' "
                        f"limits (with {LIMIT_MARGIN:.0%} margin) and away from singularities; try --space "
                        "position or joint, or another --tool")
    q = best[1]
    jac = arm.jacobian(q)[1]
    return StartPose(q=q, p=arm.task(q), manipulability=manipulability(jac) if arm.m <= arm.n else math.nan,
                     condition_number=condition_number(jac), worst_condition_number=best[0], reference_rpy=(0, 0, 0))


def _with_reference(arm_args: dict, q: np.ndarray) -> tuple[ArmModel, tuple[float, float, float]]:
    """The arm with its orientation reference at the tool's orientation at q (angles start at 0)."""
    import pinocchio as pin

    plain = ArmModel(**arm_args)
    plain._fk(q)
    rotation = plain.data.oMf[plain._tool].rotation
    roll, pitch, yaw = (round(float(x), 4) for x in pin.rpy.matrixToRpy(rotation))
    rpy = (roll, pitch, yaw)
    return ArmModel(**{**arm_args, "orientation_reference_rpy": rpy}), rpy


def _toml_list(values, fmt="{:.6g}") -> str:
    return "[" + ", ".join(fmt.format(float(v)) for v in values) + "]"


def _toml_str(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def scenario_text(name: str, urdf_ref: str, dbc_name: str, arm: ArmModel, pose: StartPose, locked: dict,
                  bitrate: int, max_velocity: float, surface_height: float, line_length: float,
                  capacity: float) -> str:
    """The commented scenario file."""
    n = arm.n
    coords = ", ".join(arm.coordinates)
    locked_lines = "".join(f"{_toml_str(k)} = {float(v):.6g}\n" for k, v in sorted(locked.items()))
    lines = [
        f"# Scenario for {name}, written by `hil init` from {urdf_ref}.",
        "# Every value can be changed; `hil show --scenario THIS_FILE` checks it as a run would.",
        f"name = {_toml_str(name)}",
        "seed = 0",
        "sample_period = 0.001      # s between samples of the true state for the metrics",
        "",
        "[arm]",
        f"urdf = {_toml_str(urdf_ref)}",
        f"tool_frame = {_toml_str(arm.tool_frame)}   # the controlled point (`hil init --tool` to choose another)",
        f"# the {n} actuated joints, base to tool; node ids 1..{n} in this order",
        f"joints = [{', '.join(_toml_str(j) for j in arm.joint_names)}]",
        "# q_seed: the start configuration found by `hil init`: inside the limits with margin, the best",
        f"# conditioned along the whole line (cond(J) {pose.condition_number:.3g} at the start, at most "
        f"{pose.worst_condition_number:.3g} on the line)",
        f"q_seed = {_toml_list(pose.q, '{:.6f}')}",
        "# the Euler angles alpha, beta, gamma are measured from the tool's orientation at the start pose",
        f"orientation_reference_rpy = {_toml_list(pose.reference_rpy, '{:.4f}')}",
    ]
    if arm.space == "pose+elbow":
        lines += [f"shoulder_frame = {_toml_str(arm.shoulder_frame)}", f"elbow_frame = {_toml_str(arm.elbow_frame)}",
                  f"wrist_frame = {_toml_str(arm.wrist_frame)}", "elbow_reference = [0.0, 0.0, 1.0]"]
    lines += ["", "[arm.locked]   # joints held fixed (JOINT = VALUE, rad or m)"] + ([locked_lines.rstrip("\n")]
                                                                                      if locked_lines else [])
    lines += [
        "",
        "[joints]",
        f"node_ids = [{', '.join(str(i) for i in range(1, n + 1))}]",
        f"acceleration = {SIM_DEFAULTS['acceleration']:g}        # rad/s^2 (m/s^2 for prismatic joints)",
        f"max_velocity = {max_velocity:.4g}        # rad/s: the lowest velocity limit of the URDF's joints",
        "over_velocity = \"reject\"   # a command above it: rejected with an EMCY (\"clamp\": saturated)",
        f"turnaround = {SIM_DEFAULTS['turnaround']:g}         # s, firmware time from command to answer",
        "heartbeat_period = 0.1",
        "watchdog_timeout = 0.5",
        "respond = true             # every command is answered by a state frame (TPDO1)",
        "# position limits: the URDF's (set joints.position_limits = [[lo, hi], ...] to override)",
        "",
        "[bus.arm]",
        f"# capacity at this bit rate: about {capacity:.0f} command/answer pairs per second",
        f"bitrate = {bitrate}",
        "",
        "[bus.sensor]",
        "bitrate = 1000000",
        "",
        "[sensor]",
        "rate = 1000.0",
        "noise = 0.0",
        "heartbeat_period = 0.1",
        "",
        "[master]",
        '# "frames": the master knows only what the joints\' state frames tell it, as on a real arm',
        'state = "frames"',
        "a = 5.0                    # 1/s, position gain (eq. 12)",
        "kp = 0.0065                # (m/s)/N, force gain (eq. 15): stiffness * kp = 65 /s",
        "ki = 0.03                  # (m/s)/(N s)",
        "integral_limit = 50.0",
        "damping = 0.01             # damped least squares where J is not square",
        "null_gain = 1.0            # 1/s: a redundant arm's extra motion is held near the start pose",
        "heartbeat_period = 0.1",
        "heartbeat_timeout = 0.35",
        "bringup_period = 0.0005",
        "",
        "[world]",
        f"surface_height = {surface_height:.6f}   # m: the tool presses force_target into it at the start",
        "step = 0.001",
        "omega = 5.0",
        f"stiffness = {SIM_DEFAULTS['stiffness']:g}",
        "",
        "[task]",
        f'space = "{arm.space}"           # coordinates: {coords}',
        f"start = {_toml_list(pose.p, '{:.9g}')}",
        "duration = 5.0",
        f"line_length = {line_length:g}          # {'rad (every joint)' if arm.space == 'joint' else 'm along +y'}",
        "line_time = 5.0",
        "osc_amplitude = 0.005",
        "osc_omega = 20.0",
        f"force_target = {SIM_DEFAULTS['force_target']:g}",
        "",
        "[stability]",
        "line = 0.001",
        "osc = 0.001",
        "force = 5.0",
        "",
        "[protocol]",
        f"dbc = {_toml_str(dbc_name)}   # the arm bus for these {n} joints, written beside this file",
    ]
    return "\n".join(lines) + "\n"


@dataclass
class InitResult:
    scenario: Path
    dbc: Path
    arm: ArmModel
    pose: StartPose
    surface_height: float
    capacity: float
    max_velocity: float


def init(urdf: Path, out: Path, tool: str | None = None, locked: dict | None = None, bitrate: int = 1_000_000,
         space: str | None = None, joints: tuple[str, ...] = (), force: bool = False) -> InitResult:
    """Write OUT (the scenario) and OUT's stem + .dbc beside it; see the module's doc."""
    from hil.config.assemble import bus_capacity, check_scenario
    from hil.config.scenario import load
    from hil.core.protocol import ArmCodec, load_dbc

    locked = dict(locked or {})
    if out.suffix != ".toml":
        raise InitError(f"--out {out}: a scenario file ends in .toml")
    dbc_path = out.with_suffix(".dbc")
    for path in (out, dbc_path):
        if path.exists() and not force:
            raise InitError(f"{path}: exists (give --force to overwrite it)")
    if not out.parent.is_dir():
        raise InitError(f"--out {out}: no directory {out.parent}")
    try:
        full = read_urdf(urdf)
        tool = tool or default_tool_frame(full, locked)
        probe = ArmModel(urdf, tool_frame=tool, space="joint", joints=joints, locked=tuple(sorted(locked.items())))
    except KinematicsError as exc:
        raise InitError(str(exc) if str(urdf) in str(exc) else f"{urdf}: {exc}") from exc
    space = space or default_space(probe.n)
    if space not in SPACES:
        raise InitError(f"--space {space}: choose from {', '.join(SPACES)}")
    if space == "pose+elbow":
        raise InitError("--space pose+elbow needs the shoulder, elbow and wrist frames: write the scenario with "
                        "--space pose, then set task.space and arm.shoulder_frame, elbow_frame, wrist_frame")
    arm_args: dict[str, Any] = dict(urdf=urdf, tool_frame=tool, space=space, joints=tuple(probe.joint_names),
                                    locked=tuple(sorted(locked.items())))
    try:
        arm = ArmModel(**arm_args)
    except KinematicsError as exc:
        raise InitError(str(exc) if str(urdf) in str(exc) else f"{urdf}: {exc}") from exc
    line_length = SIM_DEFAULTS["joint_line_length"] if space == "joint" else SIM_DEFAULTS["line_length"]
    try:
        pose = find_start_pose(arm, line_length)
    except InitError as exc:  # (about the arm in that file)
        raise InitError(f"{urdf}: {exc}") from exc
    if space in ("pose", "pose+elbow"):
        arm, rpy = _with_reference(arm_args, pose.q)
        pose.reference_rpy = rpy
        pose.p = arm.task(pose.q)
    limits = [v for v in arm.velocity_limit if v > 0]
    max_velocity = float(min(limits)) if limits else DEFAULT_VELOCITY
    z0 = float(arm.tool_position(pose.q)[2])
    surface_height = z0 + SIM_DEFAULTS["force_target"] / SIM_DEFAULTS["stiffness"]
    try:
        urdf_ref = str(Path(urdf).resolve().relative_to(out.parent.resolve()))
    except ValueError:
        urdf_ref = str(Path(urdf).resolve())
    dbc_text = arm_dbc(range(1, arm.n + 1), velocity_range(max_velocity))
    try:
        dbc_path.write_text(dbc_text)
        codec = ArmCodec(range(1, arm.n + 1), db=load_dbc(str(dbc_path.resolve())))
        out.write_text(scenario_text(out.stem, urdf_ref, dbc_path.name, arm, pose, locked, bitrate, max_velocity,
                                     surface_height, line_length, 0.0))
        capacity = bus_capacity(load(out), codec)
        out.write_text(scenario_text(out.stem, urdf_ref, dbc_path.name, arm, pose, locked, bitrate, max_velocity,
                                     surface_height, line_length, capacity))
        check_scenario(load(out))  # what every run checks: it must pass as written
    except BaseException:
        for path in (out, dbc_path):  # nothing half-written is left behind
            path.unlink(missing_ok=True)
        raise
    return InitResult(out, dbc_path, arm, pose, surface_height, capacity, max_velocity)
