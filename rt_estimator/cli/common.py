"""What many commands share: bus flags, logging, schedule and capture-model flags.

Commands import the modules that do the work inside their handlers, so ``--help`` stays
instant and a command never pays for Numba or Zenoh it does not use.
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

from ..bus.messages import NAME_PATTERN
from ..bus.session import BUS_ENV, DEFAULT_HUB, MODES, BusOptions, check_bus_name, check_endpoint

if TYPE_CHECKING:
    from ..plant.capture_model import CaptureParams
    from ..plant.schedule import Excitation, Schedule

Sub = argparse._SubParsersAction


class Parser(argparse.ArgumentParser):
    """argparse, but a bad flag is one ``error: …`` line (exit 2), like every other failure."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"error: {self.prog}: {message} (see {self.prog} --help)\n")


# ---- flag types: a bad value is refused by argparse, with the flag's name ------------------


def number(
    kind: type = float, *, gt: float | None = None, ge: float | None = None
) -> Callable[[str], float]:
    """An argparse ``type=`` for a number with a lower bound (``gt`` or ``ge``)."""

    def parse(text: str) -> float:
        try:
            value = kind(text)
        except ValueError:
            word = "an integer" if kind is int else "a number"
            raise argparse.ArgumentTypeError(f"expected {word}, got {text!r}") from None
        if value != value or value in (float("inf"), float("-inf")):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
        if gt is not None and not value > gt:
            raise argparse.ArgumentTypeError(f"must be > {gt:g}, got {text}")
        if ge is not None and not value >= ge:
            raise argparse.ArgumentTypeError(f"must be >= {ge:g}, got {text}")
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


positive = number(float, gt=0)
non_negative = number(float, ge=0)
positive_int = number(int, ge=1)
non_negative_int = number(int, ge=0)


def name(text: str) -> str:
    """A pouch, estimator or recorder name: one key chunk (``bus.messages.NAME_PATTERN``)."""
    if not re.fullmatch(NAME_PATTERN.strip("^$"), text) or len(text) > 64:
        raise argparse.ArgumentTypeError(f"{text!r} is not a valid name (1-64 of A-Z a-z 0-9 _ -)")
    return text


def _endpoint(listen: bool) -> Callable[[str], str]:
    def parse(text: str) -> str:
        try:
            return check_endpoint(text, listen=listen)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parse.__name__ = "endpoint"
    return parse


