"""`conquer train`: train Voxel-DETR (and ConQueR) from a prepared cache."""

from __future__ import annotations

import os
from pathlib import Path

import typer

from conquer.config import Config, load_config, parse_override
from conquer.errors import ConquerError
from conquer_cli.console import device_option, err_console, help_text, info, options

HELP = help_text("""Train a detector on a prepared cache split.

Writes runs/NAME/: config.toml (the resolved config), checkpoints/ (last.pt, step_<N>.pt, best.pt by val mAPH/L2 when
--val is given), metrics.jsonl (loss parts, lr, frames/s, val metrics, the thread policy, a --time-budget plan), eval/
(the last validation). --resume continues an interrupted run exactly (model, optimiser, schedule, RNG, data order).
Multi-GPU: the same command under torchrun.

Examples:

conquer train --config configs/voxel_detr_tiny.toml --cache data/demo/cache/train --val data/demo/cache/val --name tiny

conquer train --config configs/conquer_tiny.toml --cache data/demo/cache/train --name qc-tau05
--set model.contrast.tau=0.5

conquer train --name tiny --resume

conquer train --config configs/voxel_detr_tiny.toml --cache data/demo/cache/train --name smoke --max-steps 20

conquer train --config configs/voxel_detr_tiny.toml --cache data/demo/cache/train --name ten --max-steps 540
--time-budget 10

--time-budget sizes the run to the machine: it times the first steps, then plans as many steps as fit (at most
--max-steps / the epochs), with the whole OneCycle schedule and the GT-Aug fade in them; the plan goes to metrics.jsonl
and the checkpoints, and --resume follows it. --time-limit is a hard stop (the schedule is not shortened).

torchrun --nproc-per-node 8 -m conquer_cli train --config configs/voxel_detr_wod.toml --cache cache/train
--val cache/val --name paper
""")


def train_command(
    name: str = typer.Option(..., "--name", help="Run name: outputs go to RUNS/NAME/."),
    config: Path = typer.Option(None, "--config",
                                help="Config TOML (with --resume: the run's own config.toml is used)."),
    cache: Path = typer.Option(None, "--cache", help="Prepared training split, e.g. data/demo/cache/train."),
    val: Path = typer.Option(None, "--val", help="Prepared validation split: evaluated every epoch, best.pt kept."),
    runs: Path = typer.Option(Path("runs"), "--runs", help="Folder holding the run folders."),
    resume: bool = typer.Option(False, "--resume", help="Continue RUNS/NAME from checkpoints/last.pt."),
    max_steps: int = typer.Option(None, "--max-steps", min=1,
                                  help="Train this many steps instead of the config's epochs."),
    epochs: int = typer.Option(None, "--epochs", min=1, help="Override train.epochs."),
    batch_size: int = typer.Option(None, "--batch-size", min=1, help="Override train.batch_size (per process)."),
    workers: int = typer.Option(None, "--workers", min=0, help="Override train.workers (loader processes)."),
    seed: int = typer.Option(None, "--seed", help="Override train.seed."),
    device: str = device_option(),
    time_limit: float = typer.Option(
        None, "--time-limit", min=0.0,
        help="Stop cleanly after this many minutes (resumable; a hard stop, the schedule is not shortened)."),
    time_budget: float = typer.Option(
        None, "--time-budget", min=0.0,
        help="Plan the step count to this many minutes of training: the first steps are timed, then the schedule "
             "is fitted to the rest (at most --max-steps / the epochs). Validation time is not counted."),
    threads: str = typer.Option(
        "auto", "--threads",
        help="torch threads: N, or auto (start with the cores this process may use, keep whichever of all / half / "
             "one cores' worth of threads trains fastest, re-tried every few dozen steps; OMP_NUM_THREADS, when set, "
             "fixes the count). A fixed N makes runs and resumes bitwise reproducible."),
    tensorboard: bool = typer.Option(False, "--tensorboard",
                                     help="Also write TensorBoard events to RUNS/NAME/tensorboard/."),
    set_: list[str] = typer.Option(
        [], "--set", help="Override any config value, e.g. --set model.contrast.tau=0.5 (repeatable)."),
) -> None:
    from conquer.train.trainer import Trainer

    run_dir = runs / name
    cfg = _run_config(run_dir, config, cache, resume, set_,
                      {"epochs": epochs, "batch_size": batch_size, "workers": workers, "seed": seed})
    opts = _train_options(run_dir, cache, val, resume, max_steps, device, time_limit, time_budget, threads,
                          tensorboard)
    rank = int(os.environ.get("RANK", "0"))
    display = _Display(show=rank == 0 and not options.quiet and err_console.is_terminal, rank=rank)
    trainer = Trainer(cfg, opts, on_step=display.on_step, on_event=display.on_event)
    if rank == 0:
        info(_start_line(cfg, trainer, time_budget, resume, run_dir))
    try:
        result = trainer.run()
    finally:
        display.stop()
    if rank == 0:
        info(f"done: {result.steps} steps; last checkpoint {result.last_checkpoint}"
             + (f"; best {result.best_checkpoint}" if result.best_checkpoint else ""))


