"""Flags of the long-running services: logs, retention, metrics."""

from __future__ import annotations

import argparse
import os
from typing import TYPE_CHECKING

from ..ops.logs import ENV_FORMAT, ENV_LEVEL, FORMATS, LEVELS, setup_logging

if TYPE_CHECKING:
    from ..estimation.config import EstimatorConfig

__all__ = [
    "add_log_arguments",
    "add_metrics_argument",
    "add_retention_arguments",
    "apply_run_arguments",
    "logging_from_args",
]


def add_log_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("logs")
    g.add_argument(
        "--log-format",
        choices=FORMATS,
        default=os.environ.get(ENV_FORMAT, "text"),
        help="text (one line per event) or json (one object per line)",
    )
    g.add_argument(
        "--log-level",
        choices=LEVELS,
        help="debug, info, warning, error (default warning; -v: info; a service's child "
        f"process: its parent's, through ${ENV_LEVEL})",
    )


def logging_from_args(args: argparse.Namespace, verbose: bool = False) -> None:
    """The level a flag asks for, else -v's, else the parent process's, else warning."""
    level = (getattr(args, "log_level", None) or ("info" if verbose else None)
             or os.environ.get(ENV_LEVEL) or "warning")  # fmt: skip
    setup_logging(level, getattr(args, "log_format", None) or "text")


def add_retention_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("retention (oldest closed files deleted first)")
    g.add_argument(
        "--keep-gb",
        type=_positive,
        metavar="GIB",
        help="keep the recordings directory under this many GiB",
    )
    g.add_argument(
        "--keep-days",
        type=_positive,
        metavar="DAYS",
        help="delete closed recordings older than this",
    )


def add_metrics_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--metrics",
        metavar="IP:PORT",
        help="serve Prometheus metrics here, e.g. 127.0.0.1:9464 (needs [ops])",
    )


def apply_run_arguments(cfg: EstimatorConfig, args: argparse.Namespace) -> EstimatorConfig:
    """Flags win over the config file: retention into ``[recording]``, ``metrics``."""
    import msgspec

    from ..ops.metrics import parse_address

    rec = {k: v for k in ("keep_gb", "keep_days") if (v := getattr(args, k, None))}
    if rec:
        cfg = msgspec.structs.replace(cfg, recording=msgspec.structs.replace(cfg.recording, **rec))
    if getattr(args, "metrics", None):
        cfg = msgspec.structs.replace(cfg, metrics=args.metrics)
    if cfg.metrics:
        parse_address(cfg.metrics)  # a typo is an error now, not after the warm-up
    return cfg


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value