def bus(text: str) -> str:
    try:
        return check_bus_name(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def existing_file(text: str) -> str:
    if not Path(text).is_file():
        raise argparse.ArgumentTypeError(f"no such file: {text}")
    return text


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags every bus-facing command shares."""
    g = parser.add_argument_group("bus")
    g.add_argument(
        "--bus",
        type=bus,
        metavar="NAME",
        help=f"the bus's name, its Zenoh namespace: processes on other buses never see its "
        f"messages, even through the same hub (default ${BUS_ENV}, else your login name)",
    )
    g.add_argument(
        "--connect",
        action="append",
        type=_endpoint(listen=False),
        metavar="ENDPOINT",
        help=f"Zenoh endpoint to connect to (repeatable; default {DEFAULT_HUB})",
    )
    g.add_argument(
        "--listen",
        action="append",
        type=_endpoint(listen=True),
        metavar="ENDPOINT",
        help="Zenoh endpoint to listen on (default: a free loopback port)",
    )
    g.add_argument("--mode", choices=MODES, help="Zenoh mode (default peer)")
    g.add_argument(
        "--zenoh-config",
        type=existing_file,
        metavar="FILE",
        help="Zenoh JSON5 config (routers, TLS, access control), used as is",
    )
    g.add_argument(
        "--lowlatency",
        action="store_true",
        help="Zenoh low-latency transport (lower round trip, lower throughput)",
    )


def bus_options(args: argparse.Namespace) -> BusOptions:
    """The bus of a command's flags; the flags given explicitly win over a Zenoh config file."""
    explicit = {k for k in ("connect", "listen", "mode") if getattr(args, k, None)}
    if getattr(args, "lowlatency", False):
        explicit.add("lowlatency")
    if getattr(args, "bus", None):
        explicit.add("name")
    return BusOptions(
        **({"name": args.bus} if getattr(args, "bus", None) else {}),
        mode=args.mode or "peer",
        connect=tuple(args.connect) if args.connect else (DEFAULT_HUB,),
        listen=tuple(args.listen or ()),
        config_file=args.zenoh_config,
        lowlatency=bool(args.lowlatency),
        explicit=frozenset(explicit),
    )


def over_config(base: BusOptions, args: argparse.Namespace) -> BusOptions:
    """The config file's bus with the flags given on the command line on top, key by key.

    ``--listen`` replaces the file's ``listen`` and nothing else: its ``connect``,
    ``mode``, ``zenoh_config`` and ``lowlatency`` stay.
    """
    flags = bus_options(args)
    given = {k: getattr(flags, k) for k in flags.explicit}
    merged = replace(base, **given, config_file=flags.config_file or base.config_file)
    return replace(merged, explicit=base.explicit | flags.explicit)


def add_verbose(parser: argparse.ArgumentParser) -> None:
    """``-v`` and the log flags (``--log-format``, ``--log-level``) of a service."""
    from .ops import add_log_arguments

    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    add_log_arguments(parser)


def setup_logging(verbose: bool, args: argparse.Namespace | None = None) -> None:
    """One line per event, no colours off a terminal; ``--log-format``/``--log-level``."""
    from .ops import logging_from_args

    logging_from_args(args or argparse.Namespace(), verbose)


def add_schedule_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group(
        "schedule (the paper's, random from --seed and the pouch id; an excitation for a "
        "control model; or explicit pairs)"
    )
    g.add_argument("--pairs", type=positive_int, default=1000,
                   help="random (t_on, t_off) pairs")  # fmt: skip
    g.add_argument("--schedule", metavar="NAME|T_ON:T_OFF,…",
                   help="paper (the default), random-duty, prbs or chirp (excitations for a "
                   "control model, docs/control.md), or explicit pairs, e.g. "
                   "\"10:5,20:8\"")  # fmt: skip
    g.add_argument("--schedule-file", type=Path, help="explicit pairs, T_ON:T_OFF per line")
    g.add_argument("--repeats", type=positive_int, default=5, help="repeats of each pair")
    g.add_argument("--pause", type=non_negative, default=7.5,
                   help="s off after each pair's repeats")  # fmt: skip


def schedule_of(args: argparse.Namespace, pouch: str) -> Schedule | Excitation:
    """The named schedule or excitation, the explicit schedule if one was given (same for
    every pouch), else the paper's random one (ValueError: pairs that do not parse)."""
    from ..plant.schedule import EXCITATIONS, Schedule, excitation

    kw = {"repeats": args.repeats, "pause_s": args.pause}
    name = (args.schedule or "").strip()
    if name in EXCITATIONS:
        if args.schedule_file:
            raise ValueError("--schedule-file: not with an excitation (--schedule " + name + ")")
        return excitation(name, args.seed, pouch)
    if name == "paper":
        name = ""
    text = " ".join([name, args.schedule_file.read_text() if args.schedule_file else ""])
    if text.strip():
        try:
            return Schedule.parse(text, **kw)
        except ValueError as exc:
            names = ", ".join(("paper", *EXCITATIONS))
            raise ValueError(f"--schedule: {exc}, or one of the names {names}") from None
    return Schedule.random(args.seed, pouch, args.pairs, **kw)


def add_capture_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("capture model (defaults in parentheses)")
    g.add_argument("--rate", type=positive, help="frames per second (120)")
    g.add_argument("--noise", type=non_negative, metavar="MM", help="noise σ per axis (0.2 mm)")
    g.add_argument("--jitter-ms", type=non_negative, help="timestamp jitter σ (0.25 ms)")
    g.add_argument("--occlusion-rate", type=non_negative, metavar="HZ",
                   help="per marker (0.02/s)")  # fmt: skip
    g.add_argument("--swap-rate", type=non_negative, metavar="HZ",
                   help="corner label swaps (0.005/s)")  # fmt: skip
    g.add_argument("--clean", action="store_true", help="perfect capture (rates and noise 0)")


def capture_of(args: argparse.Namespace) -> CaptureParams:
    """The capture model of the ``simulate`` / ``dataset`` flags (None = the default)."""
    import msgspec

    from ..plant.capture_model import CLEAN, CaptureParams

    given = {
        "rate_hz": args.rate,
        "noise_mm": args.noise,
        "jitter_ms": args.jitter_ms,
        "occlusion_rate_hz": args.occlusion_rate,
        "swap_rate_hz": args.swap_rate,
    }
    base = CLEAN if args.clean else CaptureParams()
    return msgspec.structs.replace(base, **{k: v for k, v in given.items() if v is not None})
