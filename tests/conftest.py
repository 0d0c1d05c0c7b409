"""Shared fixtures: real Zenoh sessions on loopback (free ports, no multicast), real processes.

The helpers behind them live in ``harness.py`` (``bench/`` imports it too).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from rt_estimator.bus.session import BusOptions, open_session
from rt_estimator.ops.logs import ENV_FORMAT, ENV_LEVEL

from .harness import Procs, free_port, make_model, tmpfs


@pytest.fixture(autouse=True)
def _log_choice_of_its_own() -> Iterator[None]:
    """Each test starts and ends without a log level or format handed down: ``setup_logging``
    in this process hands its choice to child processes through the environment."""
    for k in (ENV_LEVEL, ENV_FORMAT):
        os.environ.pop(k, None)
    yield
    for k in (ENV_LEVEL, ENV_FORMAT):
        os.environ.pop(k, None)


@pytest.fixture(autouse=True)
def _state_of_its_own(tmp_path_factory, monkeypatch) -> None:
    """Each test keeps its calibration files (``$XDG_STATE_HOME``) apart, its processes too:
    none reads what another test learnt, and none writes into the home directory."""
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path_factory.mktemp("state")))


@pytest.fixture
def hub() -> str:
    """A fresh loopback endpoint for one test's bus: one process listens, the others connect."""
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def sessions(hub: str) -> Iterator:
    """Open Zenoh sessions on the test's bus; all are closed at teardown.

    ``sessions(listen=True)`` opens the one that listens on the hub endpoint.
    """
    opened = []

    def open_one(listen: bool = False):
        opts = (
            BusOptions(listen=(hub,), explicit=frozenset({"listen"}))
            if listen
            else BusOptions(connect=(hub,))
        )
        s = open_session(opts)
        opened.append(s)
        return s

    yield open_one
    for s in reversed(opened):
        s.close()


@pytest.fixture
def procs() -> Iterator[Procs]:
    ps = Procs()
    yield ps
    ps.close()


@pytest.fixture
def tiny_disk(tmp_path, request):
    """A 256 KiB tmpfs, or another size by indirect parametrization."""
    with tmpfs(tmp_path / "disk", getattr(request, "param", "256k")) as disk:
        yield disk


@pytest.fixture(scope="session")
def model_file(tmp_path_factory) -> Path:
    from rt_estimator.core.model import save_model

    path = tmp_path_factory.mktemp("models") / "tiny.npz"
    save_model(path, make_model())
    return path
