"""The time budget of a training run: time the first steps, then plan the step count that fits.

The run starts on the step cap's schedule (``max_steps`` or ``epochs``), times
``plan_timed_steps`` steps after ``plan_warmup_steps`` warm-up steps (wall time per step,
data loading and checkpoints included, validation excluded), then fixes ``total_steps`` to
what fits the rest of the budget (at most the cap); the trainer rebuilds the OneCycle schedule
for it and moves the GT-Aug fade with it (a new :class:`~conquer.train.run_span.RunSpan`, which
the batch sampler reads).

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

from conquer.errors import ConquerError
from conquer.train.distributed import rank0_values
from conquer.train.options import TrainingError
from conquer.train.run_span import RunSpan
from conquer.train.stop_signals import signal_name

#: Where the plan is checked again, as fractions of its steps after the first plan.
REPLAN_AT = (0.25, 0.5, 0.75)
#: A check re-plans when the steps that fit differ from the plan by more than this fraction.
REPLAN_TOLERANCE = 0.02


class TimeBudget:
    """A run's time budget: the plan (None until fixed), and the timing of the steps that fix it.

    It reads the step, the training time and the planned total it is given, and returns what
    changed (a plan, a re-plan); the trainer applies it (the schedule, the run's span, the log).
    """

    def __init__(self, budget_s: float, step_cap: int, warmup_steps: int, timed_steps: int, device):
        if budget_s <= 0 or timed_steps < 1 or warmup_steps < 0:
            raise ConquerError("a time budget needs a positive budget, at least one timed step and no negative warm-up")
        self.budget_s, self.step_cap, self.device = budget_s, step_cap, device
        self.warmup_steps, self.timed_steps = warmup_steps, timed_steps
        self.plan: dict | None = None
        self._warmup = warmup_steps  # this process's: at least the thread tuner's settling steps
        self._first_step = 0
        self._timing_t0: float | None = None

    def start(self, step: int, train_time: float, settle_steps: int = 0) -> dict | None:
        """Set up this process's timing (a resume warms up again; ``settle_steps``: the thread
        tuner's, timed after); a run too short to time gets the cap as its plan, returned."""
        self._warmup = max(self.warmup_steps, settle_steps)
        self._first_step, self._timing_t0 = step, None
        if self.plan is not None:
            return None
        if self.step_cap - step <= self._warmup + self.timed_steps:
            return self.fix_plan(step, train_time, None, 0)
        if self._warmup == 0:
            self._timing_t0 = train_time
        return None

    def after_step(self, step: int, train_time: float, total_steps: int) -> tuple[str, dict] | None:
        """After a step: ``("plan", plan)`` when the timed steps fix it, ``("replan", record)`` at a
        check of a fixed plan, None otherwise; ``record["total_steps"]`` is the total from now on."""
        if self.plan is not None:
            record = self.check_plan(step, train_time, total_steps)
            return None if record is None else ("replan", record)
        n = step - self._first_step
        if n == self._warmup:
            self._timing_t0 = train_time
            return None
        if n != self._warmup + self.timed_steps or self._timing_t0 is None:
            return None
        return "plan", self.fix_plan(step, train_time, (train_time - self._timing_t0) / self.timed_steps,
                                     self.timed_steps)

    def fix_plan(self, step: int, elapsed: float, step_time_s: float | None, timed_steps: int) -> dict:
        """The plan for the budget from the measured step time (None: not timed, the cap is kept)."""
        if step_time_s is None:
            total = self.step_cap
        else:
            step_time_s, elapsed = rank0_values([step_time_s, elapsed], self.device)
            remaining = max(self.budget_s - elapsed, 0.0)
            fits = math.floor(remaining / step_time_s) if step_time_s > 0 else self.step_cap
            total = max(min(self.step_cap, step + fits), step + 1)
        self.plan = {"budget_s": self.budget_s, "step_time_s": step_time_s, "timed_steps": timed_steps,
                     "total_steps": int(total), "planned_at_step": step, "step_cap": self.step_cap,
                     "elapsed_s": elapsed}
        if step_time_s is not None:
            span = int(total) - step
            self.plan["checks"] = sorted(c for c in {step + math.ceil(f * span) for f in REPLAN_AT}
                                         if step < c < total)
            self.plan["replans"] = []
        return self.plan

    def check_plan(self, step: int, elapsed: float, total_steps: int) -> dict | None:
        """At one of the plan's checks: the pace since the last plan or check, and a re-plan
        when what fits moved by more than ``REPLAN_TOLERANCE``; the check's record (None: no check)."""
        p = self.plan
        if step not in p.get("checks", []) or step >= total_steps:
            return None
        last = p["replans"][-1] if p["replans"] else {"step": p["planned_at_step"], "elapsed_s": p["elapsed_s"]}
        pace = (elapsed - last["elapsed_s"]) / max(step - last["step"], 1)
        pace, elapsed = rank0_values([pace, elapsed], self.device)
        fits = math.floor(max(self.budget_s - elapsed, 0.0) / pace) if pace > 0 else self.step_cap
        total = max(min(self.step_cap, step + fits), step + 1)
        record = {"step": step, "step_time_s": pace, "elapsed_s": elapsed, "total_steps": total_steps}
        if abs(total - total_steps) > REPLAN_TOLERANCE * total_steps:
            record["total_steps"] = p["total_steps"] = int(total)
        p["replans"].append(record)
        return record

    def plan_message(self) -> str:
        """The log line of the plan."""
        p = self.plan
        budget = f"{p['budget_s'] / 60:.1f}-minute budget"
        if p["step_time_s"] is None:
            return (f"planned {p['total_steps']} of {p['step_cap']} steps: too few steps to time "
                    f"({self.warmup_steps} warm-up + {self.timed_steps}) against the {budget}")
        head = f"planned {p['total_steps']} of {p['step_cap']} steps: {p['step_time_s']:.2f} s/step"
        if p["total_steps"] < p["step_cap"]:
            return f"{head} fits a {budget}"
        need = p["elapsed_s"] + (p["step_cap"] - p["planned_at_step"]) * p["step_time_s"]
        return f"{head}, the step cap needs ~{need / 60:.1f} minutes of the {budget}"


def fade_changed(old: RunSpan, new: RunSpan, step: int, epoch: int, workers: int) -> bool:
    """Whether the rest of ``epoch`` fades otherwise under the ``new`` span than under the ``old``:
    the loader's workers must then restart (the batches they prefetched carry the old span's marks)."""
    next_epoch, next_start = divmod(step, old.steps_per_epoch)
    return next_epoch == epoch and workers > 0 and (
        old.gt_aug_steps(epoch, next_start) != new.gt_aug_steps(epoch, next_start))


def stop_reason(step: int, total_steps: int, sig: int | None, budget: TimeBudget | None) -> str:
    """Why the run stops before its planned end: a stop signal, or the time limit."""
    where = f"at step {step} of {total_steps}"
    if sig:
        return f"stopped by {signal_name(sig)} {where}"
    if budget is None:
        return f"time limit reached {where}"
    return f"time limit reached {where}" + (": the budget's plan was not met" if budget.plan
                                            else ", before the budget's plan was fixed")


def resumed_plan(state: dict, path, step_cap: int) -> dict | None:
    """A checkpoint's plan (None: none), refusing a call with another step cap than the run's (the
    schedule depends on it)."""
    plan = state.get("plan")
    cap = plan["step_cap"] if plan is not None else state.get("total_steps")
    if cap != step_cap:
        raise TrainingError(
            f"{path} planned {state.get('total_steps')} steps"
            + (f" (of a {cap}-step cap, for its time budget)" if plan is not None else "")
            + f", this call plans {step_cap}: resume with the same --max-steps / epochs"
            " (the schedule depends on it)")
    return plan


def resumed_budget(budget: TimeBudget | None, state: dict, step_cap: int, warmup_steps: int, timed_steps: int,
                   device) -> tuple[TimeBudget | None, str | None]:
    """The budget a resumed run goes on with, its checkpoint's plan in it, and a note when it is
    the checkpoint's own instead of the one given (a run of an older version, without run.json to
    refuse another budget with)."""
    budget_s, note = state.get("time_budget_s"), None
    if budget_s is not None and (budget is None or budget.budget_s != budget_s):
        note = f"resuming with the run's own time budget, {budget_s / 60:.1f} minutes"
        budget = TimeBudget(budget_s, step_cap, warmup_steps, timed_steps, device)
    if budget is not None:
        budget.plan = state.get("plan")  # the schedule the checkpoint's scheduler state follows
    return budget, note
