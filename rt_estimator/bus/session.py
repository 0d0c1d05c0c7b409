"""Zenoh sessions and key expressions: the one place that knows how we talk to the bus.

Topology. Every process is a Zenoh *peer* that listens on loopback only and has
multicast scouting off. Peers find each other through one known endpoint, the
*hub* (default ``tcp/127.0.0.1:7447``): one process listens there (``--listen``),
the others connect to it, and gossip then connects the peers directly to each
other, so data does not pass through the hub and the hub can go away. Across
machines, run ``rt-estimator router`` and start the others with
``--mode client --connect tcp/<router>:7447``, or pass a full Zenoh JSON5 file
with ``--zenoh-config`` (TLS, access control): the file is used as is, and only
the flags given explicitly on the command line are applied on top.

Key expressions (the public interface, see README):

    lpm/<pouch>/markers | heater | estimate | truth | target | control
    lpm/@estimator/<name>/health | status,  liveliness lpm/@estimator/<name>
    lpm/@recorder/<name>/status
"""

from __future__ import annotations

import argparse
import json
import re
import threading
from dataclasses import dataclass, field

import msgspec
import zenoh

from .messages import (
    ControlState,
    Estimate,
    Health,
    HeaterCommand,
    MarkerFrame,
    RecorderStatus,
    RigFrame,
    Target,
    Truth,
)

__all__ = [
    "DEFAULT_HUB",
    "BusOptions",
    "add_bus_arguments",
    "child_argv",
    "estimator_key",
    "key",
    "message_type",
    "open_session",
    "options_from_args",
    "parse_key",
    "parse_rig_key",
    "recorder_key",
    "rig_key",
    "zenoh_config",
]

DEFAULT_HUB = "tcp/127.0.0.1:7447"
ROOT = "lpm"
POUCH_RE = re.compile(r"^[A-Za-z0-9_-]+$")
TOPIC_TYPES: dict[str, type[msgspec.Struct]] = {
    "markers": MarkerFrame,
    "heater": HeaterCommand,
    "estimate": Estimate,
    "truth": Truth,
    "target": Target,
    "control": ControlState,
}
TOPICS = tuple(TOPIC_TYPES)
RECONNECT = '{"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}'
"""How often a lost connect endpoint (a restarted router or hub) is dialled again.

Zenoh's default backs off to every 4 s: after a long router outage, clients came back
up to 2.7 s after the router did (bench/bench_faults.py); with at most 1 s, within 1 s.
"""
RIG_TOPIC_TYPES: dict[str, type[msgspec.Struct]] = {"markers": RigFrame}
"""Topics of a whole rig, ``lpm/rig/<rig>/<topic>``: one message per capture tick."""
_KEY_RE = re.compile(r"^lpm/([A-Za-z0-9_-]+)/([a-z]+)$")
_RIG_KEY_RE = re.compile(r"^lpm/rig/([A-Za-z0-9_-]+)/([a-z]+)$")
_HEALTH_RE = re.compile(r"^lpm/@estimator/[A-Za-z0-9_-]+/health$")
_RECORDER_RE = re.compile(r"^lpm/@recorder/[A-Za-z0-9_-]+/status$")


def key(pouch: str, topic: str) -> str:
    """``lpm/<pouch>/<topic>``, checking both parts so a bad id never reaches the bus."""
    if not POUCH_RE.match(pouch):
        raise ValueError(f"invalid pouch id {pouch!r}: expected [A-Za-z0-9_-]+")
    if topic not in TOPICS:
        raise ValueError(f"unknown topic {topic!r}: expected one of {', '.join(TOPICS)}")
    return f"{ROOT}/{pouch}/{topic}"


def parse_key(key_expr: str) -> tuple[str, str] | None:
    """``(pouch, topic)`` of a per-pouch key, or None for anything else."""
    m = _KEY_RE.match(key_expr)
    if m is None or m.group(2) not in TOPICS:
        return None
    return m.group(1), m.group(2)


def rig_key(rig: str, topic: str = "markers") -> str:
    """``lpm/rig/<rig>/<topic>``: one message per capture tick for the whole rig."""
    if not POUCH_RE.match(rig):
        raise ValueError(f"invalid rig name {rig!r}: expected [A-Za-z0-9_-]+")
    if topic not in RIG_TOPIC_TYPES:
        raise ValueError(f"unknown rig topic {topic!r}: expected {sorted(RIG_TOPIC_TYPES)}")
    return f"{ROOT}/rig/{rig}/{topic}"


def parse_rig_key(key_expr: str) -> tuple[str, str] | None:
    """``(rig, topic)`` of a rig key, or None for anything else."""
    m = _RIG_KEY_RE.match(key_expr)
    if m is None or m.group(2) not in RIG_TOPIC_TYPES:
        return None
    return m.group(1), m.group(2)


def message_type(key_expr: str) -> type[msgspec.Struct] | None:
    """The message type carried on ``key_expr`` (the MCAP topic name), or None if unknown."""
    parsed = parse_key(key_expr)
    if parsed is not None:
        return TOPIC_TYPES[parsed[1]]
    parsed = parse_rig_key(key_expr)
    if parsed is not None:
        return RIG_TOPIC_TYPES[parsed[1]]
    if _HEALTH_RE.match(key_expr):
        return Health
    return RecorderStatus if _RECORDER_RE.match(key_expr) else None


def estimator_key(name: str, what: str | None = None) -> str:
    """``lpm/@estimator/<name>[/<what>]`` (health, status; bare for liveliness)."""
    if not POUCH_RE.match(name):
        raise ValueError(f"invalid estimator name {name!r}: expected [A-Za-z0-9_-]+")
    base = f"{ROOT}/@estimator/{name}"
    return f"{base}/{what}" if what else base


def recorder_key(name: str) -> str:
    """``lpm/@recorder/<name>/status``, where a recorder publishes its RecorderStatus at 1 Hz."""
    if not POUCH_RE.match(name):
        raise ValueError(f"invalid recorder name {name!r}: expected [A-Za-z0-9_-]+")
    return f"{ROOT}/@recorder/{name}/status"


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


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags every bus-facing command shares."""
    g = parser.add_argument_group("bus")
    g.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"Zenoh endpoint to connect to (repeatable; default {DEFAULT_HUB})",
    )
    g.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint to listen on (default: a free loopback port)",
    )
    g.add_argument("--mode", choices=("peer", "client", "router"), help="Zenoh mode (default peer)")
    g.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="Zenoh JSON5 config (routers, TLS, access control), used as is",
    )
    g.add_argument(
        "--lowlatency",
        action="store_true",
        help="Zenoh low-latency transport (lower round trip, lower throughput)",
    )


def options_from_args(args: argparse.Namespace) -> BusOptions:
    explicit = {k for k in ("connect", "listen", "mode") if getattr(args, k, None)}
    if getattr(args, "lowlatency", False):
        explicit.add("lowlatency")
    return BusOptions(
        mode=args.mode or "peer",
        connect=tuple(args.connect) if args.connect else (DEFAULT_HUB,),
        listen=tuple(args.listen or ()),
        config_file=args.zenoh_config,
        lowlatency=bool(args.lowlatency),
        explicit=frozenset(explicit),
    )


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


def run_router(opts: BusOptions, stop: threading.Event) -> None:
    """Be a Zenoh router until ``stop`` is set (``rt-estimator router``).

    There is no ``zenohd`` on PyPI, and a Python session in router mode routes
    for client-mode sessions just as well; a real ``zenohd`` can replace it.
    """
    with open_session(opts):
        stop.wait()
