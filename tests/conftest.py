"""Shared fixtures: real Zenoh sessions on loopback (free ports, no multicast), real processes."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from rt_estimator.bus.session import BusOptions, open_session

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
            [sys.executable, "-m", "rt_estimator", *args],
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


@contextlib.contextmanager
def tmpfs(directory: Path, size: str = "256k") -> Iterator[Path]:
    """A tmpfs of ``size`` mounted on ``directory`` (created) while in the block.

    Needs root and a sandbox that allows mounts: else ``pytest.skip`` (benchmarks catch
    ``pytest.skip.Exception``).
    """
    directory.mkdir(exist_ok=True)
    try:
        out = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(directory)],
            capture_output=True,
            text=True,
        )
    except FileNotFoundError:
        pytest.skip("no mount command")
    if out.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {out.stderr.strip()}")
    try:
        yield directory
    finally:
        subprocess.run(["umount", "-l", str(directory)], check=False)


@pytest.fixture
def tiny_disk(tmp_path, request):
    """A 256 KiB tmpfs, or another size by indirect parametrization."""
    with tmpfs(tmp_path / "disk", getattr(request, "param", "256k")) as disk:
        yield disk


def fill(disk: Path) -> Path:
    filler = disk / "filler"
    with open(filler, "wb", buffering=0) as f, contextlib.suppress(OSError):
        while True:
            f.write(bytes(4096))
    return filler


def make_model(n_units: int = 64, horizons=(1, 30), seed: int = 0, heater: bool = True):
    """A small valid model with a random readout: for testing the machinery, not accuracy."""
    import numpy as np

    from rt_estimator.core.model import Model
    from rt_estimator.core.readout import InputEncoding, readout_rows
    from rt_estimator.core.reservoir import ReservoirSpec, input_weights

    spec = ReservoirSpec(n_units=n_units, seed=seed)
    enc = InputEncoding(rest=(0.0,) * 15, scale=(1.0,) * 15, heater=heater)
    rng = np.random.default_rng(seed)
    w_out = rng.normal(0, 0.01, (readout_rows(n_units, enc.n_inputs), 15 * len(horizons)))
    return Model(
        spec=spec,
        w_in=input_weights(spec, enc.n_inputs),
        encoding=enc,
        horizons=tuple(horizons),
        w_out=w_out,
        washout=30,
        provenance={"source": "tests/conftest.py: random readout"},
    )


@pytest.fixture(scope="session")
def model_file(tmp_path_factory) -> Path:
    from rt_estimator.core.model import save_model

    path = tmp_path_factory.mktemp("models") / "tiny.npz"
    save_model(path, make_model())
    return path


def wait_for(predicate, timeout: float = 10.0, interval: float = 0.05):
    """Poll ``predicate`` until it returns something truthy; that value, or None on timeout."""
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    return None


def drain(sub, timeout: float = 0.5) -> list:
    """Everything a channel subscriber holds, waiting up to ``timeout`` for stragglers."""
    import time

    out, deadline = [], time.monotonic() + timeout
    while time.monotonic() < deadline:
        s = sub.try_recv()
        if s is None:
            time.sleep(0.01)
            continue
        out.append(s)
        deadline = time.monotonic() + timeout
    return out


def query_one(session, key_expr: str, payload: bytes | None = None, timeout: float = 5.0):
    """The payload bytes of the first reply to a Zenoh query, or None."""
    kw = {"payload": payload} if payload is not None else {}
    for reply in session.get(key_expr, timeout=timeout, **kw):
        if reply.ok is not None:
            return reply.ok.payload.to_bytes()
    return None


# ---- the estimator daemon as a real process (test_daemon.py, test_reliability.py) ---------------


def start_daemon(procs, hub, model, *extra, name="est"):
    p = procs.start("run", "--model", str(model), "--connect", hub, "--name", name, *extra)
    return p


def wait_alive(session, name="est", timeout=30.0) -> bool:
    def alive():
        return any(r.ok is not None for r in session.liveliness().get(f"lpm/@estimator/{name}"))

    return bool(wait_for(alive, timeout, 0.2))


class Pouch:
    """A twin pouch whose frames the test publishes itself, one call at a time."""

    def __init__(self, session, pouch="p1", seed=1):
        import zenoh

        from rt_estimator.plant.twin import Twin, draw_pouch

        self.twin = Twin(draw_pouch(seed, pouch), seed=seed, pouch=pouch)
        self.pouch = pouch
        self.seq = 0
        self.sent: list[bytes] = []
        """Every payload published, in order (for tests that send one again)."""
        # BLOCK: this test's own bursts must not make Zenoh drop frames at the sender.
        block = zenoh.CongestionControl.BLOCK
        self.pub = session.declare_publisher(f"lpm/{pouch}/markers", congestion_control=block)

    def send(self, n: int, pace_s: float = 0.0005) -> None:
        import time

        from rt_estimator.bus.messages import encode
        from rt_estimator.plant.capture_model import marker_frame

        for _ in range(n):
            m = self.twin.step(0.0)
            payload = encode(marker_frame(self.pouch, self.seq, time.time_ns(), m))
            self.pub.put(payload)
            self.sent.append(payload)
            self.seq += 1
            time.sleep(pace_s)


def estimates(samples) -> list:
    from rt_estimator.bus.messages import Estimate, decode

    return [decode(Estimate, s.payload.to_bytes()) for s in samples]
