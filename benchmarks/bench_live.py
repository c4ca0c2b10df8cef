"""Live timing: the emulated arm as processes, and its agreement with the simulator.

    .venv/bin/python benchmarks/bench_live.py                 # 30 s at 1200 msg/s + agreement runs
    .venv/bin/python benchmarks/bench_live.py --duration 10   # shorter
    .venv/bin/python benchmarks/bench_live.py --floor-only    # only part 0 (15 s)
    .venv/bin/python benchmarks/bench_live.py --poll-idle     # the runs with hil up --poll-idle

0. The machine's floor: how late a process wakes from a 400 us sleep with nothing else running
   (at the emulated bus's priority, with idle CPUs polling as --poll-idle keeps them, then halting)
   and what one sleep and wake-up costs in CPU, and the CPU of one control-law evaluation with warm
   caches, right after the caches were evicted (as when 12 processes share 2 cores), and right
   after sleeping 100, 400 and 800 us (as the master does between slots), idle CPUs halting and
   polling; a full garbage collection in a process with a live process's imports, before and after
   freezing them.
1. `hil up` on the paper-robot scenario (500 kbit/s, answers, 300 us turnaround) at 1200 commands/s
   for `--duration` s: achieved rate, deadline misses, frames lost (commands without an answer),
   timing error against the model (p50/p99/max) and CPU per process over the task.
2. The force task live and simulated (same scenario, master on state frames in both) at 450 and
   1200 msg/s: RMSD and achieved rate side by side.
Reports figures; asserts nothing. Uses the per-user socket directory: no other hil up may run.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import select
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hil.config import scenario
from hil.config.assemble import build_nodes
from hil.live.realtime import hold_cpu_latency, raise_priority, release_cpu_latency, tighten_timer_slack
from hil.sim.run import simulate
from hil.sim.sweep import apply_overrides


def _timer_floor() -> None:
    tighten_timer_slack()
    got = raise_priority("bus")
    for idle, hold in (("idle CPUs polling (--poll-idle)", True), ("idle CPUs halting (the default)", False)):
        if hold and not hold_cpu_latency():
            print("  (no access to /dev/cpu_dma_latency: idle CPUs cannot be kept polling)", flush=True)
            continue
        late, cpu = [], []
        for _ in range(3000):
            t = time.monotonic() + 0.0004
            c0 = time.thread_time()
            select.select([], [], [], max(0.0, t - time.monotonic()))
            cpu.append(time.thread_time() - c0)
            late.append(time.monotonic() - t)
        p50, p99, worst = np.percentile(np.array(late) * 1e6, [50, 99, 100])
        print(f"  timer wake-up lateness, idle machine, {idle}: p50 {p50:.0f} us, p99 {p99:.0f} us, "
              f"max {worst:.0f} us; CPU per sleep and wake-up p50 {np.median(cpu) * 1e6:.0f} us", flush=True)
        release_cpu_latency()
    print(f"  ({got})", flush=True)


def machine_floor() -> None:
    """Wake-up lateness of a 400 us select() sleep at the bus's priority (in a child process, so that
    this one and the runs it starts keep their ordinary scheduling); control-law CPU."""
    child = multiprocessing.get_context("fork").Process(target=_timer_floor)
    child.start()
    child.join()
    nodes = build_nodes(scenario.load("paper-robot"), "force", "E", 450.0)
    law, q = nodes.master.law, nodes.master.estimator.positions(0.0)
    junk = np.ones(2 * 1024 * 1024)  # 16 MB, more than the caches
    warm, cold = [], []
    for _ in range(2000):
        t0 = time.thread_time()
        law(1.0, q, 5.0, 0.1)
        warm.append(time.thread_time() - t0)
    for _ in range(500):
        junk += 1.0
        t0 = time.thread_time()
        law(1.0, q, 5.0, 0.1)
        cold.append(time.thread_time() - t0)
    print(f"  control law (Jacobian, solve, limits) CPU: {np.median(warm) * 1e6:.0f} us with warm caches, "
          f"{np.median(cold) * 1e6:.0f} us right after evicting them (medians)")
    for idle, hold in (("halting", False), ("polling (latency held at 0)", True)):
        if hold and not hold_cpu_latency():
            print("  (no access to /dev/cpu_dma_latency: idle CPUs cannot be kept polling)")
            break
        after_sleep = []
        for gap in (0.0001, 0.0004, 0.0008):
            cpu = []
            for _ in range(1500):
                select.select([], [], [], gap)
                t0 = time.thread_time()
                law(1.0, q, 5.0, 0.1)
                cpu.append(time.thread_time() - t0)
            after_sleep.append(f"{np.median(cpu) * 1e6:.0f} us after {gap * 1e6:.0f} us")
        print(f"  control law after a sleep, idle CPUs {idle}: {', '.join(after_sleep)} (medians)")
    release_cpu_latency()
    child = multiprocessing.get_context("spawn").Process(target=_collection_time)  # a fresh interpreter
    child.start()
    child.join()


def _collection_time() -> None:
    """A full garbage collection in a process that has imported what a live process imports, before
    and after hil.live.realtime.freeze_heap."""
    import gc

    import hil.cli  # noqa: F401 - the imports of every hil process
    from hil.config.assemble import build_nodes as build  # noqa: F401
    from hil.live.realtime import freeze_heap

    def collect_ms() -> float:
        t0 = time.perf_counter()
        gc.collect()
        return (time.perf_counter() - t0) * 1e3

    tracked = len(gc.get_objects())
    before = statistics.median(collect_ms() for _ in range(5))
    freeze_heap()
    after = statistics.median(collect_ms() for _ in range(5))
    print(f"  full garbage collection after the imports ({tracked} objects): {before:.1f} ms; "
          f"after freeze_heap: {after:.3f} ms (medians of 5)", flush=True)


def hil_up(out: Path, rate: float, duration: float, scheme: str = "E", poll_idle: bool = False) -> dict:
    """One `hil up` run's metrics, with the frames lost; a run that faulted (a stall of the machine
    can make the master lose a heartbeat) is reported with its fault, not dropped."""
    run = subprocess.run([sys.executable, "-m", "hil.cli", "up", "--scenario", "paper-robot", "--task", "force",
                          "--scheme", scheme, "--rate", str(rate), "--duration", str(duration), "--out", str(out),
                          *(["--poll-idle"] if poll_idle else [])],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if not (out / "metrics.json").exists():
        raise SystemExit(f"hil up failed (exit {run.returncode}): {run.stderr.strip()}")
    metrics = json.loads((out / "metrics.json").read_text())
    if run.returncode != 0:
        print(f"  (a run ended with exit code {run.returncode}: {run.stderr.strip()})")
    per_id = json.loads((out / "bus-arm.json").read_text())["per_id"]
    commands = sum(v for k, v in per_id.items() if 0x201 <= int(k, 16) <= 0x27F)
    answers = sum(v for k, v in per_id.items() if 0x181 <= int(k, 16) <= 0x1FF)
    metrics["frames_lost"] = commands - answers
    return metrics


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--agreement-duration", type=float, default=5.0)
    parser.add_argument("--repeat", type=int, default=3, help="live runs per agreement rate (median reported)")
    parser.add_argument("--floor-only", action="store_true", help="only the machine's floor (part 0)")
    parser.add_argument("--poll-idle", action="store_true", help="run hil up with --poll-idle")
    args = parser.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print("\nmachine floor:")
    machine_floor()
    if args.floor_only:
        return
    with tempfile.TemporaryDirectory() as tmp:
        m = hil_up(Path(tmp) / "load", 1200, args.duration, poll_idle=args.poll_idle)
        err = m["timing_error_us"]
        print(f"\n1200 msg/s, {args.duration:g} s, paper-robot, scheme E, 500 kbit/s with answers:")
        print(f"  achieved rate {m['achieved_rate']:.1f} msg/s, deadline misses {m['deadline_misses']}, "
              f"skipped slots {m['skipped_slots']}, frames lost {m['frames_lost']}, bus load {m['bus_load']:.1%}"
              + (f", FAULT: {m['fault']}" if m["fault"] else ""))
        print(f"  timing error vs model: p50 {err['p50']:.0f} us, p99 {err['p99']:.0f} us, max {err['max']:.0f} us")
        print(f"  master timer lateness: {json.dumps(m['master_timer_lateness_us'])}")
        print(f"  master CPU per slot wake-up: {json.dumps(m['master_timer_cpu_us'])}, "
              f"per frame received: {json.dumps(m['master_frame_cpu_us'])}")
        print("  CPU per process over the task (% of one core): "
              + ", ".join(f"{k} {v}" for k, v in m["cpu_percent"].items()))

        s = apply_overrides(scenario.load("paper-robot"), [("master", "state", "frames")])
        print(f"\nlive vs simulated, force task, scheme E, {args.agreement_duration:g} s "
              f"(live: median of {args.repeat} runs, range in brackets):")
        print(f"  {'rate':>6s} {'live RMSD':>22s} {'sim RMSD':>9s} {'ratio':>6s} {'live rate':>10s} {'sim rate':>9s}")
        for rate in (450.0, 1200.0):
            lives = [hil_up(Path(tmp) / f"agree{rate:g}-{k}", rate, args.agreement_duration,
                            poll_idle=args.poll_idle) for k in range(args.repeat)]
            rmsds = sorted(m["rmsd"] for m in lives)
            live = statistics.median(rmsds)
            sim = simulate(s, "force", "E", rate, args.agreement_duration).metrics
            rates = statistics.median(m["achieved_rate"] for m in lives)
            print(f"  {rate:6.0f} {live:8.3f} [{rmsds[0]:.3f}-{rmsds[-1]:.3f}] {sim['rmsd']:9.3f} "
                  f"{live / sim['rmsd']:6.2f} {rates:10.1f} {sim['achieved_rate']:9.1f}")


if __name__ == "__main__":
    main()
