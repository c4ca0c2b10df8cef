"""Force/torque sensor emulator, as a sans-IO node on its own bus.

It samples at a fixed rate: reads the arm's true joint positions from the plant store, computes the
tool height with the arm model and the contact force with the world model, adds optional Gaussian
noise (seeded, so runs stay reproducible), and sends one force frame per sample.

On the simulator's plant store, the sample runs compiled (firmware_emu/_csensor.c: the same
operations as `measure` and `SensorCodec.force`, in their order); `measure` is its reference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import can
import numpy as np

from firmware_emu.world import Surface
from hil.arm.kinematics import ArmModel
from hil.core.node import Node, own_methods
from hil.core.plant import PlantState
from hil.core.protocol import HB_OPERATIONAL, SensorCodec

try:
    from firmware_emu import _csensor
except ImportError:  # not built: the Python sample
    _csensor = None  # type: ignore[assignment]

_PROFILES = {"steps": 0, "bump": 1}
_NMT_ONLY = [{"can_id": 0x000, "can_mask": 0x7FF, "extended": False}]


@dataclass(frozen=True)
class SensorConfig:
    rate: float = 1000.0  # samples per second
    noise: float = 0.0  # N, standard deviation
    heartbeat_period: float = 0.1
    seed: int = 0
    phase: float = 0.0  # s, offset of the first sample


class SensorNode(Node):
    name = "ftsensor"

    def __init__(self, config: SensorConfig, codec: SensorCodec, arm: ArmModel, plant: PlantState,
                 surface: Surface) -> None:
        super().__init__()
        self.config = config
        self.codec = codec
        self.arm = arm
        self.plant = plant
        self.surface = surface
        self.channels = (codec.channel,)
        self.rng = np.random.default_rng(config.seed)
        self.next_sample = math.inf
        self.next_heartbeat = math.inf
        self.counter = 0
        self._sampler = self._compiled_sampler()
        if self._sampler is not None:  # its step makes on_timer's frame when only a sample is due
            self._sampler.bind(codec._force.frame_id, codec.channel, can.Message, float(config.rate))
        self.steady = self._sampler if own_methods(self, SensorNode) else None

    def _compiled_sampler(self):
        """The compiled sample where its parts are compiled (the plant's terms, the arm's chain, the
        force message's layout) and the surface's profile is known; else None (`measure`)."""
        terms = self.plant._compiled if _csensor is not None and isinstance(self.plant, PlantState) else None
        encoding = self.codec.force_encoding()
        s = self.surface
        if terms is None or self.arm._compiled is None or encoding is None or s.profile not in _PROFILES:
            return None
        try:
            return _csensor.Sampler(terms, self.arm._compiled, np.empty(self.arm.n),
                                    (s.height, s.step, s.omega, s.stiffness, _PROFILES[s.profile], s.bump_start,
                                     s.bump_end), self.config.noise, self.rng.standard_normal, *encoding)
        except (TypeError, ValueError, OverflowError):  # a value the C types cannot hold (a range of None)
            return None

    def start(self, now: float) -> list[can.Message]:
        self.t_first = now + self.config.phase + 1.0 / self.config.rate
        self.next_sample = self.t_first
        if self.config.heartbeat_period > 0:
            self.next_heartbeat = now + self.config.heartbeat_period
        return [self.codec.heartbeat(0)]

    def measure(self, t: float) -> float:
        tool_z = self.arm.tool_height(self.plant.positions(t))
        force = self.surface.force(t, tool_z)
        if self.config.noise > 0:
            force += self.config.noise * float(self.rng.standard_normal())
        return force

    def next_wakeup(self) -> float:
        return min(self.next_sample, self.next_heartbeat)

    def acceptance_filters(self, channel: str) -> list[dict] | None:
        return _NMT_ONLY  # it needs no input (the same list each time: a runtime compares it)

    def on_frame(self, now: float, frame: can.Message) -> list[can.Message]:
        self.stats.rx += 1
        return []

    def on_timer(self, now: float) -> list[can.Message]:
        if self._sampler is not None:
            steady = self._sampler.step(self, now)
            if steady is not None:
                return steady
        out = []
        if now >= self.next_sample:
            data = self._sampler.sample(now, self.counter) if self._sampler is not None else None
            out.append(self.codec.force_frame(data) if data is not None
                       else self.codec.force(0.0, 0.0, self.measure(now), self.counter))
            self.counter += 1
            self.next_sample = self.t_first + self.counter / self.config.rate
        if now >= self.next_heartbeat:
            out.append(self.codec.heartbeat(HB_OPERATIONAL))
            self.next_heartbeat += self.config.heartbeat_period
        self.stats.tx += len(out)
        return out
