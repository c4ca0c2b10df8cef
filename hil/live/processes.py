"""The processes of a live arm: a joint, the F/T sensor, the master. Each runs one sans-IO node.

Every process takes python-can's interface, channel and bitrate (and python-can's config file), so
any of them can sit on a real bus: the master on ``socketcan``/``can0`` against real drives, or an
emulated joint standing in for a missing one on a real bus.
"""

from __future__ import annotations

import json
import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import can

from hil.config.assemble import (
    arm_codec,
    arm_model,
    check_rate,
    make_joint,
    make_master,
    make_sensor,
    make_task,
    sensor_codec,
    start_configuration,
)
from hil.config.scenario import Scenario
from hil.core.plant import PlantState
from hil.live.busopen import OpenedBus, open_bus
from hil.live.logwriter import ProcessLog
from hil.live.realtime import WakeAdvance, raise_priority, tighten_timer_slack
from hil.live.runner import NodeRunner
from hil.live.shmplant import SharedPlant
from hil.live.startgate import StartSignal, task_epoch
from hil.logs.recording import run_metadata
from hil.results.files import ChoicesCsv
from hil.results.timebase import task_time_to_ns, wall_clock_offset
from master.node import RunSummary

# The master in its run phase reads its frames in one batch at most this long before each slot (the
# lead adapts to what handing over a batch takes), and again at the slot, waking once per slot
# instead of for each frame (hil.live.runner; what it saves: docs/benchmarks.md).
FRAME_BATCH_LEAD = 150e-6
# The master's decisions go to the log, choices.csv and forces.csv at most this often (and at the
# end): a few slots' worth at a time, within the log writer's own batching (50 ms).
STREAM_EVERY = 0.005


class LiveError(RuntimeError):
    """A bus that cannot be opened, or another problem a user must fix (exit code 2)."""


@dataclass(frozen=True)
class BusArgs:
    interface: str | None = "hil"
    channel: str | None = None
    bitrate: int | None = None
    config: str | None = None  # python-can config file

    def open(self, default_channel: str, default_bitrate: int) -> can.BusABC:
        return self.open_echoing(default_channel, default_bitrate, receive_own=False).bus

    def open_echoing(self, default_channel: str, default_bitrate: int, receive_own: bool = True) -> OpenedBus:
        """The bus, with the echo of own frames if `receive_own` and the interface has it (hil.live.busopen)."""
        kwargs: dict = {}
        if self.config:
            if not Path(self.config).is_file():
                raise LiveError(f"{self.config}: python-can config file not found")
            kwargs.update(can.util.load_config(path=self.config))
        for key, value in (("interface", self.interface), ("channel", self.channel), ("bitrate", self.bitrate)):
            if value is not None:
                kwargs[key] = value
        kwargs.setdefault("interface", "hil")
        kwargs.setdefault("channel", default_channel)
        kwargs.setdefault("bitrate", default_bitrate)
        try:
            return open_bus(kwargs, receive_own)
        except (can.CanError, ValueError, ImportError, OSError, RuntimeError) as exc:
            raise LiveError(f"cannot open CAN bus {kwargs['interface']}:{kwargs['channel']}: {exc}") from exc


def _plant(name: str | None, n: int):
    return SharedPlant(name, n) if name else PlantState(n)


def run_joint(scenario: Scenario, node_id: int, bus: BusArgs, epoch: float | StartSignal, plant_name: str | None,
              sync: bool, priority: str = "realtime", poll_idle: bool = False) -> int:
    """Run one joint; `epoch` is task time 0 on CLOCK_MONOTONIC, or the start signal of `hil up`
    (waited for once the joint is set up, as in every process here)."""
    if node_id not in scenario.joints.node_ids:
        raise LiveError(f"joint id {node_id} is not in the scenario's joints.node_ids {scenario.joints.node_ids}")
    tighten_timer_slack()
    print(f"joint {node_id}: {raise_priority('device', priority, poll_idle)}", flush=True)
    index = scenario.joints.node_ids.index(node_id)
    codec = arm_codec(scenario)
    q0 = start_configuration(scenario, arm_model(scenario))
    plant = _plant(plant_name, len(q0))
    node = make_joint(scenario, index, codec, plant, sync, q0)
    epoch = task_epoch(epoch)
    return _run_on_one_bus(node, codec.channel, bus.open("arm", scenario.arm_bus.bitrate), epoch, f"joint {node_id}")


