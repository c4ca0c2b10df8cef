"""Simulation speed: single runs (median of several) and `hil paper`, for this tree and, with
--other, other trees side by side (interleaved, under the same load), with the ratio.

    .venv/bin/python benchmarks/bench_sim.py                                  # single runs, this tree
    .venv/bin/python benchmarks/bench_sim.py --other ../base-584ad70         # and another tree
    .venv/bin/python benchmarks/bench_sim.py --other ../base --paper 3        # also `hil paper`, 3 times each
    .venv/bin/python benchmarks/bench_sim.py --other ../a --other ../b --rounds 0 --paper 5   # hil paper only

A tree is a checkout of canarm-hil; it runs with its own .venv/bin/python if it has one, else with
this interpreter and PYTHONPATH set to it. Each single-run figure is the median over --repeat runs
in a fresh process per tree and round (after one warm-up run there: imports and caches excluded);
`hil paper` is timed as a whole command (process start, all runs, figures). Rounds alternate the
trees so that both see the same load. A benchmark, not a test: it reports figures and asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CASES = [("force", "E", 130.0), ("force", "E", 450.0), ("force", "B", 1000.0), ("osc", "D", 2000.0)]

# runs in the tree's own interpreter: times `repeat` runs of each case after a warm-up, prints JSON
WORKER = r"""
import json, sys, time
try:
    from hil.config import scenario
    from hil.sim.run import simulate
except ImportError:  # the layout before hil/ was grouped by layer
    from hil import scenario
    from hil.simrun import simulate
cases, repeat, duration = json.loads(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
s = scenario.load("paper-sim")
simulate(s, "force", "E", 450.0, 0.5)
out = {}
for task, scheme, rate in cases:
    walls, cpus = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        r = simulate(s, task, scheme, rate, duration)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    out[f"{task} {scheme} {rate:g}"] = {"walls": walls, "cpus": cpus,
                                        "slots": sum(1 for c in r.choices if 0 <= c[0] < duration)}
print(json.dumps(out))
"""


def _python(tree: Path) -> tuple[str, dict]:
    env = dict(os.environ)
    own = tree / ".venv" / "bin" / "python"
    if own.exists():
        return str(own), env
    env["PYTHONPATH"] = str(tree)
    return sys.executable, env


def single_runs(tree: Path, cases, repeat: int, duration: float) -> dict:
    python, env = _python(tree)
    done = subprocess.run([python, "-c", WORKER, json.dumps(cases), str(repeat), str(duration)], cwd=tree, env=env,
                          check=True, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def paper_run(tree: Path, jobs: int | None) -> tuple[float, float]:
    """(wall s, CPU s of the command and its worker processes)."""
    python, env = _python(tree)
    with tempfile.TemporaryDirectory() as out:
        # the console script's entry (hil.cli:entry), whether hil.cli is a module or a package
        cmd = [python, "-c", "import sys; from hil.cli import entry; sys.argv[0] = 'hil'; entry()",
               "paper", "--out", out] + (["--jobs", str(jobs)] if jobs else [])
        t0, c0 = time.perf_counter(), _children_cpu()
        subprocess.run(cmd, cwd=tree, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return time.perf_counter() - t0, _children_cpu() - c0


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--other", type=Path, action="append", default=[],
                        help="another tree to time side by side (e.g. the issue's start; repeatable)")
    parser.add_argument("--repeat", type=int, default=5, help="single runs per case, tree and round")
    parser.add_argument("--rounds", type=int, default=2, help="alternating rounds of single runs (0: none)")
    parser.add_argument("--duration", type=float, default=5.0, help="s of task time per single run")
    parser.add_argument("--paper", type=int, default=0, metavar="N", help="also time `hil paper` N times per tree")
    parser.add_argument("--jobs", type=int, default=None, help="--jobs for hil paper (default: its own)")
    parser.add_argument("--case", action="append", default=None, metavar="TASK:SCHEME:RATE",
                        help="single-run case (repeatable; default: four typical ones)")
    args = parser.parse_args()
    cases = ([(c.split(":")[0], c.split(":")[1].upper(), float(c.split(":")[2])) for c in args.case]
             if args.case else CASES)
    here = Path(__file__).resolve().parents[1]
    trees = {"this": here}
    for tree in args.other:  # each by its folder's name (made unique)
        name = tree.resolve().name
        trees[name if name not in trees else f"{name}-{len(trees)}"] = tree.resolve()
    others = [name for name in trees if name != "this"]
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"load average {os.getloadavg()[0]:.1f} at start")
    for name, tree in trees.items():
        print(f"{name}: {tree}", flush=True)
    walls: dict = {name: {} for name in trees}
    cpus: dict = {name: {} for name in trees}
    slots: dict = {}
    for _ in range(args.rounds):
        for name, tree in trees.items():
            for case, r in single_runs(tree, cases, args.repeat, args.duration).items():
                walls[name].setdefault(case, []).extend(r["walls"])
                cpus[name].setdefault(case, []).extend(r["cpus"])
                slots[case] = r["slots"]
    if args.rounds:
        head = f"{'single run (' + format(args.duration, 'g') + ' s)':24s} {'this s':>8s} {'slots/s':>8s} {'CPU s':>7s}"
        print(head + "".join(f" | {name[:14]:>14s} s {'ratio':>6s} {'CPU s':>7s} {'ratio':>6s}" for name in others))
        for case in walls["this"]:
            this, this_cpu = statistics.median(walls["this"][case]), statistics.median(cpus["this"][case])
            line = f"{case:24s} {this:8.3f} {slots[case] / this:8.0f} {this_cpu:7.3f}"
            for name in others:
                other, other_cpu = statistics.median(walls[name][case]), statistics.median(cpus[name][case])
                line += f" | {other:16.3f} {other / this:6.1f} {other_cpu:7.3f} {other_cpu / this_cpu:6.1f}"
            print(line)
    if args.paper:
        paper: dict = {name: [] for name in trees}
        paper_cpu: dict = {name: [] for name in trees}
        for _ in range(args.paper):
            for name, tree in trees.items():
                wall, cpu = paper_run(tree, args.jobs)
                print(f"  hil paper, {name}: {wall:.1f} s wall, {cpu:.1f} s CPU", flush=True)
                paper[name].append(wall)
                paper_cpu[name].append(cpu)
        this, this_cpu = statistics.median(paper["this"]), statistics.median(paper_cpu["this"])
        line = f"hil paper (180 runs of 5 s, figures): this {this:.1f} s wall, {this_cpu:.1f} s CPU"
        for name in others:
            other, other_cpu = statistics.median(paper[name]), statistics.median(paper_cpu[name])
            line += (f"; {name} {other:.1f} s wall, {other_cpu:.1f} s CPU, ratio {other / this:.2f} wall, "
                     f"{other_cpu / this_cpu:.2f} CPU")
        print(line + f" (medians of {args.paper}; walls: {json.dumps({k: [round(x, 1) for x in v] for k, v in paper.items()})})")
    print(f"load average {os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    main()
