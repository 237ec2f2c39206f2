"""A CLI that explains itself: every option of every command has help text that shows its default."""

from __future__ import annotations

import argparse
import importlib

import pytest

from pide_cli.main import COMMANDS, build_parser


def _parsers():
    for name, (module, _) in sorted(COMMANDS.items()):
        p = argparse.ArgumentParser(prog=f"pide {name}")
        importlib.import_module(module).configure(p)
        subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
        if subs:
            for sub_name, sp in subs[0].choices.items():
                yield f"{name} {sub_name}", sp
        else:
            yield name, p


@pytest.mark.parametrize("name, parser", list(_parsers()), ids=lambda v: v if isinstance(v, str) else "")
def test_every_option_has_help_that_shows_its_default(name, parser):
    missing, no_default = [], []
    for a in parser._actions:
        if isinstance(a, (argparse._HelpAction, argparse._SubParsersAction)):
            continue
        flag = a.option_strings[0] if a.option_strings else a.dest
        if not a.help or a.help == argparse.SUPPRESS:
            missing.append(flag)
            continue
        takes_value = not isinstance(a, (argparse._StoreTrueAction, argparse._StoreFalseAction))
        if a.option_strings and takes_value and "default" not in a.help:
            no_default.append(flag)
    assert not missing, f"pide {name}: options without help: {missing}"
    assert not no_default, f"pide {name}: help does not say the default: {no_default}"


def test_top_level_help_lists_every_command(capsys):
    with pytest.raises(SystemExit):
        build_parser(["--help"]).parse_args(["--help"])
    out = capsys.readouterr().out
    assert all(name in out for name in COMMANDS)
