"""Fixtures shared by the live-runtime tests, and the markers every test gets by where it lives.

Markers (registered in pyproject.toml), applied here so that no test file has to name them:
- ``live``: the test starts processes, bus servers or sockets: every test in LIVE_FILES, and every
  test that uses the ``bus_dir`` fixture. ``./test.sh -m "not live"`` runs the fast core.
- ``slow``: the test takes seconds on its own (SLOW, measured; the docs build marks itself).
"""

import fnmatch
import socket
from pathlib import Path

import pytest

LIVE_FILES = (
    "test_live.py", "test_udp_multicast.py", "test_startgate.py", "test_logwriter.py",
    "test_socketcan*.py", "test_supervisor*.py", "test_cluster.py",
)
LIVE_FIXTURES = ("bus_dir",)
# Tests that are not live but take a second or more each on a 2-core machine (file::function).
SLOW = (
    "test_faults.py::test_a_simulated_run_with_faults_is_reproducible_and_reports_them",
    "test_faults.py::test_hil_sweep_takes_fault_rules_for_every_run",
    "test_faults.py::test_a_log_of_a_run_with_faults_says_so_in_its_report",
    "test_faults.py::test_a_scenario_with_a_bad_fault_rule_is_refused",
    "test_faults.py::test_scheme_f_rides_out_lost_commands_that_e_does_not",
    "test_faults.py::test_a_bad_fault_option_is_refused",
    "test_sweep.py::test_paper_on_a_tiny_grid_writes_every_output",
    "test_sweep.py::test_small_sweep_end_to_end",
    "test_mcap.py::test_a_killed_writer_leaves_a_readable_log",
    "test_own_arm.py::test_own_arm_is_stable_in_simulation",
    "test_own_arm.py::test_init_writes_a_scenario_and_a_dbc_for_n_joints",
    "test_own_arm.py::test_small_arms_get_a_smaller_task_space",
    "test_scenario_input.py::test_fuzz_any_value_of_any_key_is_an_error_or_a_run",
)


@pytest.fixture
def listener(tmp_path):
    """A listening Unix socket with a connection waiting to be accepted (the bus loop's serve would
    return at once with an "accept" event)."""
    path = tmp_path / "l.sock"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    srv.bind(str(path))
    srv.listen()
    peer = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    peer.connect(str(path))
    yield srv
    peer.close()
    srv.close()


@pytest.fixture
def bus_dir(tmp_path_factory, monkeypatch):
    """A short private directory for the emulated buses' sockets (Unix socket paths are limited to
    about 100 bytes), so tests never meet a user's running bus."""
    path = tmp_path_factory.mktemp("s")
    monkeypatch.setenv("CANARM_HIL_DIR", str(path))
    return path


def pytest_collection_modifyitems(config, items):
    for item in items:
        name = Path(str(item.fspath)).name
        if any(fnmatch.fnmatch(name, pattern) for pattern in LIVE_FILES) or \
                any(f in getattr(item, "fixturenames", ()) for f in LIVE_FIXTURES):
            item.add_marker(pytest.mark.live)
        function = getattr(item, "originalname", None) or item.name.split("[")[0]
        if f"{name}::{function}" in SLOW:
            item.add_marker(pytest.mark.slow)


def pytest_ignore_collect(collection_path, config):
    """With `-m socketcan` only the SocketCAN tests' files are collected: in the VM that runs them
    (scripts/socketcan-vm.sh, about 20 times slower than the host) importing the others costs a minute."""
    if config.getoption("markexpr", "") == "socketcan" and collection_path.suffix == ".py":
        return not collection_path.name.startswith("test_socketcan") or None
    return None
