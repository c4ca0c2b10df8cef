"""Reproduce the paper's Section IV: every task x scheme x rate, the six figures and the numbers behind them."""

from __future__ import annotations

import csv
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from hil.config import scenario as scenarios
from hil.config.assemble import surface
from hil.results import figures
from hil.results.drawing import EarlyDrawer, draw_all
from hil.sim.seeds import point_summary, write_grid
from hil.sim.sweep import RunSpec, default_jobs, run_grid
from master.schedulers import PAPER_SCHEMES
from master.tasks import TASKS

PAPER_RATES = [50, 80, 100, 130, 200, 300, 450, 600, 800, 1000, 1500, 2000]
FIG_RATES = (130.0, 450.0)  # Figs. 5 and 6
FIG7_RATE = 450.0
FIG7_WINDOW = (2.9, 3.6)  # s, around the disturbance at 3.04 s
RUN_ORDER = ("force", "osc", "line")  # Figs. 4-7 need only the force runs: drawn while the others go


def _public(row: dict) -> dict:
    return {k: v for k, v in row.items() if not k.startswith("_")}


def reproduce(scenario_name: str, out: Path, rates=None, duration: float | None = None, jobs: int | None = None,
              schemes=None, progress=None, cluster=None, seeds: int | None = None) -> dict:
    """The whole study; with `seeds`, every point runs with seeds seed..seed+N-1 (hil.sim.seeds): the
    CSV files get a seed column, summary.csv the points' confidence intervals, thresholds.csv their
    spread, Figs. 2-4 error bars; Figs. 5-7 and summary.json's choices stay those of the first seed."""
    s = scenarios.load(scenario_name)
    rates = [float(r) for r in (rates or PAPER_RATES)]
    schemes = list(schemes or PAPER_SCHEMES)
    seed_list = [s.seed + k for k in range(seeds)] if seeds else [None]
    specs = [RunSpec(scenario_name, task, scheme, rate, duration,
                     keep_series=task == "force" and rate in FIG_RATES and k == 0, seed=seed)
             for task in TASKS for scheme in schemes for rate in rates for k, seed in enumerate(seed_list)]
    extra = [RunSpec(scenario_name, "force", scheme, rate, duration, keep_series=True, seed=seed_list[0])
             for rate in FIG_RATES if rate not in rates for scheme in schemes]
    everything = specs + extra
    pending = _figures(s, everything, len(specs), out, seeds is not None)
    # Each figure is drawn by a thread of this process once its runs are in, while the other runs go
    # (started with the first result: the run pool has forked its workers by then). The force runs
    # come first: four of the six figures need only them.
    drawer = EarlyDrawer()
    arrived: dict[int, dict] = {}

    def on_result(i: int, row: dict) -> None:
        arrived[i] = row
        if not drawer.started:
            out.mkdir(parents=True, exist_ok=True)
            drawer.start()
        for figure in [f for f in pending if f[0] <= arrived.keys()]:
            pending.remove(figure)
            drawer.put(figure[1](arrived))

    try:
        rows = run_grid(everything, jobs=jobs, progress=progress, cluster=cluster, on_result=on_result,
                        order=lambda spec: (RUN_ORDER.index(spec.task) if spec.task in RUN_ORDER else len(RUN_ORDER),
                                            -spec.rate))
    finally:
        left = drawer.finish()
    grid_rows, fig_rows = rows[:len(specs)], [r for r in rows if "_series_t" in r]
    out.mkdir(parents=True, exist_ok=True)
    public = [_public(r) for r in grid_rows]
    limits, points = write_grid(public, out, seeds is not None)

    steps = surface(s).step_times(max(r["duration"] for r in grid_rows))
    for rate, name in zip(FIG_RATES, ("fig5_force_130", "fig6_force_450")):
        series = {r["scheme"]: (r["_series_t"], r["_series_force"]) for r in fig_rows if r["rate"] == rate}
        _write_columns(out / f"{name}.csv", "t", next(iter(series.values()))[0],
                       {f"force_{k}": v[1] for k, v in sorted(series.items())})
    fig7 = {}
    e_450 = next((r for r in fig_rows if r["rate"] == FIG7_RATE and r["scheme"] == "E"), None)
    if e_450 is not None:
        t_grid, shares = _fig7_shares(s, e_450)
        n = len(s.joints.node_ids)
        _write_columns(out / "fig7_joint_rates.csv", "t", t_grid, {f"joint{j + 1}": shares[:, j] for j in range(n)})
        fig7 = _fig7_summary(t_grid, shares, steps)

    summary = _summary(public if points is None else [{**p, "rmsd": p["rmsd_mean"]} for p in points], limits, s, fig7)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    # what the thread had not begun, on forked drawers (not beside a Dask client's threads: a fork
    # of a threaded process can hang); a figure the thread failed to draw is raised once every
    # number is written and the other figures are drawn
    try:
        draw_all(left + [make(arrived) for _, make in pending], 1 if cluster is not None else jobs or default_jobs())
    finally:
        if drawer.error is not None:
            raise drawer.error
    return summary


