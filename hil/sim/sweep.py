"""Parameter sweeps: many simulated runs on all cores, their CSV files and the stability thresholds.

`min_stable_rate`: the lowest rate of the grid from which a scheme is stable at that rate and at
every higher rate of the grid; None when it is not stable at the highest rate. "Stable" is the
scenario's rule (`[stability]`, see hil/sim/run.py).
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import os
import typing
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

from hil.config import scenario as scenarios
from hil.config.assemble import arm_codec, check_rate
from hil.sim.engine import collect_rarely, rare_collections

RESULT_HEADER = ["task", "scheme", "rate", "rmsd", "unit", "stable", "bus_load"]
THRESHOLD_HEADER = ["task", "scheme", "min_stable_rate"]


@dataclass(frozen=True)
class RunSpec:
    scenario: str  # name or path (workers load it themselves)
    task: str
    scheme: str
    rate: float
    duration: float | None = None
    keep_series: bool = False  # return the force series and the choices (for figures)
    overrides: tuple[tuple[str, str, float], ...] = ()  # (section, key, value), e.g. ("master", "kp", 0.005)
    seed: int | None = None  # None: the scenario's


def apply_overrides(s, overrides):
    """A scenario with (section, key, value) overrides, each checked like a value in the file."""
    for section, key, value in overrides:
        part = getattr(s, section, None)
        if not dataclasses.is_dataclass(part):
            raise scenarios.ScenarioError(f"{s.path}: --set {section}.{key}: no section {section!r}")
        hints = typing.get_type_hints(type(part))
        if key not in hints:
            raise scenarios.ScenarioError(f"{s.path}: --set {section}.{key}: unknown key")
        value = scenarios.check_type(value, hints[key], f"--set {section}.{key}", s.path)
        s = dataclasses.replace(s, **{section: dataclasses.replace(part, **{key: value})})
    if overrides:  # ranges and cross-field checks too, as for values in the file
        try:
            scenarios.validate(s, s.path)
        except scenarios.ScenarioError as exc:
            given = ", ".join(f"{section}.{key}" for section, key, _ in overrides)
            raise scenarios.ScenarioError(f"{exc} (with --set {given})") from None
    return s


_LOADED: dict[tuple, scenarios.Scenario] = {}


def _scenario(spec: RunSpec) -> scenarios.Scenario:
    """The spec's scenario with its overrides, loaded once per process while its file's text stays the
    same (a sweep's runs share it: a scenario is frozen; parsing and checking it for every run was 2%
    of `hil paper`, reading the text is a hundredth of that)."""
    file = scenarios.resolve(spec.scenario)
    try:
        text = file.read_bytes()
    except OSError:
        return apply_overrides(scenarios.load(spec.scenario), spec.overrides)  # (load names the error)
    # each override by its value's type and repr: 1, 1.0 and True (or 0.0 and -0.0) are equal, not the same
    key = (str(file.resolve()), text,
           tuple((section, name, type(value).__name__, repr(value)) for section, name, value in spec.overrides))
    s = _LOADED.get(key)
    if s is None:
        s = apply_overrides(scenarios.load(spec.scenario), spec.overrides)
        if len(_LOADED) >= 16:
            _LOADED.clear()
        _LOADED[key] = s
    return copy.deepcopy(s)  # each run its own (a scenario's lists and dicts are not frozen): 0.07 ms


def run_one(spec: RunSpec) -> dict:
    from hil.sim.run import simulate

    s = _scenario(spec)
    result = simulate(s, spec.task, spec.scheme, spec.rate, spec.duration, seed=spec.seed)
    row = dict(result.metrics)
    if spec.keep_series:
        row["_series_t"] = result.series["t"]
        row["_series_force"] = result.series["force"]
        row["_series_err"] = result.series["err"]
        row["_choices"] = result.choices
    return row


def default_jobs() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


def run_grid(specs: list[RunSpec], jobs: int | None = None,
             progress: Callable[[int, int], None] | None = None, cluster=None,
             on_result: Callable[[int, dict], None] | None = None,
             order: Callable[[RunSpec], typing.Any] | None = None) -> list[dict]:
    """Run every spec, on this machine's cores or on a Dask cluster (`cluster`: a client of
    hil.sim.cluster.connect); results come back in the order of `specs` whatever the finishing order.
    `on_result(i, row)` is called (in this thread) as each run's row comes in, before `progress`;
    `order`, a sort key of the specs, is the order they are started in (default: on several cores
    or a cluster, highest rate first, which keeps them busy to the end; on one, the order of `specs`)."""
    jobs = jobs or default_jobs()
    key = order or (lambda spec: -spec.rate)
    parallel = cluster is not None or jobs > 1
    started = sorted(range(len(specs)), key=lambda i: key(specs[i])) if order or parallel else list(range(len(specs)))
    if cluster is not None:
        from hil.sim.cluster import run_on_cluster

        return run_on_cluster(specs, cluster, progress, on_result, started)
    results: list[dict | None] = [None] * len(specs)

    def arrived(done: int, i: int, row: dict) -> None:
        results[i] = row
        if on_result:
            on_result(i, row)
        if progress:
            progress(done, len(specs))

    if jobs == 1:
        with rare_collections():  # (the runs' garbage is not collected after each)
            for done, i in enumerate(started, start=1):
                arrived(done, i, run_one(specs[i]))
        return results  # type: ignore[return-value]
    with ProcessPoolExecutor(max_workers=jobs, initializer=collect_rarely) as pool:
        futures = {pool.submit(run_one, specs[i]): i for i in started}
        for done, future in enumerate(as_completed(futures), start=1):
            arrived(done, futures[future], future.result())
    return results  # type: ignore[return-value]


def check_grid(scenario_name: str, rates: Iterable[float], overrides=()) -> None:
    """Refuse, before running anything, a grid with a rate the bus cannot carry."""
    s = apply_overrides(scenarios.load(scenario_name), overrides)
    codec = arm_codec(s)
    for rate in rates:
        check_rate(s, codec, rate, "--rates")


def min_stable_rate(rows: list[dict]) -> float | None:
    """Lowest grid rate from which every higher rate is stable (rows of one task and scheme)."""
    threshold = None
    for row in sorted(rows, key=lambda r: r["rate"], reverse=True):
        if not row["stable"]:
            break
        threshold = row["rate"]
    return threshold


def thresholds(rows: list[dict]) -> list[dict]:
    groups: dict[tuple[str, str], list[dict]] = {}
    for row in rows:
        groups.setdefault((row["task"], row["scheme"]), []).append(row)
    return [{"task": task, "scheme": scheme, "min_stable_rate": min_stable_rate(group)}
            for (task, scheme), group in groups.items()]


def _fmt(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def _write_csv(rows: list[dict], header: list[str], path: Path) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(header)
        for row in rows:
            w.writerow([_fmt(row[k]) for k in header])


def write_results(rows: list[dict], path: Path, with_seed: bool = False) -> None:
    _write_csv(rows, RESULT_HEADER[:3] + ["seed"] + RESULT_HEADER[3:] if with_seed else RESULT_HEADER, path)


def write_thresholds(rows: list[dict], path: Path) -> None:
    _write_csv(rows, THRESHOLD_HEADER, path)


def sweep_specs(scenario_name: str, task: str, schemes: list[str], rates: list[float],
                duration: float | None = None, overrides=(), seeds: list[int] | None = None) -> list[RunSpec]:
    return [RunSpec(scenario_name, task, scheme, rate, duration, overrides=tuple(overrides), seed=seed)
            for scheme in schemes for rate in rates for seed in (seeds or [None])]
