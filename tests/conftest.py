"""Fixtures shared by the live-runtime tests."""

import pytest


@pytest.fixture
def bus_dir(tmp_path_factory, monkeypatch):
    """A short private directory for the emulated buses' sockets (Unix socket paths are limited to
    about 100 bytes), so tests never meet a user's running bus."""
    path = tmp_path_factory.mktemp("s")
    monkeypatch.setenv("CANARM_HIL_DIR", str(path))
    return path
