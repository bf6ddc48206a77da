"""Every ``kornia-lk`` subcommand's ``--help`` states the default of every option that has one.

The subcommands are read from the real parser, so a command added later is covered too. ``train`` is parsed by
LightningCLI, whose help prints ``(type: ..., default: ...)`` itself.
"""

from __future__ import annotations

import argparse
import re

import pytest

from kornia_lk.cli import build_parser, main
from kornia_lk.cli.common import HelpFormatter


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    (action,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(action.choices)


SUBCOMMANDS = [name for name in _subparsers() if name != "train"]


def _has_default(action: argparse.Action) -> bool:
    """Whether the option has a default its help must state (``None`` and ``False`` mean "not given")."""
    if action.option_strings == [] or action.help == argparse.SUPPRESS:
        return False
    if isinstance(action, (argparse._HelpAction, argparse._VersionAction)):
        return False
    return action.default not in (None, False, argparse.SUPPRESS) and action.default != []


def _entries(text: str) -> dict[str, str]:
    """The help text of each option, keyed by each of its option strings (argparse's layout: an entry starts with
    two spaces and the invocation; its continuation lines are indented further)."""
    entries: dict[str, str] = {}
    for entry in re.split(r"\n(?=  \S)", text):
        head = entry.strip().split("  ")[0]
        for option in re.findall(r"(?:^|, )(-{1,2}[\w-]+)", head):
            entries[option] = " ".join(entry.split())
    return entries


@pytest.mark.parametrize("command", SUBCOMMANDS)
def test_every_default_is_in_the_help(command: str) -> None:
    parser = _subparsers()[command]
    assert issubclass(parser.formatter_class, HelpFormatter), f"{command}: build its parser with add_command"
    entries = _entries(parser.format_help())
    missing = [
        action.option_strings[-1]
        for action in parser._actions
        if _has_default(action) and "default" not in entries[action.option_strings[-1]]
    ]
    assert missing == [], f"kornia-lk {command} --help states no default for {missing}"


@pytest.mark.parametrize("command", SUBCOMMANDS)
def test_help_prints_and_exits_zero(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main([command, "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: kornia-lk {command}") and "(default: " in out


def test_the_formatter_adds_defaults_and_leaves_stated_ones() -> None:
    parser = argparse.ArgumentParser(prog="x", formatter_class=HelpFormatter)
    parser.add_argument("--grid", type=int, default=11, help="grid points per axis")
    parser.add_argument("--crop", type=int, default=0, help="border to drop (default: none)")
    parser.add_argument("--json", default=None, help="also write JSON")
    parser.add_argument("--quiet", action="store_true", help="print nothing")
    entries = _entries(parser.format_help())
    assert entries["--grid"].endswith("grid points per axis (default: 11)")
    assert entries["--crop"].endswith("border to drop (default: none)")  # not stated twice
    assert "default" not in entries["--json"] and "default" not in entries["--quiet"]


def test_train_help_comes_from_lightning(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "fit", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert re.search(r"--model\.lr LR .*?\(type: float, default: [0-9.e-]+\)", text)
