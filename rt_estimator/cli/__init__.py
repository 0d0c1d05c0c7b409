"""The command line: every parser and handler; the domain modules never see argparse."""

from .main import main

__all__ = ["main"]
