"""`conquer train`: train Voxel-DETR (and ConQueR) from a prepared cache."""

from __future__ import annotations

import logging
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from conquer_cli.console import INPUTS, OUTPUT, console, device_option, err_console, help_text, info, options

if TYPE_CHECKING:
    from conquer.config import Config

HELP = help_text("""Train a detector on a prepared cache split.

Writes runs/NAME/: config.toml (the resolved config), run.json (the options), checkpoints/ (last.pt, step_<N>.pt,
best.pt by val mAPH/L2 when --val is given), metrics.jsonl (loss parts, lr, frames/s, val metrics, the thread policy,
a --time-budget plan), train.log (the log lines, timestamped, appended on resume), val/ (the last validation; eval
--checkpoint writes eval/<checkpoint>/). --resume continues an interrupted run exactly (model, optimiser, schedule,
RNG, data order) with the options of its run.json: --cache, --val, --max-steps and --time-budget given again must be
the same; --time-limit and --threads may change. Multi-GPU: the same command under torchrun.

Every train.log_every steps a line (step, epoch, loss, lr, frames/s, ETA) goes to train.log and, with the events (plan,
threads, validation), to stderr; on a terminal a progress bar shows the steps instead. --quiet keeps the console
silent (train.log is still written).

Examples:

conquer train --config configs/voxel_detr_tiny.toml --cache data/demo/cache/train --val data/demo/cache/val --name tiny

conquer train --config configs/conquer_tiny.toml --cache data/demo/cache/train --name qc-tau05
--set model.query_contrast.tau=0.5

conquer train --name tiny --resume

conquer train --config configs/conquer_tiny.toml --cache data/demo/cache/train --name qc-ft
--init runs/tiny/checkpoints/last.pt

conquer train --config configs/voxel_detr_tiny.toml --cache data/demo/cache/train --name smoke --max-steps 20

conquer train --config configs/voxel_detr_tiny.toml --cache data/demo/cache/train --name ten --max-steps 540
--time-budget 10

--time-budget sizes the run to the machine: it times the first steps, then plans as many steps as fit (at most
--max-steps / the epochs), with the whole OneCycle schedule and the GT-Aug fade in them; the plan goes to metrics.jsonl
and the checkpoints, and --resume follows it. --time-limit is a hard stop (the schedule is not shortened).

torchrun --nproc-per-node 8 -m conquer_cli train --config configs/voxel_detr_wod.toml --cache cache/train
--val cache/val --name paper
""")


# The command's options (declared here so that its signature reads as one line each).
_RUNS = typer.Option(Path("runs"), "--runs", rich_help_panel=OUTPUT, help="Folder holding the run folders.")
_NAME = typer.Option(..., "--name", rich_help_panel=OUTPUT, help="Run name: outputs go to RUNS/NAME/.")
_CONFIG = typer.Option(None, "--config", rich_help_panel=INPUTS,
                       help="Config TOML (with --resume: the run's own config.toml is used).")
_CACHE = typer.Option(None, "--cache", rich_help_panel=INPUTS,
                      help="Prepared training split, e.g. data/demo/cache/train.")
_VAL = typer.Option(None, "--val", rich_help_panel=INPUTS,
                    help="Prepared validation split: evaluated every epoch, best.pt kept.")
_RESUME = typer.Option(False, "--resume",
                       help="Continue RUNS/NAME from checkpoints/last.pt, with the options of its run.json.")
_MAX_STEPS = typer.Option(None, "--max-steps", min=1,
                          help="Train this many steps instead of the config's epochs.")
_EPOCHS = typer.Option(None, "--epochs", min=1, help="Override train.epochs.")
_BATCH_SIZE = typer.Option(None, "--batch-size", min=1, help="Override train.batch_size (per process).")
_WORKERS = typer.Option(None, "--workers", min=0, help="Override train.workers (loader processes).")
_SEED = typer.Option(None, "--seed", help="Override train.seed.")
_DEVICE = device_option()
_TIME_LIMIT = typer.Option(
    None, "--time-limit", min=0.0,
    help="Stop cleanly after this many minutes (resumable; a hard stop, the schedule is not shortened). "
         "--resume keeps the run's unless given.")
_TIME_BUDGET = typer.Option(
    None, "--time-budget", min=0.0,
    help="Plan the step count to this many minutes of training: the first steps are timed, then the schedule "
         "is fitted to the rest (at most --max-steps / the epochs). Validation time is not counted.")
_THREADS = typer.Option(
    None, "--threads", show_default="auto (with --resume: the run's)",
    help="torch threads: N, or auto (start with the cores this process may use, keep whichever of all / half / "
         "one cores' worth of threads trains fastest, re-tried every few dozen steps; OMP_NUM_THREADS, when set, "
         "fixes the count). A fixed N makes runs and resumes bitwise reproducible.")
_TENSORBOARD = typer.Option(False, "--tensorboard",
                            help="Also write TensorBoard events to RUNS/NAME/tensorboard/.")
