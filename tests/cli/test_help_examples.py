"""Every example of every command's --help parses against the real command (paths need not exist)."""

from __future__ import annotations

import shlex

import pytest
import typer

from conquer_cli.app import app, hoist_global_flags

ROOT = typer.main.get_command(app)


def _examples(help_text: str) -> list[str]:
    """The example command lines of a help text: lines (one per paragraph, see help_text) that start with
    ``conquer `` or ``torchrun ``, an ``Example:`` label in front allowed."""
    out = []
    for line in help_text.splitlines():
        line = line.strip().removeprefix("Examples:").removeprefix("Example:").strip()
        if line.startswith(("conquer ", "torchrun ")):
            out.append(line)
    return out


def _conquer_args(example: str) -> list[str]:
    """The arguments the example gives `conquer` (under torchrun: what follows ``-m conquer_cli``)."""
    tokens = shlex.split(example)
    if tokens[0] == "torchrun":
        at = tokens.index("-m")
        assert tokens[at + 1] == "conquer_cli", example
        return tokens[at + 2:]
    return tokens[1:]


EXAMPLES = [(name, example) for name, command in ROOT.commands.items() for example in _examples(command.help or "")]


def test_every_command_has_an_example():
    assert {name for name, _ in EXAMPLES} == set(ROOT.commands)


@pytest.mark.parametrize("name, example", EXAMPLES, ids=[f"{n}-{i}" for i, (n, _) in enumerate(EXAMPLES)])
def test_help_example_parses(name, example):
    args = hoist_global_flags(_conquer_args(example), ROOT)
    at = next(i for i, a in enumerate(args) if not a.startswith("-"))  # the global flags take no values
    assert args[at] == name, f"{example!r} is not an example of `conquer {name}`"
    group_ctx = ROOT.make_context("conquer", args[:at + 1], resilient_parsing=False)
    # Parses and checks every value (callbacks included) without running the command.
    ctx = ROOT.commands[name].make_context(name, args[at + 1:], parent=group_ctx, resilient_parsing=False)
    assert ctx.command is ROOT.commands[name]
