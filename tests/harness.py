"""The test harness: real processes, real Zenoh sessions, real pouches, real disks.

Shared by the tests (through ``conftest.py``'s fixtures) and by ``bench/``, so a figure in
a benchmark and a test always measure the same thing.
"""

from __future__ import annotations

import bisect
import contextlib
import functools
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from zenoh import SampleKind

from rt_estimator.bus.messages import (
    Estimate,
    Health,
    Status,
    Truth,
    decode,
    encode,
)
from rt_estimator.plant.capture_model import marker_frame
from rt_estimator.plant.twin import Twin, draw_pouch

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
            rc = p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
            raise
        if rc < 0 and p.stdout is not None and not p.stdout.closed:
            # Died of a signal it was not sent to stop with (an abort): show why, on failure.
            print(f"{p.args[3:]} died of signal {-rc}:\n{p.stdout.read()[-4000:]}",
                  file=sys.stderr)  # fmt: skip
        return rc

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


def fill(disk: Path) -> Path:
    filler = disk / "filler"
    with open(filler, "wb", buffering=0) as f, contextlib.suppress(OSError):
        while True:
            f.write(bytes(4096))
    return filler


def make_model(n_units: int = 64, horizons=(1, 30), seed: int = 0, heater: bool = True):
    """A small valid model with a random readout: for testing the machinery, not accuracy."""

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


def start_daemon(procs, hub, model, *extra, name="est"):
    p = procs.start("run", "--model", str(model), "--connect", hub, "--name", name, *extra)
    return p


def wait_alive(session, name="est", timeout=120.0) -> bool:
    """Whether estimator ``name`` is up within ``timeout``: long, since on a clean checkout its
    first start compiles the kernels, maybe beside another worker compiling them too."""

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
    from rt_estimator.bus.messages import decode

    return [decode(Estimate, s.payload.to_bytes()) for s in samples]


T0 = 1_700_000_000_000_000_000


DT = 1_000_000_000 // 120


@functools.cache
def twin_payloads(pouch: str = "p1", n: int = 400, seed: int = 1) -> tuple[bytes, ...]:
    """``n`` consecutive frames of a twin pouch (noise, occlusions, label swaps), as sent."""
    twin = Twin(draw_pouch(seed, pouch), seed=seed, pouch=pouch)
    return tuple(encode(marker_frame(pouch, i, T0 + i * DT, twin.step(0.0))) for i in range(n))


def status_of(session, name: str = "est") -> Status:
    return decode(Status, query_one(session, f"lpm/@estimator/{name}/status"))


def latest_health(sub, timeout: float = 3.0) -> Health | None:
    """The newest Health a RingChannel subscriber holds (waiting for one if it is empty)."""
    samples = drain(sub, 0.05) or [s for s in [wait_for(sub.try_recv, timeout, 0.02)] if s]
    return decode(Health, samples[-1].payload.to_bytes()) if samples else None


def health_where(sub, predicate, timeout: float = 15.0) -> Health | None:
    """The first Health on ``sub`` (a RingChannel) for which ``predicate`` holds."""
    return wait_for(lambda: (h := latest_health(sub, 0.5)) is not None and predicate(h) and h,
                    timeout, 0.05)  # fmt: skip


def children(pid: int) -> list[int]:
    """The live child processes of ``pid``, from /proc."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            state, ppid = stat.read_text().rsplit(")", 1)[1].split()[:2]
        except (OSError, IndexError):
            continue
        if int(ppid) == pid and state != "Z":
            out.append(int(stat.parent.name))
    return out


def rss_mib(pid: int) -> float:
    """Resident memory of a process now, MiB (from /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise ValueError(f"no VmRSS for {pid}")


def listens(port: int) -> bool:
    """Whether something accepts TCP connections on 127.0.0.1:``port``."""
    with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 1):
        return True
    return False


def sockets(pid: int) -> list[tuple[str, str, int, str]]:
    """The inet sockets a process holds: (protocol, local address, port, TCP state)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        with contextlib.suppress(OSError):
            target = os.readlink(fd)
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    found = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        for line in Path(f"/proc/{pid}/net/{proto}").read_text().splitlines()[1:]:
            fields = line.split()
            if fields[9] not in inodes:
                continue
            addr, port = fields[1].split(":")
            raw = b"".join(bytes.fromhex(addr[i : i + 8])[::-1] for i in range(0, len(addr), 8))
            family = socket.AF_INET6 if proto.endswith("6") else socket.AF_INET
            state = {"0A": "LISTEN", "01": "ESTABLISHED"}.get(fields[3], fields[3])
            found.append((proto, socket.inet_ntop(family, raw), int(port, 16), state))
    return found


class Paced:
    """A :class:`Pouch` sending at ``rate_hz`` in its own thread, keeping each frame's send time."""

    def __init__(self, pouch, rate_hz: float = 120.0) -> None:
        self.pouch, self.period = pouch, 1.0 / rate_hz
        self.sent_at: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        start = time.monotonic()
        while not self._stop.is_set():
            self.sent_at.append(time.monotonic())
            self.pouch.send(1, pace_s=0.0)
            self._stop.wait(max(0.0, start + len(self.sent_at) * self.period - time.monotonic()))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)


class Tap:
    """Arrival time and payload of every sample on ``keys``, and the estimator's liveliness."""

    def __init__(self, session, keys=("lpm/*/estimate", "lpm/*/truth", "lpm/*/markers",
                                      "lpm/rig/*/markers", "lpm/*/heater")) -> None:  # fmt: skip
        self.samples: list[tuple[float, str, bytes]] = []
        self.alive: list[tuple[float, bool]] = []
        self._subs = [session.declare_subscriber(k, self._on) for k in keys]
        self._subs.append(
            session.liveliness().declare_subscriber("lpm/@estimator/*", self._on_token)
        )

    def _on(self, sample) -> None:  # only appends: nothing in a Zenoh callback may block
        self.samples.append((time.monotonic(), str(sample.key_expr), sample.payload.to_bytes()))

    def _on_token(self, sample) -> None:
        self.alive.append((time.monotonic(), sample.kind == SampleKind.PUT))

    def forget(self, before: float) -> None:
        """Drop what arrived before ``before`` (long runs would otherwise pile it up)."""
        del self.samples[: bisect.bisect_left(self.samples, (before,))]

    def times(self, topic: str, since: float = 0.0, until: float = math.inf) -> list[float]:
        return [t for t, k, _ in list(self.samples) if k.endswith(topic) and since <= t < until]

    def first(self, topic: str, since: float, timeout: float = 30.0) -> float | None:
        """Arrival of the first ``topic`` sample after ``since`` (waiting for it)."""
        hit = wait_for(lambda: self.times(topic, since), timeout, 0.02)
        return hit[0] if hit else None

    def heater(self, since: float) -> list[tuple[float, str, float]]:
        """(arrival, pouch, heater duty) of every Truth since ``since``."""
        truths = [(t, decode(Truth, p)) for t, k, p in list(self.samples)
                  if k.endswith("/truth") and t >= since]  # fmt: skip
        return [(t, m.pouch, m.heater) for t, m in truths]
