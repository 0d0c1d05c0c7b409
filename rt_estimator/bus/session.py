"""Zenoh sessions: how every process joins the bus (loopback, no multicast, by default).

Every process is a peer that listens on loopback only; peers find each other through
one known endpoint, the *hub* (default ``tcp/127.0.0.1:7447``), and gossip connects
them directly. ``docs/security.md`` covers routers, clients, TLS and access control.

Every bus has a *name*, its Zenoh ``namespace``: each key goes on the wire as
``<name>/<key>``, so processes on two buses that share a hub (two people on one
machine, two test runs) never see each other's messages. The default name is
``$RT_ESTIMATOR_BUS``, else the login name.
"""

from __future__ import annotations

import contextlib
import getpass
import json
import os
import re
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

__all__ = [
    "BUS_ENV",
    "DEFAULT_HUB",
    "MODES",
    "BusOptions",
    "bus_name",
    "check_bus_name",
    "check_endpoint",
    "child_argv",
    "connect_endpoints",
    "default_bus_name",
    "listening_on",
    "open_session",
    "reached",
    "run_router",
    "warn_if_unreachable",
    "zenoh_config",
]

DEFAULT_HUB = "tcp/127.0.0.1:7447"
RECONNECT = '{"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}'
"""How often a lost connect endpoint (a restarted router or hub) is dialled again.

Zenoh's default backs off to every 4 s: after a long router outage, clients came back
up to 2.7 s after the router did (bench/bench_faults.py); with at most 1 s, within 1 s.
"""


MODES = ("peer", "client", "router")

PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock")
"""Zenoh's link protocols; the first five name a HOST:PORT."""

BUS_ENV = "RT_ESTIMATOR_BUS"
_BUS_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def check_bus_name(name: str) -> str:
    """``name`` if it can name a bus (one key chunk: 1-64 of A-Z a-z 0-9 _ . -), else why not."""
    if not _BUS_NAME.fullmatch(name) or name in (".", ".."):
        raise ValueError(f"bus name {name!r}: expected 1-64 of A-Z a-z 0-9 _ . - (one key chunk)")
    return name


def default_bus_name() -> str:
    """``$RT_ESTIMATOR_BUS``, else the login name (made key-safe), else ``default``.

    Two people on one machine then have two buses without a flag, and one person's
    processes find each other as before.
    """
    if name := os.environ.get(BUS_ENV):
        return check_bus_name(name)
    try:
        login = getpass.getuser()
    except (KeyError, OSError):  # no passwd entry (a container's arbitrary uid)
        login = f"uid{os.getuid()}" if hasattr(os, "getuid") else ""
    safe = re.sub(r"[^A-Za-z0-9_.-]", "_", login)[:64].strip(".")
    return safe or "default"


_ENDPOINT = re.compile(r"^(?P<proto>[A-Za-z0-9-]+)/(?P<addr>[^?#]+)(?P<rest>[?#].*)?$")


def check_endpoint(endpoint: str, *, listen: bool = False) -> str:
    """``endpoint`` if it is a well-formed Zenoh endpoint, else a ValueError saying why.

    Zenoh accepts ``tcp/localhost`` (no port) and ``tcp/host:99999`` and then retries
    them for ever in silence; a typo should be an error before anything starts.
    """
    m = _ENDPOINT.match(endpoint)
    if not m:
        raise ValueError(f"endpoint {endpoint!r}: expected PROTOCOL/ADDRESS, e.g. {DEFAULT_HUB}")
    proto, addr = m["proto"], m["addr"]
    if proto not in PROTOCOLS:
        raise ValueError(f"endpoint {endpoint!r}: unknown protocol {proto!r} "
                         f"(one of {', '.join(PROTOCOLS)})")  # fmt: skip
    if proto in PROTOCOLS[:5]:
        host, sep, port = addr.rpartition(":")
        low = 0 if listen else 1
        if not (sep and host and port.isdigit() and low <= int(port) <= 65535):
            raise ValueError(
                f"endpoint {endpoint!r}: expected {proto}/HOST:PORT with PORT {low}-65535"
                + (" (0: any free port)" if listen else "")
            )
    return endpoint


