"""``run`` (the estimator daemon) and ``router`` (a Zenoh router for scale-out)."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from .common import (
    Sub,
    add_bus_arguments,
    add_verbose,
    bus_options,
    name,
    over_config,
    setup_logging,
)
from .ops import add_metrics_argument, add_retention_arguments


def add_run(sub: Sub) -> None:
    p = sub.add_parser(
        "run",
        help="the estimator daemon: frames in, estimates out, until stopped",
        description="Serve marker frames with a model until SIGINT/SIGTERM; SIGHUP reloads the "
        "model file. Flags win over the TOML config (examples/estimator.toml).",
    )
    p.add_argument("--model", help="model file (.npz); overrides the config's `model`")
    p.add_argument("--key", help="marker frames to serve (default lpm/*/markers)")
    p.add_argument("--record", metavar="DIR", help="record every topic on lpm/** to MCAP in DIR")
    p.add_argument("--record-no-3d", action="store_true",
                   help="record without the Foxglove 3D channels, about half of the bytes "
                   "(the config's [recording] foxglove = false)")  # fmt: skip
    p.add_argument("--config", type=Path, help="TOML config (see examples/estimator.toml)")
    p.add_argument("--name", type=name, help="estimator name on the bus (default: estimator)")
    p.add_argument("--calibration", metavar="FILE",
                   help="the rig's calibration file, read at start and kept up to date; 'none' "
                   "for no file (default: the config's `calibration`, else "
                   "$XDG_STATE_HOME/rt-estimator/calibration/<name>.json)")  # fmt: skip
    p.add_argument("--adapt", action="store_true",
                   help="learn while serving: the readout follows the rig, every adopted one "
                   "kept as a model file ([adapt] enabled = true; docs/adapt.md)")  # fmt: skip
    p.add_argument("--take-over", action="store_true",
                   help="if an estimator of this name already serves, stop it and serve instead "
                   "(default: refuse to start)")  # fmt: skip
    add_verbose(p)
    add_bus_arguments(p)
    add_retention_arguments(p)
    add_metrics_argument(p)
    p.set_defaults(handler=_run)


def _run(args: argparse.Namespace) -> int:
    import msgspec

    from ..bus.session import zenoh_config
    from ..estimation.config import check_config, load_config
    from .ops import apply_run_arguments

    setup_logging(args.verbose, args)
    cfg = load_config(args.config)
    over = {k: v for k, v in (("model", args.model), ("key", args.key), ("name", args.name),
                              ("calibration", args.calibration)) if v}  # fmt: skip
    if args.record:
        over["recording"] = msgspec.structs.replace(cfg.recording, dir=args.record)
    if args.record_no_3d:
        rec = over.get("recording", cfg.recording)
        over["recording"] = msgspec.structs.replace(rec, foxglove=False)
    if args.adapt:
        over["adapt"] = msgspec.structs.replace(cfg.adapt, enabled=True)
    cfg = apply_run_arguments(msgspec.structs.replace(cfg, **over), args)
    cfg = check_config(cfg, "the config with its flags")
    bus = over_config(cfg.bus.options(), args)  # each flag replaces its key, no more
    zenoh_config(bus)  # a bad bus is an error now, not after loading and warming the model
    from ..services.daemon import run_daemon  # Numba and the rest: only once all is well

    return run_daemon(cfg, bus, take_over=args.take_over)


def add_router(sub: Sub) -> None:
    p = sub.add_parser("router", help="a Zenoh router for client-mode processes (scale-out)")
    add_verbose(p)
    add_bus_arguments(p)
    p.set_defaults(handler=_router)


def _router(args: argparse.Namespace) -> int:
    from ..bus.session import DEFAULT_HUB
    from ..services.router import serve_router
    from ..services.signals import stop_on_signals

    setup_logging(args.verbose, args)
    opts = bus_options(args)
    opts = replace(
        opts,
        mode="router",
        listen=opts.listen or (DEFAULT_HUB,),
        connect=opts.connect if "connect" in opts.explicit else (),
        explicit=opts.explicit | {"mode", "listen", "connect"},
    )
    with stop_on_signals() as stop:
        serve_router(opts, stop)
    return 0
