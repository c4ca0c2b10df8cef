"""Soak: `hil up` for a long time at 1200 msg/s, every process's memory sampled as it runs.

    .venv/bin/python benchmarks/bench_soak.py                    # one hour (3600 s), a sample a minute
    .venv/bin/python benchmarks/bench_soak.py --duration 600     # ten minutes
    .venv/bin/python benchmarks/bench_soak.py --duration 120 --interval 10

Runs `hil up` on the paper-robot scenario (force task, scheme E, 1200 msg/s) for `--duration` s of
task time and reads the resident set size (VmRSS, /proc) of every process of the run every
`--interval` s: the supervisor, both buses, the joints, the sensor, the master and the master's log
writer. At the end it prints, per process, the RSS at the first sample of the task, at its half
and at its last sample, and the growth rate once warmed up: a straight line through the samples
of the task's second half, in MB per hour; and the run's outcome (exit code, achieved rate, deadline
misses, fault). It writes every sample to OUT/soak.json (OUT: --out, default a new temporary
directory).

By default the master's heartbeat timeout is 10 s and the joints' watchdog 12 s (`--strict`: the
scenario's), so that a stall of a shared machine does not end the soak: it measures memory, not
timing. Uses the per-user socket directory unless CANARM_HIL_DIR is set: no other hil up may run
on it. Linux only (/proc). Reports figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from hil.live.supervisor import child_processes

STARTED = re.compile(r"started (\S+) \(pid (\d+)\)")


def rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=3600.0, help="seconds of task time (default 3600)")
    ap.add_argument("--interval", type=float, default=60.0, help="seconds between memory samples (default 60)")
    ap.add_argument("--rate", type=float, default=1200.0)
    ap.add_argument("--task", default="force")
    ap.add_argument("--scheme", default="E")
    ap.add_argument("--scenario", default="paper-robot")
    ap.add_argument("--priority", default="realtime", choices=("realtime", "nice", "none"))
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="hil up --set (repeatable)")
    ap.add_argument("--strict", action="store_true",
                    help="the scenario's heartbeat and watchdog timeouts (default: 10 s and 12 s, so that a "
                         "stall of a shared machine does not end the soak; memory, not timing, is measured)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    if not args.strict:
        args.overrides = ["master.heartbeat_timeout=10.0", "joints.watchdog_timeout=12.0", *args.overrides]
    out = args.out or Path(tempfile.mkdtemp(prefix="canarm-soak-"))
    out.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "hil.cli", "up", "--scenario", args.scenario, "--task", args.task,
           "--scheme", args.scheme, "--rate", repr(args.rate), "--duration", repr(args.duration),
           "--priority", args.priority, "--out", str(out / "run"),
           *[arg for item in args.overrides for arg in ("--set", item)]]
    print(f"{time.strftime('%Y-%m-%d %H:%M:%S %Z')}  {platform.node()}, {os.cpu_count()} CPUs, "
          f"Python {platform.python_version()}")
    print("$ " + " ".join(cmd), flush=True)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pids: dict[str, int] = {"supervisor": proc.pid}
    task_started = threading.Event()
    lines: list[str] = []

    def read_stdout() -> None:
        for line in proc.stdout:
            lines.append(line)
            if (m := STARTED.search(line)) is not None:
                pids[m.group(1)] = int(m.group(2))
            if "every process is ready" in line:
                task_started.set()

    reader = threading.Thread(target=read_stdout, daemon=True)
    reader.start()
    samples: list[dict] = []
    t_ready = None
    while proc.poll() is None:
        if t_ready is None and task_started.wait(timeout=1.0):
            t_ready = time.monotonic()
            next_sample = t_ready + 2.0  # first sample just after task time 0 (startup 1 s)
        if t_ready is None:
            continue
        if time.monotonic() < next_sample:
            time.sleep(min(1.0, max(0.0, next_sample - time.monotonic())))
            continue
        if "master" in pids:
            for pid, comm in child_processes(pids["master"]):
                pids.setdefault(f"master-{comm}", pid)
        sample = {"t": round(time.monotonic() - t_ready, 1),
                  "rss_kb": {name: rss_kb(pid) for name, pid in pids.items()}}
        samples.append(sample)
        print(f"  t = {sample['t']:7.1f} s  RSS MB: " + ", ".join(
            f"{name} {kb / 1024:.1f}" for name, kb in sample["rss_kb"].items() if kb is not None), flush=True)
        next_sample += args.interval
    reader.join(timeout=5)
    stderr = proc.stderr.read()
    result = {"command": cmd, "exit_code": proc.returncode, "samples": samples,
              "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "machine": platform.node(), "cpus": os.cpu_count()}
    metrics_path = out / "run" / "metrics.json"
    metrics = json.loads(metrics_path.read_text()) if metrics_path.exists() else {}
    result["metrics"] = {k: metrics.get(k) for k in ("achieved_rate", "deadline_misses", "skipped_slots", "fault",
                                                     "timing_error_us", "frames")}
    # during the task only: samples taken while the process lived, the last one (stop) left out
    during = [s for s in samples if s["t"] <= args.duration]
    print(f"\nhil up exited {proc.returncode}; achieved {metrics.get('achieved_rate')} msg/s, deadline misses "
          f"{metrics.get('deadline_misses')}, skipped slots {metrics.get('skipped_slots')}, fault {metrics.get('fault')}")
    if stderr.strip():
        print("stderr: " + stderr.strip().splitlines()[-1])
    growth = {}
    half = args.duration / 2
    print(f"{'process':18s} {'RSS first MB':>12s} {'at half MB':>11s} {'RSS last MB':>12s} "
          f"{'2nd half MB/h':>14s}  ({len(during)} samples)")
    for name in pids:
        points = [(s["t"], s["rss_kb"].get(name)) for s in during if s["rss_kb"].get(name) is not None]
        if len(points) < 2:
            continue
        t, kb = np.array(points, dtype=float).T
        # the growth rate once warmed up: a straight line through the second half's samples
        late = t >= half
        if late.sum() < 2:
            late = t >= t[len(t) // 2]
        slope = float(np.polyfit(t[late], kb[late], 1)[0]) * 3600 / 1024 if late.sum() >= 2 else float("nan")
        at_half = kb[late][0] / 1024
        growth[name] = {"first_mb": kb[0] / 1024, "half_mb": at_half, "last_mb": kb[-1] / 1024,
                        "mb_per_hour_second_half": slope}
        print(f"{name:18s} {kb[0] / 1024:12.1f} {at_half:11.1f} {kb[-1] / 1024:12.1f} {slope:14.2f}")
    result["growth"] = growth
    (out / "soak.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out / 'soak.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
