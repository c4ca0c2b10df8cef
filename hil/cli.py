"""The ``hil`` command line."""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import sys
import time
from pathlib import Path

import click

from hil.arm.kinematics import KinematicsError
from hil.config import scenario as scenarios
from hil.config.assemble import RateError
from hil.config.outputs import OutputError, check_dir, check_file, check_socket
from hil.config.scenario import ScenarioError
from hil.core.protocol import ProtocolError
from hil.live.realtime import POLICIES
from master.schedulers import SCHEMES
from master.tasks import TASKS

BAD_INPUT = 2


class Finite(click.ParamType):
    """A finite number > 0 (or >= 0 with `zero`): a run of no time, of NaN or of forever, a replay at
    speed 0, is a mistake (click's FloatRange lets NaN through)."""

    def __init__(self, name: str = "seconds", zero: bool = False) -> None:
        self.name = name
        self.zero = zero

    def convert(self, value, param, ctx):
        try:
            x = float(value)
        except (TypeError, ValueError):
            self.fail(f"{value!r} is not a number", param, ctx)
        if not math.isfinite(x) or x < 0 or (x == 0 and not self.zero):
            self.fail(f"{value!r} is not a finite number {'>= 0' if self.zero else '> 0'}", param, ctx)
        return x


POSITIVE = Finite()
BITRATE = click.IntRange(1_000, 1_000_000)  # classical CAN, bit/s


def user_errors(fn):
    """Turn the errors a user's input can cause (bad scenario, DBC, URDF, rate, bus, log) into one line
    on stderr and exit code 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from hil.live.processes import LiveError
        from hil.live.startgate import StartError
        from hil.logs.mcaplog import LogError
        from hil.sim.cluster import ClusterUnreachable

        try:
            return fn(*args, **kwargs)
        except (ScenarioError, ProtocolError, KinematicsError, RateError, LiveError, LogError, StartError,
                ClusterUnreachable, OutputError) as exc:
            click.echo(f"hil: error: {exc}", err=True)
            sys.exit(BAD_INPUT)

    return wrapper


def parse_overrides(items) -> tuple:
    """--set section.key=value -> ((section, key, value), ...), values as TOML scalars."""
    from hil.config.scenario import tomllib

    out = []
    for item in items:
        key, sep, value = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot:
            raise click.BadParameter(f"expected section.key=value, got {item!r}", param_hint="--set")
        try:
            out.append((section, name, tomllib.loads(f"v = {value.strip()}")["v"]))
        except tomllib.TOMLDecodeError:
            raise click.BadParameter(f"{item!r}: the value is not a TOML value", param_hint="--set") from None
    return tuple(out)


def load_scenario(name: str, overrides=()):
    """The scenario with its overrides, checked as a run would check it (arm, DBC, start pose) before
    any work starts."""
    from hil.config.assemble import check_scenario
    from hil.sim.sweep import apply_overrides

    s = apply_overrides(scenarios.load(name), overrides)
    check_scenario(s)
    return s


scenario_option = click.option("--scenario", "scenario_name", default="paper-sim", show_default=True,
                               help="Scenario name (shipped) or path to a TOML file.")
task_option = click.option("--task", type=click.Choice(TASKS), default="force", show_default=True)
set_option = click.option("--set", "overrides", multiple=True, metavar="SECTION.KEY=VALUE",
                          help="Override a scenario value, e.g. --set master.kp=0.005 (repeatable).")


def _check_faults(ctx, param, specs):
    from hil.core.faults import FaultError, parse_rule

    for spec in specs:
        try:
            parse_rule(spec)
        except FaultError as exc:
            raise click.BadParameter(str(exc)) from None
    return list(specs)


def fault_option(what: str):
    return click.option("--fault", "faults", multiple=True, metavar="KIND:IDS:PROBABILITY[@START-END]",
                        callback=_check_faults,
                        help=f"Inject faults on {what}: error (the frame is hit by a bit error and "
                             "retransmitted) or drop (it never reaches the wire), for identifiers IDS (* or e.g. "
                             "0x181-0x187,0x080), from START to END s of task time if given; e.g. error:*:0.01, "
                             "drop:0x183,0x703:1@2-2.5 (repeatable).")


def with_arm_faults(s, faults):
    """The scenario with `faults` added to its arm bus's."""
    if not faults:
        return s
    return dataclasses.replace(s, arm_bus=dataclasses.replace(s.arm_bus, faults=[*s.arm_bus.faults, *faults]))


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="canarm-hil")
def main() -> None:
    """Hardware-in-the-loop emulator for CAN-connected robot arms."""


