"""The training loop: run directory, checkpoints, exact resume, validation, DDP.

``runs/<name>/``::

    config.toml          the resolved config (every value, defaults included)
    checkpoints/         last.pt (every ``checkpoint_every`` steps and at the end),
                         step_<N>.pt (every ``keep_every``), best.pt (best val mAPH/L2)
    run.json             the options of the run (cache, val, max_steps, time budget / limit, ...):
                         what ``conquer train --resume`` reads instead of asking for them again
    train.log            the log lines of logger ``conquer.train`` (timestamped; appended on resume):
                         every ``log_every`` steps (step, epoch, loss, lr, frames/s, ETA) and the events
    metrics.jsonl        one JSON object per logged step (loss parts, the lr that step used, frames/s,
                         the direction BCE / accuracy per class over the window), per validation
                         (``"val"``), per start (``"threads"``) and per time-budget plan (``"plan"``)
    val/                 the last validation's predictions and ``conquer eval`` output (``conquer
                         eval --checkpoint`` writes eval/, so the two never mix)
    tensorboard/         with ``--tensorboard``: the same scalars as TensorBoard events

Resume restores model, optimiser, scheduler, AMP scaler, RNG states and the position in
the data order (epoch, batch), so an interrupted run continues exactly where it stopped.

Time budget (``time_budget_s``): the step count is a plan, not a guess (:mod:`conquer.train.budget`);
``time_limit_s`` stays a hard stop. Threads: :mod:`conquer.train.threads` picks the torch thread
counts (with ``tune_threads`` its ThreadTuner keeps adjusting them; loader workers run one thread).

Distributed: started by ``torchrun`` (``WORLD_SIZE`` > 1), each rank trains on its shard
of every global batch under ``DistributedDataParallel``; the GT count that normalises the
losses is all-reduced, so the gradients equal those of one process on the whole batch;
only rank 0 writes the run folder (:mod:`conquer.train.distributed`). Validation is shared:
every rank predicts its share of the frames, rank 0 joins and evaluates them
(:mod:`conquer.train.validation`); the time limit is rank 0's clock, so all ranks stop and
validate at the same step. The trainer leaves a process group it joined when its run ends.

Over 400 lines because the loop, its checkpoint and its exact resume share one state (step,
optimiser, scheduler, RNG, data position). The rest of the run's state are values and objects
of their own that the loop hands what they need: the run's length (``span``, a RunSpan), the
time budget and its plan (budget.py), the training clock, the step logger and its window
(step_log.py), the resume rules (resume.py); beside them stop signals, validation, threads, the sampler.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader

from conquer.checkpoint import load_checkpoint, newest_intact, save_checkpoint
from conquer.config import Config, config_to_toml
from conquer.data.dataset import CacheDataset, collate
from conquer.device import resolve_device
from conquer.errors import ConquerError
from conquer.files import write_text_atomic
from conquer.losses.criterion import LossResult, build_criterion
from conquer.models.detector import ConQueR
from conquer.ops.sparse_backend import BACKEND
from conquer.train.batch import float32_outputs, to_device
from conquer.train.budget import TimeBudget, fade_changed, resumed_budget, resumed_plan, stop_reason
from conquer.train.distributed import (
    every_rank_object,
    global_num_boxes,
    init_distributed,
    local_processes,
    rank0_flag,
    shutdown_distributed,
    world,
    wrap_ddp,
)
from conquer.train.init_weights import load_initial_weights
from conquer.train.optim import (
    amp_enabled,
    build_optimizer,
    build_scheduler,
    clip_gradients,
    rebuild_scheduler,
    stretch_scheduler,
)
from conquer.train.options import StepInfo, TrainingError, TrainOptions, TrainResult
from conquer.train.resume import check_resume
from conquer.train.rng import rng_state, seed_everything, set_rng_state
from conquer.train.run_log import (
    TensorBoardLog,
    append_jsonl,
    log_line,
    record_config_change,
    train_log,
    truncate_jsonl,
    write_run_record,
)
from conquer.train.run_span import RunSpan
from conquer.train.sampler import epoch_loader, steps_per_epoch
from conquer.train.step_log import StepLogger
from conquer.train.stop_signals import StopSignals
from conquer.train.threads import run_threads, tuned_call
from conquer.train.training_clock import TrainingClock
from conquer.train.validation import precise_bn_model, validate_split, validation_line


def _check_finite(loss: torch.Tensor, terms: dict[str, torch.Tensor], step: int, last_good: Path) -> None:
    if torch.isfinite(loss):
        return
    bad = [k for k, v in terms.items() if not torch.isfinite(v)]
    keep = f"; the last good checkpoint is {last_good}" if last_good.exists() else "; no checkpoint was written yet"
    part = f" in {', '.join(bad)}" if bad else ""
    raise TrainingError(f"non-finite loss ({loss.item()}) at step {step}{part}: training stopped{keep}")


class Trainer:
    """One training run (see the module docstring). Its state beside the model and optimiser:
    ``step``, the run's ``span`` (a value, replaced when a time budget plans the run), the
    ``budget`` (None without one), the training ``clock`` and the step ``logger``."""

    def __init__(self, cfg: Config, opts: TrainOptions, on_step: Callable[[StepInfo], None] | None = None,
                 on_event: Callable[[str], None] | None = None):
        self.cfg, self.opts = cfg, opts
        self.on_step = on_step or (lambda info: None)
        self._on_event = on_event or (lambda msg: None)
        self.device = resolve_device(opts.device)
        BACKEND.check_device(self.device)  # before any data is read
        self._owns_process_group = init_distributed(self.device)
        self.rank, self.world_size = world()
        self.run_dir = Path(opts.run_dir)
        self.ckpt_dir = self.run_dir / "checkpoints"
        self._check_run_dir()
        t = cfg.train
        # Open the caches first: a wrong path or another voxel config fails before any work.
        self.dataset = CacheDataset(opts.cache, cfg.voxel, cfg.model.max_voxels_train, shuffle_voxels=True,
                                    seed=t.seed, augment=t.augment, cap_rule=cfg.model.voxel_cap_rule)
        if opts.val is not None:
            CacheDataset(opts.val, cfg.voxel, cfg.model.max_voxels_eval)
        self.spe = steps_per_epoch(len(self.dataset), t.batch_size, self.world_size)
        if self.spe == 0:
            raise ConquerError(f"{opts.cache}: {len(self.dataset)} frames is fewer than one batch of "
                               f"{t.batch_size * self.world_size}")
        #: The steps --max-steps / epochs allow; a time budget plans at most this many.
        self.step_cap = opts.max_steps if opts.max_steps else t.epochs * self.spe
        #: The run's length as planned now: the schedule's steps, and where the GT-Aug step's fade starts.
        gt_aug = self.dataset.augmentor.gt_aug if self.dataset.augmentor is not None else None
        self.span = RunSpan(self.step_cap, self.spe, gt_aug.fade_epochs if gt_aug is not None else 0.0)
        self.budget = (TimeBudget(opts.time_budget_s, self.step_cap, opts.plan_warmup_steps, opts.plan_timed_steps,
                                  self.device) if opts.time_budget_s is not None else None)
        #: The clock of step timing, the budget and the time limit (tests swap in a fake ``now``).
        self.clock = TrainingClock()
        self.thread_policy, self.tuner = run_threads(opts.threads, opts.tune_threads, t.workers, self.device,
                                                     local_processes())
        seed_everything(t.seed)
        self.model = ConQueR(cfg).to(self.device)
        # --init: the weights only (a resumed run's weights are its checkpoint's); said when the run starts.
        self.init_report = (load_initial_weights(self.model, opts.init, self.device)
                            if opts.init is not None and not opts.resume else None)
        self.criterion = build_criterion(cfg.model, self.model.coder)
        self.optimizer = build_optimizer(self.model, t.optim)
        self.scheduler = build_scheduler(self.optimizer, t.optim, self.total_steps)
        self.use_amp = amp_enabled(t.amp, self.device)
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.use_amp)
        self.step = 0
        self.last_lr: float = self.optimizer.param_groups[0]["lr"]  # the lr of the last step taken
        self.best: float | None = None
        self.val_history: list[dict] = []
        tb = TensorBoardLog(self.run_dir / "tensorboard") if opts.tensorboard and self.rank == 0 else None
        self.logger = StepLogger(t.log_every, self.rank, self.clock, tb)
        self.ddp_model = wrap_ddp(self.model, self.device)

    @property
    def total_steps(self) -> int:
        """The steps the run is planned to (its span's)."""
        return self.span.total_steps

    @property
    def plan(self) -> dict | None:
        """The time budget's plan once fixed (None without a budget or before)."""
        return None if self.budget is None else self.budget.plan

    def on_event(self, msg: str) -> None:
        """An event of the run (plan, threads, validation, ...): to the log (rank 0) and the ``on_event`` callback."""
        if self.rank == 0:
            log_line(msg)
        self._on_event(msg)

    # -- checkpoints ----------------------------------------------------------------------
    def state(self, rng_per_rank: list[dict] | None = None) -> dict[str, Any]:
        """What a checkpoint holds; ``rng_per_rank``: every rank's random states (a resume gives each
        rank its own: the model draws random numbers in training, e.g. the noised GT groups)."""
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "rng": rng_state(),
            "rng_per_rank": rng_per_rank,
            "step": self.step,
            "total_steps": self.total_steps,
            "steps_per_epoch": self.spe,
            "world_size": self.world_size,
            "threads": "auto" if self.tuner is not None else torch.get_num_threads(),
            "step_cap": self.step_cap,
            "time_budget_s": None if self.budget is None else self.budget.budget_s,
            "plan": self.plan,
            "thread_tuner": None if self.tuner is None else self.tuner.state(),
            "train_time_s": self.clock.train_time(),
            "best": self.best,
            "val_history": self.val_history,
            "config": self.cfg.to_dict(),
            "voxel_fingerprint": self.cfg.voxel.fingerprint(),
        }

    def save(self, name: str) -> Path | None:
        """Rank 0 writes the checkpoint (every rank calls this at the same step: it gathers their random states)."""
        rng_per_rank = every_rank_object(rng_state(), self.device)
        if self.rank != 0:
            return None
        return save_checkpoint(self.ckpt_dir / name, self.state(rng_per_rank))

    def restore(self, path: Path, state: dict | None = None) -> None:
        """Continue from the checkpoint ``path`` (its ``state`` when already read)."""
        state = load_checkpoint(path, map_location=self.device) if state is None else state
        if state.get("voxel_fingerprint") != self.cfg.voxel.fingerprint():
            raise TrainingError(f"{path} was trained with another voxel config than {self.run_dir}/config.toml")
        plan = resumed_plan(state, path, self.step_cap)
        o = self.opts
        self.budget, note = resumed_budget(self.budget, state, self.step_cap, o.plan_warmup_steps, o.plan_timed_steps,
                                           self.device)
        if note:
            self.on_event(note)
        self.span = replace(self.span, total_steps=plan["total_steps"] if plan is not None else self.step_cap)
        self.clock.before_s = float(state.get("train_time_s") or 0.0)
        if self.tuner is not None and state.get("thread_tuner"):
            self.tuner.load_state(state["thread_tuner"])
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.scaler.load_state_dict(state["scaler"])
        own = state.get("rng_per_rank")
        set_rng_state(own[self.rank] if own is not None and len(own) == self.world_size else state["rng"])
        self.step = int(state["step"])
        self.best = state.get("best")
        self.val_history = list(state.get("val_history", []))

    # -- run ------------------------------------------------------------------------------
    def _check_run_dir(self) -> None:
        last = self.ckpt_dir / "last.pt"
        if self.opts.resume:
            if not last.exists():
                raise ConquerError(f"--resume: no checkpoint to resume from ({last} does not exist)")
            check_resume(self.cfg, self.opts)  # what conquer train --resume refuses, refused here too
        elif last.exists() or (self.run_dir / "metrics.jsonl").exists():
            raise ConquerError(f"{self.run_dir} already holds a run: pass --resume to continue it, "
                               "or choose another --name")

    def _prepare_run_dir(self) -> None:
        if self.rank == 0 and not self.opts.resume:
            write_text_atomic(self.run_dir / "config.toml", config_to_toml(self.cfg))
            write_run_record(self.run_dir, self.opts)

    def _loader(self, epoch: int, start: int, whole: bool = False) -> DataLoader:
        """This rank's shard of every global batch (``whole``: the global batches themselves)."""
        t, w = self.cfg.train, self.world_size
        shard = (t.batch_size * w, 0, 1) if whole else (t.batch_size, self.rank, w)
        return epoch_loader(self.dataset, t, epoch, start, *shard, lambda: self.span,
                            partial(collate, coder=self.model.coder), self.device)

    def train_step(self, batch: dict) -> LossResult:
        """One optimiser step on one (local) batch; returns its losses (the total detached)."""
        t = self.cfg.train
        batch = to_device(batch, self.device)
        num_boxes = global_num_boxes(sum(len(x["labels"]) for x in batch["targets"]), self.device)
        with torch.autocast(device_type=self.device.type, dtype=torch.float16, enabled=self.use_amp):
            outputs = self.ddp_model(batch)
        result = self.criterion(float32_outputs(outputs), batch["targets"], num_boxes)
        loss = result.total
        _check_finite(loss, result.terms, self.step + 1, self.ckpt_dir / "last.pt")
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        if t.optim.grad_clip > 0:
            self.scaler.unscale_(self.optimizer)
            clip_gradients(self.model, t.optim)
        self.last_lr = self.optimizer.param_groups[0]["lr"]  # this step's lr (the scheduler moves on below)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.model.update_ema()  # ConQueR's EMA decoder follows the step (no-op for Voxel-DETR)
        self.scheduler.step()
        self.step += 1
        result.total = loss.detach()
        return result

    def eval_model(self) -> ConQueR:
        """The model to validate / keep as best.pt (:func:`~conquer.train.validation.precise_bn_model`)."""
        # A fixed, far-away epoch index: the same batches whenever this step is validated;
        # whole global batches, so that the statistics do not depend on the number of ranks.
        return precise_bn_model(self.model, self.cfg.train.precise_bn_batches,
                                partial(self._loader, epoch=10**6 + self.step, start=0, whole=True), self.device)

    def run(self) -> TrainResult:
        """Train to the planned step count (or the time limit); leaves a process group it joined."""
        try:
            with train_log(self.run_dir) if self.rank == 0 else nullcontext(), StopSignals() as self._signals:
                return self._run()
        finally:
            if self.logger.tb is not None:
                self.logger.tb.close()
            if self._owns_process_group:
                shutdown_distributed()

    def _start(self, metrics_file: Path) -> None:
        """The run folder, the checkpoint a resume continues from, and the start's records."""
        self._prepare_run_dir()
        if self.opts.resume:
            path, state, passed_over = newest_intact(self.ckpt_dir)
            if passed_over is not None:
                self.on_event(f"{passed_over}; resuming from {path} (step {state.get('step')}), the newest intact "
                              "checkpoint of the run")
            self.restore(path, state)  # read on the CPU: load_state_dict puts each part on the device
            if self.rank == 0:
                truncate_jsonl(metrics_file, self.step)
            changed = record_config_change(self.run_dir, self.cfg, self.step) if self.rank == 0 else ""
            self.on_event(f"resumed at step {self.step} of {self.total_steps}{changed}")
        policy = self.thread_policy
        self._record(metrics_file, {"threads": policy.to_dict()}, f"threads: {policy.describe()}")
        if self.init_report is not None:
            self._record(metrics_file, {"init": self.init_report.to_dict()}, self.init_report.describe())

    def _record(self, metrics_file: Path, record: dict, message: str) -> None:
        """A record of this step to metrics.jsonl (rank 0) and its line to the log."""
        if self.rank == 0:
            append_jsonl(metrics_file, {"step": self.step, **record})
        self.on_event(message)

    def _run(self) -> TrainResult:
        t = self.cfg.train
        metrics_file = self.run_dir / "metrics.jsonl"
        self._start(metrics_file)
        self.clock.start(self.step)
        t_start = self.clock.started
        stopped = stop_signal = None
        last_ckpt: Path | None = self.ckpt_dir / "last.pt" if self.opts.resume else None
        self.logger.restart_window()
        if self.budget is not None:  # this process's timing; a run too short to time gets the cap as its plan
            plan = self.budget.start(self.step, self.clock.train_time(), self.tuner.settle_steps if self.tuner else 0)
            if plan is not None:
                self._apply_plan(plan["total_steps"], rebuild=True)
                self._record(metrics_file, {"plan": plan}, self.budget.plan_message())
        self._logged_threads = None
        self.model.train()
        while self.step < self.total_steps and stopped is None:
            epoch, start = divmod(self.step, self.spe)
            restart_loader = False
            for batch in self._loader(epoch, start):
                losses = self._tuned_train_step(batch, metrics_file)
                if self.budget is not None:
                    restart_loader = self._budget_after_step(metrics_file, epoch)
                now = self.clock.now()
                fps = self.logger.frames_per_s(len(batch["frame_ids"]) * self.world_size, now)
                info = StepInfo(self.step, self.total_steps, epoch, float(losses.total), self.last_lr, fps)
                self.logger.log(info, losses, metrics_file, now)
                if t.keep_every and self.step % t.keep_every == 0:
                    self.save(f"step_{self.step}.pt")
                done = self.step >= self.total_steps
                over_time = self.opts.time_limit_s is not None and rank0_flag(
                    now - t_start >= self.opts.time_limit_s, self.device)
                end_of_epoch = self.step % self.spe == 0
                if end_of_epoch or done or over_time:
                    epoch_done = self.step // self.spe
                    if done or (t.eval_every_epochs and end_of_epoch and epoch_done % t.eval_every_epochs == 0):
                        t_val = self.clock.now()
                        self._validate_and_keep_best(metrics_file)
                        self.clock.exclude(self.clock.now() - t_val)  # the budget counts training time only
                        self.logger.restart_window()  # frames/s without validation time
                sig = None if done else self._signals.requested(self.device)
                if self.step % t.checkpoint_every == 0 or done or over_time or sig:
                    last_ckpt = self.save("last.pt") or last_ckpt
                self.on_step(info)
                if (over_time or sig) and not done:
                    stopped, stop_signal = stop_reason(self.step, self.total_steps, sig, self.budget), sig
                    self.on_event(stopped + " (checkpoint written; --resume continues)")
                    break
                if done or restart_loader:
                    break
        return self._result(last_ckpt, stopped, stop_signal)

    def _budget_after_step(self, metrics_file: Path, epoch: int) -> bool:
        """The budget's timing after a step, applied: a plan rebuilds the schedule, a re-plan
        stretches it; True when the loader must restart (its workers hold the old fade for the rest
        of ``epoch``)."""
        change = self.budget.after_step(self.step, self.clock.train_time(), self.total_steps)
        if change is None:
            return False
        kind, record = change
        old = self.span
        self._apply_plan(record["total_steps"], rebuild=kind == "plan")
        self._record(metrics_file, {kind: record}, self.budget.plan_message() if kind == "plan" else
                     f"plan checked at step {self.step}: {record['step_time_s']:.2f} s/step, "
                     f"{record['total_steps']} steps fit the budget")
        return fade_changed(old, self.span, self.step, epoch, self.cfg.train.workers)

    def _apply_plan(self, total: int, rebuild: bool) -> None:
        """The run planned to ``total`` steps: a new span and schedule (``rebuild``: OneCycle over the
        new total from this step; else the rest of the current one stretched)."""
        if total == self.total_steps:
            return
        o = self.cfg.train.optim
        self.scheduler = (rebuild_scheduler(self.optimizer, o, total, self.step) if rebuild else
                          stretch_scheduler(self.optimizer, o, self.scheduler, self.step, self.total_steps, total))
        self.span = replace(self.span, total_steps=int(total))

    def _result(self, last_ckpt: Path | None, stopped: str | None, stop_signal: int | None) -> TrainResult:
        b = self.budget
        plan_met = None if b is None else b.plan is not None and self.step >= b.plan["total_steps"]
        if plan_met:
            self.on_event(f"plan met: {self.step} steps in {self.clock.train_time() / 60:.2f} minutes of training "
                          f"(budget {b.budget_s / 60:.2f})")
        best = self.ckpt_dir / "best.pt"
        return TrainResult(self.run_dir, self.step, last_ckpt, best if best.exists() else None, self.val_history,
                           stopped, plan=self.plan, plan_met=plan_met, train_time_s=self.clock.train_time(),
                           threads=self.thread_policy.to_dict(), stop_signal=stop_signal)

    def _tuned_train_step(self, batch: dict, metrics_file: Path) -> LossResult:
        """:meth:`train_step` with the thread tuner's count (if tuning), timed for it; a
        changed choice is logged."""
        if self.tuner is None:
            return self.train_step(batch)
        out, chosen = tuned_call(self.tuner, self.clock.now, lambda: self.train_step(batch))
        if chosen is not None and chosen != self._logged_threads:
            self._logged_threads = chosen
            self._record(metrics_file, {"threads_tuned": chosen}, f"threads: {chosen} (fastest of "
                         f"{', '.join(map(str, self.tuner.candidates))} at step {self.step})")
        return out

    def _validate_and_keep_best(self, metrics_file: Path) -> None:
        """Validate (every rank, see :meth:`validate`); rank 0 records it and keeps best.pt."""
        if self.opts.val is None:
            return
        model = self.eval_model()  # every rank predicts its share of --val, rank 0 evaluates
        record = validate_split(model, self.cfg, self.opts.val, self.run_dir / "val", self.device, self.step)
        self.val_history.append(record)
        self._record(metrics_file, {"val": record}, validation_line(record))
        if self.rank == 0:
            self.logger.scalars({f"val/{k}": v for k, v in record.items() if k != "step" and v is not None}, self.step)
        score = record["LEVEL_2/mAPH"]
        if score is not None and (self.best is None or score > self.best):
            self.best = score  # on every rank, so that every rank's state says the same
            if self.rank == 0:
                save_checkpoint(self.ckpt_dir / "best.pt", {**self.state(), "model": model.state_dict()})
        self.model.train()
