"""Build the nodes of an emulated arm from a scenario. Used by every runtime, so they run the same nodes."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from firmware_emu.joint import JointConfig, JointNode
from firmware_emu.sensor import SensorConfig, SensorNode
from firmware_emu.world import Surface
from hil.arm.kinematics import ArmModel, KinematicsError
from hil.config.scenario import Scenario, ScenarioError
from hil.core.plant import PlantState
from hil.core.protocol import ArmCodec, ArmMapping, ProtocolError, SensorCodec, load_dbc
from hil.core.timing import max_frame_bits
from master.control import ControlLaw, Gains
from master.estimator import FrameEstimator, IdealEstimator
from master.node import MasterConfig, MasterNode
from master.schedulers import make_scheduler
from master.tasks import TASKS, Task, task_support


class RateError(ValueError):
    """A message rate the bus cannot carry."""


def arm_model(s: Scenario) -> ArmModel:
    """The scenario's arm, checked against the scenario: one node id and one q_seed value per
    actuated joint, task.start in the task space, position limits; ScenarioError naming the key."""
    a = s.arm
    try:
        arm = _arm_model(str(s.urdf_path()), a.tool_frame, a.shoulder_frame, a.elbow_frame, a.wrist_frame,
                         tuple(a.orientation_reference_rpy), tuple(a.elbow_reference), s.task.space,
                         tuple(a.joints), tuple(sorted(a.locked.items())))
    except KinematicsError as exc:
        raise ScenarioError(f"{s.path}: {exc.key}: {exc}") from exc
    n, names = arm.n, ", ".join(arm.joint_names)

    def need(cond: bool, key: str, what: str) -> None:
        if not cond:
            raise ScenarioError(f"{s.path}: {key}: {what}")

    need(len(s.joints.node_ids) == n, "joints.node_ids", f"needs one node id per actuated joint: {n} ({names}), "
         f"got {len(s.joints.node_ids)}")
    need(len(a.q_seed) == n, "arm.q_seed", f"needs {n} values, one per actuated joint ({names})")
    need(len(s.task.start) == arm.m, "task.start",
         f"needs {arm.m} task coordinates ({s.task.space}: {', '.join(arm.coordinates)}), got {len(s.task.start)}")
    need(not s.joints.position_limits or len(s.joints.position_limits) == n, "joints.position_limits",
         f"needs one [lower, upper] per actuated joint ({n})")
    return arm


@lru_cache(maxsize=8)
def _arm_model(urdf, tool, shoulder, elbow, wrist, rpy, elbow_ref, space, joints, locked) -> ArmModel:
    return ArmModel(urdf, tool, shoulder, elbow, wrist, rpy, elbow_ref, space, joints, locked)


def position_limits(s: Scenario, arm: ArmModel) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) of every joint: the scenario's joints.position_limits, else the URDF's."""
    if s.joints.position_limits:
        limits = np.array(s.joints.position_limits, dtype=float)
        return limits[:, 0], limits[:, 1]
    return arm.lower.copy(), arm.upper.copy()


def joint_unit(arm: ArmModel) -> str:
    if arm.prismatic.all():
        return "m"
    return "rad|m" if arm.prismatic.any() else "rad"


def make_task(s: Scenario, name: str, arm: ArmModel | None = None) -> Task:
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; choose from {', '.join(TASKS)}")
    arm = arm or arm_model(s)
    why_not = task_support(s.task.space, name)
    if why_not:
        raise ScenarioError(f"{s.path}: task.space: {why_not} (task {name!r} in space {s.task.space!r})")
    t = s.task
    joint_space = s.task.space == "joint"
    return Task(name=name, start=tuple(t.start), line_length=t.line_length, line_time=t.line_time,
                osc_amplitude=t.osc_amplitude if name == "osc" else 0.0, osc_omega=t.osc_omega,
                force_target=t.force_target if name == "force" else 0.0, space=s.task.space,
                unit=joint_unit(arm) if joint_space else "m",
                line_axes=tuple(range(arm.n)) if joint_space else (1,),
                osc_axis=arm.n - 1 if joint_space else 5)


def start_configuration(s: Scenario, arm: ArmModel) -> np.ndarray:
    """The joint configuration at task.start (inverse kinematics from arm.q_seed), inside the joints'
    position limits."""
    try:
        q0 = arm.inverse(np.array(s.task.start), np.array(s.arm.q_seed))
    except KinematicsError as exc:
        raise ScenarioError(f"{s.path}: task.start: unreachable from arm.q_seed ({exc})") from exc
    lower, upper = position_limits(s, arm)
    outside = [f"{arm.joint_names[i]} at {q0[i]:.4g} (limits [{lower[i]:.4g}, {upper[i]:.4g}])"
               for i in range(arm.n) if not lower[i] <= q0[i] <= upper[i]]
    if outside:
        raise ScenarioError(f"{s.path}: task.start: the start configuration is outside the joints' position limits: "
                            f"{'; '.join(outside)} (`hil init` finds a start pose inside them)")
    return q0