@main.command("scenarios")
def list_scenarios() -> None:
    """List the shipped scenarios."""
    for name in scenarios.available():
        click.echo(name)


@main.command("eds")
@click.option("--scenario", "scenario_name", default="paper-robot", show_default=True,
              help="Scenario name (shipped) or path to a TOML file.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Folder for jointN.eds (N: node id).")
@set_option
@user_errors
def eds(scenario_name, out, overrides) -> None:
    """Write the EDS file of every joint of a scenario (CiA 306, read by any CANopen master)."""
    from hil.config.eds import write_eds

    s = load_scenario(scenario_name, parse_overrides(overrides))
    check_dir(out, inputs=[s.path])
    for path in write_eds(s, out):
        click.echo(f"wrote {path}")


@main.command()
@scenario_option
@task_option
@click.option("--scheme", type=click.Choice(sorted(SCHEMES), case_sensitive=False), default="E", show_default=True)
@click.option("--rate", type=float, default=130.0, show_default=True, help="Scheduled frames per second.")
@click.option("--duration", type=POSITIVE, default=None, help="Seconds of task time (default: the scenario's).")
@click.option("--seed", type=int, default=None, help="Random seed (default: the scenario's).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Directory for metrics.json, timeseries.csv, choices.csv and log.mcap.")
@set_option
@fault_option("the arm bus (added to the scenario's bus.arm.faults)")
@user_errors
def sim(scenario_name, task, scheme, rate, duration, seed, out, overrides, faults) -> None:
    """Run one experiment in deterministic virtual time."""
    from hil.sim.run import simulate, write_outputs

    s = with_arm_faults(load_scenario(scenario_name, parse_overrides(overrides)), faults)
    if out is not None:
        check_dir(out, inputs=[s.path], files=("metrics.json", "timeseries.csv", "choices.csv", "log.mcap"))
    t0 = time.perf_counter()
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    result = simulate(s, task, scheme.upper(), rate, duration, seed, log_path=out / "log.mcap" if out else None)
    wall = time.perf_counter() - t0
    m = result.metrics
    if out is not None:
        write_outputs(result, out)
    click.echo(f"{m['task']} scheme {m['scheme']} at {m['rate']:g} msg/s: RMSD {m['rmsd']:.4g} {m['unit']}, "
               f"{'stable' if m['stable'] else 'NOT stable'}, bus load {m['bus_load']:.1%}, "
               f"commands per joint {m['commands_per_joint']}"
               + (f", fault: {m['fault']}" if m["fault"] else "")
               + f" ({m['duration']:g} s simulated in {wall:.2f} s)")
    if out is not None:
        click.echo(f"wrote {out / 'metrics.json'}")
    if m["fault"]:
        sys.exit(1)


def parse_list(value: str, kind=str) -> list:
    try:
        items = [kind(x.strip()) for x in value.split(",") if x.strip()]
    except ValueError:
        raise click.BadParameter(f"not a comma-separated list of {kind.__name__}: {value!r}") from None
    if not items:
        raise click.BadParameter("empty list")
    return items


class progress_bar:
    """A rich progress bar fed by the sweep's progress callback (quiet when not a terminal)."""

    def __init__(self, label: str) -> None:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn, TimeRemainingColumn

        self.progress = Progress("[bold]" + label, BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                                 TimeRemainingColumn(), transient=False)
        self.task = None

    def __enter__(self):
        self.progress.__enter__()
        return self

    def __call__(self, done: int, total: int) -> None:
        if self.task is None:
            self.task = self.progress.add_task("runs", total=total)
        self.progress.update(self.task, completed=done)

    def __exit__(self, *exc):
        return self.progress.__exit__(*exc)


def on_cluster(address: str | None, command: str, work):
    """work(client): on the Dask cluster at `address` (its size and dashboard printed first), or
    work(None) on this machine; a run that fails on the cluster is a named fault, exit 1."""
    from hil.sim.cluster import ClusterError, connect, describe

    client = connect(address) if address else None
    if client is not None:
        click.echo(describe(client))
    try:
        return work(client)
    except ClusterError as exc:
        click.echo(f"hil {command}: fault: {exc}", err=True)
        sys.exit(1)
    finally:
        if client is not None:
            client.close()


@main.command()
@scenario_option
@task_option
@click.option("--schemes", default="A,B,C,D,E", show_default=True, help="Comma-separated schemes.")
@click.option("--rates", required=True, help="Comma-separated message rates (msg/s).")
@click.option("--duration", type=POSITIVE, default=None, help="Seconds of task time per run.")
@click.option("--jobs", type=click.IntRange(min=1), default=None, help="Worker processes (default: all cores).")
@click.option("--seeds", type=click.IntRange(1, 10_000), default=None,
              help="Run every point with N seeds (the scenario's seed + 0..N-1): results.csv gets a seed column, "
                   "summary.csv the mean RMSD with its 95%% confidence interval, thresholds.csv their spread.")
