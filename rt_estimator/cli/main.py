"""``rt-estimator``: one command line for every part of the service, one table of commands."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable

from .. import __version__
from . import (
    capture,
    commission,
    heater,
    introspect,
    models,
    plant,
    recordings,
    serve,
    tools,
    view,
)
from .common import Parser, Sub

COMMANDS: list[Callable[[Sub], None]] = [
    tools.add_demo,
    serve.add_run,
    plant.add_simulate,
    capture.add_capture,
    heater.add_heater_bridge,
    commission.add_commission,
    plant.add_actuate,
    introspect.add_status,
    introspect.add_topics,
    introspect.add_echo,
    recordings.add_record,
    recordings.add_info,
    recordings.add_replay,
    view.add_view,
    recordings.add_recover,
    models.add_train,
    models.add_evaluate,
    models.add_paper_eval,
    plant.add_dataset,
    plant.add_grasp,
    plant.add_target,
    serve.add_router,
    tools.add_plot,
    tools.add_schemas,
    tools.add_bench,
]
"""Every subcommand, in the order a newcomer meets them."""


class HelpFormatter(argparse.HelpFormatter):
    """Every option's default said the same way, and a description's paragraphs kept apart."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "%(default)" in text or not shows_default(action):
            return text
        return f"{text} (default: %(default)s)" if text else "(default: %(default)s)"

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        return "\n\n".join(super(HelpFormatter, self)._fill_text(p, width, indent)
                            for p in text.split("\n\n"))  # fmt: skip


def shows_default(action: argparse.Action) -> bool:
    """Whether ``--help`` states this option's default: one that means something by itself
    (a flag's False, an empty list and None mean: not given)."""
    if not action.option_strings and action.nargs not in ("?", "*"):
        return False
    d = action.default
    return not (d is None or d is False or d == argparse.SUPPRESS or d == [])


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="rt-estimator",
        description="Streaming state estimator for liquid phase-change pouch actuators.",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"rt-estimator {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for add in COMMANDS:
        add(sub)
    _uniform_help(parser)
    return parser


def _uniform_help(parser: argparse.ArgumentParser) -> None:
    """Every command's ``--help`` opens with its one-line summary (the line the command list
    shows), then its longer description, and states its options' defaults."""
    parser.formatter_class = HelpFormatter
    for action in parser._actions:
        if not isinstance(action, argparse._SubParsersAction):
            continue
        summaries = {a.dest: a.help for a in action._choices_actions}
        for name, p in action.choices.items():
            line = summaries.get(name) or ""
            line = line[:1].upper() + line[1:] + ("." if line and not line.endswith(".") else "")
            p.description = "\n\n".join(x for x in (line, p.description) if x)
            _uniform_help(p)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler: Callable[[argparse.Namespace], int] | None = getattr(args, "handler", None)
    if handler is None:
        parser.print_help()
        return 2
    try:
        return int(handler(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # the reader went away (`info … | head`): stop quietly, as cat does
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # nothing left to flush
        return 141  # 128 + SIGPIPE, what the shell reports for a program stopped by it
    except (OSError, ValueError) as exc:  # bad input or a file that does not load, said plainly
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except MemoryError as exc:  # the checks before allocating should make this unreachable
        print(f"error: out of memory ({exc or 'MemoryError'})", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
