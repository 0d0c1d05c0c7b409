"""``rt-estimator``: one command line for every part of the service.

Each subcommand parses its flags here and calls one function of the module that
does the work; modules are imported only when their command runs, so ``--help``
stays instant and a command never pays for Numba or Zenoh it does not use.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

from . import __version__

Handler = Callable[[argparse.Namespace], int]


def _schemas(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("schemas", help="write (or --check) the JSON Schemas under schemas/")
    p.add_argument("--out", type=Path, default=Path("schemas"), help="directory (default schemas/)")
    p.add_argument("--check", action="store_true", help="fail if the files differ from the code")

    def run(args: argparse.Namespace) -> int:
        from .messages import MESSAGE_TYPES, schema_text

        stale = []
        args.out.mkdir(parents=True, exist_ok=True)
        for kind in MESSAGE_TYPES:
            path = args.out / f"{kind.__name__}.json"
            text = schema_text(kind)
            if path.exists() and path.read_text() == text:
                continue
            stale.append(path)
            if not args.check:
                path.write_text(text)
        verb = "out of date" if args.check else "written"
        for path in stale:
            print(f"{path}: {verb}")
        if args.check and stale:
            print("run `rt-estimator schemas` to regenerate", file=sys.stderr)
            return 1
        return 0

    p.set_defaults(handler=run)


# Each entry adds one subcommand. Keep them in the order a newcomer meets them.
COMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [
    _schemas,
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rt-estimator",
        description="Streaming state estimator for liquid phase-change pouch actuators.",
    )
    parser.add_argument("--version", action="version", version=f"rt-estimator {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for add in COMMANDS:
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler: Handler | None = getattr(args, "handler", None)
    if handler is None:
        parser.print_help()
        return 2
    try:
        return int(handler(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
