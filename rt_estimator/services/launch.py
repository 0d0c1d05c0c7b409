"""Start the project's processes on a private loopback bus, and always stop them again.

A :class:`Launcher` is the hub of the bus (it listens on a free loopback port and every
child connects to it) and owns the children: each in its own process group (a Ctrl-C
reaches only the launcher, which stops them in order), each told by the kernel to stop
if the launcher dies (``PR_SET_PDEATHSIG``), each logging to a file, and all stopped —
SIGINT, SIGTERM, then SIGKILL of the group — when the ``with`` block ends.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ..bus.session import BusOptions, default_bus_name, open_session

__all__ = ["Child", "ChildDied", "Launcher", "free_endpoint"]

_PR_SET_PDEATHSIG = 1


class ChildDied(RuntimeError):
    """A child process ended while it was still needed; the text has its last log lines."""


def free_endpoint() -> str:
    """``tcp/127.0.0.1:<port>`` on a port that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


try:  # resolved now: between fork and exec, the child must not load anything
    _prctl = ctypes.CDLL(None).prctl if sys.platform == "linux" else None
except (OSError, AttributeError):
    _prctl = None


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM me when the process that started me dies."""
    _prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


@dataclass
class Child:
    """A process started by a :class:`Launcher`."""

    name: str
    process: subprocess.Popen
    log: Path
    finite: bool = False
    """It ends by itself (e.g. ``--duration``): exit code 0 is not a failure."""

    @property
    def pid(self) -> int:
        return self.process.pid

    def running(self) -> bool:
        return self.process.poll() is None

    def tail(self, lines: int = 15) -> str:
        """The end of the child's log, for error messages."""
        try:
            text = self.log.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])


class Launcher:
    """The hub of a private bus and the owner of the processes on it (a context manager).

    ``lowlatency`` puts every session — the hub's and the children's — on Zenoh's
    low-latency transport (DESIGN §12). Logs go to ``log_dir``.
    """

    def __init__(
        self, log_dir: str | Path, *, lowlatency: bool = False, bus: str | None = None
    ) -> None:
        self.hub = free_endpoint()
        self.bus = bus or default_bus_name()
        self.lowlatency = lowlatency
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.children: list[Child] = []
        self.readers: list[threading.Thread] = []
        """Threads that receive from :attr:`session`: joined once it is closed."""
        self.session = None

    def __enter__(self) -> Launcher:
        explicit = frozenset({"listen", "connect", "lowlatency"})
        opts = BusOptions(listen=(self.hub,), connect=(), lowlatency=self.lowlatency,
                          explicit=explicit, name=self.bus)  # fmt: skip
        self.session = open_session(opts)
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def bus_args(self) -> list[str]:
        """The bus flags of every child: its name, connect to the hub, same transport."""
        low = ["--lowlatency"] if self.lowlatency else []
        return ["--bus", self.bus, "--connect", self.hub, *low]

    def start(
        self, name: str, *args: str, script: str | Path | None = None, finite: bool = False
    ) -> Child:
        """Start ``rt-estimator ARGS… <bus flags>`` (or ``python SCRIPT ARGS… <bus flags>``).

        ``finite``: the child ends by itself, so exit code 0 does not count as a death.
        """
        head = [str(script)] if script else ["-m", "rt_estimator"]
        log = self.log_dir / f"{name}.log"
        with open(log, "w") as out:
            process = subprocess.Popen(
                [sys.executable, *head, *args, *self.bus_args],
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
                start_new_session=True,
                preexec_fn=_die_with_parent if _prctl else None,
            )
        child = Child(name, process, log, finite)
        self.children.append(child)
        return child

    def check(self) -> None:
        """Raise :class:`ChildDied` if a child has died (ended, unless finite and with code 0)."""
        for c in self.children:
            code = c.process.poll()
            if code is not None and not (c.finite and code == 0):
                raise ChildDied(f"{c.name} (pid {c.pid}) exited with code {code}:\n{c.tail()}")

    def wait_for(self, predicate: Callable[[], object], what: str, timeout: float = 60.0):
        """``predicate()`` once it is truthy; raises if a child dies or time runs out."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = predicate()
            if value:
                return value
            self.check()
            time.sleep(0.05)
        raise TimeoutError(f"{what}: not within {timeout:.0f} s")

    def alive(self, token: str) -> bool:
        """Is a liveliness token on ``token`` declared on the bus?"""
        replies = self.session.liveliness().get(token, timeout=1.0)
        return any(r.ok is not None for r in replies)

    def wait_alive(self, token: str, timeout: float = 60.0) -> None:
        self.wait_for(lambda: self.alive(token), f"waiting for {token}", timeout)

    def stop(self, child: Child, sig: int = signal.SIGINT, timeout: float = 20.0) -> int:
        """Ask ``child`` to stop with ``sig``; escalate to SIGTERM, then SIGKILL of its group."""
        p = child.process
        for s, wait in ((sig, timeout), (signal.SIGTERM, 5.0)):
            if p.poll() is not None:
                break
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(s)
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(wait)
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        return p.returncode

    def close(self) -> None:
        """Stop every child still running, the last started first; then close the hub."""
        for c in reversed(self.children):
            self.stop(c)
        if self.session is not None:
            self.session.close()
            self.session = None
        # A thread still inside Zenoh's receive when the interpreter exits is torn down in
        # Rust code: an abort ("FATAL: exception not rethrown") instead of the exit code.
        for t in self.readers:
            t.join(5.0)
