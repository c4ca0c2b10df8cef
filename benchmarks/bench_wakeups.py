"""Wake-ups per second and CPU of every process of a `hil up` run, optionally side by side with
another checkout of the project.

    .venv/bin/python benchmarks/bench_wakeups.py                              # force, E, 1200 msg/s, 10 s
    .venv/bin/python benchmarks/bench_wakeups.py --rate 450 --duration 20 -- --poll-idle
    .venv/bin/python benchmarks/bench_wakeups.py --duration 30 --pairs 3 --against /tmp/base
        # 3 pairs of 30 s runs, this tree and /tmp/base alternating (base, this; this, base; ...)

Runs `hil up` (paper-robot; arguments after `--` go to it) and, over the middle of its task window,
samples every process it started: voluntary context switches per second (each is the process going
to sleep, so one wake-up: a timer, a socket, a futex), preemptions per second and CPU (% of one
core). From the run's metrics.json it adds hil up's own CPU figures over the whole task window, the
arm bus's timing error against the model (p50/p99/max), the frames lost (commands without an
answer) and the achieved rate. Groups: "hardware" is the buses, joints and sensor together,
"master+log" the master with its log writer (the issue's aims: <= 40% and <= 25% of a core).

`--against DIR` runs the project in DIR (a checkout, e.g. `git archive COMMIT | tar -x -C DIR`, with
its compiled medium copied in or built) with this tree's interpreter and packages, DIR first on
PYTHONPATH; runs alternate and the table gives per-run figures, medians and the ratio this / DIR.
Reports figures; asserts nothing. Uses a private socket directory and a temporary output directory
per run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

HARDWARE = ("bus ", "joint ", "sensor ")  # the emulated hardware's roles (prefixes)
MASTER = ("master", "log writer")


def role(proc: psutil.Process) -> str:
    """A short name for one of hil up's processes: its hil subcommand (with its bus or joint), else
    what it runs."""
    try:
        args = proc.cmdline()
        name = proc.name()
    except psutil.Error:
        return "?"
    if name == "mcap-log":  # the master's log writer (hil.live.logwriter.PROCESS_NAME), forked from it
        return "log writer"
    if "hil.cli" not in args:
        return "helper"  # (multiprocessing's helpers)
    words = args[args.index("hil.cli") + 1:]
    command = words[0] if words else "?"
    if command == "up":
        return "supervisor"
    if command == "master":
        return "master"
    for option in ("--id", "--channel"):
        if option in words and words.index(option) + 1 < len(words):
            return f"{command} {words[words.index(option) + 1]}"
    return command


def one_run(args, tree: str | None) -> dict:
    """One `hil up` run of the project in `tree` (None: this one): per process (wake-ups/s,
    preempted/s, CPU %) over the middle half of the task, and figures from its metrics.json."""
    with tempfile.TemporaryDirectory(prefix="wake") as tmp:
        env = {**os.environ, "CANARM_HIL_DIR": tmp, "PYTHONUNBUFFERED": "1"}  # its lines as they come
        if tree:
            env["PYTHONPATH"] = tree + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        up = subprocess.Popen([sys.executable, "-m", "hil.cli", "up", "--task", args.task, "--scheme", args.scheme,
                               "--rate", str(args.rate), "--duration", str(args.duration), "--out", f"{tmp}/out",
                               *args.up_args], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              cwd=tree or None)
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
        rows: dict[str, tuple[float, float, float]] = {}
        for p in procs:
            try:
                ctx, cpu, now = p.num_ctx_switches(), p.cpu_times(), time.monotonic()
            except psutil.Error:
                continue
            if p.pid not in before:
                continue
            ctx0, cpu0, t0 = before[p.pid]
            span = now - t0
            rows[role(p)] = ((ctx.voluntary - ctx0.voluntary) / span, (ctx.involuntary - ctx0.involuntary) / span,
                             100 * (cpu.user + cpu.system - cpu0.user - cpu0.system) / span)
        rest = up.communicate(timeout=args.duration + 120)[0]
        if up.returncode:
            print("".join(lines) + rest, file=sys.stderr)
        out = Path(tmp) / "out"
        metrics = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").exists() else {}
        lost = None
        if (out / "bus-arm.json").exists():
            per_id = json.loads((out / "bus-arm.json").read_text()).get("per_id", {})
            commands = sum(v for k, v in per_id.items() if 0x201 <= int(k, 16) <= 0x27F)
            answers = sum(v for k, v in per_id.items() if 0x181 <= int(k, 16) <= 0x1FF)
            lost = commands - answers
    rows.pop("helper", None)
    needs = traffic_needs(metrics, args.duration)
    hardware = sum(cpu for name, (_, _, cpu) in rows.items() if name.startswith(HARDWARE))
    master = sum(cpu for name, (_, _, cpu) in rows.items() if name in MASTER)
    task_cpu = metrics.get("cpu_percent") or {}
    return {"rows": rows, "needs": needs, "hardware": hardware, "master+log": master,
            "task hardware": sum(v or 0.0 for k, v in task_cpu.items() if k.startswith(("bus-", "joint", "sensor"))),
            "task master+log": sum(v or 0.0 for k, v in task_cpu.items() if k.startswith("master")),
            "master+log us/slot": (1e4 * sum(v or 0.0 for k, v in task_cpu.items() if k.startswith("master"))
                                   / metrics["achieved_rate"]) if metrics.get("achieved_rate") else None,
            "error": metrics.get("timing_error_us") or {}, "lost": lost, "rate": metrics.get("achieved_rate"),
            "fault": metrics.get("fault"), "slot cpu": (metrics.get("master_timer_cpu_us") or {}).get("p50"),
            "frame cpu": (metrics.get("master_frame_cpu_us") or {}).get("p50"),
            "slot lateness": (metrics.get("master_timer_lateness_us") or {}).get("p50"), "code": up.returncode}


def traffic_needs(metrics: dict, duration: float) -> dict[str, float]:
    """The wake-ups per second the run's traffic needs, by process (paper-robot, unsynchronized):
    a joint wakes for each command it gets and for its answer (300 us later), for the master's
    heartbeat frame and for its own heartbeat; the sensor for each sample and its heartbeat; the
    master once per slot and for its heartbeat (the frames it gets wait for the next slot)."""
    from hil.config import scenario

    s = scenario.load("paper-robot")
    needs: dict[str, float] = {}
    per_joint = metrics.get("commands_per_joint") or []
    sync = (metrics.get("sync_frames") or 0) / duration
    for k, commands in enumerate(per_joint):
        needs[f"joint {s.joints.node_ids[k]}"] = (2 * commands / duration + 1 / s.joints.heartbeat_period
                                                  + 1 / s.master.heartbeat_period + sync)
    needs["sensor sensor"] = s.sensor.rate + 1 / s.sensor.heartbeat_period
    if metrics.get("achieved_rate"):
        needs["master"] = metrics["achieved_rate"] + 1 / s.master.heartbeat_period
    return needs


def _fmt(values: list[float], digits: int = 0) -> str:
    med = statistics.median(values)
    return f"{med:.{digits}f} [" + ", ".join(f"{v:.{digits}f}" for v in values) + "]"


def report(label: str, runs: list[dict]) -> dict[str, float]:
    """Print one tree's runs (medians, each run in brackets); the medians, by figure."""
    print(f"\n{label} ({len(runs)} run(s); median [each run]):")
    print(f"{'process':>14s} {'wake-ups/s':>26s} {'traffic needs':>14s} {'preempted/s':>26s} {'CPU %':>26s}")
    medians: dict[str, float] = {}
    names = sorted({name for run in runs for name in run["rows"]})
    for name in names:
        have = [run["rows"][name] for run in runs if name in run["rows"]]
        vol, invol, cpu = ([row[i] for row in have] for i in range(3))
        medians[f"{name} wake-ups"] = statistics.median(vol)
        medians[f"{name} CPU"] = statistics.median(cpu)
        need = [run["needs"][name] for run in runs if name in run.get("needs", {})]
        need_text = f"{statistics.median(need):.0f}" if need else "-"
        print(f"{name:>14s} {_fmt(vol):>26s} {need_text:>14s} {_fmt(invol):>26s} {_fmt(cpu, 1):>26s}")
    for key in ("hardware", "master+log", "task hardware", "task master+log"):
        medians[key] = statistics.median(run[key] for run in runs)
        print(f"{key:>16s} CPU %: {_fmt([run[key] for run in runs], 1)}")
    for pct in ("p50", "p99", "max"):
        values = [run["error"].get(pct) for run in runs if run["error"].get(pct) is not None]
        if values:
            medians[f"timing error {pct}"] = statistics.median(values)
            print(f"  timing error {pct} (us): {_fmt(values)}")
    values = [run["master+log us/slot"] for run in runs if run["master+log us/slot"] is not None]
    if values:  # (a master that skipped slots on a busy machine did less work)
        medians["master+log us/slot"] = statistics.median(values)
        print(f"  master+log CPU per slot achieved (us): {_fmt(values)}")
    for key in ("slot cpu", "frame cpu", "slot lateness"):
        values = [run[key] for run in runs if run[key] is not None]
        if values:
            medians[f"master {key}"] = statistics.median(values)
            print(f"  master {key} p50 (us): {_fmt(values)}")
    print(f"  frames lost: {[run['lost'] for run in runs]}; achieved rate: "
          f"{[round(run['rate'], 1) if run['rate'] else None for run in runs]}; faults: "
          f"{[run['fault'] for run in runs]}")
    return medians


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="force")
    ap.add_argument("--scheme", default="E")
    ap.add_argument("--rate", type=float, default=1200.0)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--pairs", type=int, default=1, help="runs of each tree (alternating with --against)")
    ap.add_argument("--against", metavar="DIR", help="another checkout of the project to run side by side")
    ap.add_argument("up_args", nargs="*", help="more arguments for hil up (after --)")
    args = ap.parse_args()
    print(f"# {time.strftime('%Y-%m-%d %H:%M')} {platform.node()} {os.cpu_count()} cores, python "
          f"{platform.python_version()}, load average {os.getloadavg()[0]:.1f}")
    print(f"hil up --task {args.task} --scheme {args.scheme} --rate {args.rate:g} --duration {args.duration:g} "
          + " ".join(args.up_args))
    trees = [None] if not args.against else [str(Path(args.against).resolve()), None]
    runs: dict[str | None, list[dict]] = {tree: [] for tree in trees}
    for k in range(args.pairs):
        for tree in (trees if k % 2 == 0 else trees[::-1]):  # alternate which goes first
            runs[tree].append(one_run(args, tree))
    loads = os.getloadavg()
    medians = {tree: report(tree or "this tree", runs[tree]) for tree in trees}
    if args.against:
        base, new = medians[trees[0]], medians[None]
        print("\nratio this / against (medians):")
        for key in ("hardware", "master+log", "task hardware", "task master+log", "master+log us/slot",
                    "timing error p99",
                    "master slot cpu", "master frame cpu", "master slot lateness", *(k for k in new if k.endswith("wake-ups"))):
            if base.get(key) and key in new:
                print(f"  {key}: {new[key]:.1f} / {base[key]:.1f} = {new[key] / base[key]:.2f}")
    print(f"# load average at the end {loads[0]:.1f} {loads[1]:.1f} {loads[2]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
