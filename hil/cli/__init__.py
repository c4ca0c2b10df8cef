"""The ``hil`` command line: the main group, with one module per command group (hil.cli.config:
scenarios and your own arm; hil.cli.experiments: the simulator and its studies; hil.cli.live: the live
runtime; hil.cli.logs: logs), and the entry point that turns every user error into one
``hil: error:`` line and exit code 2."""

from __future__ import annotations

import sys

import click

from hil.cli import config, experiments, live, logs
from hil.cli.common import with_arm_faults

__all__ = ["entry", "main", "run", "with_arm_faults"]


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="canarm-hil")
def main() -> None:
    """Hardware-in-the-loop emulator for CAN-connected robot arms."""


for command in (config.list_scenarios, config.show, config.eds, config.init_cmd,
                experiments.sim, experiments.sweep, experiments.paper,
                live.bus, live.joint, live.sensor, live.master_cmd, live.up,
                logs.replay, logs.report, logs.log):
    main.add_command(command)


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
