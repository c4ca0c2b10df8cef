"""Wake-ups per second and CPU of every process of a `hil up` run.

    .venv/bin/python benchmarks/bench_wakeups.py                              # force, E, 1200 msg/s, 10 s
    .venv/bin/python benchmarks/bench_wakeups.py --rate 450 --duration 20 -- --poll-idle

Runs `hil up` (paper-robot; arguments after `--` go to it) and, over the middle of its task window,
samples every process it started: voluntary context switches per second (each is the process going
to sleep, so one wake-up: a timer, a socket, a futex) and CPU (% of one core). Reports figures;
asserts nothing. Uses a private socket directory and a temporary output directory.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time

import psutil


def role(proc: psutil.Process) -> str:
    """A short name for one of hil up's processes: its hil subcommand (with its bus or joint), else
    what it runs."""
    try:
        args = proc.cmdline()
    except psutil.Error:
        return "?"
    if "hil.cli" not in args:
        return "helper"  # (the master's log writer, multiprocessing's helpers)
    words = args[args.index("hil.cli") + 1:]
    command = words[0] if words else "?"
    if command == "up":
        return "supervisor"
    for option in ("--id", "--channel"):
        if option in words and words.index(option) + 1 < len(words):
            return f"{command} {words[words.index(option) + 1]}"
    return command


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="force")
    ap.add_argument("--scheme", default="E")
    ap.add_argument("--rate", type=float, default=1200.0)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("up_args", nargs="*", help="more arguments for hil up (after --)")
    args = ap.parse_args()
    print(f"# {time.strftime('%Y-%m-%d %H:%M')} {platform.node()} {os.cpu_count()} cores, python "
          f"{platform.python_version()}, load average {os.getloadavg()[0]:.1f}")
    with tempfile.TemporaryDirectory(prefix="wake") as tmp:
        env = {**os.environ, "CANARM_HIL_DIR": tmp, "PYTHONUNBUFFERED": "1"}  # its lines as they come
        up = subprocess.Popen([sys.executable, "-m", "hil.cli", "up", "--task", args.task, "--scheme", args.scheme,
                               "--rate", str(args.rate), "--duration", str(args.duration), "--out", f"{tmp}/out",
                               *args.up_args], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        parent = psutil.Process(up.pid)
        # the task window starts once every process is up; sample its middle half
        deadline = time.monotonic() + 180
        lines = []
        assert up.stdout is not None
        for line in up.stdout:
            lines.append(line)
            if "every process is ready" in line or time.monotonic() > deadline:
                break  # the task starts 1 s later (hil up --startup)
        time.sleep(1.0 + args.duration / 4)
        procs = [parent, *parent.children(recursive=True)]
        before = {}
        for p in procs:
            try:
                before[p.pid] = (p.num_ctx_switches(), p.cpu_times(), time.monotonic())
            except psutil.Error:
                pass
        time.sleep(args.duration / 2)
        rows = []
        for p in procs:
            try:
                ctx, cpu, now = p.num_ctx_switches(), p.cpu_times(), time.monotonic()
            except psutil.Error:
                continue
            if p.pid not in before:
                continue
            ctx0, cpu0, t0 = before[p.pid]
            span = now - t0
            rows.append((role(p), (ctx.voluntary - ctx0.voluntary) / span, (ctx.involuntary - ctx0.involuntary) / span,
                         100 * (cpu.user + cpu.system - cpu0.user - cpu0.system) / span))
        rest = up.communicate(timeout=args.duration + 120)[0]
    print(f"hil up --task {args.task} --scheme {args.scheme} --rate {args.rate:g} --duration {args.duration:g} "
          + " ".join(args.up_args))
    print(f"{'process':>12s} {'wake-ups/s':>11s} {'preempted/s':>12s} {'CPU %':>6s}")
    for name, vol, invol, cpu in sorted(rows):
        print(f"{name:>12s} {vol:11.0f} {invol:12.0f} {cpu:6.1f}")
    if up.returncode:
        print("".join(lines) + rest, file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
