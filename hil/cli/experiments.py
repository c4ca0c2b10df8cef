"""``hil sim``, ``hil sweep``, ``hil paper``: the simulator and the studies run on it."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import click

from hil.cli.common import (
    POSITIVE,
    fault_option,
    load_scenario,
    parse_list,
    parse_overrides,
    scenario_option,
    set_option,
    task_option,
    user_errors,
    with_arm_faults,
)
from hil.config.outputs import check_dir
from master.schedulers import SCHEMES
from master.tasks import TASKS


@click.command()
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

    scenario = with_arm_faults(load_scenario(scenario_name, parse_overrides(overrides)), faults)
    if out is not None:
        check_dir(out, inputs=[scenario.path], files=("metrics.json", "timeseries.csv", "choices.csv", "log.mcap"))
    t0 = time.perf_counter()
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    result = simulate(scenario, task, scheme.upper(), rate, duration, seed, log_path=out / "log.mcap" if out else None)
    wall = time.perf_counter() - t0
    metrics = result.metrics
    if out is not None:
        write_outputs(result, out)
    click.echo(f"{metrics['task']} scheme {metrics['scheme']} at {metrics['rate']:g} msg/s: "
               f"RMSD {metrics['rmsd']:.4g} {metrics['unit']}, "
               f"{'stable' if metrics['stable'] else 'NOT stable'}, bus load {metrics['bus_load']:.1%}, "
               f"commands per joint {metrics['commands_per_joint']}"
               + (f", fault: {metrics['fault']}" if metrics["fault"] else "")
               + f" ({metrics['duration']:g} s simulated in {wall:.2f} s)")
    if out is not None:
        click.echo(f"wrote {out / 'metrics.json'}")
    if metrics["fault"]:
        sys.exit(1)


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


@click.command()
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

    scheme_list = [x.upper() for x in parse_list(schemes, option="--schemes")]
    for x in scheme_list:
        if x not in SCHEMES:
            raise click.BadParameter(f"unknown scheme {x!r}", param_hint="--schemes")
    rate_list = parse_list(rates, float, "--rates")
    overrides = parse_overrides(overrides)
    if faults:  # the runs load the scenario themselves: the rules go to them as an override
        arm_faults = with_arm_faults(load_scenario(scenario_name, overrides), faults).arm_bus.faults
        overrides = (*overrides, ("arm_bus", "faults", arm_faults))
    scenario = load_scenario(scenario_name, overrides)
    check_grid(scenario_name, rate_list, overrides)
    check_dir(out, inputs=[scenario.path], files=("results.csv", "thresholds.csv", "summary.csv"))
    seed_list = [scenario.seed + k for k in range(seeds)] if seeds else None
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


@click.command()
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

    rate_list = parse_list(rates, float, "--rates") if rates else PAPER_RATES
    scenario = load_scenario(scenario_name)
    check_grid(scenario_name, rate_list)
    check_dir(out, inputs=[scenario.path])
    t0 = time.perf_counter()

    def work(client):
        with progress_bar("paper") as bar:
            return reproduce(scenario_name, out, rate_list, duration, jobs, progress=bar, cluster=client, seeds=seeds)

    summary = on_cluster(cluster, "paper", work)
    for task in TASKS:
        limits = summary[task]["min_stable_rate"]
        click.echo(f"{task:5s} stable from: " + ", ".join(f"{k} {v:g}" if v else f"{k} never"
                                                         for k, v in sorted(limits.items())))
    click.echo(f"done in {time.perf_counter() - t0:.1f} s; wrote {out}")
