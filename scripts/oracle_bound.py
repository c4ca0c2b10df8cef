"""The oracle bound (hil/sim/oracle.py) on a grid of rates: the lowest stable rate of a scheduler that
knows the simulated truth and the surface's future.

    python scripts/oracle_bound.py --task force --rates 25,30,35,40,45,50,55,60,65,70,80,100,200,450 \
        [--horizon 4] [--gains 1,0.75,0.5,0.25] [--jobs 2] [--fault drop:0x201-0x207:0.3]

prints one line per rate (RMSD, stable) and the threshold."""

from __future__ import annotations

import argparse

from hil.sim.oracle import oracle_grid


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper-sim")
    ap.add_argument("--task", default="force")
    ap.add_argument("--rates", required=True)
    ap.add_argument("--horizon", type=int, default=None)
    ap.add_argument("--gains", default=None, help="step gains of the candidate values, e.g. 1,0.5")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--fault", action="append", default=[])
    a = ap.parse_args()
    gains = tuple(float(g) for g in a.gains.split(",")) if a.gains else None
    rates = [float(r) for r in a.rates.split(",")]
    rows, threshold = oracle_grid(a.scenario, a.task, rates, a.duration, tuple(a.fault), a.jobs, a.horizon, gains)
    for row in rows:
        value = row.get("rmsd_settled", row["rmsd"])
        print(f"{a.task} oracle {row['rate']:g} msg/s: RMSD {value:.4g} {row['unit']}, "
              f"{'stable' if row['stable'] else 'unstable'}")
    print(f"{a.task} oracle: stable from {f'{threshold:g} msg/s' if threshold else 'never (in this grid)'}")


if __name__ == "__main__":
    main()
