"""Simulation speed: single runs (median of several) and, with --paper, the whole `hil paper`.

    .venv/bin/python benchmarks/bench_sim.py            # single runs
    .venv/bin/python benchmarks/bench_sim.py --paper    # also times `hil paper` (a few minutes)

Reports simulated seconds per wall second and scheduler decisions (bus slots) per wall second.
A benchmark, not a test: it reports figures and asserts nothing.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hil.config import scenario
from hil.sim.run import simulate

CASES = [("force", "E", 130.0), ("force", "E", 450.0), ("force", "B", 1000.0), ("osc", "D", 2000.0)]


def single_runs(repeat: int) -> None:
    s = scenario.load("paper-sim")
    print(f"{'task':6s} {'scheme':6s} {'rate':>6s} {'wall s (median)':>16s} {'sim s / wall s':>15s} {'decisions / s':>14s}")
    for task, scheme, rate in CASES:
        walls = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            result = simulate(s, task, scheme, rate)
            walls.append(time.perf_counter() - t0)
        wall = statistics.median(walls)
        slots = len([c for c in result.choices if 0 <= c[0] < result.metrics["duration"]])
        print(f"{task:6s} {scheme:6s} {rate:6.0f} {wall:16.3f} {result.metrics['duration'] / wall:15.2f} "
              f"{slots / wall:14.0f}")


def paper_run() -> None:
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "hil.cli", "paper", "--out", out], check=True,
                       stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        runs = len(Path(out, "results.csv").read_text().splitlines()) - 1
    print(f"hil paper: {runs} grid runs of 5 s (+ figures) in {wall:.1f} s wall")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--paper", action="store_true")
    args = parser.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    single_runs(args.repeat)
    if args.paper:
        paper_run()


if __name__ == "__main__":
    main()
