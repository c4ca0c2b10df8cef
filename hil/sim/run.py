"""One simulated experiment: build the arm from a scenario, run it in virtual time, compute metrics,
and write them (``metrics.json``, ``timeseries.csv``, ``choices.csv``)."""

from __future__ import annotations

import csv
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hil.config.assemble import ArmNodes, build_nodes
from hil.config.scenario import Scenario
from hil.core.faults import bus_faults
from hil.core.medium import Medium
from hil.logs.mcaplog import McapLog
from hil.logs.recording import MasterStateWriter, run_metadata
from hil.results.files import g9, write_choices, write_metrics
from hil.results.metrics import is_stable, rmsd, sample_times, truth_series
from hil.results.timebase import task_time_to_ns
from hil.sim.engine import Simulation, collect_leftovers, rare_collections

STARTUP = 0.05  # s of virtual time before t = 0 for boot-up and the CiA 402 enable sequence
# with injected faults, time for the master to send lost bring-up steps again (master.bringup_retry)
FAULTY_STARTUP = 0.5
DRAIN = 0.05  # s after the end of the task for the stop sequence


@dataclass
class SimResult:
    metrics: dict
    series: dict[str, np.ndarray]
    choices: list  # master.node.Choice
    nodes: ArmNodes


def simulate(scenario: Scenario, task: str, scheme: str, rate: float, duration: float | None = None,
             seed: int | None = None, log_path: Path | None = None, with_sensor: bool | None = None,
             configure: Callable[[ArmNodes], None] | None = None) -> SimResult:
    """Run one experiment; with `log_path`, record every frame of both buses and the master's state
    to an MCAP log (log time: ns since the start of the simulation, task time 0 at STARTUP, or at
    FAULTY_STARTUP where faults are injected).

    The F/T sensor runs when the task reads it or a log is written, unless `with_sensor` says
    otherwise: a free-motion task never reads the force, and the sensor is on its own bus, so
    leaving it out changes no result and saves a third of a short run's time. `configure` is called
    with the nodes before the run starts."""
    if with_sensor is None:
        with_sensor = task == "force" or log_path is not None
    collect_leftovers()
    nodes = build_nodes(scenario, task, scheme, rate, duration, seed, with_sensor=with_sensor, history=True)
    if configure is not None:  # e.g. hil.sim.oracle, which gives the master a scheduler that sees the plant
        configure(nodes)
    duration = nodes.master.config.duration
    run_seed = scenario.seed if seed is None else seed
    arm_bus = Medium(nodes.codec.channel, scenario.arm_bus.bitrate,
                     bus_faults(scenario.arm_bus.faults, run_seed, nodes.codec.channel))
    sensor_bus = Medium(nodes.sensor_codec.channel, scenario.sensor_bus.bitrate,
                        bus_faults(scenario.sensor_bus.faults, run_seed, nodes.sensor_codec.channel))
    startup = STARTUP if arm_bus.faults is None and sensor_bus.faults is None else FAULTY_STARTUP
    log = state_writer = None
    hook = None
    if log_path is not None:
        to_ns = task_time_to_ns(startup)
        log = McapLog(log_path, run_metadata(scenario, "simulation", task, scheme, rate, duration,
                                             "ns since the start of the simulation", to_ns(0.0)),
                      {nodes.codec.channel: nodes.codec.db, nodes.sensor_codec.channel: nodes.sensor_codec.db},
                      flush_interval=math.inf)
        state_writer = MasterStateWriter(log, nodes.master, to_ns)

        def hook(frame, sender):
            log.frame(frame, frame.channel, to_ns(frame.timestamp))

    sim = Simulation(nodes.all, [arm_bus, sensor_bus], t_start=-startup, t_end=duration + DRAIN,
                     done=lambda: nodes.master.finished, done_by=nodes.master, frame_hook=hook)

    def snapshot():
        return arm_bus.stats.busy_time, arm_bus.stats.frames, sensor_bus.stats.frames

    with rare_collections():  # once for the three calls (each would end with a collection)
        sim.run(until=0.0)
        b0, f0, s0 = snapshot()
        sim.run(until=duration - 1e-12)  # the task window [0, duration)
        b1, f1, s1 = snapshot()
        sim.run()
    if log is not None:
        state_writer.update()
        log.close()
    # the truth, sampled every sample_period in [0, duration), from the joints' published motion
    times = sample_times(duration, scenario.sample_period)
    series = truth_series(nodes.arm, nodes.task, nodes.surface, times, nodes.plant.positions_many(times))
    master = nodes.master
    run = master.log.summary(master.n, duration, master.t0)
    metrics = {"task": task, "scheme": scheme.upper(), "rate": rate, "duration": duration,
               "scenario": scenario.name, "seed": run_seed, **rmsd(nodes.task, series, scenario.stability.settle)}
    threshold = getattr(scenario.stability, task)
    metrics.update({
        "stable": is_stable(metrics, threshold, master.fault),
        "stable_threshold": threshold,
        "bus_load": (b1 - b0) / duration,
        "achieved_rate": run.scheduled / duration,
        "commands_per_joint": run.commands_per_joint,
        "sync_frames": run.sync_frames,
        "frames": {"arm": f1 - f0, "sensor": s1 - s0},
        "bus_max_wait_s": arm_bus.stats.max_wait,
        "fault": master.fault,
        "events": [f"{t:.6f} {text}" for t, text in master.log.events],
        "emcy": sum(j.emcy_sent for j in nodes.joints),
        "malformed_frames": sum(n.stats.malformed for n in nodes.all),
    })
    faulty = [bus for bus in (arm_bus, sensor_bus) if bus.faults is not None]
    if faulty:  # (the whole run, start-up included)
        metrics["injected_faults"] = {bus.name: {"rules": [r.spec for r in bus.faults.rules],
                                                 **bus.stats.faults_summary()} for bus in faulty}
    return SimResult(metrics, series, master.log.choices, nodes)


def write_outputs(result: SimResult, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    write_metrics(out / "metrics.json", result.metrics, nan_as_null=False)
    series = result.series
    names = result.nodes.arm.coordinates  # the task space's coordinates (x, y, z, ... or q1..qn)
    with open(out / "timeseries.csv", "w", newline="") as fh:
        writer = csv.writer(fh, lineterminator="\n")
        writer.writerow(["t", *names, *(f"err_{c}" for c in names), "force"])
        for t, position, error, force in zip(series["t"], series["p"], series["err"], series["force"]):
            writer.writerow([g9(t), *map(g9, position), *map(g9, error), g9(force)])
    write_choices(out / "choices.csv", result.choices)
