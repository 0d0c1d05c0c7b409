"""``rt-estimator capture natnet``: Motive's stream onto the bus, by a rig file.

Only the parser and the handler live here; the work is in :mod:`..rig.natnet_source` and
:mod:`..rig.bridge`. Flags win over the rig file's ``[natnet]`` section.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import Sub, add_bus_arguments, add_verbose, bus_options, setup_logging


def add_capture(sub: Sub) -> None:
    p = sub.add_parser(
        "capture",
        help="bridge a motion-capture system onto the bus (OptiTrack Motive: natnet)",
        description="Receive a motion-capture stream and publish the rig file's pouches as rig "
        "frames (lpm/rig/<rig>/markers) and/or per-pouch frames (lpm/<pouch>/markers), in mm, "
        "Z up, stamped with the capture time. Status on lpm/@bridge/<name>/status every second.",
    )
    systems = p.add_subparsers(dest="system", metavar="SYSTEM", required=True)
    n = systems.add_parser(
        "natnet",
        help="OptiTrack Motive (NatNet 3.x/4.x, unicast or multicast)",
        description="Connect to Motive's NatNet stream (bitstream 3.0–4.1) and bridge it. "
        "See docs/real-rig.md for Motive's streaming settings and examples/rig.toml.",
    )
    n.add_argument("--rig", type=Path, required=True, help="rig file (TOML, see examples/rig.toml)")
    n.add_argument("--server", help="Motive's address (rig file, else 127.0.0.1)")
    n.add_argument("--local", help="this machine's interface towards Motive (else 0.0.0.0)")
    mode = n.add_mutually_exclusive_group()
    mode.add_argument("--unicast", action="store_true", help="Motive streams unicast")
    mode.add_argument("--multicast", action="store_true", help="Motive streams multicast")
    n.add_argument("--group", help="multicast group (else 239.255.42.99)")
    n.add_argument("--command-port", type=int, help="Motive's command port (else 1510)")
    n.add_argument("--data-port", type=int, help="the data port (else 1511)")
    n.add_argument("--bitstream", help="ask Motive for this NatNet version, e.g. 3.1 (unicast)")
    n.add_argument("--publish", choices=("rig", "pouches", "both"),
                   help="rig frames, per-pouch frames or both (default: the rig file's "
                   "publish, itself rig by default)")  # fmt: skip
    n.add_argument("--timeout", type=float, default=2.0, help="s without frames: reconnect")
    n.add_argument("--name", default="natnet", help="name in lpm/@bridge/<name>")
    add_verbose(n)
    add_bus_arguments(n)
    n.set_defaults(handler=_run_natnet)


def _run_natnet(args: argparse.Namespace) -> int:
    import logging

    import msgspec

    from ..ops.sdnotify import Notifier
    from ..rig.bridge import run_bridge
    from ..rig.natnet_source import NatNetOptions, NatNetSource
    from ..rig.rigfile import load_rig
    from ..services.signals import stop_on_signals

    setup_logging(args.verbose, args)
    rig = load_rig(args.rig, warn=logging.getLogger("rt_estimator.rig.bridge").warning)
    if args.publish:
        rig = msgspec.structs.replace(rig, publish=args.publish)
    settings = rig.natnet
    if args.bitstream:
        settings = msgspec.structs.replace(settings, bitstream=args.bitstream)
    transmission = "unicast" if args.unicast else "multicast" if args.multicast else None
    options = NatNetOptions.from_settings(
        settings,
        rig.max_latency_ms,
        server=args.server,
        local=args.local,
        multicast=None if transmission is None else transmission == "multicast",
        group=args.group,
        command_port=args.command_port,
        data_port=args.data_port,
        timeout_s=args.timeout,
    )
    with stop_on_signals() as stop:
        final = run_bridge(NatNetSource(options), rig, bus_options(args), name=args.name, stop=stop,
                           notifier=Notifier.from_env())  # fmt: skip
    print(
        f"capture: {final.frames_in} frames in, {final.frames_out} ticks out, "
        f"dropped {final.dropped or 'none'}, markers {final.markers or 'all seen'}",
        flush=True,
    )
    return 0
