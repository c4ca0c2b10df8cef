"""Joint-local velocity controller firmware, as a sans-IO node.

Behaviour (the paper's model plus what a real drive firmware has):
- keeps the last commanded target velocity and accelerates toward it with a constant acceleration;
- synchronous mode (CANopen synchronous RPDO): a command is latched and applied on the next SYNC;
- rejects commands that are not finite or exceed its velocity limit: holds its target and sends EMCY;
- answers every command with a state frame (statusword, position, velocity) after its turnaround time;
- NMT (boot-up, pre-operational, operational, stopped) and the CiA 402 drive state machine: velocity
  commands act only in operational + operation enabled; leaving operation enabled ramps to zero;
- watchdog: no frame from the master (command, SYNC, master heartbeat) for `watchdog_timeout`:
  ramp to zero, set the statusword warning bit and send EMCY;
- heartbeat every `heartbeat_period`.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import can

from firmware_emu import cia402
from firmware_emu.cia402 import DriveState
from hil.node import Node
from hil.plant import PlantState, Segment
from hil.protocol import (HB_BOOTUP, HB_OPERATIONAL, HB_PREOPERATIONAL, HB_STOPPED, NMT_PREOP,
                          NMT_RESET_COMM, NMT_RESET_NODE, NMT_START, NMT_STOP, ArmCodec, FrameError)

# EMCY error codes (CiA 301/402) and our reason codes (the DBC's value table)
EMCY_NONE, EMCY_VELOCITY, EMCY_COMMUNICATION, EMCY_PROTOCOL = 0x0000, 0x8400, 0x8100, 0x8200
REASON_OUT_OF_RANGE, REASON_NOT_FINITE, REASON_WATCHDOG, REASON_MALFORMED, REASON_NOT_OPERATIONAL = 1, 2, 3, 4, 5


@dataclass(frozen=True)
class JointConfig:
    node_id: int
    index: int  # 0-based position in the arm
    accel: float  # rad/s^2
    max_velocity: float  # rad/s
    turnaround: float = 0.0003  # s from end of a command frame to the state frame being queued
    heartbeat_period: float = 0.1  # s (0 = no heartbeat)
    watchdog_timeout: float = 0.5  # s (0 = off)
    sync_mode: bool = False
    respond: bool = True  # answer every command with a state frame
    q0: float = 0.0  # initial position, rad


class JointNode(Node):
    def __init__(self, config: JointConfig, codec: ArmCodec, plant: PlantState | None = None) -> None:
        super().__init__()
        self.config = config
        self.codec = codec
        self.plant = plant
        self.name = f"joint{config.node_id}"
        self.channels = (codec.channel,)
        self.nmt_state = HB_BOOTUP
        self.drive = DriveState.SWITCH_ON_DISABLED
        self.warning = False
        self.segment = Segment(0.0, config.q0, 0.0, 0.0, config.accel)
        self.pending: float | None = None  # latched target in synchronous mode
        self.responses: deque[float] = deque()
        self.next_heartbeat = math.inf
        self.watchdog_deadline = math.inf
        self.emcy_sent = 0
        self.commands_applied = 0

    # -- physics -----------------------------------------------------------------------------
    def _set_target(self, now: float, target: float) -> None:
        self.segment = self.segment.retarget(now, target)
        if self.plant is not None:
            self.plant.publish(self.config.index, self.segment)

    # -- node interface ----------------------------------------------------------------------
    def start(self, now: float) -> list[can.Message]:
        self.segment = Segment(now, self.config.q0, 0.0, 0.0, self.config.accel)
        if self.plant is not None:
            self.plant.publish(self.config.index, self.segment)
        out = [self.codec.heartbeat(self.config.index, HB_BOOTUP)]
        self.nmt_state = HB_PREOPERATIONAL
        if self.config.heartbeat_period > 0:
            self.next_heartbeat = now + self.config.heartbeat_period
        return out

    def next_wakeup(self) -> float:
        first_response = self.responses[0] if self.responses else math.inf
        return min(first_response, self.next_heartbeat, self.watchdog_deadline)

    def acceptance_filters(self, channel: str) -> list[dict] | None:
        c = self.codec
        ids = [c.frame_id("nmt"), c.frame_id("sync"), c.frame_id("master_heartbeat"),
               c.frame_id("command", self.config.index)]
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]

    def on_frame(self, now: float, frame: can.Message) -> list[can.Message]:
        self.stats.rx += 1
        kind = self.codec.kind_of(frame.arbitration_id)
        if kind is not None and (kind[0] in ("state", "emcy", "heartbeat")
                                 or (kind[0] == "command" and kind[1] != self.config.index)):
            return []  # other nodes' traffic: not ours to decode
        try:
            decoded = self.codec.decode(frame)
        except FrameError as exc:
            self.stats.bad_frame(exc)
            if self.codec.kind_of(frame.arbitration_id) == ("command", self.config.index):
                return [self._emcy(EMCY_PROTOCOL, REASON_MALFORMED)]
            return []
        if decoded is None:
            self.stats.unknown += 1
            return []
        kind, index, values = decoded
        if kind == "nmt":
            self._nmt(now, *self.codec.nmt_fields(values))
        elif kind == "sync":
            self._feed_watchdog(now)
            if self.pending is not None and self.nmt_state == HB_OPERATIONAL:
                if self.drive is DriveState.OPERATION_ENABLED:
                    self._set_target(now, self.pending)
                    self.commands_applied += 1
                self.pending = None
        elif kind == "master_heartbeat":
            self._feed_watchdog(now)
        elif kind == "command" and index == self.config.index:
            return self._command(now, *self.codec.command_fields(values))
        return []

    def on_timer(self, now: float) -> list[can.Message]:
        out: list[can.Message] = []
        while self.responses and self.responses[0] <= now:
            self.responses.popleft()
            out.append(self._state_frame(now))
        if now >= self.next_heartbeat:
            out.append(self.codec.heartbeat(self.config.index, self.nmt_state))
            period = self.config.heartbeat_period
            self.next_heartbeat += period * max(1, math.floor((now - self.next_heartbeat) / period) + 1)
        if now >= self.watchdog_deadline:
            self.watchdog_deadline = math.inf
            self.warning = True
            self.pending = None
            self._set_target(now, 0.0)
            out.append(self._emcy(EMCY_COMMUNICATION, REASON_WATCHDOG))
        self.stats.tx += len(out)
        return out

    # -- handlers ----------------------------------------------------------------------------
    def _nmt(self, now: float, command: int, node_id: int) -> None:
        if node_id not in (0, self.config.node_id):
            return
        if command == NMT_START:
            self.nmt_state = HB_OPERATIONAL
        elif command == NMT_STOP:
            self.nmt_state = HB_STOPPED
            self._stop_motion(now)
        elif command == NMT_PREOP:
            self.nmt_state = HB_PREOPERATIONAL
            self._stop_motion(now)
        elif command in (NMT_RESET_NODE, NMT_RESET_COMM):
            self._stop_motion(now)
            self.drive = DriveState.SWITCH_ON_DISABLED
            self.nmt_state = HB_PREOPERATIONAL
            self.warning = False

    def _stop_motion(self, now: float) -> None:
        self.pending = None
        self.watchdog_deadline = math.inf
        if self.segment.target != 0.0:
            self._set_target(now, 0.0)

    def _feed_watchdog(self, now: float) -> None:
        if self.config.watchdog_timeout > 0 and self.nmt_state == HB_OPERATIONAL:
            self.watchdog_deadline = now + self.config.watchdog_timeout

    def _command(self, now: float, controlword: int, velocity: float) -> list[can.Message]:
        if self.nmt_state != HB_OPERATIONAL:
            return []  # PDOs are not processed outside operational (CiA 301)
        self._feed_watchdog(now)
        out: list[can.Message] = []
        was_enabled = self.drive is DriveState.OPERATION_ENABLED
        self.drive = cia402.next_state(self.drive, controlword)
        enabled = self.drive is DriveState.OPERATION_ENABLED
        if was_enabled and not enabled:
            self._stop_motion(now)
            self._feed_watchdog(now)
        if not math.isfinite(velocity):
            out.append(self._emcy(EMCY_VELOCITY, REASON_NOT_FINITE))
        elif abs(velocity) > self.config.max_velocity:
            out.append(self._emcy(EMCY_VELOCITY, REASON_OUT_OF_RANGE, velocity))
        elif enabled:
            self.warning = False
            if self.config.sync_mode:
                self.pending = velocity
            else:
                self._set_target(now, velocity)
                self.commands_applied += 1
        if self.config.respond:
            self.responses.append(now + self.config.turnaround)
        self.stats.tx += len(out)
        return out

    def _state_frame(self, now: float) -> can.Message:
        q, v = self.segment.at(now)
        status = cia402.statusword(self.drive, self.warning, target_reached=(v == self.segment.target))
        return self.codec.state(self.config.index, status, q, v)

    def _emcy(self, code: int, reason: int, detail: float = 0.0) -> can.Message:
        self.emcy_sent += 1
        return self.codec.emcy(self.config.index, code, reason, detail if math.isfinite(detail) else 0.0)