def _run_on_one_bus(node, channel: str, can_bus: can.BusABC, epoch: float, name: str) -> int:
    """Run a node on one bus until SIGINT/SIGTERM (or it finishes); 1 if its bus was lost."""
    try:
        runner = NodeRunner(node, {channel: can_bus}, epoch, wake_advance=WakeAdvance(), measure_cpu=False)
        runner.install_signal_handlers()
        runner.run()
    finally:
        can_bus.shutdown()
    if runner.fault is not None:
        print(f"{name}: fault: {runner.fault}", file=sys.stderr, flush=True)
        return 1
    return 0


def run_sensor(scenario: Scenario, bus: BusArgs, epoch: float | StartSignal, plant_name: str | None,
               priority: str = "realtime", poll_idle: bool = False) -> int:
    tighten_timer_slack()
    print(f"sensor: {raise_priority('device', priority, poll_idle)}", flush=True)
    scodec = sensor_codec(scenario)
    arm = arm_model(scenario)
    plant = _plant(plant_name, len(scenario.joints.node_ids))
    if isinstance(plant, PlantState):
        raise LiveError("the sensor emulator needs the joints' plant state: give --plant (hil up does)")
    epoch = task_epoch(epoch)  # the joints start with it
    deadline = time.monotonic() + 10.0
    while not plant.published():  # wait for every joint's first segment
        if time.monotonic() > deadline:
            raise LiveError("no joint published its state within 10 s")
        time.sleep(0.01)
    node = make_sensor(scenario, scodec, arm, plant)
    return _run_on_one_bus(node, scodec.channel, bus.open("sensor", scenario.sensor_bus.bitrate), epoch, "sensor")


def run_master(scenario: Scenario, task_name: str, scheme: str, rate: float, duration: float | None,
               arm_bus: BusArgs, sensor_bus: BusArgs | None, epoch: float | StartSignal, out: Path | None,
               boot_timeout: float = 10.0, log_flush: float = 1.0) -> int:
    """Run the master; 0 on a clean run, 1 when it stopped the arm on a fault. With `out`, every frame
    it sends or receives goes to out/log.mcap (flushed every `log_flush` s)."""
    tighten_timer_slack()
    master, codec, scodec = _build_master(scenario, task_name, scheme, rate, duration, boot_timeout)
    epoch = task_epoch(epoch)
    log, to_ns = None, None
    if out is not None:
        # the log writer is forked before the buses are opened: it holds no bus connection, and no
        # thread an interface may start can hold a lock across the fork
        log, to_ns = _open_master_log(scenario, master, task_name, scheme, rate, codec, scodec, epoch, out, log_flush)
    buses, logged_when_sent = _open_master_buses(scenario, codec, scodec, arm_bus, sensor_bus, log)
    stream = MasterStream(master, log, to_ns, out)
    runner, wall = _run_master_node(master, buses, logged_when_sent, epoch, rate, log, stream)
    if out is not None:
        write_master_outputs(master, runner, stream, out, wall)
    return _report_master(master, runner, stream, log)


def _build_master(scenario: Scenario, task_name: str, scheme: str, rate: float, duration: float | None,
                  boot_timeout: float):
    """The master node for the scenario's arm and task (the rate checked against the bus), with the
    arm's and the sensor's codecs."""
    task = make_task(scenario, task_name)
    codec = arm_codec(scenario)
    check_rate(scenario, codec, rate)
    scodec = sensor_codec(scenario)
    arm = arm_model(scenario)
    q0 = start_configuration(scenario, arm)
    master = make_master(scenario, task, scheme, rate, duration, codec, scodec, arm, q0, plant=None,
                         boot_timeout=boot_timeout)
    return master, codec, scodec


def _open_master_log(scenario: Scenario, master, task_name: str, scheme: str, rate: float, codec, scodec,
                     epoch: float, out: Path, log_flush: float):
    """The log writer of out/log.mcap, and the conversion of task time to the log's UNIX time in ns."""
    out.mkdir(parents=True, exist_ok=True)
    to_ns = task_time_to_ns(wall_clock_offset() + epoch)  # task time 0 in UNIX time
    try:
        log = ProcessLog(out / "log.mcap", run_metadata(scenario, "live", task_name, scheme, rate,
                                                        master.config.duration, "UNIX time ns (bus timestamps)",
                                                        to_ns(0.0)),
                         {codec.channel: codec.db, scodec.channel: scodec.db}, flush_interval=log_flush)
    except OSError as exc:
        raise LiveError(str(exc)) from exc
    print(f"master: logging every frame to {out / 'log.mcap'} (writer process {log.pid})", flush=True)
    return log, to_ns