_SET = typer.Option(
    [], "--set", help="Override any config value, e.g. --set model.query_contrast.tau=0.5 (repeatable).")
_ALLOW_PARTIAL = typer.Option(False, "--allow-partial",
                              help="Train / validate on splits some of whose shards are not prepared.")
_ALLOW_CHANGE = typer.Option(False, "--allow-config-change",
                             help="With --resume: train on with the --config / --set given where they "
                                  "differ from the run's (recorded); without it a difference is refused.")
_INIT = typer.Option(
    None, "--init", rich_help_panel=INPUTS,
    help="Start from this checkpoint's weights (fine-tuning: a fresh optimiser and schedule; "
         "parameters missing from it, or of another shape, are listed and keep their init).")


def train_command(
    runs: Path = _RUNS,
    name: str = _NAME,
    config: Path = _CONFIG,
    cache: Path = _CACHE,
    val: Path = _VAL,
    resume: bool = _RESUME,
    max_steps: int = _MAX_STEPS,
    epochs: int = _EPOCHS,
    batch_size: int = _BATCH_SIZE,
    workers: int = _WORKERS,
    seed: int = _SEED,
    device: str = _DEVICE,
    time_limit: float = _TIME_LIMIT,
    time_budget: float = _TIME_BUDGET,
    threads: str = _THREADS,
    tensorboard: bool = _TENSORBOARD,
    set_: list[str] = _SET,
    allow_partial: bool = _ALLOW_PARTIAL,
    allow_change: bool = _ALLOW_CHANGE,
    init: Path = _INIT,
) -> None:
    from conquer.train.run_log import close_train_log, enable_info
    from conquer.train.trainer import Trainer

    run_dir = runs / name
    cfg = _run_config(run_dir, config, cache, resume, set_,
                      {"epochs": epochs, "batch_size": batch_size, "workers": workers, "seed": seed}, allow_change)
    _check_start(time_budget, resume, init)
    kept = {"cache": cache, "val": val, "max_steps": max_steps, "tensorboard": tensorboard, "init": init,
            "time_limit_s": None if time_limit is None else time_limit * 60,
            "time_budget_s": None if time_budget is None else time_budget * 60}
    if resume:
        kept, threads = _resumed(run_dir, kept, threads)
    opts = _train_options(run_dir, resume, device, threads or "auto", {**kept, "allow_config_change": allow_change})
    _check_whole(opts, allow_partial)
    rank = int(os.environ.get("RANK", "0"))
    display = _Display(show=rank == 0 and not options.quiet and err_console.is_terminal)
    trainer = Trainer(cfg, opts, on_step=display.on_step)
    console_log = _ConsoleLog(display) if rank == 0 and not options.quiet else None
    if rank == 0:
        info(_start_line(cfg, trainer, opts.time_budget_s, resume, run_dir))
    if console_log is not None:
        enable_info(console_log)
    try:
        result = trainer.run()
    finally:
        display.stop()
        if console_log is not None:
            close_train_log(console_log)
    _report_end(result, rank, run_dir)


def _check_start(time_budget: float | None, resume: bool, init: Path | None) -> None:
    if time_budget is not None and time_budget <= 0:
        raise typer.BadParameter("must be more than 0 minutes", param_hint="--time-budget")
    if resume and init is not None:
        raise typer.BadParameter("a resumed run continues from its own checkpoint; --init starts a new run",
                                 param_hint="--init")


def _resumed(run_dir: Path, kept: dict, threads: str | None) -> tuple[dict, str | None]:
    """A resumed run's options (its run.json's where not given) and threads (its own, unless given)."""
    from conquer.train.resume import ResumeRefused, recorded_threads, resumed_options
    from conquer.train.run_log import read_run_record

    record = read_run_record(run_dir)
    try:
        return resumed_options(run_dir, record, kept), threads or recorded_threads(record or {})
    except ResumeRefused as exc:
        raise typer.BadParameter(str(exc), param_hint=exc.option) from None


def _report_end(result, rank: int, run_dir: Path) -> None:
    """The run's last line; a run stopped by a signal exits 130 / 143 once its checkpoint is saved."""
    if result.stop_signal:
        # Not a failure to report as one: the run stopped where asked, resumable.
        from conquer.train.stop_signals import exit_code

        if rank == 0:
            err_console.print(f"{result.stopped_early}: checkpoint {result.last_checkpoint}; "
                              f"`conquer train --resume --name {run_dir.name} --runs {run_dir.parent}` continues",
                              highlight=False, soft_wrap=True)
        raise typer.Exit(exit_code(result.stop_signal))
    if rank == 0:
        info(f"done: {result.steps} steps; last checkpoint {result.last_checkpoint}"
             + (f"; best {result.best_checkpoint}" if result.best_checkpoint else ""))