@click.option("--cluster", default=None, metavar="tcp://HOST:PORT",
              help="Run on the Dask scheduler at this address (default: this machine's cores).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True)
@set_option
@fault_option("the arm bus of every run (added to the scenario's bus.arm.faults)")
@user_errors
def sweep(scenario_name, task, schemes, rates, duration, jobs, seeds, cluster, out, overrides, faults) -> None:
    """Run every (scheme, rate) pair; write results.csv and thresholds.csv."""
    from hil.sim.sweep import check_grid, run_grid, sweep_specs

    scheme_list = [x.upper() for x in parse_list(schemes)]
    for x in scheme_list:
        if x not in SCHEMES:
            raise click.BadParameter(f"unknown scheme {x!r}", param_hint="--schemes")
    rate_list = parse_list(rates, float)
    overrides = parse_overrides(overrides)
    if faults:  # the runs load the scenario themselves: the rules go to them as an override
        arm_faults = with_arm_faults(load_scenario(scenario_name, overrides), faults).arm_bus.faults
        overrides = (*overrides, ("arm_bus", "faults", arm_faults))
    s = load_scenario(scenario_name, overrides)
    check_grid(scenario_name, rate_list, overrides)
    check_dir(out, inputs=[s.path], files=("results.csv", "thresholds.csv", "summary.csv"))
    seed_list = [s.seed + k for k in range(seeds)] if seeds else None
    specs = sweep_specs(scenario_name, task, scheme_list, rate_list, duration, overrides, seed_list)
    t0 = time.perf_counter()

    def work(client):
        with progress_bar(f"sweep {task}") as bar:
            return run_grid(specs, jobs=jobs, progress=bar, cluster=client)

    rows = on_cluster(cluster, "sweep", work)
    from hil.sim.seeds import write_grid

    out.mkdir(parents=True, exist_ok=True)
    limits, points = write_grid(rows, out, seeds is not None)
    written = [out / "results.csv", out / "thresholds.csv"] + ([out / "summary.csv"] if points else [])
    for row in limits:
        rate = row["min_stable_rate"]
        spread = (f" (seeds: {row['min_stable_rate_low']:g}-{row['min_stable_rate_high']:g}, "
                  f"{row['never_stable_seeds']} never)" if seeds and row["min_stable_rate_low"] is not None else "")
        click.echo(f"{task} {row['scheme']}: stable from {f'{rate:g} msg/s' if rate else 'never (in this grid)'}"
                   + spread)
    click.echo(f"{len(rows)} runs in {time.perf_counter() - t0:.1f} s; wrote {', '.join(map(str, written))}")


@main.command()
@scenario_option
@click.option("--rates", default=None, help="Comma-separated rates (default: 12 rates from 50 to 2000 msg/s).")
@click.option("--duration", type=POSITIVE, default=None, help="Seconds of task time per run (default: the scenario's).")
@click.option("--jobs", type=click.IntRange(min=1), default=None, help="Worker processes (default: all cores).")
@click.option("--cluster", default=None, metavar="tcp://HOST:PORT",
              help="Run on the Dask scheduler at this address (default: this machine's cores).")
@click.option("--seeds", type=click.IntRange(1, 10_000), default=None,
              help="Run every point with N seeds: a seed column, summary.csv with 95%% confidence intervals, "
                   "thresholds with their spread, error bars on Figs. 2-4.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True)
@user_errors
def paper(scenario_name, rates, duration, jobs, cluster, seeds, out) -> None:
    """Reproduce the paper's Section IV: CSV files, six figures, summary.json."""
    from hil.sim.paper import PAPER_RATES, reproduce
    from hil.sim.sweep import check_grid

    rate_list = parse_list(rates, float) if rates else PAPER_RATES
    s = load_scenario(scenario_name)
    check_grid(scenario_name, rate_list)
    check_dir(out, inputs=[s.path])
    t0 = time.perf_counter()

    def work(client):
        with progress_bar("paper") as bar:
            return reproduce(scenario_name, out, rate_list, duration, jobs, progress=bar, cluster=client, seeds=seeds)

    summary = on_cluster(cluster, "paper", work)
    for task in TASKS:
        lim = summary[task]["min_stable_rate"]
        click.echo(f"{task:5s} stable from: " + ", ".join(f"{k} {v:g}" if v else f"{k} never"
                                                         for k, v in sorted(lim.items())))
    click.echo(f"done in {time.perf_counter() - t0:.1f} s; wrote {out}")


def bus_options(prefix: str = "", what: str = "the bus"):
    """python-can's --interface, --channel, --bitrate and config file, optionally prefixed (--sensor-...)."""
    dash = f"--{prefix}-" if prefix else "--"
    under = f"{prefix}_" if prefix else ""

    def decorate(fn):
        fn = click.option(f"{dash}can-config", f"{under}can_config", default=None,
                          help=f"python-can config file for {what}.")(fn)
        fn = click.option(f"{dash}bitrate", f"{under}bitrate", type=BITRATE, default=None,
                          help=f"Bit rate of {what} (default: the scenario's).")(fn)
        fn = click.option(f"{dash}channel", f"{under}channel", default=None,
                          help=f"python-can channel of {what} (emulated: a bus name).")(fn)
        fn = click.option(f"{dash}interface", f"{under}interface", default=None,
                          help=f"python-can interface of {what} (default: hil, the emulated medium).")(fn)
        return fn

    return decorate


epoch_option = click.option("--epoch", type=float, default=None,
                            help="Task time 0 on CLOCK_MONOTONIC (hil up sets it; default: now + 1 s).")
start_fd_option = click.option("--start-fd", type=int, default=None, hidden=True,
                                help="hil up's start handshake (hil.live.startgate); replaces --epoch.")
plant_option = click.option("--plant", default=None, help="Shared-memory plant state name (hil up sets it).")
_priority = click.option("--priority", type=click.Choice(POLICIES), default="realtime", show_default=True,
                         help="Scheduling of the emulated hardware: SCHED_FIFO (falls back to nice -10, "
                              "then unchanged, where not permitted), nice -10, or unchanged.")
_poll_idle = click.option("--poll-idle", is_flag=True,
                          help="Hold the CPU wake-up latency at 0 while running (/dev/cpu_dma_latency, needs "
                               "root): idle CPUs poll instead of halting. Less CPU per process and quicker "
                               "wake-ups; the CPUs never sleep, and on a VM the host may stall them "
                               "(docs/benchmarks.md).")


def scheduling_options(f):
    """--priority and --poll-idle: how the emulated hardware is scheduled (hil.live.realtime)."""
    return _priority(_poll_idle(f))


def _epoch(value, start_fd=None):
    """Task time 0: hil up's start signal, --epoch, or 1 s from now."""
    if start_fd is not None:
        from hil.live.startgate import StartSignal

        return StartSignal(start_fd)
    return time.monotonic() + 1.0 if value is None else value


@main.command()
@click.option("--channel", default="arm", show_default=True, help="Bus name (or socket path).")
@click.option("--bitrate", type=BITRATE, default=500_000, show_default=True)
@click.option("--duration", type=POSITIVE, default=None, help="Stop after this many seconds.")
@click.option("--stats", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the bus statistics (JSON) here on exit.")
@click.option("--report", type=Finite(zero=True), default=0.0, help="Print statistics every N seconds.")
@click.option("--window", type=float, nargs=2, default=None, help="CLOCK_MONOTONIC window for load statistics.")
@click.option("--bridge", default=None, metavar="INTERFACE:CHANNEL",
              help="Mirror the bus onto a python-can bus with its timing, e.g. socketcan:vcan0.")
@scheduling_options
@fault_option("this bus")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the fault draws.")
@start_fd_option
@user_errors
def bus(channel, bitrate, duration, stats, report, window, bridge, priority, poll_idle, faults, seed,
        start_fd) -> None:
    """Run an emulated CAN bus (the local medium) until Ctrl-C."""
    from hil.live.busserver import run_bus
    from hil.live.startgate import StartSignal
    from hil.live.wire import socket_path

    try:
        path = socket_path(channel)
    except OSError as exc:  # the socket directory ($CANARM_HIL_DIR) cannot be made
        raise OutputError(f"--channel {channel}: no socket directory: {exc}") from None
    check_socket(path)  # before the run, as --stats: the end of a run must not be lost to a bad path
    if stats is not None:
        check_file(stats, "--stats")

    if window is not None and not (math.isfinite(window[0]) and math.isfinite(window[1]) and window[0] < window[1]):
        click.echo(f"hil: error: --window {window[0]:g} {window[1]:g}: the window must end after it starts "
                   f"(START END, seconds on CLOCK_MONOTONIC)", err=True)
        sys.exit(BAD_INPUT)
    try:
        st = run_bus(channel, bitrate, duration, stats, report, tuple(window) if window else None, bridge,
                     echo=lambda m: click.echo(m, err=True), priority=priority, poll_idle=poll_idle,
                     start=None if start_fd is None else StartSignal(start_fd), faults=faults, seed=seed)
    except RuntimeError as exc:
        click.echo(f"hil: error: {exc}", err=True)
        sys.exit(BAD_INPUT)
    err = st["timing_error_us"]
    click.echo(f"bus {channel}: {st['frames']} frames, load {st['bus_load']:.1%}, timing error p50 "
               f"{err['p50']:.0f} us, p99 {err['p99']:.0f} us, max {err['max']:.0f} us", err=True)


@main.command()
@click.option("--id", "node_id", type=click.IntRange(1, 127), required=True, help="CANopen node id of the joint.")
@scenario_option
@bus_options()
@click.option("--sync", is_flag=True, help="Synchronous mode: latch commands until SYNC.")
@epoch_option
@start_fd_option
@plant_option
@scheduling_options
@set_option
@user_errors
def joint(node_id, scenario_name, interface, channel, bitrate, can_config, sync, epoch, start_fd, plant,
          priority, poll_idle, overrides) -> None:
    """Run one emulated joint controller on a bus."""
    from hil.live.processes import BusArgs, run_joint

    s = load_scenario(scenario_name, parse_overrides(overrides))
    sys.exit(run_joint(s, node_id, BusArgs(interface, channel, bitrate, can_config), _epoch(epoch, start_fd), plant,
                       sync, priority, poll_idle))


@main.command()
@scenario_option
@bus_options()
@epoch_option
@start_fd_option
@plant_option
@scheduling_options
@set_option
@user_errors
def sensor(scenario_name, interface, channel, bitrate, can_config, epoch, start_fd, plant, priority,
           poll_idle, overrides) -> None:
    """Run the emulated F/T sensor on its bus (needs the joints' shared plant state)."""
    from hil.live.processes import BusArgs, run_sensor

    s = load_scenario(scenario_name, parse_overrides(overrides))
    sys.exit(run_sensor(s, BusArgs(interface, channel, bitrate, can_config), _epoch(epoch, start_fd), plant,
                        priority, poll_idle))


@main.command("master")
@scenario_option
@task_option
@click.option("--scheme", type=click.Choice(sorted(SCHEMES), case_sensitive=False), default="E", show_default=True)
@click.option("--rate", type=float, default=450.0, show_default=True)
@click.option("--duration", type=POSITIVE, default=None)
@bus_options(what="the arm bus")
@bus_options("sensor", what="the sensor bus")
@click.option("--no-sensor", is_flag=True, help="Run without a sensor bus (free-motion tasks).")
@click.option("--boot-timeout", type=POSITIVE, default=10.0, show_default=True,
              help="Seconds to wait for every joint's heartbeat.")
@epoch_option
@start_fd_option
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None)
@set_option
@user_errors
def master_cmd(scenario_name, task, scheme, rate, duration, interface, channel, bitrate, can_config,
               sensor_interface, sensor_channel, sensor_bitrate, sensor_can_config, no_sensor, boot_timeout,
               epoch, start_fd, out, overrides) -> None:
    """Run the master (control loop + scheduler) against emulated or real joints."""
    from hil.config.assemble import make_task
    from hil.live.processes import BusArgs, LiveError, run_master

    s = load_scenario(scenario_name, parse_overrides(overrides))
    if no_sensor and make_task(s, task).is_force:
        raise LiveError(f"--no-sensor: the {task} task needs the sensor bus (the measured force is its control "
                        f"input); leave out --no-sensor, or run --task line or osc")
    if out is not None:
        check_dir(out, inputs=[s.path], files=("master.json", "choices.csv", "forces.csv", "log.mcap"))
    sensor_bus = None if no_sensor else BusArgs(sensor_interface, sensor_channel, sensor_bitrate, sensor_can_config)
    code = run_master(s, task, scheme.upper(), rate, duration, BusArgs(interface, channel, bitrate, can_config),
                      sensor_bus, _epoch(epoch, start_fd), out, boot_timeout)
    sys.exit(code)


@main.command()
@click.option("--scenario", "scenario_name", default="paper-robot", show_default=True,
              help="Scenario name (shipped) or path to a TOML file.")
@task_option
@click.option("--scheme", type=click.Choice(sorted(SCHEMES), case_sensitive=False), default="E", show_default=True)
@click.option("--rate", type=float, default=450.0, show_default=True)
@click.option("--duration", type=POSITIVE, default=None, help="Seconds of task time (default: the scenario's).")
@click.option("--startup", type=Finite(zero=True), default=1.0, show_default=True,
              help="Seconds from the moment every process is set up to task time 0 (the master's boot-up "
                   "and enable sequence happen in them).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("runs/latest"),
              show_default=True)
@click.option("--bridge", default=None, metavar="INTERFACE:CHANNEL",
              help="Mirror the arm bus onto a python-can bus with its timing, e.g. socketcan:vcan0.")
@scheduling_options
@click.option("--pin-master/--no-pin-master", default=True, show_default=True,
              help="Give the master a CPU of its own (the last one allowed), the rest to everything else.")
@click.option("--master", "master_kind", type=click.Choice(["project", "none"]), default="project", show_default=True,
              help="none: no master; the arm runs until --duration or Ctrl-C for a CANopen master of your own.")
@click.option("--ready-timeout", type=POSITIVE, default=120.0, show_default=True,
              help="Seconds every process may take to set itself up (imports, buses): more on a slow machine.")
@set_option
@fault_option("the arm bus (added to the scenario's bus.arm.faults)")
@user_errors
def up(scenario_name, task, scheme, rate, duration, startup, out, bridge, priority, poll_idle,
       pin_master, master_kind, ready_timeout, overrides, faults) -> None:
    """Run the emulated arm: buses, one process per joint, the sensor and the master, each its own process."""
    from hil.live.supervisor import run_arm, run_arm_without_master

    s = with_arm_faults(load_scenario(scenario_name, parse_overrides(overrides)), faults)
    check_dir(out, inputs=[s.path], files=("metrics.json", "master.json", "choices.csv", "forces.csv", "log.mcap"))
    if master_kind == "none":
        result = run_arm_without_master(s, scenario_name, duration, out, echo=click.echo, bridge=bridge,
                                        priority=priority, poll_idle=poll_idle, overrides=overrides)
        if result.message:
            click.echo(f"hil: error: {result.message}" if result.exit_code == BAD_INPUT
                       else f"hil up: {result.message}", err=True)
        sys.exit(result.exit_code)
    if s.master.state == "ideal":
        click.echo("note: live, the master knows only what the state frames tell it "
                   "(master.state = \"ideal\" is for simulation)")
    result = run_arm(s, scenario_name, task, scheme.upper(), rate, duration, out, startup, echo=click.echo,
                     bridge=bridge, priority=priority, poll_idle=poll_idle, pin_master=pin_master,
                     ready_timeout=ready_timeout, overrides=overrides)
    m = result.metrics
    if m:
        err = m.get("timing_error_us") or {}
        click.echo(f"{m['task']} scheme {m['scheme']} at {m['rate']:g} msg/s (achieved {m['achieved_rate'] or 0:.1f}): "
                   f"RMSD {m['rmsd']:.4g} {m['unit']}, {'stable' if m['stable'] else 'NOT stable'}, "
                   f"bus load {(m['bus_load'] or 0):.1%}, deadline misses {m['deadline_misses']}, "
                   f"skipped slots {m['skipped_slots']}, "
                   f"timing error p50/p99/max {err.get('p50', 0):.0f}/{err.get('p99', 0):.0f}/"
                   f"{err.get('max', 0):.0f} us")
        click.echo("CPU per process (% of a core): " + ", ".join(f"{k} {v}" for k, v in m["cpu_percent"].items()))
        for bus in m.get("bus_off", {}):
            click.echo(f"bus {bus}: {m['bus_off'][bus]} bus-off(s), {m['lost_heartbeats'][bus]} heartbeat(s) lost "
                       f"(injected faults)")
        if m.get("fault"):
            click.echo(f"fault: {m['fault']}")
        click.echo(f"wrote {out / 'metrics.json'}")
    if result.message:
        click.echo(f"hil: error: {result.message}" if result.exit_code == BAD_INPUT else f"hil up: {result.message}",
                   err=True)
    sys.exit(result.exit_code)


log_argument = click.argument("log", type=click.Path(exists=True, dir_okay=False, path_type=Path))


def parse_ids(value: str | None):
    if not value:
        return None
    try:
        return {int(x, 0) for x in value.split(",") if x.strip()}
    except ValueError:
        raise click.BadParameter(f"not a comma-separated list of identifiers: {value!r}") from None


@main.command()
@log_argument
@click.option("--interface", default="hil", show_default=True, help="python-can interface to replay onto.")
@click.option("--channel", default=None, help="Channel (default: each logged bus onto the emulated bus of its name).")
@click.option("--bus", "buses", default=None, help="Replay only these logged buses (comma-separated, e.g. arm).")
@click.option("--ids", default=None, help="Replay only these identifiers (comma-separated, 0x201,0x202).")
@click.option("--speed", type=Finite("factor"), default=1.0, show_default=True, help="Time scale: 2 plays twice as fast.")
@click.option("--loop", type=click.IntRange(min=1), default=1, show_default=True, help="Play the log this many times.")
@user_errors
def replay(log, interface, channel, buses, ids, speed, loop) -> None:
    """Put a log's frames back on a bus with their original timing."""
    from hil.live.replay import replay as run_replay

    stats = run_replay(log, interface, channel, parse_list(buses) if buses else None, parse_ids(ids), speed, loop,
                       echo=lambda m: click.echo(m, err=True))
    late = stats["send_lateness_us"]
    line = (f"replayed {stats['frames']} frames of {', '.join(stats['buses'])} at x{speed:g}; send lateness "
            f"p50 {late['p50']:.0f} us, p99 {late['p99']:.0f} us, max {late['max']:.0f} us")
    eof = stats["end_of_frame_error_us"]
    if eof:
        line += f"; end-of-frame error vs log p50 {eof['p50']:.0f} us, p99 {eof['p99']:.0f} us, max {eof['max']:.0f} us"
    click.echo(line)


@main.command()
@log_argument
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True)
@user_errors
def report(log, out) -> None:
    """Metrics (JSON) and plots (PNG) from a log, without a bus."""
    from hil.logs.report import REPORT_FILES
    from hil.logs.report import report as make_report

    check_dir(out, inputs=[log], files=REPORT_FILES)
    metrics, contents = make_report(log, out)
    for text in contents.warnings:
        click.echo(f"warning: {text}", err=True)
    rmsd = metrics.get("rmsd")
    click.echo(f"{metrics['task']} scheme {metrics['scheme']}: " + ", ".join(f"{k} {v}" for k, v in metrics["frames"].items())
               + " frames" + (f", RMSD {rmsd:.4g} {metrics['unit']} ({metrics['rmsd_source']})" if rmsd is not None else "")
               + f", commands per joint {metrics['commands_per_joint']}"
               + "".join(f", faults injected on {bus}: {', '.join(rules)}"
                         for bus, rules in metrics["injected_faults"].items())
               + f"; wrote {out / 'report.json'}")


@main.group()
def log() -> None:
    """Work with MCAP logs."""


EXPORT_FORMATS = {"candump": ("CanutilsLogWriter", ".log"), "asc": ("ASCWriter", ".asc"),
                  "blf": ("BLFWriter", ".blf"), "csv": ("CSVWriter", ".csv")}


@log.command("export")
@log_argument
@click.option("--format", "fmt", type=click.Choice(sorted(EXPORT_FORMATS)), required=True)
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Output file (default: the log's name with the format's suffix).")
@click.option("--bus", "buses", default=None, help="Only these logged buses (comma-separated).")
@user_errors
def log_export(log, fmt, out, buses) -> None:
    """Export a log's frames with python-can's writers (candump, ASC, BLF, CSV)."""
    import os

    import can

    from hil.logs.mcaplog import LogError, LogStream, iter_frames

    writer_name, suffix = EXPORT_FORMATS[fmt]
    out = check_file(out or log.with_suffix(suffix), inputs=[log])
    wanted = set(parse_list(buses)) if buses else None
    stream = LogStream(log)
    # written to a file of its own beside --out, which becomes --out only once complete: a failed
    # export leaves no half file, and never touches a file --out already names
    partial = out.with_name(f".{out.name}.{os.getpid()}.partial{suffix}")
    count = 0
    try:
        with getattr(can, writer_name)(str(partial)) as writer:
            for bus, msg in iter_frames(stream):
                if wanted is None or bus in wanted:
                    writer.on_message_received(msg)
                    count += 1
        missing = sorted(wanted - set(stream.buses)) if wanted is not None else []
        if missing:
            raise LogError(f"--bus {', '.join(missing)}: {log} has no such bus; its buses: "
                           f"{', '.join(sorted(stream.buses)) or 'none (no frames)'}")
        if stream.frames == 0 and not stream.complete:
            raise LogError(f"{log}: no readable frames (damaged MCAP file: {stream.stopped})")
        os.replace(partial, out)
    finally:
        if partial.exists():
            partial.unlink()
    for text in stream.warnings():
        click.echo(f"warning: {text}", err=True)
    click.echo(f"wrote {count} frames to {out}")


def _parse_locks(ctx, param, items):
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep or not name.strip() or not math.isfinite(out.get(name.strip(), math.nan)):
            raise click.BadParameter(f"expected JOINT=VALUE (a number, rad or m), got {item!r}")
    return out


@main.command("init")
@click.option("--urdf", type=click.Path(dir_okay=False, path_type=Path), required=True, help="URDF file of the arm.")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="Scenario file to write (.toml); the arm bus's DBC is written beside it (.dbc).")
@click.option("--tool", default=None, help="Tool frame (default: the chain's last link).")
@click.option("--lock", "locks", multiple=True, metavar="JOINT=VALUE", callback=_parse_locks,
              help="Hold a joint fixed at VALUE (rad or m), e.g. a gripper's (repeatable).")
