"""Zenoh sessions: how every process joins the bus (loopback, no multicast, by default).

Every process is a peer that listens on loopback only; peers find each other through
one known endpoint, the *hub* (default ``tcp/127.0.0.1:7447``), and gossip connects
them directly. ``docs/bus.md`` covers routers, clients, TLS and access control.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh

__all__ = ["DEFAULT_HUB", "BusOptions", "child_argv", "open_session", "run_router", "zenoh_config"]

DEFAULT_HUB = "tcp/127.0.0.1:7447"
RECONNECT = '{"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}'
"""How often a lost connect endpoint (a restarted router or hub) is dialled again.

Zenoh's default backs off to every 4 s: after a long router outage, clients came back
up to 2.7 s after the router did (bench/bench_faults.py); with at most 1 s, within 1 s.
"""


@dataclass(frozen=True)
class BusOptions:
    """How a process joins the bus. The defaults are safe: loopback, no multicast."""

    mode: str = "peer"
    connect: tuple[str, ...] = (DEFAULT_HUB,)
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    lowlatency: bool = False
    explicit: frozenset[str] = field(default_factory=frozenset)
    """Options given on the command line, which win over a config file."""

    def sibling(self) -> BusOptions:
        """Options for another session (or child process) joining the same bus as this one.

        It dials what this one dials plus this one's own listen endpoints (it cannot
        listen on them too), listens on a free loopback port, and is a peer when this
        one is a router. A Zenoh config file is passed on as is.
        """
        wanted = self.explicit if self.config_file else {"mode", "connect", "listen", "lowlatency"}
        explicit = set(wanted & {"mode", "lowlatency"})
        connect = self.connect
        if wanted & {"connect", "listen"}:
            dial = (*self.connect, *(e for e in self.listen if not e.endswith(":0")))
            connect = tuple(dict.fromkeys(dial))
            explicit |= {"connect", "listen"}
        return BusOptions(
            mode="peer" if self.mode == "router" else self.mode,
            connect=connect,
            listen=(),
            config_file=self.config_file,
            lowlatency=self.lowlatency,
            explicit=frozenset(explicit),
        )


def zenoh_config(opts: BusOptions = BusOptions()) -> zenoh.Config:
    """Build the Zenoh config for ``opts``."""
    if opts.config_file:
        cfg = zenoh.Config.from_file(opts.config_file)
        wanted = opts.explicit
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("connect/retry", RECONNECT)
        wanted = frozenset({"mode", "connect", "listen", "lowlatency"})
    if "mode" in wanted:
        cfg.insert_json5("mode", json.dumps(opts.mode))
    if "connect" in wanted:
        connect = [c for c in opts.connect if c not in opts.listen]  # never dial yourself
        cfg.insert_json5("connect/endpoints", json.dumps(connect))
    if "listen" in wanted:
        # A peer without an explicit listen endpoint listens on every interface.
        listen = list(opts.listen) or (["tcp/127.0.0.1:0"] if opts.mode != "client" else [])
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
    if "lowlatency" in wanted and opts.lowlatency:
        cfg.insert_json5("transport/unicast/lowlatency", "true")
        cfg.insert_json5("transport/unicast/qos/enabled", "false")
    return cfg


def open_session(opts: BusOptions = BusOptions()) -> zenoh.Session:
    """Open a Zenoh session; use it as a context manager so it is always closed."""
    zenoh.init_log_from_env_or("error")
    return zenoh.open(zenoh_config(opts))


def child_argv(opts: BusOptions) -> list[str]:
    """Bus flags for a child process that joins the same bus as a process with ``opts``."""
    sib = opts.sibling()
    argv = ["--zenoh-config", sib.config_file] if sib.config_file else []
    if "mode" in sib.explicit:
        argv += ["--mode", sib.mode]
    if "connect" in sib.explicit:
        for endpoint in sib.connect:
            argv += ["--connect", endpoint]
    if "lowlatency" in sib.explicit and sib.lowlatency:
        argv.append("--lowlatency")
    return argv


def run_router(
    opts: BusOptions, stop: threading.Event, ready: Callable[[], object] | None = None
) -> None:
    """Be a Zenoh router until ``stop`` is set (``rt-estimator router``).

    There is no ``zenohd`` on PyPI, and a Python session in router mode routes
    for client-mode sessions just as well; a real ``zenohd`` can replace it.
    ``ready`` is called once the router listens (systemd's READY=1).
    """
    with open_session(opts):
        if ready is not None:
            ready()
        stop.wait()
