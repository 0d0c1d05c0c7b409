"""``rt-estimator heater-bridge``: drive a heater board from the bus, or emulate one.

Only the parser and the handlers live here; the work is in :mod:`..rig.heater_bridge` and
:mod:`..rig.heater_device`. Flags win over the TOML's ``[heater]`` section.

rt-estimator heater-bridge serial --port /dev/ttyACM0 --channel gripper-L=0 --channel R=1
rt-estimator heater-bridge serial --config examples/heater.toml
rt-estimator heater-bridge emulate --link /tmp/heater0      # a board on a pseudo-terminal
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import time
from pathlib import Path

from .common import Sub, add_bus_arguments, add_verbose, bus_options, setup_logging

__all__ = ["add_heater_bridge"]

_FLAGS = {  # flag dest → HeaterConfig field
    "port": "port",
    "baud": "baud",
    "name": "name",
    "key": "key",
    "deadman": "deadman_s",
    "heartbeat": "heartbeat_s",
    "reply_timeout": "reply_timeout_s",
    "identify_timeout": "identify_timeout_s",
    "reconnect": "reconnect_s",
    "status_period": "status_period_s",
}


def add_heater_bridge(sub: Sub) -> None:
    p = sub.add_parser(
        "heater-bridge",
        help="heater commands on the bus → a heater board over serial (or emulate a board)",
        description="Bridge lpm/<pouch>/heater to a microcontroller that switches the Peltier "
        "heaters (examples/firmware/), or run an emulated board on a pseudo-terminal. "
        "See docs/real-rig.md.",
    )
    modes = p.add_subparsers(dest="mode", metavar="MODE", required=True)

    s = modes.add_parser(
        "serial",
        help="drive a board on a serial port",
        description="Hear the heater commands of the mapped pouches, write their duties to "
        "the board, heartbeat it, turn a channel off when its commands stop for --deadman s, "
        "and every heater off when the bridge stops. Status on lpm/@heater/<name>/status.",
    )
    s.add_argument("--config", type=Path, help="TOML with [heater] (and [bus]) sections")
    s.add_argument("--port", help="serial device, e.g. /dev/serial/by-id/usb-Arduino_…")
    s.add_argument("--channel", action="append", default=[], metavar="POUCH=CH",
                   help="pouch → board channel (repeatable; adds to the config's)")  # fmt: skip
    s.add_argument("--baud", type=int, help="(115200)")
    s.add_argument("--name", help="bridge name on the bus (heater)")
    s.add_argument("--key", help="heater commands to hear (lpm/*/heater)")
    s.add_argument("--deadman", type=float, help="s without commands → channel off (2)")
    s.add_argument("--heartbeat", type=float, help="s between heartbeats to the board (0.2)")
    s.add_argument("--reply-timeout", type=float, help="s of board silence → reopen (1)")
    s.add_argument("--identify-timeout", type=float, help="s for the board to answer (3)")
    s.add_argument("--reconnect", type=float, help="s between attempts to open the port (1)")
    s.add_argument("--status-period", type=float, help="s between status messages (1)")
    add_verbose(s)
    add_bus_arguments(s)
    s.set_defaults(handler=_serial)

    e = modes.add_parser(
        "emulate",
        help="an emulated board on a pseudo-terminal, for trying the bridge without hardware",
        description="Create a pseudo-terminal at --link that speaks the heater protocol as "
        "the firmware does (watchdog included) and log every change of its outputs.",
    )
    e.add_argument("--link", type=Path, required=True, help="path of the symlink to create")
    e.add_argument("--channels", type=int, default=4, help="channels of the emulated board")
    e.add_argument("--watchdog-ms", type=int, default=1000, help="the emulated board's watchdog")
    e.add_argument("--reply-delay", type=float, default=0.0, help="s added to every reply")
    e.add_argument("--silent", action="store_true", help="obey but never answer")
    e.set_defaults(handler=_emulate)


SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
"""SIGHUP too: the terminal the bridge ran in went away. Each stops it, heaters off."""


def _serial(args: argparse.Namespace) -> int:
    import msgspec

    from ..estimation.config import ConfigError
    from ..services.signals import stop_on_signals

    setup_logging(args.verbose, args)
    try:
        import serial  # noqa: F401
    except ImportError:
        print("error: pyserial is missing: pip install 'rt-estimator[rig]'", file=sys.stderr)
        return 2
    from ..ops.sdnotify import Notifier
    from ..rig.heater_bridge import DeviceMismatch, HeaterBridge, load_heater_config

    try:
        cfg, bus_cfg = load_heater_config(args.config)
        over = {f: getattr(args, d) for d, f in _FLAGS.items() if getattr(args, d) is not None}
        channels = dict(cfg.channels)
        for item in args.channel:
            pouch, sep, ch = item.partition("=")
            if not (sep and ch.strip().isdigit()):
                raise ConfigError(f"--channel expects POUCH=CH, got {item!r}")
            channels[pouch.strip()] = int(ch)
        cfg = msgspec.structs.replace(cfg, **over, channels=channels).check()
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    cli_bus = bus_options(args)
    bus = bus_cfg.options() if bus_cfg and not (cli_bus.explicit or args.zenoh_config) else cli_bus
    try:
        with stop_on_signals(SIGNALS) as stop:
            return HeaterBridge(cfg, bus).run(stop, Notifier.from_env())
    except DeviceMismatch as exc:
        print(f"error: {exc}; heaters off", file=sys.stderr)
        return 2


def _emulate(args: argparse.Namespace) -> int:
    from ..rig.heater_device import PtyDevice
    from ..services.signals import stop_on_signals

    setup_logging(True)
    log = logging.getLogger("rt_estimator.rig.emulate")
    dev = PtyDevice(
        args.link,
        channels=args.channels,
        watchdog_ms=args.watchdog_ms,
        reply_delay_s=args.reply_delay,
        silent=args.silent,
    )
    with stop_on_signals(SIGNALS) as stop, dev:
        print(f"emulated heater board at {args.link}", flush=True)
        seen = 0
        while not stop.wait(0.1):
            with dev.lock:
                new, seen = dev.duty_log[seen:], len(dev.duty_log)
            for t_ns, ch, duty in new:
                stamp = time.strftime("%H:%M:%S", time.localtime(t_ns / 1e9))
                log.info("%s channel %d → %d/1000 (%s)", stamp, ch, duty, dev.state)
    return 0
