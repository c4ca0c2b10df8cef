"""Sweeps on a Dask cluster (scheduler and workers of the `dask` CLI, on 127.0.0.1 only), and seeds."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from hil.cli import main
from hil.sim.seeds import confidence_interval

DASK = Path(sys.executable).with_name("dask")
GRID = ["--task", "line", "--schemes", "B,E", "--rates", "100,300,600", "--duration", "0.5"]


def _spawn(args, log):
    return subprocess.Popen([str(DASK), *args], stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


@pytest.fixture
def cluster(tmp_path):
    """A scheduler and two single-threaded workers (no nanny: a killed worker stays dead)."""
    from distributed import Client

    info = tmp_path / "scheduler.json"
    log = open(tmp_path / "dask.log", "w")
    procs = [_spawn(["scheduler", "--host", "127.0.0.1", "--port", "0", "--dashboard-address", "127.0.0.1:0",
                     "--scheduler-file", str(info)], log)]
    deadline = time.monotonic() + 60
    while not info.exists() or not info.read_text().strip():
        assert time.monotonic() < deadline and procs[0].poll() is None, (tmp_path / "dask.log").read_text()
        time.sleep(0.1)
    address = json.loads(info.read_text())["address"]
    assert address.startswith("tcp://127.0.0.1:"), address
    workers = [_spawn(["worker", address, "--host", "127.0.0.1", "--nthreads", "1", "--no-nanny",
                       "--no-dashboard", "--name", f"w{i}"], log) for i in range(2)]
    client = Client(address, timeout=30)
    try:
        client.wait_for_workers(2, timeout=90)
        yield address, client, workers
    finally:
        client.close()
        for p in workers + procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in workers + procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
        log.close()


def test_a_sweep_on_the_cluster_equals_the_local_one(tmp_path, cluster):
    address, _, _ = cluster
    local = CliRunner().invoke(main, ["sweep", *GRID, "--jobs", "1", "--out", str(tmp_path / "local")])
    assert local.exit_code == 0, local.output
    remote = CliRunner().invoke(main, ["sweep", *GRID, "--cluster", address, "--out", str(tmp_path / "remote")])
    assert remote.exit_code == 0, remote.output
    assert f"Dask cluster {address}: 2 worker(s); dashboard http://127.0.0.1:" in remote.output
    for name in ("results.csv", "thresholds.csv"):
        assert (tmp_path / "local" / name).read_bytes() == (tmp_path / "remote" / name).read_bytes()


def test_a_worker_killed_mid_sweep_has_its_runs_done_elsewhere(tmp_path, cluster):
    address, client, workers = cluster
    out = tmp_path / "remote"
    sweep = subprocess.Popen([sys.executable, "-m", "hil.cli", "sweep", *GRID[:4], "--rates", "100,200,300,400,500",
                              "--duration", "2", "--cluster", address, "--out", str(out)],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        victim = None
        deadline = time.monotonic() + 120
        while victim is None:  # a worker with a run in hand
            assert time.monotonic() < deadline and sweep.poll() is None, "no run reached a worker"
            busy = [w for w, tasks in client.processing().items() if tasks]
            if busy:
                name = client.scheduler_info()["workers"][busy[0]]["name"]
                victim = workers[int(str(name)[1:])]
            time.sleep(0.05)
        os.killpg(victim.pid, signal.SIGKILL)
        output, _ = sweep.communicate(timeout=300)
    finally:
        if sweep.poll() is None:
            sweep.kill()
    assert sweep.returncode == 0, output
    with open(out / "results.csv") as fh:
        assert len(list(csv.DictReader(fh))) == 10


def test_an_unreachable_scheduler_is_one_error_line(tmp_path):
    result = CliRunner().invoke(main, ["sweep", *GRID, "--cluster", "tcp://127.0.0.1:9", "--out", str(tmp_path / "x")])
    assert result.exit_code == 2 and result.output.startswith("hil: error: --cluster tcp://127.0.0.1:9: no Dask")
    assert not (tmp_path / "x").exists()


def test_seeds_give_confidence_intervals_that_match_the_per_seed_rows(tmp_path):
    from scipy import stats

    out = tmp_path / "s"
    result = CliRunner().invoke(main, ["sweep", "--task", "force", "--schemes", "E", "--rates", "200,450",
                                       "--duration", "1", "--seeds", "4", "--set", "sensor.noise=0.5",
                                       "--jobs", "1", "--out", str(out)])
    assert result.exit_code == 0, result.output
    with open(out / "results.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["seed"] for r in rows] == ["0", "1", "2", "3"] * 2
    with open(out / "summary.csv") as fh:
        summary = list(csv.DictReader(fh))
    assert len(summary) == 2
    for point in summary:
        values = [float(r["rmsd"]) for r in rows if r["rate"] == point["rate"]]
        assert len(set(values)) > 1  # the noise makes the seeds differ
        mean = sum(values) / len(values)
        low, high = stats.t.interval(0.95, len(values) - 1, loc=mean, scale=stats.sem(values))
        assert float(point["rmsd_mean"]) == pytest.approx(mean, rel=1e-5)
        assert float(point["rmsd_ci95_low"]) == pytest.approx(low, rel=1e-4)
        assert float(point["rmsd_ci95_high"]) == pytest.approx(high, rel=1e-4)
        assert float(point["stable_fraction"]) == sum(r["stable"] == "true" for r in rows
                                                      if r["rate"] == point["rate"]) / 4
    with open(out / "thresholds.csv") as fh:
        (spread,) = list(csv.DictReader(fh))
    assert spread["seeds"] == "4" and spread["min_stable_rate"] != ""


def test_confidence_interval_of_one_value_or_equal_values_is_a_point():
    assert confidence_interval([2.0]) == (2.0, 2.0, 2.0)
    assert confidence_interval([1.5, 1.5, 1.5]) == (1.5, 1.5, 1.5)
