"""Every subcommand has a description and every option a help text that shows (or states) its default."""

import argparse

from imupose.apps import cli


def _subparsers():
    p = cli.build_parser()
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices


def test_every_option_has_help_with_its_default():
    problems = []
    for name, sp in _subparsers().items():
        if not (sp.description or "").strip():
            problems.append(f"{name}: no description")
        fmt = sp._get_formatter()
        for a in sp._actions:
            if isinstance(a, argparse._HelpAction):
                continue
            text = fmt._expand_help(a) if a.help else ""
            if not text.strip():
                problems.append(f"{name} {a.option_strings or a.dest}: no help")
            elif a.option_strings and not a.required and not isinstance(a.const, bool) \
                    and a.default is not argparse.SUPPRESS and "default" not in text:
                problems.append(f"{name} {a.option_strings}: help does not show the default: {text!r}")
    assert not problems, "\n".join(problems)


def test_help_renders_for_every_subcommand(capsys):
    for name, sp in _subparsers().items():
        text = sp.format_help()
        assert sp.description in text
        assert "default" in text or name == "info", name  # info has no option with a default
