"""What every command group of the ``hil`` command line shares: the user-error rule (one
``hil: error:`` line, exit code 2), the scenario and its overrides, the options several groups take."""

from __future__ import annotations

import dataclasses
import functools
import math
import sys

import click

from hil.arm.kinematics import KinematicsError
from hil.config import scenario as scenarios
from hil.config.assemble import RateError
from hil.config.outputs import OutputError
from hil.config.scenario import ScenarioError
from hil.core.protocol import ProtocolError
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

    scenario = apply_overrides(scenarios.load(name), overrides)
    check_scenario(scenario)
    return scenario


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


def with_arm_faults(scenario, faults):
    """The scenario with `faults` added to its arm bus's."""
    if not faults:
        return scenario
    arm_bus = dataclasses.replace(scenario.arm_bus, faults=[*scenario.arm_bus.faults, *faults])
    return dataclasses.replace(scenario, arm_bus=arm_bus)


def parse_list(value: str, kind=str, option: str | None = None) -> list:
    """A comma-separated option's values; a bad one is click's usage error naming `option`."""
    try:
        items = [kind(x.strip()) for x in value.split(",") if x.strip()]
    except ValueError:
        raise click.BadParameter(f"not a comma-separated list of {kind.__name__}: {value!r}",
                                 param_hint=option) from None
    if not items:
        raise click.BadParameter("empty list", param_hint=option)
    return items