def _zenoh_text(exc: BaseException) -> str:
    """A Zenoh error as one plain line: no Rust source locations, no Debug wrapping."""
    text = str(exc)
    if m := re.search(r'msg: "((?:[^"\\]|\\.)*)"', text):
        text = m.group(1)
    where = re.search(r"-->\s*(\d+):(\d+)", text)
    what = re.search(r"=\s*([^\n]+)", text)
    if where and what:  # a JSON5 parse error drawn over several lines
        text = f"line {where.group(1)}, column {where.group(2)}: {what.group(1)}"
    text = re.sub(r"\s+at /\S+\.rs:\d+\.?", "", text)
    return " ".join(text.split()).strip(" .[]") or type(exc).__name__


@dataclass(frozen=True)
class BusOptions:
    """How a process joins the bus. The defaults are safe: loopback, no multicast, a bus
    of one's own name."""

    mode: str = "peer"
    connect: tuple[str, ...] = (DEFAULT_HUB,)
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    lowlatency: bool = False
    explicit: frozenset[str] = field(default_factory=frozenset)
    """Options given on the command line, which win over a config file."""
    name: str = field(default_factory=default_bus_name)
    """The bus's name: the Zenoh namespace every key is put under (:func:`default_bus_name`)."""

    def sibling(self) -> BusOptions:
        """Options for another session (or child process) joining the same bus as this one.

        It dials what this one dials plus this one's own listen endpoints (it cannot
        listen on them too), listens on a free loopback port, and is a peer when this
        one is a router. A Zenoh config file is passed on as is.
        """
        wanted = self.explicit if self.config_file else {"mode", "connect", "listen", "lowlatency"}
        explicit = set(wanted & {"mode", "lowlatency"}) | (self.explicit & {"name"})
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
            name=self.name,
        )


def zenoh_config(opts: BusOptions | None = None) -> zenoh.Config:
    """Build the Zenoh config for ``opts`` (default: :class:`BusOptions` as of now, its bus
    name from the environment at the call); a ValueError saying which option is wrong."""
    opts = opts or BusOptions()
    wanted = opts.explicit if opts.config_file else {"mode", "connect", "listen", "lowlatency"}
    if "mode" in wanted and opts.mode not in MODES:
        raise ValueError(f"bus mode {opts.mode!r}: expected one of {', '.join(MODES)}")
    for endpoint in opts.connect if "connect" in wanted else ():
        check_endpoint(endpoint)
    for endpoint in opts.listen if "listen" in wanted else ():
        check_endpoint(endpoint, listen=True)
    check_bus_name(opts.name)
    if opts.config_file:
        path = Path(opts.config_file)
        if not path.is_file():
            raise ValueError(f"Zenoh config {path}: no such file")
        try:
            cfg = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise ValueError(f"Zenoh config {path}: {_zenoh_text(exc)}") from None
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("connect/retry", RECONNECT)
    try:
        _apply(cfg, opts, wanted)
    except zenoh.ZError as exc:  # what the checks above did not foresee
        raise ValueError(f"bus options: {_zenoh_text(exc)}") from None
    # A router routes every bus (its access control sees their keys whole); a file's own
    # namespace stays unless the name was given.
    named = not opts.config_file or "name" in opts.explicit or not _namespace(cfg)
    if named and _mode(cfg) != "router":
        cfg.insert_json5("namespace", json.dumps(opts.name))
    return cfg


def _mode(cfg: zenoh.Config) -> str:
    try:
        return str(json.loads(cfg.get_json("mode")) or "peer")
    except (zenoh.ZError, ValueError):
        return "peer"


def _apply(cfg: zenoh.Config, opts: BusOptions, wanted: frozenset[str] | set[str]) -> None:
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


