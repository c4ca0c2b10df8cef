"""What the runtimes record in a run's MCAP log besides the frames: metadata and the master's state.

Recording is the runtime's job (it owns files); the master node only keeps its decisions in memory
(`MasterNode.log`), and `MasterStateWriter` copies what is new into the log.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from importlib import metadata as importlib_metadata

from hil.config.scenario import Scenario
from hil.logs.mcaplog import McapLog


def software_version() -> str:
    try:
        return importlib_metadata.version("canarm-hil")
    except importlib_metadata.PackageNotFoundError:  # pragma: no cover - running from a source tree
        return "unknown"


def run_metadata(s: Scenario, runtime: str, task: str, scheme: str, rate: float, duration: float,
                 time_base: str, task_time_zero_ns: int) -> dict[str, str]:
    text = s.path.read_text(encoding="utf-8") if s.path else ""
    return {"software": "canarm-hil", "version": software_version(), "runtime": runtime,
            "scenario": s.name, "scenario_file": str(s.path), "scenario_toml": text, "task": task,
            "scheme": scheme, "rate": repr(rate), "duration": repr(duration), "seed": str(s.seed),
            "bitrate_arm": str(s.arm_bus.bitrate), "bitrate_sensor": str(s.sensor_bus.bitrate),
            "joint_ids": ",".join(map(str, s.joints.node_ids)), "force_target": repr(s.task.force_target),
            "faults_arm": json.dumps(s.arm_bus.faults), "faults_sensor": json.dumps(s.sensor_bus.faults),
            "time_base": time_base, "task_time_zero_ns": str(task_time_zero_ns)}


class MasterStateWriter:
    """Writes the master's new decisions and events to the log (an McapLog, or the live master's
    hil.live.logwriter.ProcessLog, which has its writing methods); call `update()` as often as
    convenient."""

    def __init__(self, log: McapLog, master, to_ns: Callable[[float], int]) -> None:
        self.log = log
        self.master = master
        self.to_ns = to_ns
        self._choices = 0
        self._events = 0

    def update(self) -> None:
        choices = self.master.log.choices
        for c in choices[self._choices:]:
            self.log.master_state(self.to_ns(c.t), c.t, c.joint + 1, c.value, c.force, c.task_error)
        self._choices = len(choices)
        events = self.master.log.events
        for t, text in events[self._events:]:
            self.log.event(self.to_ns(t), t, text)
        self._events = len(events)
