"""How long a run has trained: the clock the step timing, the time budget, the time limit and the
ETA read (tests swap in a fake ``now``)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass


@dataclass
class TrainingClock:
    """Training seconds: this process's since :meth:`start`, validation excluded, plus ``before_s``
    (the runs this one resumes)."""

    now: Callable[[], float] = time.perf_counter
    before_s: float = 0.0
    started: float | None = None  # now() when this process started training
    validation_s: float = 0.0  # seconds of validation since then (not training time)
    start_step: int = 0  # the step this process started at (the ETA's pace is this process's)

    def start(self, step: int) -> None:
        self.started, self.validation_s, self.start_step = self.now(), 0.0, step

    def exclude(self, seconds: float) -> None:
        """Seconds spent on something other than training (validation)."""
        self.validation_s += seconds

    def train_time(self) -> float:
        """Training seconds so far (resumed parts included, validation excluded)."""
        if self.started is None:
            return self.before_s
        return self.before_s + (self.now() - self.started) - self.validation_s

    def eta_s(self, step: int, total_steps: int) -> float | None:
        """Seconds to ``total_steps`` at this process's training pace so far (None before a step)."""
        done = step - self.start_step
        if done <= 0 or self.started is None:
            return None
        return (self.now() - self.started - self.validation_s) / done * (total_steps - step)
