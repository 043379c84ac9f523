"""The logging half of :class:`~conquer.train.trainer.Trainer` (a mixin): every ``log_every``
steps the step's losses and direction statistics to metrics.jsonl, TensorBoard and the log
line, with the ETA at this process's training pace."""

from __future__ import annotations

from pathlib import Path

from conquer.losses.criterion import LossResult
from conquer.train.direction_log import DirectionWindow
from conquer.train.options import StepInfo
from conquer.train.run_log import append_jsonl, log_line, step_line


class StepLogging:
    """Reads the trainer's ``step``, ``total_steps``, ``rank``, ``cfg``, ``direction_window``, ``tb``,
    ``clock`` and its timing (``_step0``, ``_t_run``, ``_val_s``)."""

    def _log_step(self, info: StepInfo, result: LossResult, metrics_file: Path) -> bool:
        """Every ``log_every`` steps and at the last: the step to metrics.jsonl, TensorBoard and the log
        (rank 0); whether it was logged."""
        self.direction_window.add(result.stats)
        if self.step % self.cfg.train.log_every and self.step != self.total_steps:
            return False
        losses, direction = {k: float(v) for k, v in result.terms.items()}, self.direction_window.take()
        info.parts = {**losses, **direction}
        if self.rank == 0:
            append_jsonl(metrics_file, {"step": self.step, "epoch": info.epoch, "loss": info.loss, "lr": info.lr,
                                        "frames_per_s": info.frames_per_s, **info.parts})
            self._tb_scalars({"loss": info.loss, "lr": info.lr, "frames_per_s": info.frames_per_s,
                              **{f"loss/{k}": v for k, v in losses.items()}, **direction})
            line = step_line(info, self._eta_s())
            log_line(f"{line}  {DirectionWindow.describe(direction)}".rstrip(), step=True)
        return True

    def _eta_s(self) -> float | None:
        """Seconds to the planned end at this process's training pace so far (validation excluded)."""
        done = self.step - self._step0
        if done <= 0 or self._t_run is None:
            return None
        return (self.clock() - self._t_run - self._val_s) / done * (self.total_steps - self.step)

    def _tb_scalars(self, values: dict[str, float]) -> None:
        if self.tb is not None:
            self.tb.scalars(values, self.step)