def _open_master_buses(scenario: Scenario, codec, scodec, arm_bus: BusArgs, sensor_bus: BusArgs | None,
                       log: ProcessLog | None) -> tuple[dict[str, can.BusABC], set[str]]:
    """The arm bus and (unless None) the sensor bus, with the channels whose interface does not echo
    the master's frames. Own frames come back as echoes with their bus timestamps, so the log has
    every frame on the bus; on an interface without echoes they are logged when sent. A bus that
    cannot be opened closes the others and removes the log (nothing was run)."""
    buses: dict[str, can.BusABC] = {}
    logged_when_sent: set[str] = set()
    try:
        for channel, args, name, bitrate in ((codec.channel, arm_bus, "arm", scenario.arm_bus.bitrate),
                                             (scodec.channel, sensor_bus, "sensor", scenario.sensor_bus.bitrate)):
            if args is None:
                continue
            buses[channel], echoes = args.open_echoing(name, bitrate)
            if not echoes:
                logged_when_sent.add(channel)
                print(f"master: the {name} bus's interface does not echo the frames it sends: the log takes "
                      f"them when they are sent, with the time of sending", flush=True)
    except LiveError:
        for bus in buses.values():
            bus.shutdown()
        if log is not None:  # nothing was run: no log
            log.close()
            log.path.unlink(missing_ok=True)
        raise
    return buses, logged_when_sent


def _run_master_node(master, buses: dict[str, can.BusABC], logged_when_sent: set[str], epoch: float, rate: float,
                     log: ProcessLog | None, stream: MasterStream) -> tuple[NodeRunner, float]:
    """Run the master until it finishes or is stopped (SIGINT/SIGTERM, a bus lost), its decisions
    streamed out after every step; then the buses are shut down and the log closed. The runner and
    the run's wall-clock seconds."""
    next_update = [0.0]

    def after_step() -> None:  # (at most every STREAM_EVERY s: the decisions wait that long in memory)
        now = time.monotonic()
        if now < next_update[0]:
            return
        next_update[0] = now + STREAM_EVERY
        stream.update()
        if log is not None:
            log.maybe_flush()

    runner = NodeRunner(master, buses, epoch, deadline_tolerance=0.25 / rate,
                        on_interrupt=lambda now: master.stop(now, "interrupted"),
                        on_bus_lost=lambda now, channel, fault: master.stop(now, fault),
                        frame_log=(lambda channel, msg: log.frame(msg, channel)) if log else None,
                        record_log=log,
                        log_when_sent=logged_when_sent, after_step=after_step, batch_lead=FRAME_BATCH_LEAD,
                        wake_advance=WakeAdvance())
    runner.install_signal_handlers()
    t_wall = time.monotonic()
    try:
        runner.run()
    finally:
        for bus in buses.values():
            bus.shutdown()
        stream.update()
        stream.close()
        if log is not None:
            log.close()
    return runner, time.monotonic() - t_wall


def _report_master(master, runner: NodeRunner, stream: MasterStream, log: ProcessLog | None) -> int:
    """The run's end on stdout/stderr (the frames the log lacks, the fault or the summary, a log
    that failed); the exit code: 1 on a fault or a failed log, else 0."""
    if log is not None:
        for channel, (sent, echoed) in runner.missing_echoes().items():
            print(f"master: warning: the {channel} bus echoed {echoed} of the {sent} frames the master sent: "
                  f"the log lacks the others", file=sys.stderr, flush=True)
    if master.fault is not None:
        print(f"master: fault: {master.fault}", file=sys.stderr, flush=True)
    else:
        run = stream.summary()
        ran = task_time_run(master, runner, stream)
        print(f"master: done: {run.scheduled} slots in {ran:g} s of task time "
              f"({run.scheduled / ran if ran > 0 else 0.0:.1f} msg/s), {runner.stats.deadline_misses} late, "
              f"{master.skipped_slots} skipped",
              flush=True)
    if log is not None and log.error:
        print(f"master: {log.error}", file=sys.stderr, flush=True)
        return 1
    return 0 if master.fault is None else 1


def task_time_run(master, runner: NodeRunner, stream: MasterStream) -> float:
    """The task time the run lasted: its duration, or less where it was stopped (Ctrl-C, a fault)
    before the end; 0 if no slot came."""
    if stream.first_slot is None:
        return 0.0
    return max(0.0, min(master.config.duration, runner.now() - master.t0))


