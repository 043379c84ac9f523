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
optimiser, scheduler, RNG, data position); what is separable already lives beside it: the
time budget (budget.py), stop signals, validation, the run log, threads, the sampler.
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from collections.abc import Callable
from contextlib import nullcontext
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
from conquer.train.batch import float32_outputs, to_device
from conquer.train.budget import TimeBudget
from conquer.train.direction_log import DirectionWindow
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
from conquer.train.optim import amp_enabled, build_optimizer, build_scheduler, clip_gradients
from conquer.train.options import StepInfo, TrainOptions, TrainResult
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
from conquer.train.sampler import EpochBatchSampler, steps_per_epoch
from conquer.train.step_log import StepLogging
from conquer.train.stop_signals import StopSignals
from conquer.train.threads import (
    ThreadPolicy,
    ThreadTuner,
    apply_thread_policy,
    choose_thread_policy,
    explicit_threads,
    tuner_candidates,
    worker_init,
)
from conquer.train.validation import shared_precise_bn_copy, validate_split, validation_line


class TrainingError(ConquerError):
    """Training cannot go on (non-finite loss, incompatible resume, ...)."""


def _check_finite(loss: torch.Tensor, terms: dict[str, torch.Tensor], step: int, last_good: Path) -> None:
    if torch.isfinite(loss):
        return
    bad = [k for k, v in terms.items() if not torch.isfinite(v)]
    keep = f"; the last good checkpoint is {last_good}" if last_good.exists() else "; no checkpoint was written yet"
    part = f" in {', '.join(bad)}" if bad else ""
    raise TrainingError(f"non-finite loss ({loss.item()}) at step {step}{part}: training stopped{keep}")