def _figures(s, specs: list[RunSpec], grid: int, out: Path, seeds: bool) -> list[tuple[set, Callable]]:
    """The six figures, each as (the indices of the runs it needs, a function of the rows by index
    that gives its plot); `grid`: how many of `specs` are the grid's (the rest only feed Figs. 5-7)."""
    def steps(rows, need):
        return surface(s).step_times(max(rows[i]["duration"] for i in need))

    def task_plot(task, name):
        need = {i for i in range(grid) if specs[i].task == task}

        def make(rows):
            mine = [_public(rows[i]) for i in sorted(need)]
            return (figures.rmsd_vs_rate, (mine, task, out / name),
                    {"threshold": getattr(s.stability, task), "points": point_summary(mine) if seeds else None})
        return need, make

    def force_plot(rate, name):
        need = {i for i, spec in enumerate(specs) if spec.keep_series and spec.rate == rate}

        def make(rows):
            series = {rows[i]["scheme"]: (rows[i]["_series_t"], rows[i]["_series_force"]) for i in sorted(need)}
            return (figures.force_vs_time, (series, s.task.force_target, rate, out / f"{name}.png"),
                    {"steps": steps(rows, need)})
        return need, make

    def rates_plot():
        need = {i for i, spec in enumerate(specs) if spec.keep_series and spec.rate == FIG7_RATE and spec.scheme == "E"}

        def make(rows):
            t_grid, shares = _fig7_shares(s, rows[min(need)])
            return (figures.joint_rates, (t_grid, shares, FIG7_RATE, out / "fig7_joint_rates.png"),
                    {"steps": steps(rows, need)})
        return need, make

    made = [task_plot(task, name) for task, name in zip(TASKS, ("fig2_line.png", "fig3_osc.png", "fig4_force.png"))]
    made += [force_plot(rate, name) for rate, name in zip(FIG_RATES, ("fig5_force_130", "fig6_force_450"))]
    made.append(rates_plot())
    return [(need, make) for need, make in made if need]


def _fig7_shares(s, e_450: dict):
    """Fig. 7's time grid and each joint's share of the commands on it."""
    t_grid = np.round(np.arange(FIG7_WINDOW[0], FIG7_WINDOW[1] + 1e-9, 0.005), 6)
    return t_grid, figures.relative_rates(e_450["_choices"], len(s.joints.node_ids), t_grid, window=0.1)


def _write_columns(path: Path, first: str, t, columns: dict) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow([first, *columns])
        for i, ti in enumerate(t):
            w.writerow([f"{ti:.6g}", *(f"{col[i]:.6g}" for col in columns.values())])


def _fig7_summary(t_grid, shares, steps) -> dict:
    """Which joints gain share of the commands right after the first disturbance in the window."""
    step = next((t for t in steps if t_grid[0] < t < t_grid[-1]), None)
    if step is None:
        return {}
    before = shares[(t_grid >= step - 0.1) & (t_grid < step)].mean(axis=0)
    after = shares[(t_grid >= step + 0.03) & (t_grid < step + 0.08)].mean(axis=0)
    gain = after - before
    order = [int(j) + 1 for j in np.argsort(-gain)]
    return {"disturbance_s": round(step, 4), "share_before": [round(float(x), 4) for x in before],
            "share_after": [round(float(x), 4) for x in after], "joints_by_gain": order}


def _summary(rows, limits, s, fig7) -> dict:
    out: dict = {"scenario": s.name, "stable_thresholds": {t: getattr(s.stability, t) for t in TASKS}}
    for task in TASKS:
        lim = {r["scheme"]: r["min_stable_rate"] for r in limits if r["task"] == task}
        e = lim.get("E")
        out[task] = {"min_stable_rate": lim,
                     "ratio_to_E": {k: (round(v / e, 3) if v and e else None) for k, v in lim.items()}}
        by_rate: dict[float, dict[str, float]] = {}
        for r in rows:
            if r["task"] == task:
                by_rate.setdefault(r["rate"], {})[r["scheme"]] = r["rmsd"]
        out[task]["best_scheme_by_rate"] = {f"{rate:g}": min(v, key=v.get) for rate, v in sorted(by_rate.items())}
    out["fig7"] = fig7
    return out