def open_session(opts: BusOptions | None = None) -> zenoh.Session:
    """Open a Zenoh session; use it as a context manager so it is always closed.

    A bus that cannot be joined (a port in use, no router for a client) is a ValueError
    that says which endpoint and what is wrong, not a Zenoh traceback.
    """
    cfg = zenoh_config(opts or BusOptions())
    zenoh.init_log_from_env_or("error")
    before = _listen_sockets()
    try:
        session = zenoh.open(cfg)
    except zenoh.ZError as exc:
        raise ValueError(_open_error(cfg, _zenoh_text(exc))) from None
    _LISTENING[str(session.info.zid())] = _listen_locators(cfg, before)
    _CONNECTING[str(session.info.zid())] = tuple(_endpoints(cfg, "connect"))
    _NAMES[str(session.info.zid())] = _namespace(cfg)
    return session


def _namespace(cfg: zenoh.Config) -> str:
    try:
        return str(json.loads(cfg.get_json("namespace")) or "")
    except (zenoh.ZError, ValueError):
        return ""


def _open_error(cfg: zenoh.Config, text: str) -> str:
    if m := re.search(r"bound to (\S+?):? .*Address already in use", text):
        return (f"cannot listen on {m.group(1)}: address already in use (another process "
                "listens there: stop it, or choose another --listen port)")  # fmt: skip
    if "Unable to connect to any of" in text:
        where = ", ".join(_endpoints(cfg, "connect")) or "(no endpoint)"
        return (f"cannot connect to a router at {where}: none answers there, or it refused "
                "this client (its certificate, user or password); a client needs one at start "
                "(`rt-estimator router`)")  # fmt: skip
    listen = ", ".join(_endpoints(cfg, "listen")) or "nothing"
    connect = ", ".join(_endpoints(cfg, "connect")) or "nothing"
    return f"cannot join the bus (listen on {listen}, connect to {connect}): {text}"


def _endpoints(cfg: zenoh.Config, what: str) -> list[str]:
    """The ``listen``/``connect`` endpoints a Zenoh config gives this process's mode."""
    try:
        value = json.loads(cfg.get_json(f"{what}/endpoints"))
        mode = json.loads(cfg.get_json("mode")) or "peer"
    except (zenoh.ZError, ValueError):
        return []
    if isinstance(value, dict):
        value = value.get(mode, [])
    return [str(v) for v in value or []]


_LISTENING: dict[str, tuple[str, ...]] = {}
_CONNECTING: dict[str, tuple[str, ...]] = {}
_NAMES: dict[str, str] = {}


def bus_name(session: zenoh.Session) -> str:
    """The name (Zenoh namespace) of the bus a session of :func:`open_session` is on."""
    return _NAMES.get(str(session.info.zid()), "")


def listening_on(session: zenoh.Session) -> tuple[str, ...]:
    """Where a session of :func:`open_session` listens, free ports resolved (Linux).

    Zenoh's Python API does not say which port ``tcp/127.0.0.1:0`` became; the
    process's own listening sockets (``/proc``) do, before and after the open.
    """
    return _LISTENING.get(str(session.info.zid()), ())


def connect_endpoints(session: zenoh.Session) -> tuple[str, ...]:
    """The endpoints a session of :func:`open_session` dials."""
    return _CONNECTING.get(str(session.info.zid()), ())


def _listen_sockets() -> set[tuple[str, int]]:
    """(address, port) of this process's listening TCP sockets; empty where there is no /proc."""
    inodes = set()
    with contextlib.suppress(OSError):
        for fd in os.scandir("/proc/self/fd"):
            with contextlib.suppress(OSError):
                target = os.readlink(fd.path)
                if target.startswith("socket:["):
                    inodes.add(target[8:-1])
    found = set()
    for proto, family in (("tcp", socket.AF_INET), ("tcp6", socket.AF_INET6)):
        with contextlib.suppress(OSError):
            for line in Path(f"/proc/self/net/{proto}").read_text().splitlines()[1:]:
                fields = line.split()
                if fields[3] != "0A" or fields[9] not in inodes:  # 0A: LISTEN
                    continue
                addr, port = fields[1].split(":")
                raw = b"".join(bytes.fromhex(addr[i : i + 8])[::-1] for i in range(0, len(addr), 8))
                found.add((socket.inet_ntop(family, raw), int(port, 16)))
    return found


