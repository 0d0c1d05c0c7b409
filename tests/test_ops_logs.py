"""Service logs: one line per event, JSON on request, no colour codes in files."""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import pty
import select
import signal
import subprocess
import sys
import time

import pytest

from rt_estimator.ops.logs import JsonFormatter, RateLimitedLog, TextFormatter, setup_logging

from .harness import ROOT, wait_for

ESC = b"\x1b"


@pytest.fixture
def root_logger():
    """Give setup_logging a root logger and an environment to change, then restore both."""
    env = dict(os.environ)
    for k in ("NO_COLOR", "JOURNAL_STREAM", "RT_ESTIMATOR_LOG_FORMAT", "RT_ESTIMATOR_LOG_LEVEL"):
        os.environ.pop(k, None)
    root = logging.getLogger()
    saved = root.handlers[:], root.level
    yield root
    root.handlers[:], _ = saved
    root.setLevel(saved[1])
    os.environ.clear()
    os.environ.update(env)


def _record(msg="frame %s refused", args=("x",), exc=False, **extra):
    try:
        if exc:
            raise ValueError("bad\nvalue")
    except ValueError:
        exc_info = sys.exc_info()
    else:
        exc_info = None
    r = logging.LogRecord("rt_estimator.daemon", logging.WARNING, __file__, 1, msg, args, exc_info)
    r.__dict__.update(extra)
    return r


def test_text_is_one_line_per_event_with_level_and_extra_fields():
    line = TextFormatter().format(_record("two\nlines %s", ("here",), exc=True, kind="malformed"))
    assert "\n" not in line
    assert " WARNING rt_estimator.daemon: two\\nlines here kind=malformed | Traceback" in line
    assert ESC.decode() not in line
    assert TextFormatter(colour=True).format(_record()).count("\x1b[33mWARNING\x1b[0m") == 1
    assert TextFormatter(journal=True).format(_record()).startswith("<4>rt_estimator.daemon: ")


def test_json_is_one_object_per_line_with_extra_fields():
    line = JsonFormatter().format(_record(exc=True, kind="malformed", repeats=3, obj=object()))
    assert "\n" not in line
    out = json.loads(line)
    assert out["level"] == "warning" and out["logger"] == "rt_estimator.daemon"
    assert out["msg"] == "frame x refused" and out["kind"] == "malformed" and out["repeats"] == 3
    assert out["ts"].endswith("Z") and "ValueError" in out["exc"] and "object" in out["obj"]
    assert JsonFormatter(journal=True).format(_record()).startswith('<4>{"ts":')


def test_rate_limited_log_says_once_how_often(root_logger):
    stream = io.StringIO()
    setup_logging("info", "json", stream)
    rl = RateLimitedLog(logging.getLogger("t"), period=0.2)
    for _ in range(100):
        rl.warning("malformed", "rejected frame (malformed)")
    rl.warning("duplicate", "rejected frame (duplicate)")  # another kind has its own budget
    time.sleep(0.25)
    rl.warning("malformed", "rejected frame (malformed)")
    lines = [json.loads(x) for x in stream.getvalue().splitlines()]
    assert [(x["kind"], x["repeats"]) for x in lines] == [
        ("malformed", 1),
        ("duplicate", 1),
        ("malformed", 100),
    ]
    assert lines[-1]["msg"].endswith("(×100 in the last 0 s)")


def test_setup_logging_under_journald_and_off_a_terminal(root_logger, tmp_path):
    with open(tmp_path / "journal", "w") as stream:
        st = os.fstat(stream.fileno())
        os.environ["JOURNAL_STREAM"] = f"{st.st_dev}:{st.st_ino}"
        setup_logging("info", "text", stream)
        logging.getLogger("rt_estimator.x").error("it broke")
    assert (tmp_path / "journal").read_text() == "<3>rt_estimator.x: it broke\n"
    assert os.environ["NO_COLOR"] == "1"  # Zenoh, which writes to stdout, is told too
    assert os.environ["RT_ESTIMATOR_LOG_FORMAT"] == "text"  # children log alike
    with pytest.raises(ValueError, match="log format"):
        setup_logging("info", "xml")
    with pytest.raises(ValueError, match="log level"):
        setup_logging("loud")


def _env(**kw):
    env = {k: v for k, v in os.environ.items() if k not in ("NO_COLOR", "RT_ESTIMATOR_LOG_FORMAT")}
    return {**env, "PYTHONUNBUFFERED": "1", "RUST_LOG": "info", **kw}


def _cli(*args):
    return [sys.executable, "-m", "rt_estimator", *args]


def test_zenoh_lines_are_plain_in_a_file_and_coloured_on_a_terminal(hub, tmp_path):
    """The same router, RUST_LOG=info: its output to a file, then to a pseudo-terminal."""
    path = tmp_path / "router.log"
    with open(path, "wb") as out:
        r = subprocess.Popen(_cli("router", "--listen", hub), stdout=out, stderr=out,
                             cwd=ROOT, env=_env())  # fmt: skip
        assert wait_for(lambda: b"zenoh" in path.read_bytes(), 20), path.read_bytes()
        r.send_signal(signal.SIGTERM)
        assert r.wait(15) == 0
    text = path.read_bytes()
    assert b"zenoh::" in text and ESC not in text

    main, child = pty.openpty()
    r = subprocess.Popen(_cli("router", "--listen", hub), stdout=child, stderr=child,
                         cwd=ROOT, env=_env())  # fmt: skip
    os.close(child)
    got = b""
    deadline = time.monotonic() + 20
    with contextlib.suppress(OSError):
        while b"zenoh" not in got and time.monotonic() < deadline:
            if select.select([main], [], [], 0.2)[0]:
                got += os.read(main, 65536)
    r.send_signal(signal.SIGTERM)
    assert r.wait(15) == 0
    os.close(main)
    assert ESC in got, got  # on a terminal, colours are welcome


def test_a_flag_beats_the_level_a_parent_handed_down(root_logger, monkeypatch):
    # A service's child inherits its parent's level through the environment; a process
    # started with -v (or --log-level) by hand says what it wants whatever is inherited.
    import argparse

    from rt_estimator.cli.ops import logging_from_args

    cases = [
        ("warning", None, True, logging.INFO),
        ("warning", "error", True, logging.ERROR),
        ("debug", None, False, logging.DEBUG),
        (None, None, False, logging.WARNING),
    ]
    for handed_down, flag, verbose, want in cases:
        if handed_down:
            monkeypatch.setenv("RT_ESTIMATOR_LOG_LEVEL", handed_down)
        else:
            monkeypatch.delenv("RT_ESTIMATOR_LOG_LEVEL", raising=False)
        logging_from_args(argparse.Namespace(log_level=flag), verbose=verbose)
        assert logging.getLogger().level == want, (handed_down, flag, verbose)
    # What the parser makes of a command line: the handed-down level is not a flag.
    from rt_estimator.cli.main import build_parser

    monkeypatch.setenv("RT_ESTIMATOR_LOG_LEVEL", "warning")
    args = build_parser().parse_args(["simulate", "--pouch", "p", "-v"])
    logging_from_args(args, verbose=args.verbose)
    assert logging.getLogger().level == logging.INFO
