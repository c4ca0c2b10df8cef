"""The paper's figures, as PNG, from sweep results (matplotlib, no display needed).

matplotlib is imported on first use (a third of a second): `hil paper` has it imported while its
runs go (`preload`), not before them."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def preload() -> None:
    """Import matplotlib now (from a thread while the runs go: nothing forks meanwhile)."""
    _pyplot()

COLORS = {"A": "tab:blue", "B": "tab:orange", "C": "tab:green", "D": "tab:red", "E": "black"}
TITLES = {"line": "Straight line", "osc": "Straight line with oscillating gamma",
          "force": "Force tracking with step disturbances"}


def save(fig, path: Path, dpi: int = 120) -> None:
    """Lay out, write the PNG and free the figure."""
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    _pyplot().close(fig)


def rmsd_vs_rate(rows: list[dict], task: str, path: Path, threshold: float | None = None,
                 points: list[dict] | None = None) -> None:
    """RMSD against rate per scheme; with `points` (hil.sim.seeds.point_summary) the seeds' mean with its
    95% confidence interval as error bars."""
    fig, ax = _pyplot().subplots(figsize=(6, 4))
    unit = "N" if task == "force" else "m"
    for scheme in sorted({r["scheme"] for r in rows if r["task"] == task}):
        if points is None:
            pts = sorted((r["rate"], r["rmsd"]) for r in rows if r["task"] == task and r["scheme"] == scheme)
            ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", ms=3, label=scheme, color=COLORS.get(scheme))
            continue
        mine = sorted((p for p in points if p["task"] == task and p["scheme"] == scheme), key=lambda p: p["rate"])
        mean = np.array([p["rmsd_mean"] for p in mine])
        err = np.array([[m - p["rmsd_ci95_low"], p["rmsd_ci95_high"] - m] for m, p in zip(mean, mine)]).T
        ax.errorbar([p["rate"] for p in mine], mean, yerr=err, marker="o", ms=3, capsize=2, label=scheme,
                    color=COLORS.get(scheme))
    if threshold is not None:
        ax.axhline(threshold, color="grey", ls=":", lw=1, label="stable limit")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("messages per second")
    ax.set_ylabel(f"RMSD [{unit}]")
    ax.set_title(TITLES.get(task, task))
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    save(fig, path)


def force_vs_time(series: dict[str, tuple[np.ndarray, np.ndarray]], target: float, rate: float, path: Path,
                  window=(2.5, 4.0), steps=()) -> None:
    fig, ax = _pyplot().subplots(figsize=(6, 4))
    for scheme, (t, force) in sorted(series.items()):
        mask = (t >= window[0]) & (t <= window[1])
        ax.plot(t[mask], force[mask], label=scheme, color=COLORS.get(scheme), lw=1.2 if scheme == "E" else 0.9)
    ax.axhline(target, color="grey", ls="--", lw=1)
    for t_step in steps:
        if window[0] <= t_step <= window[1]:
            ax.axvline(t_step, color="grey", ls=":", lw=0.8)
    ax.set_ylim(0, 2 * target)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("force [N]")
    ax.set_title(f"Force tracking at {rate:g} msg/s (target {target:g} N)")
    ax.legend(loc="upper right")
    save(fig, path)


def relative_rates(choices, n: int, t_grid: np.ndarray, window: float) -> np.ndarray:
    """Share of the commands in a centred window that went to each joint: array (len(t_grid), n).
    O(commands + grid points x joints), from cumulative counts, so that an hour of commands is quick."""
    kept = sorted((c[0], c[1]) for c in choices if 0 <= c[1] < n)
    times = np.array([c[0] for c in kept], dtype=float)
    joints = np.array([c[1] for c in kept], dtype=int)
    t_grid = np.asarray(t_grid, dtype=float)
    counts = np.zeros((len(times) + 1, n))
    if len(times):
        counts[1:] = np.cumsum(np.eye(n)[joints], axis=0)  # counts[i, j]: commands to j among the first i
    lo = np.searchsorted(times, t_grid - window / 2, side="left")
    hi = np.searchsorted(times, t_grid + window / 2, side="left")
    in_window = counts[hi] - counts[lo]
    total = in_window.sum(axis=1, keepdims=True)
    return np.divide(in_window, total, out=np.zeros((len(t_grid), n)), where=total > 0)


def joint_rates(t_grid: np.ndarray, shares: np.ndarray, rate: float, path: Path, steps=(), title=None) -> None:
    fig, ax = _pyplot().subplots(figsize=(6, 4))
    for j in range(shares.shape[1]):
        ax.plot(t_grid, shares[:, j], label=f"joint {j + 1}", lw=1.5 if j in (1, 3) else 1.0)
    for t_step in steps:
        if t_grid[0] <= t_step <= t_grid[-1]:
            ax.axvline(t_step, color="grey", ls=":", lw=0.8)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("share of commands")
    ax.set_title(title or f"Relative command rate per joint, scheme E at {rate:g} msg/s")
    ax.legend(ncol=2, fontsize=8)
    save(fig, path)
