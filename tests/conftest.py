"""Shared fixtures: real Zenoh sessions on loopback (free ports, no multicast), real processes."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from rt_estimator.bus import BusOptions, open_session

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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


class Procs:
    """Real `rt-estimator` processes, stopped (SIGINT, then SIGKILL) at teardown."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []

    def start(self, *args: str, **kw) -> subprocess.Popen:
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **kw.pop("env", {})}
        p = subprocess.Popen(
            [sys.executable, "-m", "rt_estimator.cli", *args],
            cwd=kw.pop("cwd", ROOT),
            env=env,
            stdout=kw.pop("stdout", subprocess.PIPE),
            stderr=kw.pop("stderr", subprocess.STDOUT),
            text=True,
            **kw,
        )
        self.procs.append(p)
        return p

    def stop(self, p: subprocess.Popen, sig: int = signal.SIGINT, timeout: float = 15.0) -> int:
        if p.poll() is None:
            p.send_signal(sig)
        try:
            return p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
            raise

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.fixture
def procs() -> Iterator[Procs]:
    ps = Procs()
    yield ps
    ps.close()