class Trainer(TimeBudget, StepLogging):
    """One training run (see the module docstring)."""

    def __init__(self, cfg: Config, opts: TrainOptions, on_step: Callable[[StepInfo], None] | None = None,
                 on_event: Callable[[str], None] | None = None):
        self.cfg, self.opts = cfg, opts
        self.on_step = on_step or (lambda info: None)
        self._on_event = on_event or (lambda msg: None)
        self.device = resolve_device(opts.device)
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
        self.total_steps = self.step_cap
        self.budget_s = opts.time_budget_s
        if opts.time_budget_s is not None and (opts.time_budget_s <= 0 or opts.plan_timed_steps < 1
                                               or opts.plan_warmup_steps < 0):
            raise ConquerError("a time budget needs a positive budget, at least one timed step and no negative warm-up")
        #: The budget's plan once fixed (see the module docstring).
        self.plan: dict | None = None
        #: The clock of step timing, the budget and the time limit (tests swap in a fake one).
        self.clock: Callable[[], float] = time.perf_counter
        self._train_time_before = 0.0  # training seconds of the runs this one resumes
        self._t_run: float | None = None  # clock() when this process started training
        self._val_s = 0.0  # seconds of validation since then (not training time)
        self._step0 = 0  # the step this process started training at (the ETA's pace is this process's)
        threads = opts.threads if opts.threads is not None else explicit_threads()
        source = "--threads" if opts.threads is not None else "OMP_NUM_THREADS"
        self.thread_policy: ThreadPolicy = apply_thread_policy(choose_thread_policy(
            t.workers, threads=threads, processes=local_processes(), source=source))
        tune = opts.tune_threads and threads is None and self.device.type == "cpu"
        self.tuner = ThreadTuner(tuner_candidates(self.thread_policy.intra_op)) if tune else None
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
        self.direction_window = DirectionWindow()
        self.tb = TensorBoardLog(self.run_dir / "tensorboard") if opts.tensorboard and self.rank == 0 else None
        self.ddp_model = wrap_ddp(self.model, self.device)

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
            "time_budget_s": self.budget_s,
            "plan": self.plan,
            "thread_tuner": None if self.tuner is None else self.tuner.state(),
            "train_time_s": self.train_time(),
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
        plan = state.get("plan")
        cap = plan["step_cap"] if plan is not None else state.get("total_steps")
        if cap != self.step_cap:
            raise TrainingError(
                f"{path} planned {state.get('total_steps')} steps"
                + (f" (of a {cap}-step cap, for its time budget)" if plan is not None else "")
                + f", this call plans {self.step_cap}: resume with the same --max-steps / epochs"
                " (the schedule depends on it)")
        if state.get("time_budget_s") is not None:
            if self.budget_s != state["time_budget_s"]:
                self.on_event(f"resuming with the run's own time budget, {state['time_budget_s'] / 60:.1f} minutes")
            self.budget_s = state["time_budget_s"]
        # The recorded plan is the schedule the checkpoint's scheduler state follows.
        self.plan = plan
        self.total_steps = plan["total_steps"] if plan is not None else self.step_cap
        self._train_time_before = float(state.get("train_time_s") or 0.0)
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
        sampler = EpochBatchSampler(len(self.dataset), shard[0], t.seed, epoch, start, *shard[1:],
                                    span=lambda: self.span)
        return DataLoader(self.dataset, batch_sampler=sampler, num_workers=t.workers, worker_init_fn=worker_init,
                          collate_fn=partial(collate, coder=self.model.coder), pin_memory=self.device.type == "cuda")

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

    def validate(self, model: ConQueR) -> dict:
        """Predict on --val with ``model`` (every rank its share) and evaluate; returns L1/L2 mAP/mAPH."""
        record = validate_split(model, self.cfg, self.opts.val, self.run_dir / "val", self.device, self.step)
        self.val_history.append(record)
        return record

    def eval_model(self) -> ConQueR:
        """The model to validate / keep as best.pt: with ``train.precise_bn_batches`` a copy
        whose BatchNorm statistics are re-estimated on that many training batches (the same on every rank)."""
        n = self.cfg.train.precise_bn_batches
        if n <= 0:
            return self.model
        # A fixed, far-away epoch index: the same batches whenever this step is validated;
        # whole global batches, so that the statistics do not depend on the number of ranks.
        loader = partial(self._loader, epoch=10**6 + self.step, start=0, whole=True)
        return shared_precise_bn_copy(self.model, lambda: itertools.islice(iter(loader()), n), self.device)

    def run(self) -> TrainResult:
        """Train to the planned step count (or the time limit); leaves a process group it joined."""
        try:
            with train_log(self.run_dir) if self.rank == 0 else nullcontext(), StopSignals() as self._signals:
                return self._run()
        finally:
            if self.tb is not None:
                self.tb.close()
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
        if self.rank == 0:
            append_jsonl(metrics_file, {"step": self.step, "threads": self.thread_policy.to_dict()})
        self.on_event(f"threads: {self.thread_policy.describe()}")
        if self.init_report is not None:
            if self.rank == 0:
                append_jsonl(metrics_file, {"step": self.step, "init": self.init_report.to_dict()})
            self.on_event(self.init_report.describe())

    def _run(self) -> TrainResult:
        t = self.cfg.train
        metrics_file = self.run_dir / "metrics.jsonl"
        self._start(metrics_file)
        self._t_run, self._val_s, self._step0 = self.clock(), 0.0, self.step
        t_start = self._t_run
        stopped = stop_signal = None
        last_ckpt: Path | None = self.ckpt_dir / "last.pt" if self.opts.resume else None
        window_t, window_frames = self.clock(), 0
        self._start_budget_timing(metrics_file)
        self._logged_threads = None
        self.model.train()
        while self.step < self.total_steps and stopped is None:
            epoch, start = divmod(self.step, self.spe)
            restart_loader = False
            for batch in self._loader(epoch, start):
                losses = self._tuned_train_step(batch, metrics_file)
                if self.budget_s is not None:
                    restart_loader = self._budget_after_step(metrics_file, epoch)
                window_frames += len(batch["frame_ids"]) * self.world_size
                now = self.clock()
                fps = window_frames / max(now - window_t, 1e-9)
                lr = self.last_lr
                info = StepInfo(self.step, self.total_steps, epoch, float(losses.total), lr, fps)
                if self._log_step(info, losses, metrics_file):
                    window_t, window_frames = now, 0
                if t.keep_every and self.step % t.keep_every == 0:
                    self.save(f"step_{self.step}.pt")
                done = self.step >= self.total_steps
                over_time = self.opts.time_limit_s is not None and rank0_flag(
                    now - t_start >= self.opts.time_limit_s, self.device)
                end_of_epoch = self.step % self.spe == 0
                if end_of_epoch or done or over_time:
                    epoch_done = self.step // self.spe
                    if done or (t.eval_every_epochs and end_of_epoch and epoch_done % t.eval_every_epochs == 0):
                        t_val = self.clock()
                        self._validate_and_keep_best(metrics_file)
                        self._val_s += self.clock() - t_val  # the budget counts training time only
                        window_t, window_frames = self.clock(), 0  # frames/s without validation time
                sig = None if done else self._signals.requested(self.device)
                if self.step % t.checkpoint_every == 0 or done or over_time or sig:
                    last_ckpt = self.save("last.pt") or last_ckpt
                self.on_step(info)
                if (over_time or sig) and not done:
                    stopped, stop_signal = self._stop_reason(sig), sig
                    self.on_event(stopped + " (checkpoint written; --resume continues)")
                    break
                if done or restart_loader:
                    break
        return self._result(last_ckpt, stopped, stop_signal)

    def _result(self, last_ckpt: Path | None, stopped: str | None, stop_signal: int | None) -> TrainResult:
        plan_met = None if self.budget_s is None else self.plan is not None and self.step >= self.plan["total_steps"]
        if plan_met:
            self.on_event(f"plan met: {self.step} steps in {self.train_time() / 60:.2f} minutes of training "
                          f"(budget {self.budget_s / 60:.2f})")
        best = self.ckpt_dir / "best.pt"
        return TrainResult(self.run_dir, self.step, last_ckpt, best if best.exists() else None, self.val_history,
                           stopped, plan=self.plan, plan_met=plan_met, train_time_s=self.train_time(),
                           threads=self.thread_policy.to_dict(), stop_signal=stop_signal)

    def _tuned_train_step(self, batch: dict, metrics_file: Path) -> LossResult:
        """:meth:`train_step` with the thread tuner's count (if tuning), timed for it; a
        changed choice is logged."""
        if self.tuner is None:
            return self.train_step(batch)
        if self.tuner.next_threads() != torch.get_num_threads():
            torch.set_num_threads(self.tuner.next_threads())
        t_step = self.clock()
        out = self.train_step(batch)
        chosen = self.tuner.observe(self.clock() - t_step)
        if chosen is not None and chosen != self._logged_threads:
            self._logged_threads = chosen
            if self.rank == 0:
                append_jsonl(metrics_file, {"step": self.step, "threads_tuned": chosen})
            self.on_event(f"threads: {chosen} (fastest of {', '.join(map(str, self.tuner.candidates))} "
                          f"at step {self.step})")
        return out

    def _validate_and_keep_best(self, metrics_file: Path) -> None:
        """Validate (every rank, see :meth:`validate`); rank 0 records it and keeps best.pt."""
        if self.opts.val is None:
            return
        model = self.eval_model()
        record = self.validate(model)
        if self.rank == 0:
            append_jsonl(metrics_file, {"step": self.step, "val": record})
            self._tb_scalars({f"val/{k}": v for k, v in record.items() if k != "step" and v is not None})
        self.on_event(validation_line(record))
        score = record["LEVEL_2/mAPH"]
        if score is not None and (self.best is None or score > self.best):
            self.best = score  # on every rank, so that every rank's state says the same
            if self.rank == 0:
                save_checkpoint(self.ckpt_dir / "best.pt", {**self.state(), "model": model.state_dict()})
        self.model.train()


def replace_train(cfg: Config, **changes) -> Config:
    """A copy of ``cfg`` with ``train`` fields changed (CLI overrides)."""
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **changes))