def write_master_outputs(master, runner: NodeRunner, stream: MasterStream, out: Path, wall: float) -> None:
    """master.json (choices.csv and forces.csv were written as the run went, by `stream`)."""
    out.mkdir(parents=True, exist_ok=True)
    run = stream.summary()
    ran = task_time_run(master, runner, stream)
    report = {"fault": master.fault, "events": stream.events(), "event_count": stream.events_total,
              "scheduled": run.scheduled, "achieved_rate": run.scheduled / ran if ran > 0 else 0.0,
              "task_time_s": ran,
              "commands_per_joint": run.commands_per_joint, "sync_frames": run.sync_frames,
              "first_slot": stream.first_slot,
              "task_start": master.t0 if stream.first_slot is not None else None,
              "skipped_slots": master.skipped_slots, "lost_buses": runner.lost,
              "malformed_frames": master.stats.malformed, "unknown_frames": master.stats.unknown,
              "wall_s": wall, **runner.stats.summary()}
    (out / "master.json").write_text(json.dumps(report, indent=2) + "\n")


class MasterStream:
    """Moves the master's decisions out of its memory as the run goes, so that a run of any length
    takes the same memory: each new choice (and measured force) goes to the log (as
    hil.logs.recording.MasterStateWriter writes them), to choices.csv (forces.csv) appended as it comes,
    and into the counts of the run's summary (`MasterLog.summary`'s), then leaves the master's
    lists. Events go to the log likewise; master.json keeps the first and the last EVENTS_KEPT of
    them (a stalled machine makes one "skipped N slot(s)" event after another: 30 000 in 10
    minutes). Without `out` nothing is written, the counts are kept all the same."""

    EVENTS_KEPT = 100

    def __init__(self, master, log, to_ns, out: Path | None) -> None:
        self.master = master
        self.log = log
        self.to_ns = to_ns
        self.events_total = 0
        self._first_events: list[tuple[float, str]] = []
        self._last_events: deque[tuple[float, str]] = deque(maxlen=self.EVENTS_KEPT)
        self._counts = [0] * master.n
        self._scheduled = self._syncs = 0
        self.first_slot: float | None = None
        self._forces_file = None
        self._choices_csv: ChoicesCsv | None = None
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
            self._choices_csv = ChoicesCsv(out / "choices.csv")
            self._forces_file = open(out / "forces.csv", "w", newline="")
            self._forces_file.write("t,force\n")

    def update(self) -> None:
        master = self.master
        choices = master.log.choices
        if choices:
            start, end = master.t0, master.t0 + master.config.duration  # fixed before the first choice
            log, to_ns, rows = self.log, self.to_ns, self._choices_csv
            if rows is not None:
                rows.add_many(choices)
            for c in choices:
                if log is not None:
                    log.master_state(to_ns(c.t), c.t, c.joint + 1, c.value, c.force, c.task_error)
                if self.first_slot is None and c.t >= 0.0:
                    self.first_slot = c.t
                if start <= c.t < end:
                    self._scheduled += 1
                    if c.joint < 0:
                        self._syncs += 1
                    else:
                        self._counts[c.joint] += 1
            choices.clear()
        forces = master.log.forces
        if forces:
            if self._forces_file is not None:  # (the rows csv.writer makes of these numbers)
                self._forces_file.write("".join(f"{t:.9g},{force:.6g}\n" for t, force in forces))
            forces.clear()
        events = master.log.events
        if events:
            for t, text in events:
                if self.log is not None:
                    self.log.event(self.to_ns(t), t, text)
                if len(self._first_events) < self.EVENTS_KEPT:
                    self._first_events.append((t, text))
                else:
                    self._last_events.append((t, text))
            self.events_total += len(events)
            events.clear()

    def events(self) -> list[str]:
        """The run's events as master.json has them: the first and last EVENTS_KEPT, the number left
        out between them (every one is in the log)."""
        left_out = self.events_total - len(self._first_events) - len(self._last_events)
        return ([f"{t:.6f} {text}" for t, text in self._first_events]
                + ([f"... {left_out} more event(s), every one in the log"] if left_out else [])
                + [f"{t:.6f} {text}" for t, text in self._last_events])

    def summary(self) -> RunSummary:
        return RunSummary(self._scheduled, list(self._counts), self._syncs)

    def close(self) -> None:
        if self._choices_csv is not None:
            self._choices_csv.close()
        if self._forces_file is not None:
            self._forces_file.close()
        self._forces_file = None
        self._choices_csv = None
