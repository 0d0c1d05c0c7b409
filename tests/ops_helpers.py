"""A fake systemd for tests: the notify socket a real service process talks to."""

from __future__ import annotations

import socket
import struct
import threading
import time
import uuid


class FakeNotifySocket:
    """An AF_UNIX datagram socket in the abstract namespace, as systemd's ``$NOTIFY_SOCKET``.

    Records every datagram with its arrival time and, like systemd (SO_PASSCRED),
    the sender's pid.
    """

    def __init__(self) -> None:
        name = f"rt-estimator-test-{uuid.uuid4().hex}"
        self.address = "@" + name
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
        self.sock.bind(b"\0" + name.encode())
        self.sock.settimeout(0.1)
        self.received: list[tuple[float, int, str]] = []
        """(monotonic time, sender pid, datagram)."""
        self._lock = threading.Lock()
        self._closed = False
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def env(self, watchdog_usec: int | None = None) -> dict[str, str]:
        env = {"NOTIFY_SOCKET": self.address}
        if watchdog_usec:
            env["WATCHDOG_USEC"] = str(watchdog_usec)
        return env

    def _loop(self) -> None:
        space = socket.CMSG_SPACE(struct.calcsize("iII"))
        while not self._closed:
            try:
                data, anc, _, _ = self.sock.recvmsg(4096, space)
            except TimeoutError:
                continue
            except OSError:
                return
            pid = -1
            for level, kind, payload in anc:
                if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS:
                    pid = struct.unpack("iII", payload[: struct.calcsize("iII")])[0]
            with self._lock:
                self.received.append((time.monotonic(), pid, data.decode()))

    def messages(self, field: str | None = None, since: float = 0.0) -> list[tuple[float, str]]:
        """``(time, datagram)`` of datagrams with a line starting with ``field``."""
        with self._lock:
            got = list(self.received)
        return [
            (t, m)
            for t, _, m in got
            if t >= since and (field is None or any(x.startswith(field) for x in m.split("\n")))
        ]

    def wait_for(self, field: str, timeout: float = 30.0, since: float = 0.0) -> tuple[float, str]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            got = self.messages(field, since)
            if got:
                return got[0]
            time.sleep(0.02)
        raise AssertionError(f"no {field} within {timeout} s; got {self.messages()}")

    def pids(self) -> set[int]:
        with self._lock:
            return {pid for _, pid, _ in self.received}

    def close(self) -> None:
        self._closed = True
        self._thread.join(2)
        self.sock.close()

    def __enter__(self) -> FakeNotifySocket:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def field(datagram: str, name: str) -> str | None:
    for line in datagram.split("\n"):
        if line.startswith(name + "="):
            return line.split("=", 1)[1]
    return None


def monotonic_usec() -> int:
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000


__all__ = ["FakeNotifySocket", "field", "monotonic_usec"]
