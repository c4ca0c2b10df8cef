"""Runs of a sweep on a Dask distributed cluster (`hil sweep --cluster tcp://HOST:PORT`).

Each run is one Dask task: `hil.sim.sweep.run_one` on a `RunSpec`, so a worker needs this project
installed (the same version: the results are bit for bit those of a local run) and the scenario's
files (its TOML, URDF, DBC) at the same path, or a shipped scenario. Dask re-runs the tasks of a
worker that dies on the others (`distributed.scheduler.allowed-failures`, 3 by default).
"""

from __future__ import annotations

from collections.abc import Callable


class ClusterUnreachable(ValueError):
    """No Dask scheduler at the address given (a user error: the CLI exits 2)."""


class ClusterError(RuntimeError):
    """A run failed on the cluster: it raised, or every worker it was tried on died (exit 1)."""


def connect(address: str, timeout: float = 10.0):
    """A Dask client of the scheduler at `address`; ClusterUnreachable where none answers."""
    from distributed import Client

    try:
        return Client(address, timeout=timeout)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ClusterUnreachable(f"--cluster {address}: no Dask scheduler answers there ({exc})") from exc


def describe(client) -> str:
    workers = len(client.scheduler_info().get("workers", {}))
    return f"Dask cluster {client.scheduler.address}: {workers} worker(s); dashboard {client.dashboard_link}"


def run_on_cluster(specs: list, client, progress: Callable[[int, int], None] | None = None,
                   on_result: Callable[[int, dict], None] | None = None,
                   order: list[int] | None = None) -> list[dict]:
    """Run every spec on the cluster of `client` (see `connect`); results in the order of `specs`;
    `on_result(i, row)` as each comes in; `order`: the indices of `specs` in the order to submit them."""
    from distributed import as_completed

    from hil.sim.sweep import run_one

    submitted = list(order) if order is not None else list(range(len(specs)))
    futures = [client.submit(run_one, specs[i], pure=False,
                             key=f"hil-run-{i}-{specs[i].task}-{specs[i].scheme}-{specs[i].rate}-{specs[i].seed}")
               for i in submitted]
    index = {f.key: i for i, f in zip(submitted, futures)}
    results: list[dict | None] = [None] * len(specs)
    for done, future in enumerate(as_completed(futures), start=1):
        try:
            results[index[future.key]] = future.result()
        except Exception as exc:  # a run that raised, or whose workers kept dying
            raise ClusterError(f"run {specs[index[future.key]]} failed on the cluster: {exc!r}") from exc
        if on_result:
            on_result(index[future.key], results[index[future.key]])
        if progress:
            progress(done, len(specs))
    return results  # type: ignore[return-value]
