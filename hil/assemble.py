"""Build the nodes of an emulated arm from a scenario. Used by every runtime, so they run the same nodes."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from firmware_emu.joint import JointConfig, JointNode
from firmware_emu.sensor import SensorConfig, SensorNode
from firmware_emu.world import Surface
from hil.kinematics import ArmModel, KinematicsError
from hil.plant import PlantState
from hil.protocol import ArmCodec, ArmMapping, ProtocolError, SensorCodec
from hil.scenario import Scenario, ScenarioError
from hil.timing import max_frame_bits
from master.control import ControlLaw, Gains
from master.estimator import FrameEstimator, IdealEstimator
from master.node import MasterConfig, MasterNode
from master.schedulers import make_scheduler
from master.tasks import TASKS, Task


class RateError(ValueError):
    """A message rate the bus cannot carry."""


def arm_model(s: Scenario) -> ArmModel:
    return _arm_model(str(s.urdf_path()), s.arm.tool_frame, s.arm.shoulder_frame, s.arm.elbow_frame,
                      s.arm.wrist_frame, tuple(s.arm.orientation_reference_rpy), tuple(s.arm.elbow_reference))


@lru_cache(maxsize=8)
def _arm_model(urdf, tool, shoulder, elbow, wrist, rpy, elbow_ref) -> ArmModel:
    return ArmModel(urdf, tool, shoulder, elbow, wrist, rpy, elbow_ref)


def make_task(s: Scenario, name: str) -> Task:
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; choose from {', '.join(TASKS)}")
    t = s.task
    return Task(name=name, start=tuple(t.start), line_length=t.line_length, line_time=t.line_time,
                osc_amplitude=t.osc_amplitude if name == "osc" else 0.0, osc_omega=t.osc_omega,
                force_target=t.force_target if name == "force" else 0.0)


def start_configuration(s: Scenario, arm: ArmModel) -> np.ndarray:
    try:
        return arm.inverse(np.array(s.task.start), np.array(s.arm.q_seed))
    except KinematicsError as exc:
        raise ScenarioError(f"{s.path}: task.start: unreachable from arm.q_seed ({exc})") from exc


def surface(s: Scenario) -> Surface:
    w = s.world
    return Surface(height=w.surface_height, step=w.step, omega=w.omega, stiffness=w.stiffness, profile=w.profile,
                   bump_start=w.bump_start, bump_end=w.bump_end)


def arm_codec(s: Scenario) -> ArmCodec:
    base = s.path.parent if s.path else None
    try:
        return ArmCodec(s.joints.node_ids, ArmMapping.from_dict(s.protocol), base=base)
    except ProtocolError as exc:
        raise ScenarioError(f"{s.path}: protocol: {exc}") from exc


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
    return (1.0 - hb_share) / slot


def check_rate(s: Scenario, codec: ArmCodec, rate: float) -> None:
    if not rate > 0:
        raise RateError(f"rate must be > 0 msg/s, got {rate}")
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


def make_joint(s: Scenario, index: int, codec: ArmCodec, plant, sync_mode: bool, q0: np.ndarray) -> JointNode:
    j = s.joints
    return JointNode(JointConfig(node_id=j.node_ids[index], index=index, accel=j.acceleration,
                                 max_velocity=j.max_velocity, turnaround=j.turnaround,
                                 heartbeat_period=j.heartbeat_period, watchdog_timeout=j.watchdog_timeout,
                                 sync_mode=sync_mode, respond=j.respond, q0=float(q0[index])), codec, plant)


def make_sensor(s: Scenario, scodec: SensorCodec, arm: ArmModel, plant, seed: int | None = None) -> SensorNode:
    return SensorNode(SensorConfig(rate=s.sensor.rate, noise=s.sensor.noise, heartbeat_period=s.sensor.heartbeat_period,
                                   seed=s.seed if seed is None else seed), scodec, arm, plant, surface(s))


def make_master(s: Scenario, task: Task, scheme: str, rate: float, duration: float | None, codec: ArmCodec,
                scodec: SensorCodec, arm: ArmModel, q0: np.ndarray, plant=None, boot_timeout: float = 5.0) -> MasterNode:
    """The master; it reads the plant truth only with `master.state = "ideal"` and a plant given."""
    scheduler = make_scheduler(scheme, len(s.joints.node_ids))
    m, j = s.master, s.joints
    law = ControlLaw(arm, task, Gains(a=m.a, kp=m.kp, ki=m.ki, integral_limit=m.integral_limit),
                     np.full(len(q0), j.max_velocity))
    estimator = (IdealEstimator(plant) if m.state == "ideal" and plant is not None
                 else FrameEstimator(q0, j.acceleration))
    config = MasterConfig(rate=rate, duration=s.task.duration if duration is None else duration,
                          heartbeat_period=m.heartbeat_period, heartbeat_timeout=m.heartbeat_timeout,
                          bringup_period=m.bringup_period, stiffness_model=s.world.stiffness,
                          boot_timeout=boot_timeout, max_catch_up=m.max_catch_up, answers=j.respond,
                          answer_timeout=m.answer_timeout)
    return MasterNode(config, codec, scheduler, law, estimator, scodec)


def build_nodes(s: Scenario, task_name: str, scheme: str, rate: float, duration: float | None = None,
                seed: int | None = None, with_sensor: bool = True, history: bool = False) -> ArmNodes:
    """All nodes of an arm for the simulator, sharing one in-memory plant store (keeping every
    published segment with `history`). Without `with_sensor` the F/T sensor node is left out: its
    bus is separate from the arm bus, so a task that does not read the force runs the same without it."""
    task = make_task(s, task_name)
    sync_mode = make_scheduler(scheme, len(s.joints.node_ids)).synchronized
    codec = arm_codec(s)
    check_rate(s, codec, rate)
    scodec = sensor_codec(s)
    arm = arm_model(s)
    q0 = start_configuration(s, arm)
    plant = PlantState(len(q0), history=history)
    joints = [make_joint(s, i, codec, plant, sync_mode, q0) for i in range(len(q0))]
    sensor = make_sensor(s, scodec, arm, plant, seed) if with_sensor else None
    master = make_master(s, task, scheme, rate, duration, codec, scodec, arm, q0, plant)
    return ArmNodes(joints, sensor, master, plant, arm, task, surface(s), codec, scodec)
