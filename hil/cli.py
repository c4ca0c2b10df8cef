"""The ``hil`` command line."""

from __future__ import annotations

import functools
import json
import sys
import time
from pathlib import Path

import click

from hil import scenario as scenarios
from hil.assemble import RateError
from hil.kinematics import KinematicsError
from hil.protocol import ProtocolError
from hil.scenario import ScenarioError
from master.schedulers import SCHEMES
from master.tasks import TASKS

BAD_INPUT = 2


def user_errors(fn):
    """Turn the errors a user's input can cause into one line on stderr and exit code 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (ScenarioError, ProtocolError, KinematicsError, RateError) as exc:
            click.echo(f"hil: error: {exc}", err=True)
            sys.exit(BAD_INPUT)

    return wrapper


def load_scenario(name: str):
    return scenarios.load(name)


scenario_option = click.option("--scenario", "scenario_name", default="paper-sim", show_default=True,
                               help="Scenario name (shipped) or path to a TOML file.")
task_option = click.option("--task", type=click.Choice(TASKS), default="force", show_default=True)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="canarm-hil")
def main() -> None:
    """Hardware-in-the-loop emulator for CAN-connected robot arms."""


@main.command("scenarios")
def list_scenarios() -> None:
    """List the shipped scenarios."""
    for name in scenarios.available():
        click.echo(name)


@main.command()
@scenario_option
@task_option
@click.option("--scheme", type=click.Choice(sorted(SCHEMES), case_sensitive=False), default="E", show_default=True)
@click.option("--rate", type=float, default=130.0, show_default=True, help="Scheduled frames per second.")
@click.option("--duration", type=float, default=None, help="Seconds of task time (default: the scenario's).")
@click.option("--seed", type=int, default=None, help="Random seed (default: the scenario's).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Directory for metrics.json, timeseries.csv and choices.csv.")
@user_errors
def sim(scenario_name, task, scheme, rate, duration, seed, out) -> None:
    """Run one experiment in deterministic virtual time."""
    from hil.simrun import simulate, write_outputs

    s = load_scenario(scenario_name)
    t0 = time.perf_counter()
    result = simulate(s, task, scheme.upper(), rate, duration, seed)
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


@main.command()
@scenario_option
def show(scenario_name) -> None:
    """Print a scenario as it was read (after validation)."""
    import dataclasses

    s = load_scenario(scenario_name)
    click.echo(json.dumps(dataclasses.asdict(s), indent=2, default=str))


if __name__ == "__main__":  # pragma: no cover
    main()
