"""``rt-estimator view``: the bus, live in Foxglove (parser and handler)."""

from __future__ import annotations

import argparse
import sys

from .common import Sub, add_bus_arguments, add_verbose, bus_options, setup_logging


def add_view(sub: Sub) -> None:
    p = sub.add_parser(
        "view",
        help="serve the bus live to Foxglove (WebSocket), with 3D scenes of the pouches",
        description="Serve every topic on --key (and the estimator and recorder service "
        "topics it covers) to Foxglove over its WebSocket protocol, each on a channel with "
        "its JSON Schema, plus the same 3D channels as every recording: "
        "/foxglove/<pouch>/scene (markers, truth, predicted shapes), /foxglove/tf (pouch "
        "frames), /foxglove/log. In Foxglove: Open connection → Foxglove WebSocket → "
        "ws://HOST:PORT, then import examples/foxglove-layout.json. Its own process and "
        "Zenoh session: the estimator never waits for it.",
    )
    p.add_argument("--key", default="lpm/**", help="key expression to serve")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on")
    p.add_argument("--port", type=int, default=8765, help="WebSocket port (0: any free)")
    p.add_argument("--scene-hz", type=float, default=30.0, metavar="HZ",
                   help="most 3D scenes per pouch and second (0: every message)")  # fmt: skip
    p.add_argument("--no-3d", action="store_true", help="only the JSON topics")
    add_verbose(p)
    add_bus_arguments(p)
    p.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    from ..services.signals import stop_on_signals
    from ..viz.live import serve

    setup_logging(args.verbose, args)
    if not 0 <= args.port <= 65535:
        print(f"error: --port must be 0-65535, got {args.port}", file=sys.stderr)
        return 2
    if args.scene_hz < 0:
        print(f"error: --scene-hz must be >= 0, got {args.scene_hz}", file=sys.stderr)
        return 2

    def ready(port: int) -> None:
        print(f"serving the bus to Foxglove on ws://{args.host}:{port}", flush=True)

    with stop_on_signals() as stop:
        stats = serve(bus_options(args), key=args.key, host=args.host, port=args.port,
                      scene_hz=args.scene_hz, foxglove_3d=not args.no_3d, stop=stop,
                      on_ready=ready)  # fmt: skip
    print(
        f"served {stats.received} messages on {len(stats.topics)} topics "
        f"({stats.rejected} not JSON, not shown)"
    )
    return 0
