"""A run's logs: ``metrics.jsonl`` (one JSON object per line), ``train.log`` (the lines of logger
``conquer.train``), ``run.json`` (its options) and, optionally, TensorBoard."""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from conquer.errors import ConquerError
from conquer.files import write_json_atomic, write_text_atomic
from conquer.train.options import StepInfo, TrainOptions, options_record

#: The logger of training: the step lines and the trainer's events.
LOGGER = "conquer.train"
TRAIN_LOG = "train.log"
RUN_RECORD = "run.json"
#: Set (true) on the records of the step lines: a console with a progress bar leaves them out.
STEP_LINE = "conquer_step_line"


def log_line(message: str, step: bool = False) -> None:
    """One line of the training log; ``step``: a step's line (a progress bar shows those instead)."""
    logging.getLogger(LOGGER).info(message, extra={STEP_LINE: step})


@contextmanager
def train_log(run_dir: Path) -> Iterator[logging.Handler]:
    """Within the block, logger ``conquer.train``'s lines are appended, timestamped, to ``run_dir/train.log``."""
    run_dir.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(run_dir / TRAIN_LOG, mode="a", encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(message)s", "%Y-%m-%d %H:%M:%S"))
    enable_info(handler)
    try:
        yield handler
    finally:
        close_train_log(handler)


def enable_info(handler: logging.Handler) -> None:
    """Attach ``handler`` to logger ``conquer.train``, which logs from INFO up (the default, WARNING, would drop
    every line)."""
    logger = logging.getLogger(LOGGER)
    if logger.getEffectiveLevel() > logging.INFO:
        logger.setLevel(logging.INFO)
    logger.addHandler(handler)


def close_train_log(handler: logging.Handler) -> None:
    logging.getLogger(LOGGER).removeHandler(handler)
    handler.close()


def _clock(seconds: float) -> str:
    m, s = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{s:02d}"


def step_line(info: StepInfo, eta_s: float | None) -> str:
    """The log line of one step, e.g. ``step 20/540  epoch 0  loss 3.1416  lr 1.00e-04  12.3 frames/s  ETA 0:41:07``."""
    eta = "--" if eta_s is None else _clock(eta_s)
    return (f"step {info.step}/{info.total_steps}  epoch {info.epoch}  loss {info.loss:.4f}  lr {info.lr:.2e}  "
            f"{info.frames_per_s:.1f} frames/s  ETA {eta}")


def write_run_record(run_dir: Path, opts: TrainOptions) -> None:
    """Record the run's options in ``run_dir/run.json`` (what ``--resume`` reads)."""
    write_json_atomic(run_dir / RUN_RECORD, options_record(opts))


def read_run_record(run_dir: Path) -> dict | None:
    """The options a run recorded (``run.json``), None for a run without one (started by an older conquer)."""
    path = run_dir / RUN_RECORD
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:  # ValueError: bad JSON or bytes that are not UTF-8
        raise ConquerError(f"{path} is unreadable ({exc.__class__.__name__})") from None


def append_jsonl(path: Path, record: dict) -> None:
    """Append one record as a line of JSON."""
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def truncate_jsonl(path: Path, step: int) -> None:
    """Drop the records logged after ``step`` (a resume redoes them)."""
    if not path.exists():
        return
    kept = [line for line in path.read_text(errors="replace").splitlines() if _step_of(line) is not None
            and _step_of(line) <= step]
    write_text_atomic(path, "".join(line + "\n" for line in kept))


def _step_of(line: str) -> int | None:
    """A log line's step; None for a line that is not a record (a line torn by a kill, damage)."""
    try:
        record = json.loads(line)
    except ValueError:
        return None
    return int(record.get("step", 0)) if isinstance(record, dict) else None


class TensorBoardLog:
    """Scalars to ``log_dir`` as TensorBoard events, the writer opened on the first scalar."""

    def __init__(self, log_dir: Path):
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            raise ConquerError("--tensorboard needs the tensorboard package: pip install tensorboard "
                               "(or pip install -e '.[tensorboard]')") from None
        self._writer_class = SummaryWriter
        self.log_dir = log_dir
        self._writer = None

    def scalars(self, values: dict[str, float], step: int) -> None:
        if self._writer is None:
            # purge_step: a resumed run replaces the events logged after its checkpoint.
            self._writer = self._writer_class(log_dir=str(self.log_dir), purge_step=step)
        for k, v in values.items():
            self._writer.add_scalar(k, v, step)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()


def record_config_change(run_dir: Path, cfg, step: int) -> str:
    """On resume: where ``cfg`` differs from the run's ``config.toml`` (``--allow-config-change``),
    the new config replaces it and the change is appended to ``metrics.jsonl``
    (``{"step", "config_change": {key: [old, new]}}``); returns "" or the change for the log."""
    from conquer.config import config_to_toml, load_config
    from conquer.config.changes import config_changes, describe_changes

    changes = config_changes(load_config(run_dir / "config.toml"), cfg)
    if not changes:
        return ""
    write_text_atomic(run_dir / "config.toml", config_to_toml(cfg))
    append_jsonl(run_dir / "metrics.jsonl", {"step": step, "config_change": {k: list(v) for k, v in changes.items()}})
    return f", with a changed config ({describe_changes(changes)})"