@click.option("--joints", default=None, help="Comma-separated actuated joints, base to tool (default: every movable "
                                             "joint on the chain to the tool).")
@click.option("--space", type=click.Choice(["pose", "position", "joint"]), default=None,
              help="Task space (default: pose for 6+ joints, position for 3-5, joint for 1-2).")
@click.option("--bitrate", type=BITRATE, default=1_000_000, show_default=True, help="Arm bus bit rate.")
@click.option("--force", is_flag=True, help="Overwrite the scenario and DBC if they exist.")
@user_errors
def init_cmd(urdf, out, tool, locks, joints, space, bitrate, force) -> None:
    """Write a scenario (and its DBC) for your own arm from its URDF, ready for hil sim and hil up."""
    from hil.config.scaffold import InitError, init

    if not urdf.is_file():
        raise click.BadParameter(f"no file {urdf}", param_hint="--urdf")
    check_file(out, inputs=[urdf])
    check_file(out.with_suffix(".dbc"), inputs=[urdf])
    try:
        r = init(urdf, out, tool, locks, bitrate, space, tuple(parse_list(joints)) if joints else (), force)
    except InitError as exc:
        click.echo(f"hil: error: {exc}", err=True)
        sys.exit(BAD_INPUT)
    arm, pose = r.arm, r.pose
    click.echo(f"arm: {arm.n} joints ({', '.join(arm.joint_names)}), node ids 1..{arm.n}, tool frame {arm.tool_frame!r}")
    click.echo(f"task space: {arm.space} ({', '.join(arm.coordinates)})")
    click.echo("start pose: q = [" + ", ".join(f"{x:.4f}" for x in pose.q) + "]")
    click.echo(f"  manipulability {pose.manipulability:.4g}, condition number of J {pose.condition_number:.3g} "
               f"(at most {pose.worst_condition_number:.3g} along the line)")
    click.echo(f"force task: surface at z = {r.surface_height:.4f} m; joints' velocity limit {r.max_velocity:.4g}")
    click.echo(f"arm bus at {bitrate} bit/s: about {r.capacity:.0f} command/answer pairs per second")
    click.echo(f"wrote {r.scenario} and {r.dbc}")
    click.echo(f"next: hil sim --scenario {r.scenario} --task line --scheme E --rate 500")


