"""Sweeps over several seeds: per point the mean RMSD with a 95% confidence interval and the fraction
of stable seeds; per (task, scheme) the stability threshold of each seed and their spread.

The interval is Student's t: mean +- t(0.975, N - 1) s / sqrt(N), s the sample standard deviation
over the N seeds (scipy.stats.t). With one seed, or where every seed gives the same RMSD (nothing in
the scenario is random: no sensor noise, no fault draws), its width is 0.
"""

from __future__ import annotations

import math
import statistics
from pathlib import Path

from hil.sim.sweep import _write_csv, min_stable_rate, thresholds, write_results, write_thresholds

SUMMARY_HEADER = ["task", "scheme", "rate", "seeds", "rmsd_mean", "rmsd_ci95_low", "rmsd_ci95_high", "unit",
                  "stable_fraction"]
SPREAD_HEADER = ["task", "scheme", "min_stable_rate", "min_stable_rate_low", "min_stable_rate_high", "seeds",
                 "never_stable_seeds"]


def confidence_interval(values: list[float], level: float = 0.95) -> tuple[float, float, float]:
    """(mean, low, high) of `values` with Student's t interval (low = high = mean for one value)."""
    from scipy.stats import t as student_t

    mean = statistics.fmean(values)
    if len(values) < 2:
        return mean, mean, mean
    half = student_t.ppf(0.5 + level / 2, len(values) - 1) * statistics.stdev(values) / math.sqrt(len(values))
    return mean, mean - half, mean + half


def point_summary(rows: list[dict]) -> list[dict]:
    """One row per (task, scheme, rate) over its seeds, in the order the points first appear."""
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        groups.setdefault((row["task"], row["scheme"], row["rate"]), []).append(row)
    out = []
    for (task, scheme, rate), group in groups.items():
        values = [r["rmsd"] for r in group]
        finite = [v for v in values if math.isfinite(v)]
        mean, low, high = confidence_interval(finite) if finite else (math.nan,) * 3
        out.append({"task": task, "scheme": scheme, "rate": rate, "seeds": len(group), "rmsd_mean": mean,
                    "rmsd_ci95_low": low, "rmsd_ci95_high": high, "unit": group[0]["unit"],
                    "stable_fraction": sum(bool(r["stable"]) for r in group) / len(group)})
    return out


def threshold_spread(rows: list[dict]) -> list[dict]:
    """Per (task, scheme): each seed's lowest stable rate, their median and range; seeds never stable
    on the grid are counted apart (and make the median None when they are half or more)."""
    groups: dict[tuple, dict[int, list[dict]]] = {}
    for row in rows:
        groups.setdefault((row["task"], row["scheme"]), {}).setdefault(row["seed"], []).append(row)
    out = []
    for (task, scheme), by_seed in groups.items():
        per_seed = [min_stable_rate(seed_rows) for seed_rows in by_seed.values()]
        found = sorted(r for r in per_seed if r is not None)
        never = len(per_seed) - len(found)
        median = statistics.median(found + [math.inf] * never) if per_seed else None
        out.append({"task": task, "scheme": scheme,
                    "min_stable_rate": median if median is not None and math.isfinite(median) else None,
                    "min_stable_rate_low": found[0] if found else None,
                    "min_stable_rate_high": found[-1] if found else None,
                    "seeds": len(per_seed), "never_stable_seeds": never})
    return out


def write_grid(rows: list[dict], out: Path, seeds: bool) -> tuple[list[dict], list[dict] | None]:
    """results.csv and thresholds.csv of a grid's rows in `out` (a sweep's, the paper's); with `seeds`,
    a seed column, thresholds with their spread and summary.csv. (thresholds rows, summary rows or None)."""
    write_results(rows, out / "results.csv", with_seed=seeds)
    if not seeds:
        limits = thresholds(rows)
        write_thresholds(limits, out / "thresholds.csv")
        return limits, None
    limits, points = threshold_spread(rows), point_summary(rows)
    _write_csv(limits, SPREAD_HEADER, out / "thresholds.csv")
    _write_csv(points, SUMMARY_HEADER, out / "summary.csv")
    return limits, points
