"""What a resume may change, in one place: ``conquer train --resume`` and :class:`Trainer` from
Python refuse the same things.

A resumed run continues as it was trained: with its own config.toml (another config only with
``allow_change``, the changes recorded), its own training and validation splits, step cap and
time budget (its run.json); ``--time-limit`` and ``--threads`` may change.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from conquer.config import Config, load_config
from conquer.errors import ConquerError
from conquer.train.options import TrainOptions
from conquer.train.run_log import RUN_RECORD, read_run_record

#: What a resume reads from the run's run.json when left out; given, it must be the run's value
#: (the data and the schedule depend on it), with the option that sets it.
KEPT = {"cache": "--cache", "val": "--val", "max_steps": "--max-steps", "time_budget_s": "--time-budget"}


class ResumeRefused(ConquerError):
    """A resume that would not continue the run as it was trained; ``option`` names what sets it."""

    def __init__(self, message: str, option: str):
        super().__init__(message)
        self.option = option


def run_config_file(path: Path) -> Config:
    """A run's own config.toml: conquer train writes every section, so one that lacks any is
    damaged (an empty or cut file still parses as TOML, with defaults for the rest)."""
    from conquer.config.loading import config_file_keys

    keys = config_file_keys(path)
    missing = [f.name for f in dataclasses.fields(Config) if f.name not in keys]
    if missing:
        raise ConquerError(f"{path} is damaged: it lacks {', '.join(missing)} (conquer train writes every section); "
                           "restore it (every checkpoint of the run holds its config) or start a new run")
    return load_config(path)


def run_config(run_dir: Path) -> Config:
    """The config a run was trained with (its config.toml)."""
    cfg_file = run_dir / "config.toml"
    if not cfg_file.exists():
        raise ConquerError(f"--resume: {run_dir} is not a run folder (no config.toml)")
    return run_config_file(cfg_file)


def resume_config(run_cfg: Config, given: Config | None, allow_change: bool) -> Config:
    """The config to resume with: the run's where ``given`` (a --config / --set) says the same;
    where they differ, refused naming the keys, or (``allow_change``) the given one, its changes
    recorded for the run (``config_change`` in metrics.jsonl, the log)."""
    from conquer.config.changes import config_changes, describe_changes

    if given is None:
        return run_cfg
    changes = config_changes(run_cfg, given)
    if changes and not allow_change:
        raise ResumeRefused(
            f"the run's config.toml differs from the one given in {len(changes)} key(s): "
            f"{describe_changes(changes)}; leave --config / --set out to resume as trained, or pass "
            "--allow-config-change (recorded in the run's metrics.jsonl)", "--config / --set")
    return given if changes else run_cfg


def resumed_options(run_dir: Path, record: dict | None, given: dict) -> dict:
    """The options of a resumed run: the ones recorded in its run.json (``record``), checked
    against those ``given`` (None: left out)."""
    if record is None:  # started by an older conquer: what it was given is not known
        if given["cache"] is None:
            raise ResumeRefused(f"give the training split again ({run_dir} has no {RUN_RECORD})", "--cache")
        return given
    kept = dict(given)
    for key, opt in KEPT.items():
        was, now = record.get(key), given[key]
        if key in ("cache", "val"):
            was = None if was is None else Path(was)
            now = None if now is None else Path(now).resolve()
        if now is not None and now != was:
            shown = "" if was is None else f" {was / 60:g}" if key == "time_budget_s" else f" {was}"
            raise ResumeRefused(f"{run_dir} was started {'without' if was is None else 'with'} {opt}{shown}: "
                                "leave it out when resuming, or give the same value", opt)
        kept[key] = was
    if given["time_limit_s"] is None:
        kept["time_limit_s"] = record.get("time_limit_s")
    kept["tensorboard"] = given["tensorboard"] or bool(record.get("tensorboard"))
    return kept


def recorded_threads(record: dict) -> str:
    """The --threads a run was started with (its run.json ``record``): a fixed count keeps a resume
    bitwise reproducible."""
    return "auto" if record.get("tune_threads", True) or record.get("threads") is None else str(record["threads"])


def check_resume(cfg: Config, opts: TrainOptions) -> None:
    """Refuse a resume of ``opts.run_dir`` with another config (unless ``opts.allow_config_change``)
    or other recorded options than the run's: what ``conquer train --resume`` refuses."""
    resume_config(run_config(opts.run_dir), cfg, opts.allow_config_change)
    record = read_run_record(opts.run_dir)
    if record is not None:
        given = {k: getattr(opts, k) for k in KEPT} | {"time_limit_s": opts.time_limit_s,
                                                      "tensorboard": opts.tensorboard}
        resumed_options(opts.run_dir, record, given)