def _run_config(run_dir: Path, config: Path | None, cache: Path | None, resume: bool, set_: list[str],
                train_overrides: dict) -> Config:
    """The config to train with: the run's own config.toml on --resume, else --config with
    --set and the train.* options on top."""
    from conquer.train.trainer import replace_train

    if resume and set_:
        raise typer.BadParameter("a resumed run keeps its config.toml: --set cannot change it", param_hint="--set")
    if resume:
        cfg_file = run_dir / "config.toml"
        if not cfg_file.exists():
            raise ConquerError(f"--resume: {run_dir} is not a run folder (no config.toml)")
        if cache is None:
            raise typer.BadParameter("give the training split again when resuming", param_hint="--cache")
        return load_config(cfg_file)
    if config is None:
        raise typer.BadParameter("required (or --resume)", param_hint="--config")
    if cache is None:
        raise typer.BadParameter("required", param_hint="--cache")
    cfg = load_config(config, dict(parse_override(x) for x in set_))
    return replace_train(cfg, **{k: v for k, v in train_overrides.items() if v is not None})


def _train_options(run_dir: Path, cache: Path, val: Path | None, resume: bool, max_steps: int | None, device: str,
                   time_limit: float | None, time_budget: float | None, threads: str, tensorboard: bool):
    """The trainer's options from the command line (minutes -> seconds, ``--threads``)."""
    from conquer.train.trainer import TrainOptions

    if time_budget is not None and time_budget <= 0:
        raise typer.BadParameter("must be more than 0 minutes", param_hint="--time-budget")
    if threads != "auto" and not (threads.isdigit() and int(threads) >= 1):
        raise typer.BadParameter(f"must be a positive integer or auto, got {threads!r}", param_hint="--threads")
    return TrainOptions(cache=cache, val=val, run_dir=run_dir, max_steps=max_steps, resume=resume, device=device,
                        time_limit_s=None if time_limit is None else time_limit * 60, tensorboard=tensorboard,
                        time_budget_s=None if time_budget is None else time_budget * 60,
                        threads=None if threads == "auto" else int(threads), tune_threads=threads == "auto")


def _start_line(cfg: Config, trainer, time_budget: float | None, resume: bool, run_dir: Path) -> str:
    if time_budget is None:
        steps = f"{trainer.total_steps} steps"
    elif resume:  # the run's recorded plan (if fixed) is read with the checkpoint
        steps = f"up to {trainer.step_cap} steps, as the run's time-budget plan says"
    else:
        steps = (f"up to {trainer.step_cap} steps, planned to a {time_budget:.1f}-minute budget"
                 " after timing the first ones")
    return (f"training {cfg.name}: {steps} ({trainer.spe} per epoch, batch {cfg.train.batch_size}"
            f" x {trainer.world_size} process(es)) on {trainer.device} -> {run_dir}")


class _Display:
    """The training progress bar (on a terminal, rank 0 only) and the trainer's event lines."""

    def __init__(self, show: bool, rank: int):
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.rank = rank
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
        if self.rank == 0:
            (self.bar.console.print if self.task is not None else info)(msg)

    def stop(self) -> None:
        self.bar.stop()
