"""Shared console, run options, progress bars, help-text and option helpers of the CLI."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    Task,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.text import Text

from conquer.device import DEVICES

console = Console(stderr=False, highlight=False, soft_wrap=True)
err_console = Console(stderr=True, highlight=False, soft_wrap=True)


@dataclass
class RunOptions:
    debug: bool = False
    quiet: bool = False


options = RunOptions()


class RateColumn(ProgressColumn):
    """Items per second, e.g. ``12.3 frames/s``."""

    def __init__(self, unit: str):
        super().__init__()
        self.unit = unit

    def render(self, task: Task) -> Text:
        speed = task.finished_speed or task.speed
        return Text("--" if speed is None else f"{speed:.1f} {self.unit}/s", style="cyan")


#: The help panels of a command's input files and its output: `conquer --help` groups options by them, and
#: pipelines read them (:func:`conquer_cli.pipeline_cmd.command_tree`): an input's files are hashed into its
#: stage's key and must exist; the output options, in the command's order, name the stage's output folder.
INPUTS = "Inputs"
OUTPUT = "Output"


def progress(unit: str) -> Progress:
    """A progress bar with count, rate, elapsed time and ETA (off with --quiet or when stderr is not a terminal)."""
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        RateColumn(unit),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
        console=err_console,
        disable=options.quiet or not err_console.is_terminal,
        transient=False,
    )


def info(message: str) -> None:
    """Print a status line unless --quiet."""
    if not options.quiet:
        console.print(message)


def help_text(text: str) -> str:
    """A help text written wrapped in the source, as one line per paragraph (typer keeps the line breaks of
    later paragraphs).

    Paragraphs are separated by blank lines; the lines of each are joined with single spaces. A trailing
    newline is kept.
    """
    end = "\n" if text.endswith("\n") else ""
    paragraphs = text.removesuffix("\n").split("\n\n")
    return "\n\n".join(" ".join(p.split("\n")) for p in paragraphs) + end


def _check_device(value: str) -> str:
    if value not in DEVICES:
        raise typer.BadParameter(f"must be {', '.join(DEVICES[:-1])} or {DEVICES[-1]}, got {value!r}")
    return value


def device_option(help: str = "auto, cpu or cuda.") -> Any:
    """The ``--device`` option of every command: its name is checked against the library's
    :data:`~conquer.device.DEVICES` while parsing (a usage error, exit 2)."""
    return typer.Option("auto", "--device", help=help, callback=_check_device)
