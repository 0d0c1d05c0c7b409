"""The command line: one table of commands, help and version, errors as one line."""

import subprocess
import sys

from rt_estimator import __version__


def test_version_and_help():
    out = subprocess.run(
        [sys.executable, "-m", "rt_estimator", "--version"], capture_output=True, text=True
    )
    assert out.returncode == 0 and __version__ in out.stdout
    out = subprocess.run(
        [sys.executable, "-m", "rt_estimator", "--help"], capture_output=True, text=True
    )
    assert out.returncode == 0 and "schemas" in out.stdout