def _run_config(run_dir: Path, config: Path | None, cache: Path | None, resume: bool, set_: list[str],
                train_overrides: dict, allow_change: bool = False) -> Config:
    """The config to train with: the run's own config.toml on --resume (another --config / --set
    only with ``allow_change``: :mod:`conquer.train.resume`), else --config with --set and the
    train.* options on top."""
    from conquer.config import load_config, parse_override, replace_train
    from conquer.train.resume import ResumeRefused, resume_config, run_config

    if resume:
        cfg = run_config(run_dir)
        given = None
        if config is not None or set_:
            given = load_config(config or run_dir / "config.toml", dict(parse_override(x) for x in set_))
            # The train.* options left out are the run's, as they are everywhere on --resume.
            given = replace_train(given, **{k: getattr(cfg.train, k) if v is None else v
                                            for k, v in train_overrides.items()})
        try:
            cfg = resume_config(cfg, given, allow_change)
        except ResumeRefused as exc:
            raise typer.BadParameter(str(exc), param_hint=exc.option) from None
        for key, value in train_overrides.items():
            if value is not None and value != getattr(cfg.train, key):
                raise typer.BadParameter(f"a resumed run keeps its config.toml (train.{key} = "
                                         f"{getattr(cfg.train, key)}): leave it out or give the same value",
                                         param_hint="--" + key.replace("_", "-"))
        return cfg
    if config is None:
        raise typer.BadParameter("required (or --resume)", param_hint="--config")
    if cache is None:
        raise typer.BadParameter("required", param_hint="--cache")
    cfg = load_config(config, dict(parse_override(x) for x in set_))
    return replace_train(cfg, **{k: v for k, v in train_overrides.items() if v is not None})


def _train_options(run_dir: Path, resume: bool, device: str, threads: str, kept: dict):
    """The trainer's options from the command line (``--threads``) and the run's ``kept`` ones."""
    from conquer.train.trainer import TrainOptions

    if threads != "auto" and not (threads.isdigit() and int(threads) >= 1):
        raise typer.BadParameter(f"must be a positive integer or auto, got {threads!r}", param_hint="--threads")
    return TrainOptions(run_dir=run_dir, resume=resume, device=device, tune_threads=threads == "auto",
                        threads=None if threads == "auto" else int(threads), **kept)


def _check_whole(opts, allow_partial: bool) -> None:
    """The training and validation splits are whole (every shard prepared), unless allowed."""
    from conquer.data.completeness import require_whole

    for what, split in (("--cache", opts.cache), ("--val", opts.val)):
        if split is not None:
            require_whole(split, allow_partial, what)


def _start_line(cfg: Config, trainer, time_budget_s: float | None, resume: bool, run_dir: Path) -> str:
    from conquer.ops.sparse_backend import BACKEND

    if time_budget_s is None:
        steps = f"{trainer.total_steps} steps"
    elif resume:  # the run's recorded plan (if fixed) is read with the checkpoint
        steps = f"up to {trainer.step_cap} steps, as the run's time-budget plan says"
    else:
        steps = (f"up to {trainer.step_cap} steps, planned to a {time_budget_s / 60:.1f}-minute budget"
                 " after timing the first ones")
    return (f"training {cfg.name}: {steps} ({trainer.spe} per epoch, batch {cfg.train.batch_size}"
            f" x {trainer.world_size} process(es)) on {trainer.device} ({BACKEND.name} {BACKEND.version}) -> {run_dir}")


class _Display:
    """The training progress bar (on a terminal, rank 0 only) and the event lines printed above it."""

    def __init__(self, show: bool):
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.show = show
        self.bar = Progress(TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(),
                            TextColumn("{task.fields[status]}"), TimeElapsedColumn(), TextColumn("ETA"),
                            TimeRemainingColumn(), console=err_console, disable=not show)
        self.task = None

    def on_step(self, s) -> None:
        if self.task is None:
            self.bar.start()
            self.task = self.bar.add_task("train", total=s.total_steps, completed=s.step - 1, status="")
        self.bar.update(self.task, total=s.total_steps, completed=s.step,  # a time budget's plan changes the total
                        status=f"epoch {s.epoch}  loss {s.loss:.3f}  lr {s.lr:.2e}  {s.frames_per_s:.1f} frames/s")

    def on_event(self, msg: str) -> None:
        # Above the bar once it runs; the message is text, not markup.
        (self.bar.console if self.task is not None else console).print(msg, markup=False)

    def stop(self) -> None:
        self.bar.stop()


class _ConsoleLog(logging.Handler):
    """The training log on the console (rank 0, not --quiet): on a terminal the events, above the progress bar
    (which shows the steps); elsewhere (a batch job's stderr) every line as it comes, time-stamped."""

    def __init__(self, display: _Display):
        super().__init__()
        self.display = display

    def emit(self, record: logging.LogRecord) -> None:
        from conquer.train.run_log import STEP_LINE

        try:
            if not self.display.show:  # a batch job's log: each line with its time, as train.log
                stamp = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(record.created))
                sys.stderr.write(f"{stamp} {record.getMessage()}\n")
                sys.stderr.flush()
            elif not getattr(record, STEP_LINE, False):
                self.display.on_event(record.getMessage())
        except Exception:  # noqa: BLE001 - logging's rule: a broken console never stops training
            self.handleError(record)
