"""``hil scenarios``, ``hil show``, ``hil eds``, ``hil init``: the scenarios and your own arm."""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path

import click

from hil.cli.common import (
    BAD_INPUT,
    BITRATE,
    load_scenario,
    parse_list,
    parse_overrides,
    scenario_option,
    set_option,
    user_errors,
)
from hil.config import scenario as scenarios
from hil.config.outputs import check_dir, check_file


@click.command("scenarios")
def list_scenarios() -> None:
    """List the shipped scenarios."""
    for name in scenarios.available():
        click.echo(name)


@click.command("eds")
@click.option("--scenario", "scenario_name", default="paper-robot", show_default=True,
              help="Scenario name (shipped) or path to a TOML file.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Folder for jointN.eds (N: node id).")
@set_option
@user_errors
def eds(scenario_name, out, overrides) -> None:
    """Write the EDS file of every joint of a scenario (CiA 306, read by any CANopen master)."""
    from hil.config.eds import write_eds

    scenario = load_scenario(scenario_name, parse_overrides(overrides))
    check_dir(out, inputs=[scenario.path])
    for path in write_eds(scenario, out):
        click.echo(f"wrote {path}")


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


@click.command("init")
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
        scaffold = init(urdf, out, tool, locks, bitrate, space, tuple(parse_list(joints, option="--joints")) if joints else (), force)
    except InitError as exc:
        click.echo(f"hil: error: {exc}", err=True)
        sys.exit(BAD_INPUT)
    arm, pose = scaffold.arm, scaffold.pose
    click.echo(f"arm: {arm.n} joints ({', '.join(arm.joint_names)}), node ids 1..{arm.n}, "
               f"tool frame {arm.tool_frame!r}")
    click.echo(f"task space: {arm.space} ({', '.join(arm.coordinates)})")
    click.echo("start pose: q = [" + ", ".join(f"{x:.4f}" for x in pose.q) + "]")
    click.echo(f"  manipulability {pose.manipulability:.4g}, condition number of J {pose.condition_number:.3g} "
               f"(at most {pose.worst_condition_number:.3g} along the line)")
    click.echo(f"force task: surface at z = {scaffold.surface_height:.4f} m; "
               f"joints' velocity limit {scaffold.max_velocity:.4g}")
    click.echo(f"arm bus at {bitrate} bit/s: about {scaffold.capacity:.0f} command/answer pairs per second")
    click.echo(f"wrote {scaffold.scenario} and {scaffold.dbc}")
    click.echo(f"next: hil sim --scenario {scaffold.scenario} --task line --scheme E --rate 500")


@click.command()
@scenario_option
@set_option
@user_errors
def show(scenario_name, overrides) -> None:
    """Print a scenario as it was read (after validation and any --set)."""
    scenario = load_scenario(scenario_name, parse_overrides(overrides))
    click.echo(json.dumps(dataclasses.asdict(scenario), indent=2, default=str))
