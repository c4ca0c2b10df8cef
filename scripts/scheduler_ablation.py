"""Ablation of scheme G on a grid of rates: what each of its ingredients buys (docs/schedulers.md).

    python scripts/scheduler_ablation.py [--task force] [--rates 25,30,...] [--jobs 2]

Each variant is a scheme with some class attributes changed (see VARIANTS), or the oracle
(hil/sim/oracle.py) with some of its knowledge or choices taken away. Prints a Markdown table: the
lowest stable rate of each variant (every higher rate of the grid stable too) and its RMSD at each rate."""

from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor

from hil.config import scenario as scenarios
from hil.sim.oracle import simulate_oracle
from hil.sim.run import simulate
from hil.sim.sweep import min_stable_rate
from master.schedulers import SCHEMES

# (label, scheme or "oracle", attribute overrides)
VARIANTS = [
    ("E (the paper)", "E", {}),
    ("F: E against what the joints answered", "F", {}),
    ("I: F with the analytic hold-aware value min(1, 1/(gamma h))", "I", {}),
    ("G without E over the hold (the other commands held)", "G", {"base_policy": False}),
    ("G with the values 1, 1/2 only", "G", {"step_gains": (1.0, 0.5)}),
    ("G over one slot, not the expected hold", "G", {"horizon": 1}),
    ("G over the hold slot by slot, 2 samples a slot (no CPU bound)", "G", {"max_steps": None, "substeps": 2}),
    ("G taking any lower predicted cost (no margin)", "G", {"margin": 0.0}),
    ("G: predictive hold (as shipped)", "G", {}),
    ("H: rollout over the joints, E's values", "H", {}),
    ("J: rollout over the joints and the values 1, 1/2", "J", {}),
    ("oracle, E's values only (better ordering alone)", "oracle", {"step_gains": (1.0,)}),
    ("oracle (as in hil/sim/oracle.py)", "oracle", {}),
]


def run(args) -> dict:
    scenario, task, index, rate = args
    _, scheme, overrides = VARIANTS[index]
    s = scenarios.load(scenario)
    if scheme == "oracle":
        m = simulate_oracle(s, task, rate, horizon=overrides.get("horizon"),
                            step_gains=overrides.get("step_gains")).metrics
    else:
        cls = SCHEMES[scheme]
        saved = {key: cls.__dict__[key] for key in overrides if key in cls.__dict__}
        for key, value in overrides.items():
            setattr(cls, key, value)
        try:
            m = simulate(s, task, scheme, rate).metrics
        finally:  # the worker runs other variants next
            for key in overrides:
                if key in saved:
                    setattr(cls, key, saved[key])
                else:
                    delattr(cls, key)
    return {"variant": index, "rate": rate, "stable": m["stable"], "rmsd": m.get("rmsd_settled", m["rmsd"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper-sim")
    ap.add_argument("--task", default="force")
    ap.add_argument("--rates", default="25,30,35,40,45,50,55,60,65,70,75,80,90,100,200,450")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--variants", default=None, help="comma-separated indices into VARIANTS (default: all)")
    a = ap.parse_args()
    rates = [float(r) for r in a.rates.split(",")]
    chosen = [int(i) for i in a.variants.split(",")] if a.variants else range(len(VARIANTS))
    jobs = [(a.scenario, a.task, i, r) for i in chosen for r in rates]
    with ProcessPoolExecutor(max_workers=a.jobs) as pool:
        rows = list(pool.map(run, jobs))
    print(f"| variant | stable from | {' | '.join(f'{r:g}' for r in rates)} |")
    print("|---|---|" + "---|" * len(rates))
    for i in chosen:
        mine = [r for r in rows if r["variant"] == i]
        limit = min_stable_rate(mine)
        cells = [f"{r['rmsd']:.3g}" + ("" if r["stable"] else "*") for r in mine]
        print(f"| {VARIANTS[i][0]} | {f'{limit:g}' if limit else '-'} | {' | '.join(cells)} |")
    print("\n(RMSD at each rate; * unstable)")


if __name__ == "__main__":
    main()
