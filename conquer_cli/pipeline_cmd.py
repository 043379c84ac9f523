"""`conquer run`: execute a pipeline file (the format: :mod:`conquer.pipeline`).

The runner lives in the library and is handed this CLI's own commands: their options
(:func:`command_tree`) and a way to run one in this process (:func:`executor`).
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import typer
from rich.markup import escape
from typer.core import TyperGroup

from conquer.errors import ConquerError
from conquer.pipeline.commands import CommandTree, Execute, Launch, Param, Running, Start, torchrun_args
from conquer_cli.console import INPUTS, OUTPUT, help_text, info, options
from conquer_cli.world_errors import world_error

HELP = help_text("""Run a pipeline: its stages (synth / prepare / train / eval / report) in dependency order.

A stage whose command, config files and upstream stages are unchanged since it last finished is skipped; an interrupted
training resumes; the first failure stops the run with its message (finished stages are kept, so re-running continues).
All pipeline errors (unknown stage kind or option, a reference to a missing stage, a cycle, a missing input file) are
reported before anything runs.

Examples:

conquer run pipelines/demo.toml

conquer run pipelines/demo.toml --from train_conquer

conquer run pipelines/seeds.toml --jobs 2

conquer run pipelines/ablations.toml --dry-run
""")


def command_tree(root: TyperGroup) -> CommandTree:
    """The options of every `conquer` command, as pipeline stages name them (``set_`` -> ``set``)."""
    tree: dict[str, dict[str, Param]] = {}
    for name, command in root.commands.items():
        tree[name] = {}
        for p in command.params:
            key = p.name.rstrip("_")
            positional = p.param_type_name == "argument"
            tree[name][key] = Param(
                key=key,
                positional=positional,
                flag=bool(getattr(p, "is_flag", False)),
                opt="" if positional else p.opts[0],
                off_opt=(p.secondary_opts or [None])[0] if not positional else None,
                several=bool(getattr(p, "multiple", False)) or p.nargs == -1,
                role={INPUTS: "input", OUTPUT: "output"}.get(getattr(p, "rich_help_panel", None)),
                default=None if callable(p.default) else p.default,
            )
    return tree


def executor(root: TyperGroup) -> Execute:
    """Run one `conquer` command line in this process; any failure becomes a ConquerError."""

    def execute(argv: list[str]) -> None:
        try:
            # The stage's own call would reset the global flags: it gets those of `conquer run`.
            rc = root.main(args=[*_global_flags(), *argv], prog_name="conquer", standalone_mode=False)
        except ConquerError:
            raise
        except SystemExit as exc:
            if exc.code not in (0, None):
                raise ConquerError(f"`conquer {argv[0]}` exited with {exc.code}") from None
            return
        except Exception as exc:  # noqa: BLE001 - click usage errors and bugs alike become one line
            message = world_error(exc) or (exc.format_message() if hasattr(exc, "format_message")
                                           else f"{type(exc).__name__}: {exc}")
            raise ConquerError(message) from None
        if isinstance(rc, int) and rc != 0:
            raise ConquerError(f"`conquer {argv[0]}` exited with {rc}")

    return execute


def _global_flags() -> list[str]:
    """``--quiet`` / ``--debug`` as `conquer run` was given them, for the stages it runs."""
    return (["--quiet"] if options.quiet else []) + (["--debug"] if options.debug else [])


def launcher() -> Launch:
    """Run one `conquer` command line under ``python -m torch.distributed.run`` (this Python's
    torchrun), its output passed through; a failing rank becomes a ConquerError."""

    def launch(argv: list[str], options: Mapping[str, Any]) -> None:
        command = [sys.executable, "-m", "torch.distributed.run", *torchrun_args(options), "-m", "conquer_cli",
                   *_global_flags(), *argv]
        rc = subprocess.run(command).returncode
        if rc != 0:
            raise ConquerError(f"`torchrun {' '.join(torchrun_args(options))} -m conquer_cli {argv[0]}` exited "
                               f"with {rc} (the ranks' messages are above)")

    return launch


class StageProcess:
    """One stage's `conquer` command in a process (and session) of its own, each line of its
    output passed to ``log`` behind the stage's name (:data:`conquer.pipeline.Running`)."""

    def __init__(self, name: str, argv: list[str], launch: Mapping[str, Any] | None, log):
        inner = ["-m", "conquer_cli", *_global_flags(), *argv]
        command = [sys.executable, *(["-m", "torch.distributed.run", *torchrun_args(launch)] if launch else []),
                   *inner]
        # A session of its own: a terminal's Ctrl-C reaches the runner, which passes it on once.
        self.proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     errors="replace", start_new_session=True)
        self._pump = threading.Thread(target=self._pass_on, args=(name, log), daemon=True)
        self._pump.start()

    def _pass_on(self, name: str, log) -> None:
        for line in self.proc.stdout:
            log(f"[{name}] {line.rstrip()}")

    def poll(self) -> int | None:
        rc = self.proc.poll()
        if rc is not None:
            self._pump.join()
        return rc

    def send_signal(self, sig: int) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)


def starter(log) -> Start:
    """Start one stage's command in its own process (``conquer run --jobs N``, ``[pipeline] jobs``)."""

    def start(name: str, argv: list[str], launch: Mapping[str, Any] | None) -> Running:
        return StageProcess(name, argv, launch, log)

    return start


def run_command(
    ctx: typer.Context,
    pipeline: Path = typer.Argument(..., help="Pipeline TOML, e.g. pipelines/demo.toml."),
    force: bool = typer.Option(False, "--force", help="Re-run every stage, up to date or not."),
    from_stage: str = typer.Option(None, "--from", help="Re-run this stage and every stage after it."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Print what would run, run nothing."),
    jobs: int = typer.Option(None, "--jobs", "-j", min=1, help="Stages run at once, each in a process of its own "
                             "(default: the pipeline's [pipeline] jobs, else 1)."),
) -> None:
    from conquer.pipeline.parallel import StageInterrupted
    from conquer.pipeline.runner import run_pipeline

    root = ctx.find_root().command
    log = lambda m: info(escape(m))  # noqa: E731
    try:
        result = run_pipeline(pipeline, command_tree(root), executor(root), force=force, from_stage=from_stage,
                              dry_run=dry_run, log=log, launch=launcher(), jobs=jobs, start=starter(log))
    except StageInterrupted as exc:
        if exc.signal == signal.SIGTERM:
            info("stopped by SIGTERM: the running stages were stopped (a training saves a checkpoint); "
                 "re-run the same command to continue")
            raise typer.Exit(143) from None
        raise KeyboardInterrupt from None
    ran = sum(1 for _, s in result if s == "ran")
    skipped = sum(1 for _, s in result if s == "skipped")
    info(f"{pipeline}: {ran} stage(s) ran, {skipped} up to date" + (" (dry run)" if dry_run else ""))
