"""``hil replay``, ``hil report``, ``hil log export``: what is done with a run's MCAP log."""

from __future__ import annotations

from pathlib import Path

import click

from hil.cli.common import Finite, parse_list, user_errors
from hil.config.outputs import check_dir, check_file

log_argument = click.argument("log", type=click.Path(exists=True, dir_okay=False, path_type=Path))


def parse_ids(value: str | None):
    if not value:
        return None
    try:
        return {int(x, 0) for x in value.split(",") if x.strip()}
    except ValueError:
        raise click.BadParameter(f"not a comma-separated list of identifiers: {value!r}") from None


@click.command()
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

    stats = run_replay(log, interface, channel, parse_list(buses, option="--bus") if buses else None, parse_ids(ids), speed, loop,
                       echo=lambda metrics: click.echo(metrics, err=True))
    late = stats["send_lateness_us"]
    line = (f"replayed {stats['frames']} frames of {', '.join(stats['buses'])} at x{speed:g}; send lateness "
            f"p50 {late['p50']:.0f} us, p99 {late['p99']:.0f} us, max {late['max']:.0f} us")
    eof = stats["end_of_frame_error_us"]
    if eof:
        line += f"; end-of-frame error vs log p50 {eof['p50']:.0f} us, p99 {eof['p99']:.0f} us, max {eof['max']:.0f} us"
    if stats.get("timed"):  # handed to the bus ahead of their start times (hil.live.replay)
        line += f"; timed: handed over at least {stats['least_ahead_s'] * 1e3:.1f} ms ahead, {stats['late']} late"
    click.echo(line)


@click.command()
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


@click.group()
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
    wanted = set(parse_list(buses, option="--bus")) if buses else None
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
