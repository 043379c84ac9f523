"""What a training run is asked (:class:`TrainOptions`, beside the config), what it reports
after every step (:class:`StepInfo`) and what it returns (:class:`TrainResult`)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path

from conquer.errors import ConquerError

#: Steps a time budget skips before timing (the first ones pay for allocations, loader
#: start-up and one-off kernel choices).
PLAN_WARMUP_STEPS = 2
#: Steps a time budget times, after the warm-up, to plan the rest of the run.
PLAN_TIMED_STEPS = 6


class TrainingError(ConquerError):
    """Training cannot go on (non-finite loss, incompatible resume, ...)."""


@dataclass
class TrainOptions:
    """What a ``conquer train`` call adds to the config."""

    cache: Path
    run_dir: Path
    val: Path | None = None
    max_steps: int | None = None
    resume: bool = False
    device: str = "auto"
    #: Stop cleanly (checkpoint written) after this many seconds of training.
    time_limit_s: float | None = None
    #: Size the run to this many seconds of training (validation excluded): the step count
    #: is planned from the timed first steps (see the module docstring), at most the cap.
    time_budget_s: float | None = None
    #: Warm-up and timed steps of the budget's timing.
    plan_warmup_steps: int = PLAN_WARMUP_STEPS
    plan_timed_steps: int = PLAN_TIMED_STEPS
    #: torch intra-op threads (None: :func:`choose_thread_policy`'s choice, or OMP_NUM_THREADS when set).
    threads: int | None = None
    #: Tune the count while training (:class:`ThreadTuner`; ``--threads auto``); not with ``threads``.
    tune_threads: bool = False
    #: Also write TensorBoard event files to ``run_dir/tensorboard/`` (needs the tensorboard package).
    tensorboard: bool = False
    #: Start a new run from this checkpoint's weights (fine-tuning; a fresh optimiser and schedule).
    init: Path | None = None
    #: With ``resume``: train on with a config that differs from the run's config.toml (the
    #: changes recorded); without it a difference is refused (:mod:`conquer.train.resume`).
    allow_config_change: bool = False


def options_record(opts: TrainOptions) -> dict:
    """What a run records of its options (``run.json``) for ``--resume``: every option but the run folder,
    ``resume`` and ``allow_config_change`` (a call's, not the run's), the split folders as absolute paths (a
    resume may start in another folder)."""
    record = {}
    for f in fields(opts):
        value = getattr(opts, f.name)
        if f.name in ("cache", "val", "init") and value is not None:
            value = str(Path(value).resolve())
        if f.name not in ("run_dir", "resume", "allow_config_change"):
            record[f.name] = value
    return record


@dataclass
class StepInfo:
    """What the progress display gets after every step."""

    step: int
    total_steps: int
    epoch: int
    loss: float
    lr: float
    frames_per_s: float
    parts: dict[str, float] = field(default_factory=dict)


@dataclass
class TrainResult:
    run_dir: Path
    steps: int
    last_checkpoint: Path | None
    best_checkpoint: Path | None
    val_history: list[dict] = field(default_factory=list)
    stopped_early: str | None = None
    #: The time budget's plan (None without a budget, or when the run stopped before it was fixed).
    plan: dict | None = None
    #: With a budget: whether the run reached the planned step count (None without one).
    plan_met: bool | None = None
    #: Training seconds so far, resumed parts included, validation excluded.
    train_time_s: float = 0.0
    #: The thread policy this process trained with (:meth:`ThreadPolicy.to_dict`).
    threads: dict | None = None
    #: The signal (SIGINT / SIGTERM) that stopped the run after a step, its checkpoint saved.
    stop_signal: int | None = None
