"""CPU per scheduling decision: the master's scheduler call (control law included) timed in a
simulated run, median over runs. Usage: python scripts/scheduler_cpu.py [SCHEMES] [RATE] [RUNS]
e.g. python scripts/scheduler_cpu.py E,G,H,I 1200 3 (paper-sim force, 2.5 s runs: 3 000 decisions each
at 1200 msg/s)."""

from __future__ import annotations

import statistics
import sys
import time

from hil.config import scenario as scenarios
from hil.sim.run import simulate


def per_decision(scheme: str, rate: float, task: str = "force", duration: float = 2.5) -> float:
    """Mean seconds of CPU per scheduler call in one run."""
    spent = []

    def timed(nodes):
        sched = nodes.master.scheduler
        inner = sched.next

        def next_(ctx, t):
            t0 = time.thread_time()
            action = inner(ctx, t)
            spent.append(time.thread_time() - t0)
            return action

        sched.next = next_

    simulate(scenarios.load("paper-sim"), task, scheme, rate, duration, configure=timed)
    return sum(spent) / len(spent)


def main() -> None:
    schemes = (sys.argv[1] if len(sys.argv) > 1 else "E,G").split(",")
    rate = float(sys.argv[2]) if len(sys.argv) > 2 else 1200.0
    runs = int(sys.argv[3]) if len(sys.argv) > 3 else 3
    results = {x: [] for x in schemes}
    for _ in range(runs):  # interleaved, so every scheme sees the same load
        for x in schemes:
            results[x].append(per_decision(x, rate))
    base = statistics.median(results[schemes[0]])
    for x in schemes:
        med = statistics.median(results[x])
        print(f"{x}: {1e6 * med:.0f} us per decision (median of {runs}; {med / base:.2f} x {schemes[0]}; "
              f"slot {1e6 / rate:.0f} us)")


if __name__ == "__main__":
    main()