@main.command()
@scenario_option
@set_option
@user_errors
def show(scenario_name, overrides) -> None:
    """Print a scenario as it was read (after validation and any --set)."""
    s = load_scenario(scenario_name, parse_overrides(overrides))
    click.echo(json.dumps(dataclasses.asdict(s), indent=2, default=str))


def run(args=None) -> int:
    """The command line, with click's own usage errors (an unknown option, a bad value) turned into
    one `hil: error: ...` line and exit code 2, as every other user error."""
    try:
        code = main.main(args=args, prog_name="hil", standalone_mode=False)
    except click.exceptions.NoArgsIsHelpError as exc:  # `hil` alone: the help, as click prints it
        click.echo(exc.format_message(), err=True)
        return exc.exit_code
    except click.ClickException as exc:
        click.echo(f"hil: error: {exc.format_message()}", err=True)
        return exc.exit_code
    except click.exceptions.Abort:
        click.echo("hil: aborted", err=True)
        return 1
    return code if isinstance(code, int) else 0


def entry() -> None:
    """Console entry point. HIL_PROFILE=DIR writes a cProfile file per process into DIR (for developers)."""
    import os

    profile_dir = os.environ.get("HIL_PROFILE")
    if not profile_dir:
        sys.exit(run())
    import cProfile

    profiler = cProfile.Profile()
    try:
        sys.exit(profiler.runcall(run))
    finally:
        name = "-".join(a.strip("-") for a in sys.argv[1:3]) or "hil"
        profiler.dump_stats(os.path.join(profile_dir, f"{name}-{os.getpid()}.prof"))


if __name__ == "__main__":  # pragma: no cover
    entry()
