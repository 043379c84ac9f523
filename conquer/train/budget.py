"""The time budget of a training run: time the first steps, then plan the step count that fits.

The run starts on the step cap's schedule (``max_steps`` or ``epochs``), times
``plan_timed_steps`` steps after ``plan_warmup_steps`` warm-up steps (wall time per step,
data loading and checkpoints included, validation excluded), then fixes ``total_steps`` to
what fits the rest of the budget (at most the cap), rebuilds the OneCycle schedule for it
and moves the GT-Aug fade with it (a new :class:`~conquer.train.run_span.RunSpan`, which the
batch sampler reads).

A machine's pace drifts (another process, thermal limits, the thread tuner's retries), so
the plan is checked at a quarter, half and three quarters of its steps: the pace since the
last check gives the steps that still fit, and a total that moved by more than
``REPLAN_TOLERANCE`` is re-planned. A re-plan stretches the rest of the schedule rather
than restarting it: the learning rate goes on from where it was along the same OneCycle
shape, over the new number of steps. The plan (with its re-plans) is kept in the
checkpoint, so a resumed run follows it instead of timing again.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

from conquer.train.distributed import rank0_values
from conquer.train.optim import rebuild_scheduler, stretch_scheduler
from conquer.train.run_log import append_jsonl
from conquer.train.run_span import RunSpan
from conquer.train.stop_signals import signal_name

#: Where the plan is checked again, as fractions of its steps after the first plan.
REPLAN_AT = (0.25, 0.5, 0.75)
#: A check re-plans when the steps that fit differ from the plan by more than this fraction.
REPLAN_TOLERANCE = 0.02


class TimeBudget:
    """The budget half of :class:`~conquer.train.trainer.Trainer` (a mixin: it reads and sets the
    trainer's ``step``, ``step_cap``, ``total_steps``, ``spe``, ``scheduler``, ``plan``, ``budget_s``,
    ``clock``, ``opts`` and ``cfg``; the run's length is the value :attr:`span`)."""

    budget_s: float | None
    plan: dict | None
    clock: Callable[[], float]
    _train_time_before: float
    _t_run: float | None
    _val_s: float

    def train_time(self) -> float:
        """Training seconds so far (resumed parts included, validation excluded)."""
        if self._t_run is None:
            return self._train_time_before
        return self._train_time_before + (self.clock() - self._t_run) - self._val_s

    @property
    def span(self) -> RunSpan:
        """The run's length as planned now (the schedule's steps and the GT-Aug fade)."""
        return RunSpan(self.total_steps, self.spe, self.cfg.train.augment.gt_aug_fade_epochs)

    def fix_plan(self, step_time_s: float | None, timed_steps: int) -> dict:
        """Fix ``total_steps`` for the budget from the measured step time (None: not timed,
        the cap is kept); rebuilds the schedule and the fade. Returns the plan."""
        elapsed = self.train_time()
        if step_time_s is None:
            total = self.step_cap
        else:
            step_time_s, elapsed = rank0_values([step_time_s, elapsed], self.device)
            remaining = max(self.budget_s - elapsed, 0.0)
            fits = math.floor(remaining / step_time_s) if step_time_s > 0 else self.step_cap
            total = max(min(self.step_cap, self.step + fits), self.step + 1)
        self.plan = {"budget_s": self.budget_s, "step_time_s": step_time_s, "timed_steps": timed_steps,
                     "total_steps": int(total), "planned_at_step": self.step, "step_cap": self.step_cap,
                     "elapsed_s": elapsed}
        if step_time_s is not None:
            span = int(total) - self.step
            self.plan["checks"] = sorted(c for c in {self.step + math.ceil(f * span) for f in REPLAN_AT}
                                         if self.step < c < total)
            self.plan["replans"] = []
        if total != self.total_steps:
            self.total_steps = int(total)
            self.scheduler = rebuild_scheduler(self.optimizer, self.cfg.train.optim, self.total_steps, self.step)
        return self.plan

    def check_plan(self) -> dict | None:
        """At one of the plan's checks: the pace since the last plan or check, and a re-plan
        when what fits moved by more than ``REPLAN_TOLERANCE``; returns the re-plan (None: kept)."""
        p = self.plan
        if self.step not in p.get("checks", []) or self.step >= self.total_steps:
            return None
        last = p["replans"][-1] if p["replans"] else {"step": p["planned_at_step"], "elapsed_s": p["elapsed_s"]}
        elapsed = self.train_time()
        pace = (elapsed - last["elapsed_s"]) / max(self.step - last["step"], 1)
        pace, elapsed = rank0_values([pace, elapsed], self.device)
        fits = math.floor(max(self.budget_s - elapsed, 0.0) / pace) if pace > 0 else self.step_cap
        total = max(min(self.step_cap, self.step + fits), self.step + 1)
        record = {"step": self.step, "step_time_s": pace, "elapsed_s": elapsed, "total_steps": self.total_steps}
        if abs(total - self.total_steps) > REPLAN_TOLERANCE * self.total_steps:
            self.scheduler = stretch_scheduler(self.optimizer, self.cfg.train.optim, self.scheduler, self.step,
                                               self.total_steps, total)
            record["total_steps"] = self.total_steps = p["total_steps"] = int(total)
        p["replans"].append(record)
        return record

    def _plan_message(self) -> str:
        p = self.plan
        budget = f"{p['budget_s'] / 60:.1f}-minute budget"
        if p["step_time_s"] is None:
            return (f"planned {p['total_steps']} of {p['step_cap']} steps: too few steps to time "
                    f"({self.opts.plan_warmup_steps} warm-up + {self.opts.plan_timed_steps}) against the {budget}")
        head = f"planned {p['total_steps']} of {p['step_cap']} steps: {p['step_time_s']:.2f} s/step"
        if p["total_steps"] < p["step_cap"]:
            return f"{head} fits a {budget}"
        need = p["elapsed_s"] + (p["step_cap"] - p["planned_at_step"]) * p["step_time_s"]
        return f"{head}, the step cap needs ~{need / 60:.1f} minutes of the {budget}"

    def _start_budget_timing(self, metrics_file: Path) -> None:
        """Set up the budget's timing for this process (a resume warms up again); a run too
        short to time keeps the cap."""
        self._plan_warmup = self.opts.plan_warmup_steps
        if self.tuner is not None:  # time the steps after the tuner's first choice
            self._plan_warmup = max(self._plan_warmup, self.tuner.settle_steps)
        self._plan_first_step, self._timing_t0 = self.step, None
        if self.budget_s is None or self.plan is not None:
            return
        if self.step_cap - self.step <= self._plan_warmup + self.opts.plan_timed_steps:
            self._record_plan(metrics_file, self.fix_plan(None, 0))
        elif self._plan_warmup == 0:
            self._timing_t0 = self.train_time()

    def _budget_after_step(self, metrics_file: Path, epoch: int) -> bool:
        """Time the budget's steps and fix the plan after the last one, or check a fixed plan;
        True when the loader must restart (its workers hold the fade of the old plan for
        the rest of ``epoch``)."""
        if self.plan is not None:
            old = self.span
            record = self.check_plan()
            if record is None:
                return False
            if self.rank == 0:
                append_jsonl(metrics_file, {"step": self.step, "replan": record})
            self.on_event(f"plan checked at step {self.step}: {record['step_time_s']:.2f} s/step, "
                          f"{record['total_steps']} steps fit the budget")
            return self._fade_changed(old, epoch)
        timed = self.opts.plan_timed_steps
        n = self.step - self._plan_first_step
        if n == self._plan_warmup:
            self._timing_t0 = self.train_time()
            return False
        if n != self._plan_warmup + timed or self._timing_t0 is None:
            return False
        old = self.span
        self._record_plan(metrics_file, self.fix_plan((self.train_time() - self._timing_t0) / timed, timed))
        return self._fade_changed(old, epoch)

    def _fade_changed(self, old: RunSpan, epoch: int) -> bool:
        """Whether the rest of ``epoch`` fades otherwise than under the ``old`` span: the loader's
        workers must then restart (the batches they prefetched carry the old span's marks)."""
        next_epoch, next_start = divmod(self.step, self.spe)
        return next_epoch == epoch and self.cfg.train.workers > 0 and (
            old.gt_aug_steps(epoch, next_start) != self.span.gt_aug_steps(epoch, next_start))

    def _record_plan(self, metrics_file: Path, plan: dict) -> None:
        if self.rank == 0:
            append_jsonl(metrics_file, {"step": self.step, "plan": plan})
        self.on_event(self._plan_message())

    def _stop_reason(self, sig: int | None) -> str:
        """Why the run stops before its planned end: a stop signal, or the time limit."""
        where = f"at step {self.step} of {self.total_steps}"
        if sig:
            return f"stopped by {signal_name(sig)} {where}"
        if self.budget_s is None:
            return f"time limit reached {where}"
        return f"time limit reached {where}" + (": the budget's plan was not met" if self.plan
                                                else ", before the budget's plan was fixed")