def surface(s: Scenario) -> Surface:
    w = s.world
    return Surface(height=w.surface_height, step=w.step, omega=w.omega, stiffness=w.stiffness, profile=w.profile,
                   bump_start=w.bump_start, bump_end=w.bump_end)


def arm_codec(s: Scenario) -> ArmCodec:
    """The arm bus codec, checked against the joints: the command's velocity signal carries
    joints.max_velocity (a command the firmware accepts must be encodable)."""
    base = s.path.parent if s.path else None
    try:
        codec = _shared_codec(tuple(s.joints.node_ids), ArmMapping.from_dict(s.protocol), base)
    except ProtocolError as exc:
        raise ScenarioError(f"{s.path}: protocol: {exc}") from exc
    lo, hi = codec.command_velocity_range()
    v = s.joints.max_velocity
    if not (lo <= -v and v <= hi):
        raise ScenarioError(f"{s.path}: joints.max_velocity: {v:g} is more than the DBC's command signal "
                            f"({codec.mapping.command_message}.{codec.mapping.command_velocity}) carries "
                            f"([{lo:g}, {hi:g}]); lower it, or widen the signal in the DBC")
    return codec


_CODECS: dict[tuple, ArmCodec] = {}


def _shared_codec(node_ids: tuple[int, ...], mapping: ArmMapping, base: Path | None) -> ArmCodec:
    """One ArmCodec per message set and process while its DBC file stays the same (load_dbc's cache
    gives the same database then): a codec is not changed after it is made, and the joints' object
    dictionaries, built once per codec (firmware_emu.joint), are shared through it across a sweep's runs."""
    db = load_dbc(mapping.dbc, base)
    key = (node_ids, mapping, id(db))
    codec = _CODECS.get(key)
    if codec is None or codec.db is not db:
        codec = ArmCodec(node_ids, mapping, base=base, db=db)
        if len(_CODECS) >= 16:
            _CODECS.clear()
        _CODECS[key] = codec
    return codec


def sensor_codec(s: Scenario) -> SensorCodec:
    return SensorCodec(base=s.path.parent if s.path else None)


def bus_capacity(s: Scenario, codec: ArmCodec) -> float:
    """Highest scheduled command rate (frames/s) the arm bus carries with worst-case bit stuffing:
    command + turnaround + answer per slot, after the heartbeats' share of the bus."""
    lengths = codec.frame_lengths()
    bitrate = s.arm_bus.bitrate
    slot = max_frame_bits(lengths["command"]) / bitrate
    if s.joints.respond:
        slot += s.joints.turnaround + max_frame_bits(lengths["state"]) / bitrate
    hb_frames_per_s = len(s.joints.node_ids) / s.joints.heartbeat_period + 1 / s.master.heartbeat_period
    hb_share = hb_frames_per_s * max_frame_bits(1) / bitrate
    return max(0.0, 1.0 - hb_share) / slot


def check_sensor_rate(s: Scenario, scodec: SensorCodec) -> None:
    """The sensor bus must carry sensor.rate force frames a second and the heartbeat."""
    bitrate = s.sensor_bus.bitrate
    load = (s.sensor.rate * max_frame_bits(scodec.force_length()) + max_frame_bits(1) / s.sensor.heartbeat_period) / bitrate
    if load > 1.0:
        raise ScenarioError(f"{s.path}: sensor.rate: {s.sensor.rate:g} force frames/s need {load:.0%} of the "
                            f"sensor bus at {bitrate} bit/s: at most 100%")


def check_scenario(s: Scenario) -> None:
    """Everything a run checks before it starts, without running: the arm (URDF, joints, frames),
    the message set, the start pose and its limits, the sensor bus (`hil show` runs this)."""
    arm = arm_model(s)
    arm_codec(s)
    check_sensor_rate(s, sensor_codec(s))
    start_configuration(s, arm)


def check_rate(s: Scenario, codec: ArmCodec, rate: float, option: str = "--rate") -> None:
    """Refuse a rate that is not positive or that the arm bus cannot carry (`option`: the argument
    that gave it, named in the error)."""
    if not rate > 0:
        raise RateError(f"{option}: a rate must be > 0 msg/s, got {rate:g}")
    capacity = bus_capacity(s, codec)
    if rate > capacity:
        answers = " + answer + turnaround" if s.joints.respond else ""
        raise RateError(f"{rate:g} msg/s is more than the arm bus carries: at most {capacity:.0f} msg/s "
                        f"(command{answers}, worst-case stuffing, at {s.arm_bus.bitrate} bit/s)")


