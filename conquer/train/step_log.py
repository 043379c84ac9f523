"""The training log's step records: every ``log_every`` steps the step's losses and direction
statistics to metrics.jsonl, TensorBoard and the log line, with the ETA at this process's
training pace. The logging window (the direction sums and the frames since the last logged
step) is this object's own."""

from __future__ import annotations

from pathlib import Path

from conquer.losses.criterion import LossResult
from conquer.train.direction_log import DirectionWindow
from conquer.train.options import StepInfo
from conquer.train.run_log import TensorBoardLog, append_jsonl, log_line, step_line
from conquer.train.training_clock import TrainingClock


class StepLogger:
    """Rank 0 writes; every rank keeps the window (the direction sums are added up on every rank)."""

    def __init__(self, log_every: int, rank: int, clock: TrainingClock, tb: TensorBoardLog | None = None):
        self.log_every, self.rank, self.clock, self.tb = log_every, rank, clock, tb
        self.direction = DirectionWindow()
        self.window_t, self.window_frames = clock.now(), 0

    def restart_window(self) -> None:
        """Frames/s from now on (after a pause that is not training: validation)."""
        self.window_t, self.window_frames = self.clock.now(), 0

    def frames_per_s(self, frames: int, now: float) -> float:
        """Frames/s over the window at clock time ``now``, ``frames`` (this step's, all ranks) added."""
        self.window_frames += frames
        return self.window_frames / max(now - self.window_t, 1e-9)

    def log(self, info: StepInfo, result: LossResult, metrics_file: Path, now: float) -> bool:
        """Every ``log_every`` steps and at the last: the step to metrics.jsonl, TensorBoard and the
        log (rank 0), and a new window from clock time ``now``; whether it was logged."""
        self.direction.add(result.stats)
        if info.step % self.log_every and info.step != info.total_steps:
            return False
        losses, direction = {k: float(v) for k, v in result.terms.items()}, self.direction.take()
        info.parts = {**losses, **direction}
        if self.rank == 0:
            append_jsonl(metrics_file, {"step": info.step, "epoch": info.epoch, "loss": info.loss, "lr": info.lr,
                                        "frames_per_s": info.frames_per_s, **info.parts})
            self.scalars({"loss": info.loss, "lr": info.lr, "frames_per_s": info.frames_per_s,
                          **{f"loss/{k}": v for k, v in losses.items()}, **direction}, info.step)
            line = step_line(info, self.clock.eta_s(info.step, info.total_steps))
            log_line(f"{line}  {DirectionWindow.describe(direction)}".rstrip(), step=True)
        self.window_t, self.window_frames = now, 0
        return True

    def scalars(self, values: dict[str, float], step: int) -> None:
        """To TensorBoard, where it is on."""
        if self.tb is not None:
            self.tb.scalars(values, step)
