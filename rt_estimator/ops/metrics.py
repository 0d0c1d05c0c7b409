"""Prometheus metrics of a running daemon, on a loopback HTTP endpoint of its own.

The bus has Health at 1 Hz; a Prometheus server wants to scrape. The
:class:`DaemonCollector` reads, at scrape time, the very counters Health is made
of (``frames_in``, the intake's counts, …): nothing is added to the frames path.
Latency is a cumulative histogram folded from each Health window by the health
thread (:class:`LatencyHistogram`), so its count is the sum of the windows'
``latency.n``. The recorder's figures are those of the last Health.

``prometheus-client`` is the optional ``[ops]`` extra; it is imported only when
``--metrics`` is given. The server runs in its own (daemon) thread.
"""

from __future__ import annotations

import ipaddress
import logging
import threading
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["LATENCY_BUCKETS_S", "LatencyHistogram", "MetricsServer"]

log = logging.getLogger(__name__)

LATENCY_BUCKETS_S = (
    0.0001, 0.00025, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 1.0,
)  # fmt: skip
"""Upper bounds of a latency (s), capture or receive → publish: the budget (5 ms) mid-range."""


class LatencyHistogram:
    """Cumulative latency counts, fed a window at a time (off the frames path)."""

    def __init__(self, bounds_s: Sequence[float] = LATENCY_BUCKETS_S) -> None:
        self.bounds_s = tuple(bounds_s)
        self._bounds_ns = np.asarray(self.bounds_s) * 1e9
        self._counts = np.zeros(len(self.bounds_s) + 1, dtype=np.int64)  # last: +Inf
        self._sum_s = 0.0
        self._lock = threading.Lock()

    def add(self, latencies_ns: Sequence[float]) -> None:
        if not len(latencies_ns):
            return
        ns = np.asarray(latencies_ns, dtype=np.float64)
        # "le" buckets: a latency equal to a bound belongs to it.
        idx = np.searchsorted(self._bounds_ns, ns, side="left")
        counts = np.bincount(idx, minlength=len(self._counts))
        with self._lock:
            self._counts += counts
            self._sum_s += float(ns.sum()) / 1e9

    def snapshot(self) -> tuple[list[tuple[str, int]], int, float]:
        """``([(le, cumulative count), …, ("+Inf", n)], n, sum in s)``."""
        with self._lock:
            cum = np.cumsum(self._counts)
            total_s = self._sum_s
        les = [*(repr(b) for b in self.bounds_s), "+Inf"]
        return list(zip(les, (int(c) for c in cum), strict=True)), int(cum[-1]), total_s


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` too) for the metrics endpoint."""
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    try:
        number = int(port)
        ipaddress.ip_address(host)
    except ValueError:
        number = -1
    if not sep or not 0 <= number <= 65535:
        raise ValueError(f"--metrics expects IP:PORT, e.g. 127.0.0.1:9464; got {text!r}")
    return host, number


class MetricsServer:
    """The HTTP endpoint (``GET /metrics``), served from its own thread until :meth:`close`."""

    def __init__(self, address: str, collector: Any) -> None:
        try:
            from prometheus_client import CollectorRegistry, start_http_server
            from prometheus_client.process_collector import ProcessCollector
        except ImportError:
            raise ValueError(
                "--metrics needs prometheus-client: pip install 'rt-estimator[ops]'"
            ) from None
        host, port = parse_address(address)
        if not ipaddress.ip_address(host).is_loopback:
            log.warning("metrics on %s: reachable from the network, not loopback only", address)
        registry = CollectorRegistry(auto_describe=True)
        registry.register(collector)
        ProcessCollector(registry=registry)  # memory and CPU of a months-long process
        self._server, self._thread = start_http_server(port, host, registry)
        self.host = host
        self.port = self._server.server_port
        log.info("metrics on http://%s:%d/metrics", host, self.port)

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()
