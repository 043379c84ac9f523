"""Shared console, run options and progress bars of the CLI."""

from __future__ import annotations

from dataclasses import dataclass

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
