"""Stall probe: one process per CPU at real-time priority, waking every millisecond, that reports
every gap over `--gap` ms (the machine, not the probe, stopped for that long).

    .venv/bin/python benchmarks/stall_probe.py --seconds 40 &      # then, meanwhile:
    .venv/bin/hil up --scenario paper-robot --task force --scheme E --rate 1200 --duration 30

Used to tell stalls of the machine from stalls of a process (docs/benchmarks.md). Bounded in time;
no network. Needs the right to SCHED_FIFO for the priority (else it runs at the default one).
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import select
import time


def probe(cpu: int, seconds: float, gap_ms: float) -> None:
    os.sched_setaffinity(0, {cpu})
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))  # above the emulated buses (30)
    except (PermissionError, OSError):
        pass
    end = time.monotonic() + seconds
    last = time.monotonic()
    gaps = []
    while last < end:
        select.select([], [], [], 0.001)
        now = time.monotonic()
        if (now - last) * 1e3 > gap_ms:
            gaps.append((time.time(), (now - last) * 1e3))
        last = now
    for wall, gap in gaps:
        print(f"cpu {cpu}: at {time.strftime('%H:%M:%S', time.localtime(wall))}.{int(wall % 1 * 1000):03d}, "
              f"a gap of {gap:.1f} ms", flush=True)
    print(f"cpu {cpu}: {len(gaps)} gaps over {gap_ms:g} ms in {seconds:g} s", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=40.0)
    parser.add_argument("--gap", type=float, default=5.0, help="report gaps longer than this (ms)")
    args = parser.parse_args()
    procs = [multiprocessing.Process(target=probe, args=(cpu, args.seconds, args.gap))
             for cpu in sorted(os.sched_getaffinity(0))]
    for p in procs:
        p.start()
    for p in procs:
        p.join()


if __name__ == "__main__":
    main()
