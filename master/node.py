"""The master: control loop and command scheduler, as a sans-IO node on the arm and sensor buses.

Phases:
0. boot: waits for a heartbeat (boot-up or periodic) from every joint, as a CANopen master does;
1. bring-up: NMT start to all nodes, then the CiA 402 enable sequence (shutdown, switch on, enable
   operation) to every joint; waits until every joint's statusword says "operation enabled". A joint
   not enabled `bringup_retry` after the sequence (its answer lost, or a command) gets the step it
   needs again (shutdown from switch on disabled, fault reset from fault, else enable operation),
   until `enable_timeout`;
2. run: one scheduled frame per bus slot, at t_k = k / rate, for `duration` s from the task's start
   t0: 0, or the first slot after every joint is enabled if that is later (the task then starts at
   its beginning there, never midway). A master woken more than `max_catch_up` after a slot's time
   (a stall) skips the slots that have passed instead of sending them in a burst;
3. stop: zero velocity to every joint (plus SYNC in synchronized mode), then done.

It sends its own heartbeat (the joints' watchdogs listen to it) and watches the joints' heartbeats:
a joint silent for longer than `heartbeat_timeout` stops the arm and ends the run with a fault.
Statuswords are decoded with the CiA 402 masks (firmware_emu.cia402.state_of). In the run phase a
joint reporting fault (or fault reaction active), or sending an EMCY other than the ones after which
it goes on running (EMCY_NOT_FATAL), stops the arm with a fault naming the joint and the reason,
e.g. "joint 7: position limit (EMCY 0x8612)".
The master never reads the plant truth for control unless given an `IdealEstimator`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import can
import numpy as np

from firmware_emu import cia402
from firmware_emu.cia402 import DriveState, state_of
from hil.arm.kinematics import ArmModel
from hil.core.node import Node, own_methods
from hil.core.plant import PlantState
from hil.core.protocol import (
    CW_ENABLE_OPERATION,
    CW_FAULT_RESET,
    CW_SHUTDOWN,
    CW_SWITCH_ON,
    HB_OPERATIONAL,
    NMT_START,
    ArmCodec,
    FrameError,
    SensorCodec,
)
from master import schedulers
from master.control import ControlLaw
from master.estimator import IdealEstimator
from master.schedulers import Action, Scheduler

FAULT_STATES = (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE)

try:
    from master import _cmaster
except ImportError:  # not built (a source tree without `pip install -e .`): the Python path alone
    _cmaster = None  # type: ignore[assignment]
# EMCY codes after which the joint goes on running (it holds its target or ramps to zero and reports it
# in its statusword): logged; any other EMCY in the run phase stops the arm with a fault
EMCY_NOT_FATAL = frozenset({0x0000, 0x8100, 0x8200, 0x8210, 0x8220, 0x8400})
EMCY_REASONS = {0x8612: "position limit", 0x8611: "following error", 0x7300: "sensor error",
                0x5000: "hardware error", 0x4000: "temperature", 0x3000: "voltage", 0x2000: "current",
                0x6000: "software error", 0x8000: "monitoring"}


@dataclass(frozen=True)
class MasterConfig:
    rate: float  # scheduled frames per second (commands + SYNC)
    duration: float  # s of task time
    heartbeat_period: float = 0.1
    heartbeat_timeout: float = 0.35  # a joint heartbeat older than this stops the arm
    bringup_period: float = 0.001  # s between bring-up and stop frames
    enable_timeout: float = 1.0  # s for all joints to reach operation enabled
    bringup_retry: float = 0.05  # s after the enable sequence before a joint not enabled is sent it again
    boot_timeout: float = 5.0  # s for every joint to be heard after the master starts
    stiffness_model: float = 10_000.0  # N/m, contact model used by scheme D's force predictor
    max_catch_up: float = 0.005  # s: a slot due longer ago than this is skipped, not sent late
    answers: bool = True  # every command is answered by a state frame (the scenario's joints.respond)
    answer_timeout: float = 0.002  # s: a command with no answer by then is taken as lost (scheme F)


class Choice(NamedTuple):
    t: float
    joint: int  # 0-based, -1 for SYNC
    value: float  # rad/s
    force: float  # the last measured force when the choice was made
    task_error: float  # the master's estimate of |p_d - p| (z left out in the force task)


@dataclass
class RunSummary:
    scheduled: int  # scheduled slots (commands + SYNC) in the task window
    commands_per_joint: list[int]
    sync_frames: int


@dataclass
class MasterLog:
    choices: list[Choice] = field(default_factory=list)
    events: list[tuple[float, str]] = field(default_factory=list)
    forces: list[tuple[float, float]] = field(default_factory=list)  # (t, measured force)

    def summary(self, n: int, duration: float, start: float = 0.0) -> RunSummary:
        """What was scheduled in the task window [start, start + duration)."""
        counts = [0] * n
        syncs = scheduled = 0
        for c in self.choices:
            if start <= c.t < start + duration:
                scheduled += 1
                if c.joint < 0:
                    syncs += 1
                else:
                    counts[c.joint] += 1
        return RunSummary(scheduled, counts, syncs)


class MasterNode(Node):
    name = "master"

    def __init__(self, config: MasterConfig, codec: ArmCodec, scheduler: Scheduler, law: ControlLaw,
                 estimator, sensor_codec: SensorCodec | None = None, compiled: bool = True) -> None:
        """`compiled`: the run phase's state and force frames handled compiled where built
        (master/_cmaster.c; False: in Python alone, the reference it is tested against)."""
        super().__init__()
        self.config = config
        self.codec = codec
        self.sensor_codec = sensor_codec
        self.scheduler = scheduler
        self.law = law
        self.estimator = estimator
        self.n = scheduler.n
        self.slot_period = 1.0 / config.rate
        self.channels = (codec.channel,) + ((sensor_codec.channel,) if sensor_codec else ())
        self.phase = "idle"
        self.fault: str | None = None
        self.log = MasterLog()
        self.u_sent = np.zeros(self.n)
        self.u_answered = np.zeros(self.n)  # the last command each joint answered (scheme F)
        self._unanswered: list[tuple[float, float] | None] = [None] * self.n  # (command, answer deadline)
        self.latched = np.zeros(self.n)
        self.drive = [DriveState.SWITCH_ON_DISABLED] * self.n
        self.hb_deadline = [math.inf] * self.n  # a list: numpy is slower on 7 floats
        self._hb_first = math.inf  # min(hb_deadline), read at every wake-up: kept as the deadlines change
        self._heard = np.zeros(self.n, dtype=bool)  # joints heard during boot
        self.force = 0.0
        self.integral = 0.0
        self._last_force_t: float | None = None
        self._queue: list[can.Message] = []  # bring-up / stop frames, one per bringup_period
        self._next_queued = math.inf
        self._next_retry = math.inf  # bring-up: when joints not yet enabled get their next step again
        self._next_hb = math.inf
        self._slot = 0
        self._next_slot = math.inf
        self._enable_deadline = math.inf
        self.skipped_slots = 0
        self.t0 = 0.0  # node time of the task's start (its first slot)
        self._fast = self._compiled_frames() if compiled else None
        self.steady = self._fast if own_methods(self, MasterNode) else None

    def _compiled_frames(self):
        """The compiled run-phase frames and slot bookkeeping (master/_cmaster.c), or None: the joints'
        state frames and heartbeats whose messages have a compiled layout, the force frame where the sensor codec
        decodes it by its compiled layout (and the force task's integral constants are floats), and
        the command frames where every joint's has a compiled layout. Everything goes to Python once
        the node's config, codecs, scheduler, law or estimator is not the one this was made for."""
        if _cmaster is None:
            return None
        codec, sc, m = self.codec, self.sensor_codec, self.codec.mapping
        states = {msg.frame_id: (i, msg._compiled, msg.length) for i, msg in enumerate(codec._state)
                  if getattr(msg, "_compiled", None) is not None and not msg.is_extended_frame}
        limit, target = self.law.gains.integral_limit, self.law.task.force_target
        integrate = self.law.task.is_force
        force = (sc is not None and sc._force_names is not None and not sc._force.is_extended_frame
                 and (not integrate or type(limit) is float and type(target) is float))
        commands = [(msg.frame_id, msg._compiled) for msg in codec._command
                    if getattr(msg, "_compiled", None) is not None and not msg.is_extended_frame]
        if len(commands) != len(codec._command):
            commands = []  # every joint's command compiled, or none
        if not states and not force and not commands:
            return None
        return _cmaster.Fast(
            sensor_channel=sc.channel if sc is not None else None, states=states, status_name=m.state_status,
            pos_name=m.state_position, vel_name=m.state_velocity, by_4f=cia402._BY_4F, by_6f=cia402._BY_6F,
            faults=FAULT_STATES, force_id=sc._force.frame_id if force else -1,
            force_len=sc._force.length if force else 0, force_layout=sc._force._compiled if force else None,
            force_name=sc._force_names[2] if force else None, tell_estimator=type(self.estimator) is not IdealEstimator,
            integrate=integrate, integral_limit=float(limit), force_target=float(target), commands=commands,
            cw_name=m.command_control, tv_name=m.command_velocity, controlword=CW_ENABLE_OPERATION,
            choice_type=Choice, message_type=can.Message, arm_channel=codec.channel,
            answer_timeout=float(self.config.answer_timeout), synchronized=self.scheduler.synchronized,
            made_for=tuple((name, getattr(self, name)) for name in
                           ("config", "codec", "sensor_codec", "scheduler", "law", "estimator")),
            slot=self._compiled_slot(commands),
            heartbeats={msg.frame_id: (i, msg._compiled, msg.length) for i, msg in enumerate(codec._heartbeat)
                        if getattr(msg, "_compiled", None) is not None and not msg.is_extended_frame},
            heartbeat_timeout=float(self.config.heartbeat_timeout), sync=self._compiled_sync())

    # the schedulers whose choice the compiled slot makes (their own classes, not subclasses)
    _COMPILED_SCHEMES = {schedulers.SequentialSameControl: "A", schedulers.SequentialUpdatedControl: "B",
                         schedulers.Synchronized: "C", schedulers.SynchronizedPredictive: "D",
                         schedulers.OptimizedOrdering: "E"}

    def _compiled_slot(self, commands) -> tuple | None:
        """What the compiled slot (master/_cmaster.c, Fast.timer) needs, or None where it does not make
        this master's choice: schemes A-E on the compiled law (J square), the compiled chain and every
        command frame compiled, with every method the path stands for the one its class defines (no
        subclass, no method replaced on a class or an object: `_slot_methods_own`). The joints'
        positions are read from the plant's compiled terms where the estimator is the ideal one, else
        asked of the estimator. `parts` are the objects the path uses in place of the Python calls; once
        one is no longer there, the slot is Python's."""
        scheme = self._COMPILED_SCHEMES.get(type(self.scheduler))
        law = self.law
        if scheme is None or not commands or type(law) is not ControlLaw or law._compiled is None:
            return None
        arm = law.arm
        if type(arm) is not ArmModel or arm._compiled is None or arm.n != self.n or not _slot_methods_own(self):
            return None
        parts: tuple[tuple[object, str, object], ...] = (
            (law, "_compiled", law._compiled), (law, "arm", arm), (law, "task", law.task), (arm, "_compiled", arm._compiled))
        est, terms = self.estimator, None
        if type(est) is IdealEstimator and type(est.plant) is PlantState and est.plant._compiled is not None:
            terms = est.plant._compiled
            parts += ((est, "plant", est.plant), (est.plant, "_compiled", terms))
        config = self.config
        return (scheme, law._compiled, arm._compiled, terms, parts, np.empty, float(config.duration),
                float(config.max_catch_up), float(config.stiffness_model), law.task.is_force)

    def _compiled_sync(self) -> tuple | None:
        """What the compiled slot needs to make schemes C and D's SYNC slot: codec.sync()'s frame (made
        once here: its data carries no values) and the value its Choice logs; None (the SYNC slot stays
        Python's) where the codec's sync is not ArmCodec's own as this module found it (replaced on the
        class or the object, or a subclass's), or cannot make the frame (Python's path then fails where
        it did, at the slot)."""
        codec = self.codec
        if not self.scheduler.synchronized or type(codec).sync is not _ARM_SYNC \
                or "sync" in getattr(codec, "__dict__", {}):
            return None
        try:
            frame = codec.sync()
        except Exception:  # noqa: BLE001 - left to the Python path, which raises it at the slot
            return None
        return (frame.arbitration_id, bytes(frame.data), bool(frame.is_extended_id), float(schedulers.SYNC.value))

    # -- context for the schedulers ------------------------------------------------------------
    def control(self, t: float):
        return self.law(t - self.t0, self.estimator.positions(t), self.force, self.integral)

    def u_running(self, t: float) -> np.ndarray:
        """What each joint is known or expected to run at `t`: the last command it answered, or the
        last one sent while its answer may still come. Where commands are not answered: u_sent."""
        if not self.config.answers:
            return self.u_sent
        u = self.u_answered.copy()
        for i, pending in enumerate(self._unanswered):
            if pending is not None and t < pending[1]:
                u[i] = pending[0]
        return u

    def predicted_control(self, t_apply: float):
        t_now = self._slot * self.slot_period
        q_pred = self.estimator.positions(t_apply)
        force, integral = self.force, self.integral
        if self.law.task.is_force:
            z_now = self.law.arm.tool_position(self.estimator.positions(t_now))[2]
            z_pred = self.law.arm.tool_position(q_pred)[2]
            force = max(0.0, self.force + self.config.stiffness_model * (z_now - z_pred))
            integral = self.integral + (self.law.task.force_target - self.force) * (t_apply - t_now)
        return self.law(t_apply - self.t0, q_pred, force, integral)

    # -- node interface ------------------------------------------------------------------------
    def start(self, now: float) -> list[can.Message]:
        self.phase = "boot"
        self._next_hb = now
        self._enable_deadline = now + self.config.boot_timeout
        return []

    def _boot_done(self, now: float) -> list[can.Message]:
        """Every joint has been heard: NMT start, then the enable sequence."""
        self.phase = "bringup"
        self.hb_deadline = [now + self.config.heartbeat_timeout] * self.n
        self._hb_first = min(self.hb_deadline)
        for cw in (CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OPERATION):
            self._queue.extend(self.codec.command(i, cw, 0.0) for i in range(self.n))
        self._next_queued = now + self.config.bringup_period
        self._enable_deadline = now + self.config.enable_timeout
        return [self.codec.nmt(NMT_START, 0)]

    @property
    def finished(self) -> bool:
        return self.phase == "done"

    @property
    def batch_frames(self) -> bool:
        """In the run phase frames only update the estimate, force and heartbeat deadlines that the
        next slot reads (boot and bring-up answer frames, so they are handled as they come)."""
        return self.phase == "run"

    def next_wakeup(self) -> float:
        if self.phase == "done":
            return math.inf
        hb = self._hb_first if self.phase in ("bringup", "run") else math.inf
        retry = self._next_retry if self.phase == "bringup" else math.inf
        return min(self._next_hb, self._next_queued, self._next_slot, hb, self._enable_deadline, retry)

    def on_frame(self, now: float, frame: can.Message) -> list[can.Message]:
        if self._fast is not None:
            steady = self._fast.frame(self, now, frame)
            if steady is not None:
                return steady
        self.stats.rx += 1
        if self.sensor_codec is not None and frame.channel == self.sensor_codec.channel:
            self._sensor_frame(now, frame, self.sensor_codec)
            return []
        try:
            decoded = self.codec.decode(frame)
        except FrameError as exc:
            self.stats.bad_frame(exc)
            return []
        if decoded is None:
            self.stats.unknown += 1
            return []
        kind, index, values = decoded
        if kind == "state":
            pending = self._unanswered[index]
            if pending is not None:  # the answer to the last command: it arrived
                self.u_answered[index] = pending[0]
                self._unanswered[index] = None
            status, position, velocity = self.codec.state_fields(values)
            self.estimator.on_state(now, index, position, velocity)
            state = state_of(status)
            if state is not None:
                self.drive[index] = state
                if self.phase == "run" and state in FAULT_STATES:
                    self.stop(now, f"joint {self.codec.joint_ids[index]}: drive fault "
                                   f"(statusword 0x{status:04X}, {state.name.lower().replace('_', ' ')})")
            if self.phase == "bringup":
                self._check_ready(now)
        elif kind == "heartbeat":
            self.hb_deadline[index] = now + self.config.heartbeat_timeout
            self._hb_first = min(self.hb_deadline)
            if self.phase == "boot":
                self._heard[index] = True
                if self._heard.all():
                    return self._boot_done(now)
        elif kind == "emcy":
            code = int(values.get("ErrorCode", 0))
            self.log.events.append((now, f"EMCY from joint {self.codec.joint_ids[index]}: "
                                         f"code 0x{code:04X} "
                                         f"reason {int(values.get('Reason', 0))}"))
            if self.phase == "run" and code not in EMCY_NOT_FATAL:
                reason = EMCY_REASONS.get(code, "drive error")
                self.stop(now, f"joint {self.codec.joint_ids[index]}: {reason} (EMCY 0x{code:04X})")
        return []

    def _sensor_frame(self, now: float, frame: can.Message, sensor_codec: SensorCodec) -> None:
        try:
            force = sensor_codec.decode_force(frame)
        except FrameError as exc:
            self.stats.bad_frame(exc)
            return
        if force is None:
            return
        self.force = force[2]
        if self.phase == "run" and self.law.task.is_force:
            if self._last_force_t is not None:
                limit = self.law.gains.integral_limit
                f_err = self.law.task.force_target - self.force
                self.integral = min(max(self.integral + f_err * (now - self._last_force_t), -limit), limit)
            self._last_force_t = now
        self.log.forces.append((now, self.force))

    def on_timer(self, now: float) -> list[can.Message]:
        if self._fast is not None:
            steady = self._fast.timer(self, now)  # a run-phase command slot, compiled
            if steady is not None:
                return steady
        out: list[can.Message] = []
        if now >= self._next_hb:
            out.append(self.codec.master_heartbeat(HB_OPERATIONAL))
            self._next_hb = now + self.config.heartbeat_period if self.phase != "stop" else math.inf
        if self.phase in ("bringup", "run"):
            if self._hb_first <= now:  # named: every joint silent for over half the timeout (a bus stall)
                silent = now + 0.5 * self.config.heartbeat_timeout
                ids = ", ".join(str(self.codec.joint_ids[i]) for i, d in enumerate(self.hb_deadline) if d <= silent)
                self.stop(now, f"heartbeat lost from joint(s) {ids}")
        if self.phase == "boot" and now >= self._enable_deadline:
            unheard = ", ".join(str(self.codec.joint_ids[i]) for i in np.flatnonzero(~self._heard))
            self.stop(now, f"no heartbeat from joint(s) {unheard} within {self.config.boot_timeout:g} s")
        if self.phase == "bringup" and not self._check_ready(now):
            if now >= self._enable_deadline:
                not_enabled = ", ".join(str(self.codec.joint_ids[i]) for i, d in enumerate(self.drive)
                                        if d is not DriveState.OPERATION_ENABLED)
                self.stop(now, f"joints did not reach operation enabled in time (joint(s) {not_enabled})")
            elif not self._queue and now >= self._next_retry:
                self._retry_enable(now)
        if self.phase == "run" and now >= self._next_slot:
            if now - self._next_slot > self.config.max_catch_up:
                self._skip_passed_slots(now)
            if self._next_slot >= self.t0 + self.config.duration:
                self.stop(now, None)
            else:
                out.append(self._run_slot(self._next_slot))
                if self.phase == "run":  # the slot may have stopped the arm (a non-finite command)
                    self._slot += 1
                    self._next_slot = self._slot * self.slot_period
        if self._queue and now >= self._next_queued:
            out.append(self._queue.pop(0))
            self._next_queued = now + self.config.bringup_period if self._queue else math.inf
            if not self._queue and self.phase == "stop":
                self.phase = "done"
            elif not self._queue and self.phase == "bringup":
                self._next_retry = now + self.config.bringup_retry
        self.stats.tx += len(out)
        return out

    def _retry_enable(self, now: float) -> None:
        """Send every joint not enabled the step its last reported state needs (its answer to the
        sequence may have been lost, or the command itself)."""
        steps = {DriveState.SWITCH_ON_DISABLED: CW_SHUTDOWN, DriveState.FAULT: CW_FAULT_RESET}
        for i, state in enumerate(self.drive):
            if state is not DriveState.OPERATION_ENABLED:
                self._queue.append(self.codec.command(i, steps.get(state, CW_ENABLE_OPERATION), 0.0))
        self._next_queued = now
        self._next_retry = math.inf  # set again when the queue is sent

    def _skip_passed_slots(self, now: float) -> None:
        """Woken long after a slot's time (its process or machine stalled): go on with the latest
        slot whose time has come. Sending the passed ones in a burst would put commands for past
        times on the bus and hold it busy long after the stall, the joints' heartbeats (the lowest
        priority) first: a 60 ms stall became a heartbeat-loss fault that way."""
        latest = max(self._slot, math.floor(now * self.config.rate + 1e-9))
        skipped = latest - self._slot
        if skipped:
            self.log.events.append((now, f"skipped {skipped} slot(s): woke {1e3 * (now - self._next_slot):.1f} ms "
                                         f"after the slot's time"))
            self.skipped_slots += skipped
            self._slot = latest
            self._next_slot = latest * self.slot_period

    def _check_ready(self, now: float) -> bool:
        """Enter the run phase once every joint is enabled; the first slot is the next k / rate >= 0,
        and the task starts there."""
        if self._queue or not all(d is DriveState.OPERATION_ENABLED for d in self.drive):
            return False
        self.phase = "run"
        self._enable_deadline = math.inf
        self._slot = max(0, math.ceil(now * self.config.rate - 1e-9))
        self._next_slot = self.t0 = self._slot * self.slot_period
        if self.t0 > 0.0:
            self.log.events.append((now, f"the arm was enabled after task time 0: the task starts at t = {self.t0:.3f} s"))
        return True

    def _run_slot(self, t: float) -> can.Message:
        action: Action = self.scheduler.next(self, t)
        if self._fast is not None:
            frame = self._fast.slot(self, t, action)
            if frame is not None:
                return frame
        self.log.choices.append(Choice(t, action.joint, action.value, self.force, self.law.last_error))
        if action.joint < 0:
            for i in range(self.n):
                self.estimator.on_applied(t, i, self.latched[i])
            return self.codec.sync()
        value = action.value
        if not math.isfinite(value):
            self.stop(t, f"control law produced a non-finite command for joint {action.joint + 1}")
            value = 0.0
        self.u_sent[action.joint] = value
        self._unanswered[action.joint] = (value, t + self.config.answer_timeout)
        if self.scheduler.synchronized:
            self.latched[action.joint] = value
        else:
            self.estimator.on_applied(t, action.joint, value)
        return self.codec.command(action.joint, CW_ENABLE_OPERATION, value)

    def stop(self, now: float, reason: str | None) -> None:
        """Command every joint to zero (then SYNC if latched), and finish."""
        if self.phase in ("stop", "done"):
            return
        if self.phase == "boot":  # nothing was started: nothing to stop
            if reason:
                self.fault = reason
                self.log.events.append((now, reason))
            self.phase = "done"
            return
        if reason:
            self.fault = reason
            self.log.events.append((now, f"stopping the arm: {reason}"))
        self.phase = "stop"
        self._next_slot = math.inf
        self._enable_deadline = math.inf
        self._queue = [self.codec.command(i, CW_ENABLE_OPERATION, 0.0) for i in range(self.n)]
        if self.scheduler.synchronized:
            self._queue.append(self.codec.sync())
        self._next_queued = now


_ARM_SYNC = ArmCodec.sync  # (the compiled SYNC slot stands for it: MasterNode._compiled_sync)


def _methods(*where: tuple[type, str]) -> tuple[tuple[type, str, object], ...]:
    return tuple((cls, name, getattr(cls, name)) for cls, name in where)


# the methods the compiled slot stands for, as their modules define them (taken at import: a method
# replaced later, on its class or on one object, leaves the slot to Python)
_SLOT_METHODS = _methods(
    (MasterNode, "control"), (MasterNode, "predicted_control"), (MasterNode, "_run_slot"), (ControlLaw, "__call__"),
    (ArmModel, "jacobian"), (ArmModel, "tool_position"), (IdealEstimator, "positions"), (PlantState, "positions"),
    *((cls, name) for cls in MasterNode._COMPILED_SCHEMES for name in ("next", "command", "choose", "scores")
      if hasattr(cls, name)))


def _slot_methods_own(master: MasterNode) -> bool:
    """Whether every method the compiled slot stands for is its class's own, on the master's parts."""
    if any(getattr(cls, name) is not method for cls, name, method in _SLOT_METHODS):
        return False
    law, est = master.law, master.estimator
    instances = [(master, ("control", "predicted_control", "_run_slot")), (law.arm, ("jacobian", "tool_position")),
                 (est, ("positions",)), (getattr(est, "plant", None), ("positions",)),
                 (master.scheduler, ("next", "command", "choose", "scores"))]
    return not any(name in getattr(obj, "__dict__", {}) for obj, names in instances for name in names)
