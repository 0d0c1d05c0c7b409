"""Every command's --help: exits 0, opens with a one-line description, states its defaults."""

from __future__ import annotations

import argparse

import pytest

from rt_estimator.cli.main import COMMANDS, build_parser, shows_default


def commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """(path, parser) of every command and sub-command, depth first."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, p in action.choices.items():
                yield (*path, name), p
                yield from commands(p, (*path, name))


def test_every_command_has_a_description_and_states_its_defaults(capsys):
    found = list(commands(build_parser()))
    assert len({path[0] for path, _ in found}) == len(COMMANDS)
    for path, p in found:
        with pytest.raises(SystemExit) as exit_:
            build_parser().parse_args([*path, "--help"])
        assert exit_.value.code == 0, path
        out = capsys.readouterr().out
        summary = out.split("\n\n")[1]  # the paragraph after the usage
        assert summary[:1].isupper() and summary.endswith("."), (path, summary)
        assert not summary.startswith(("positional arguments", "options")), path
        assert len(summary) < 200, (path, summary)  # one line of the command list
        formatter = p._get_formatter()
        for action in p._actions:
            if not shows_default(action):
                continue
            text = formatter._expand_help(action)
            assert f"(default: {action.default})" in text, (path, action.dest, text)
            assert text.count("default") == 1, (path, action.dest, text)  # said once


def test_a_default_is_stated_only_where_it_means_something():
    p = argparse.ArgumentParser()
    given = {
        "--flag": p.add_argument("--flag", action="store_true"),
        "--none": p.add_argument("--none"),
        "--many": p.add_argument("--many", action="append", default=[]),
        "--rate": p.add_argument("--rate", type=float, default=2.0),
        "name": p.add_argument("name", nargs="?", default="*"),
        "files": p.add_argument("files", nargs="+"),
    }
    shown = {k for k, a in given.items() if shows_default(a)}
    assert shown == {"--rate", "name"}
