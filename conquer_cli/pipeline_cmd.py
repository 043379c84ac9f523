"""`conquer run`: execute a pipeline file (see conquer_cli/pipeline.py for the format)."""

from __future__ import annotations

from pathlib import Path

import typer

from conquer_cli.console import info

HELP = """Run a pipeline: its stages (synth / prepare / train / eval / report) in dependency order.

A stage whose command, config files and upstream stages are unchanged since it last finished is skipped; an interrupted training resumes; the first failure stops the run with its message (finished stages are kept, so re-running continues). All pipeline errors (unknown stage kind or option, a reference to a missing stage, a cycle, a missing input file) are reported before anything runs.

Examples:

conquer run pipelines/demo.toml

conquer run pipelines/demo.toml --from train_conquer

conquer run pipelines/ablations.toml --dry-run
"""


def run_command(
    pipeline: Path = typer.Argument(..., help="Pipeline TOML, e.g. pipelines/demo.toml."),
    force: bool = typer.Option(False, "--force", help="Re-run every stage, up to date or not."),
    from_stage: str = typer.Option(None, "--from", help="Re-run this stage and every stage after it."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Print what would run, run nothing."),
) -> None:
    from conquer_cli.pipeline import run_pipeline

    from rich.markup import escape

    result = run_pipeline(pipeline, force=force, from_stage=from_stage, dry_run=dry_run, log=lambda m: info(escape(m)))
    ran = sum(1 for _, s in result if s == "ran")
    skipped = sum(1 for _, s in result if s == "skipped")
    info(f"{pipeline}: {ran} stage(s) ran, {skipped} up to date" + (" (dry run)" if dry_run else ""))
