"""``hil bus``, ``hil joint``, ``hil sensor``, ``hil master``, ``hil up``: the live runtime's processes
and the arm they make up."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import click

from hil.cli.common import (
    BAD_INPUT,
    BITRATE,
    POSITIVE,
    Finite,
    fault_option,
    load_scenario,
    parse_overrides,
    scenario_option,
    set_option,
    task_option,
    user_errors,
    with_arm_faults,
)
from hil.config.outputs import OutputError, check_dir, check_file, check_socket
from hil.live.realtime import POLICIES
from master.schedulers import SCHEMES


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


@click.command()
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
        bus_stats = run_bus(channel, bitrate, duration, stats, report, tuple(window) if window else None, bridge,
                     echo=lambda metrics: click.echo(metrics, err=True), priority=priority, poll_idle=poll_idle,
                     start=None if start_fd is None else StartSignal(start_fd), faults=faults, seed=seed)
    except RuntimeError as exc:
        click.echo(f"hil: error: {exc}", err=True)
        sys.exit(BAD_INPUT)
    err = bus_stats["timing_error_us"]
    click.echo(f"bus {channel}: {bus_stats['frames']} frames, load {bus_stats['bus_load']:.1%}, timing error p50 "
               f"{err['p50']:.0f} us, p99 {err['p99']:.0f} us, max {err['max']:.0f} us", err=True)


@click.command()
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

    scenario = load_scenario(scenario_name, parse_overrides(overrides))
    sys.exit(run_joint(scenario, node_id, BusArgs(interface, channel, bitrate, can_config), _epoch(epoch, start_fd),
                       plant, sync, priority, poll_idle))


@click.command()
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

    scenario = load_scenario(scenario_name, parse_overrides(overrides))
    sys.exit(run_sensor(scenario, BusArgs(interface, channel, bitrate, can_config), _epoch(epoch, start_fd), plant,
                        priority, poll_idle))


@click.command("master")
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

    scenario = load_scenario(scenario_name, parse_overrides(overrides))
    if no_sensor and make_task(scenario, task).is_force:
        raise LiveError(f"--no-sensor: the {task} task needs the sensor bus (the measured force is its control "
                        f"input); leave out --no-sensor, or run --task line or osc")
    if out is not None:
        check_dir(out, inputs=[scenario.path], files=("master.json", "choices.csv", "forces.csv", "log.mcap"))
    sensor_bus = None if no_sensor else BusArgs(sensor_interface, sensor_channel, sensor_bitrate, sensor_can_config)
    code = run_master(scenario, task, scheme.upper(), rate, duration, BusArgs(interface, channel, bitrate, can_config),
                      sensor_bus, _epoch(epoch, start_fd), out, boot_timeout)
    sys.exit(code)


@click.command()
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

    scenario = with_arm_faults(load_scenario(scenario_name, parse_overrides(overrides)), faults)
    check_dir(out, inputs=[scenario.path],
              files=("metrics.json", "master.json", "choices.csv", "forces.csv", "log.mcap"))
    if master_kind == "none":
        result = run_arm_without_master(scenario, scenario_name, duration, out, echo=click.echo, bridge=bridge,
                                        priority=priority, poll_idle=poll_idle, overrides=overrides)
        if result.message:
            click.echo(f"hil: error: {result.message}" if result.exit_code == BAD_INPUT
                       else f"hil up: {result.message}", err=True)
        sys.exit(result.exit_code)
    if scenario.master.state == "ideal":
        click.echo("note: live, the master knows only what the state frames tell it "
                   "(master.state = \"ideal\" is for simulation)")
    result = run_arm(scenario, scenario_name, task, scheme.upper(), rate, duration, out, startup, echo=click.echo,
                     bridge=bridge, priority=priority, poll_idle=poll_idle, pin_master=pin_master,
                     ready_timeout=ready_timeout, overrides=overrides)
    metrics = result.metrics
    if metrics:
        err = metrics.get("timing_error_us") or {}
        click.echo(f"{metrics['task']} scheme {metrics['scheme']} at {metrics['rate']:g} msg/s "
                   f"(achieved {metrics['achieved_rate'] or 0:.1f}): "
                   f"RMSD {metrics['rmsd']:.4g} {metrics['unit']}, {'stable' if metrics['stable'] else 'NOT stable'}, "
                   f"bus load {(metrics['bus_load'] or 0):.1%}, deadline misses {metrics['deadline_misses']}, "
                   f"skipped slots {metrics['skipped_slots']}, "
                   f"timing error p50/p99/max {err.get('p50', 0):.0f}/{err.get('p99', 0):.0f}/"
                   f"{err.get('max', 0):.0f} us")
        click.echo("CPU per process (% of a core): " + ", ".join(f"{k} {v}" for k, v in metrics["cpu_percent"].items()))
        for bus in metrics.get("bus_off", {}):
            click.echo(f"bus {bus}: {metrics['bus_off'][bus]} bus-off(s), "
                       f"{metrics['lost_heartbeats'][bus]} heartbeat(s) lost (injected faults)")
        if metrics.get("fault"):
            click.echo(f"fault: {metrics['fault']}")
        click.echo(f"wrote {out / 'metrics.json'}")
    if result.message:
        click.echo(f"hil: error: {result.message}" if result.exit_code == BAD_INPUT else f"hil up: {result.message}",
                   err=True)
    sys.exit(result.exit_code)