def _listen_locators(cfg: zenoh.Config, before: set[tuple[str, int]]) -> tuple[str, ...]:
    new = sorted(_listen_sockets() - before)
    out = []
    for endpoint in _endpoints(cfg, "listen"):
        m = _ENDPOINT.match(endpoint)
        host, _, port = (m["addr"] if m else "").rpartition(":")
        if m and port == "0":
            bare = host.strip("[]")
            ports = [p for a, p in new if a == bare or bare in ("0.0.0.0", "::")]
            if ports:
                ip = f"[{bare}]" if ":" in bare else bare
                out.extend(f"{m['proto']}/{ip}:{p}" for p in ports)
                new = [(a, p) for a, p in new if p not in ports]
                continue
        out.append(endpoint)
    return tuple(out)


def _resolved(endpoint: str) -> set[str]:
    """``endpoint`` as the locators a link to it shows (host names resolved)."""
    m = _ENDPOINT.match(endpoint)
    if not m:
        return {endpoint}
    host, sep, port = m["addr"].rpartition(":")
    if not sep or not port.isdigit():
        return {f"{m['proto']}/{m['addr']}"}
    try:
        infos = socket.getaddrinfo(host.strip("[]"), int(port), proto=socket.IPPROTO_TCP)
    except (OSError, UnicodeError):
        return {f"{m['proto']}/{m['addr']}"}
    ips = {i[4][0] for i in infos}
    return {f"{m['proto']}/{f'[{ip}]' if ':' in ip else ip}:{port}" for ip in ips}


def reached(session: zenoh.Session, endpoints: tuple[str, ...] | list[str]) -> bool:
    """Whether ``session`` has a link to one of ``endpoints`` right now.

    ``session.info.peers_zid()``/``routers_zid()`` say whether it talks to anyone, but
    a daemon's two sessions talk to each other; a link's far end says to whom.
    """
    want = set().union(*(_resolved(e) for e in endpoints)) if endpoints else set()
    with contextlib.suppress(zenoh.ZError):
        return any(link.dst.split("?")[0] in want for link in session.info.links())
    return False


def warn_if_unreachable(
    session: zenoh.Session, warn: Callable[[str], object], after_s: float = 3.0
) -> threading.Timer | None:
    """Call ``warn`` once if none of the session's connect endpoints is reached by ``after_s``.

    Zenoh keeps dialling (every second here), so this is a warning, not an exit: the
    hub or router may be started later.
    """
    endpoints = connect_endpoints(session)
    if not endpoints:
        return None

    def check() -> None:
        if not session.is_closed() and not reached(session, endpoints):
            warn(
                f"nothing answers at {', '.join(endpoints)} after {after_s:g} s; Zenoh keeps "
                "trying every second (start the hub or router there, or pass --connect)"
            )

    timer = threading.Timer(after_s, check)
    timer.daemon = True
    timer.start()
    return timer


def child_argv(opts: BusOptions) -> list[str]:
    """Bus flags for a child process that joins the same bus as a process with ``opts``."""
    sib = opts.sibling()
    argv = ["--zenoh-config", sib.config_file] if sib.config_file else []
    if not sib.config_file or "name" in sib.explicit:
        argv += ["--bus", sib.name]
    if "mode" in sib.explicit:
        argv += ["--mode", sib.mode]
    if "connect" in sib.explicit:
        for endpoint in sib.connect:
            argv += ["--connect", endpoint]
    if "lowlatency" in sib.explicit and sib.lowlatency:
        argv.append("--lowlatency")
    return argv


def run_router(
    opts: BusOptions,
    stop: threading.Event,
    ready: Callable[[zenoh.Session], object] | None = None,
) -> None:
    """Be a Zenoh router until ``stop`` is set (``rt-estimator router``).

    There is no ``zenohd`` on PyPI, and a Python session in router mode routes
    for client-mode sessions just as well; a real ``zenohd`` can replace it.
    ``ready`` is called with the session once the router listens (systemd's READY=1).
    """
    with open_session(opts) as session:
        if ready is not None:
            ready(session)
        stop.wait()