@dataclass
class ArmNodes:
    joints: list[JointNode]
    sensor: SensorNode | None  # None: the sensor bus is left silent (see `build_nodes`)
    master: MasterNode
    plant: PlantState
    arm: ArmModel
    task: Task
    surface: Surface
    codec: ArmCodec
    sensor_codec: SensorCodec

    @property
    def all(self):
        return [self.master, *self.joints] + ([self.sensor] if self.sensor is not None else [])


def make_joint(s: Scenario, index: int, codec: ArmCodec, plant, sync_mode: bool, q0: np.ndarray,
               arm: ArmModel | None = None) -> JointNode:
    """The emulated drive of joint `index`, with its position limits (joints.position_limits, else
    the URDF's) and velocity limit: the drive enforces them (firmware_emu/joint.py). `arm`: the
    scenario's arm where the caller has it (else it is looked up)."""
    j = s.joints
    lower, upper = position_limits(s, arm or arm_model(s))
    return JointNode(JointConfig(node_id=j.node_ids[index], index=index, accel=j.acceleration,
                                 max_velocity=j.max_velocity, turnaround=j.turnaround,
                                 heartbeat_period=j.heartbeat_period, watchdog_timeout=j.watchdog_timeout,
                                 sync_mode=sync_mode, respond=j.respond, q0=float(q0[index]),
                                 lower=float(lower[index]), upper=float(upper[index]),
                                 over_velocity=j.over_velocity), codec, plant)


def make_sensor(s: Scenario, scodec: SensorCodec, arm: ArmModel, plant, seed: int | None = None) -> SensorNode:
    return SensorNode(SensorConfig(rate=s.sensor.rate, noise=s.sensor.noise, heartbeat_period=s.sensor.heartbeat_period,
                                   seed=s.seed if seed is None else seed), scodec, arm, plant, surface(s))


def make_master(s: Scenario, task: Task, scheme: str, rate: float, duration: float | None, codec: ArmCodec,
                scodec: SensorCodec, arm: ArmModel, q0: np.ndarray, plant=None, boot_timeout: float = 5.0) -> MasterNode:
    """The master; it reads the plant truth only with `master.state = "ideal"` and a plant given."""
    scheduler = make_scheduler(scheme, len(s.joints.node_ids))
    m, j = s.master, s.joints
    law = ControlLaw(arm, task, Gains(a=m.a, kp=m.kp, ki=m.ki, integral_limit=m.integral_limit, damping=m.damping,
                                      null_gain=m.null_gain),
                     np.full(len(q0), j.max_velocity), q_rest=q0)
    estimator = (IdealEstimator(plant) if m.state == "ideal" and plant is not None
                 else FrameEstimator(q0, j.acceleration))
    config = MasterConfig(rate=rate, duration=s.task.duration if duration is None else duration,
                          heartbeat_period=m.heartbeat_period, heartbeat_timeout=m.heartbeat_timeout,
                          bringup_period=m.bringup_period, stiffness_model=s.world.stiffness,
                          boot_timeout=boot_timeout, max_catch_up=m.max_catch_up, answers=j.respond,
                          answer_timeout=m.answer_timeout, enable_timeout=m.enable_timeout)
    return MasterNode(config, codec, scheduler, law, estimator, scodec)


def build_nodes(s: Scenario, task_name: str, scheme: str, rate: float, duration: float | None = None,
                seed: int | None = None, with_sensor: bool = True, history: bool = False) -> ArmNodes:
    """All nodes of an arm for the simulator, sharing one in-memory plant store (keeping every
    published segment with `history`). Without `with_sensor` the F/T sensor node is left out: its
    bus is separate from the arm bus, so a task that does not read the force runs the same without it."""
    arm = arm_model(s)
    task = make_task(s, task_name, arm)
    sync_mode = make_scheduler(scheme, len(s.joints.node_ids)).synchronized
    codec = arm_codec(s)
    check_rate(s, codec, rate)
    scodec = sensor_codec(s)
    if with_sensor:
        check_sensor_rate(s, scodec)
    q0 = start_configuration(s, arm)
    plant = PlantState(len(q0), history=history)
    joints = [make_joint(s, i, codec, plant, sync_mode, q0, arm) for i in range(len(q0))]
    sensor = make_sensor(s, scodec, arm, plant, seed) if with_sensor else None
    master = make_master(s, task, scheme, rate, duration, codec, scodec, arm, q0, plant)
    return ArmNodes(joints, sensor, master, plant, arm, task, surface(s), codec, scodec)
