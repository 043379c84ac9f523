"""The training loop: run directory, checkpoints, exact resume, validation, DDP.

``runs/<name>/``::

    config.toml          the resolved config (every value, defaults included)
    checkpoints/         last.pt (every ``checkpoint_every`` steps and at the end),
                         step_<N>.pt (every ``keep_every``), best.pt (best val mAPH/L2)
    metrics.jsonl        one JSON object per logged step (loss parts, the lr that step used,
                         frames/s), per validation (``"val"``: L1/L2 mAP/mAPH), per start
                         (``"threads"``: the thread policy) and per time-budget plan (``"plan"``)
    eval/                the last validation's ``conquer eval`` output
    tensorboard/         with ``--tensorboard``: the same scalars as TensorBoard events

Resume restores model, optimiser, scheduler, AMP scaler, RNG states and the position in
the data order (epoch, batch), so an interrupted run continues exactly where it stopped.

Time budget (``time_budget_s``): the step count is a plan, not a guess. The run starts on
the step cap's schedule (``max_steps`` or ``epochs``), times :data:`PLAN_TIMED_STEPS` steps
after :data:`PLAN_WARMUP_STEPS` warm-up steps (wall time per step, data loading and
checkpoints included, validation excluded), then fixes ``total_steps`` to what fits the
rest of the budget (at most the cap), rebuilds the OneCycle schedule for it and moves the
GT-Aug fade with it. The plan is kept in the checkpoint, so a resumed run follows it
instead of timing again; ``time_limit_s`` stays a hard stop.

Threads: :mod:`conquer.train.threads` picks the torch thread counts at the start (with
``tune_threads`` its ThreadTuner keeps adjusting them; loader workers run one thread); the
choice goes to ``metrics.jsonl`` and ``on_event``.

Distributed: started by ``torchrun`` (``WORLD_SIZE`` > 1), each rank trains on its shard
of every global batch under ``DistributedDataParallel``; the GT count that normalises the
losses is all-reduced, so the gradients equal those of one process on the whole batch;
only rank 0 writes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from conquer.config import Config, config_to_toml
from conquer.data.dataset import CacheDataset, collate
from conquer.errors import ConquerError
from conquer.losses.contrast import build_criterion
from conquer.models.voxel_detr import VoxelDETR
from conquer.train.checkpoint import load_checkpoint, save_checkpoint
from conquer.train.optim import build_optimizer, build_scheduler, rebuild_scheduler
from conquer.train.sampler import EpochBatchSampler, steps_per_epoch
from conquer.train.threads import (
    ThreadPolicy,
    ThreadTuner,
    apply_thread_policy,
    choose_thread_policy,
    explicit_threads,
    tuner_candidates,
    worker_init,
)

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


# -- distributed helpers --------------------------------------------------------------------
def world() -> tuple[int, int]:
    """(rank, world size) of this process (``(0, 1)`` outside torch.distributed)."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def init_distributed(device: torch.device) -> None:
    """Join the process group when launched by torchrun (``WORLD_SIZE`` > 1)."""
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")


def global_num_boxes(local: int, device: torch.device) -> float:
    """GT count normalising the losses: the mean over ranks of the per-rank counts, at least 1.

    DDP averages gradients over ranks, so dividing each rank's summed loss by the mean
    count gives the gradient of the whole batch's loss divided by its total count.
    """
    n = torch.tensor([float(local)], device=device)
    if dist.is_available() and dist.is_initialized():
        dist.all_reduce(n)
        n = n / dist.get_world_size()
    return max(float(n.item()), 1.0)


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConquerError("--device cuda: no CUDA device available (install a CUDA build of torch; see README, GPU install)")
    if name not in ("cpu", "cuda"):
        raise ConquerError(f"--device must be auto, cpu or cuda, got {name!r}")
    if name == "cuda" and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    return torch.device(name)


# -- state ----------------------------------------------------------------------------------
def _rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None}


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def to_device(batch: dict, device: torch.device) -> dict:
    out = dict(batch)
    out["voxel_coords"] = batch["voxel_coords"].to(device, non_blocking=True)
    out["voxel_features"] = batch["voxel_features"].to(device, non_blocking=True)
    out["targets"] = [{k: v.to(device) for k, v in t.items()} for t in batch["targets"]]
    return out


def _append_jsonl(path: Path, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def _check_finite(loss: torch.Tensor, parts: dict[str, torch.Tensor], step: int, last_good: Path) -> None:
    if torch.isfinite(loss):
        return
    bad = [k for k, v in parts.items() if not torch.isfinite(v)]
    keep = f"; the last good checkpoint is {last_good}" if last_good.exists() else "; no checkpoint was written yet"
    part = f" in {', '.join(bad)}" if bad else ""
    raise TrainingError(f"non-finite loss ({loss.item()}) at step {step}{part}: training stopped{keep}")


class Trainer:
    """One training run (see the module docstring)."""

    def __init__(self, cfg: Config, opts: TrainOptions, on_step: Callable[[StepInfo], None] | None = None,
                 on_event: Callable[[str], None] | None = None):
        self.cfg, self.opts = cfg, opts
        self.on_step = on_step or (lambda info: None)
        self.on_event = on_event or (lambda msg: None)
        self.device = resolve_device(opts.device)
        init_distributed(self.device)
        self.rank, self.world_size = world()
        self.run_dir = Path(opts.run_dir)
        self.ckpt_dir = self.run_dir / "checkpoints"
        self._check_run_dir()
        t = cfg.train
        # Open the caches first: a wrong path or another voxel config fails before any work.
        self.dataset = CacheDataset(opts.cache, cfg.voxel, cfg.model.max_voxels_train, shuffle_voxels=True,
                                    seed=t.seed, augment=t.augment)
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
        self._set_fade()
        threads = opts.threads if opts.threads is not None else explicit_threads()
        source = "--threads" if opts.threads is not None else "OMP_NUM_THREADS"
        self.thread_policy: ThreadPolicy = apply_thread_policy(choose_thread_policy(
            t.workers, threads=threads, processes=int(os.environ.get("LOCAL_WORLD_SIZE", "1")), source=source))
        tune = opts.tune_threads and threads is None and self.device.type == "cpu"
        self.tuner = ThreadTuner(tuner_candidates(self.thread_policy.intra_op)) if tune else None
        seed_everything(t.seed)
        self.model = VoxelDETR(cfg).to(self.device)
        self.criterion = build_criterion(self.model.num_classes, cfg.model.loss, self.model.coder, cfg.model.contrast)
        self.optimizer = build_optimizer(self.model, t.optim)
        self.scheduler = build_scheduler(self.optimizer, t.optim, self.total_steps)
        self.use_amp = t.amp and self.device.type == "cuda"
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.use_amp)
        self.step = 0
        self.last_lr: float = self.optimizer.param_groups[0]["lr"]  # the lr of the last step taken
        self.best: float | None = None
        self.val_history: list[dict] = []
        self.tb = None
        if opts.tensorboard and self.rank == 0:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                raise ConquerError("--tensorboard needs the tensorboard package: pip install tensorboard "
                                   "(or pip install -e '.[tensorboard]')") from None
            self._summary_writer = SummaryWriter
        self.ddp_model = self.model
        if self.world_size > 1:
            from torch.nn.parallel import DistributedDataParallel as DDP

            self.ddp_model = DDP(self.model, device_ids=[self.device.index] if self.device.type == "cuda" else None,
                                 find_unused_parameters=False)

    # -- checkpoints ----------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "rng": _rng_state(),
            "step": self.step,
            "total_steps": self.total_steps,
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
        if self.rank != 0:
            return None
        return save_checkpoint(self.ckpt_dir / name, self.state())

    def restore(self, path: Path) -> None:
        state = load_checkpoint(path, map_location=self.device)
        if state.get("voxel_fingerprint") != self.cfg.voxel.fingerprint():
            raise TrainingError(f"{path} was trained with another voxel config than {self.run_dir}/config.toml")
        plan = state.get("plan")
        cap = plan["step_cap"] if plan is not None else state.get("total_steps")
        if cap != self.step_cap:
            raise TrainingError(
                f"{path} planned {state.get('total_steps')} steps"
                + (f" (of a {cap}-step cap, for its time budget)" if plan is not None else "")
                + f", this call plans {self.step_cap}: resume with the same --max-steps / epochs (the schedule depends on it)")
        if state.get("time_budget_s") is not None:
            if self.budget_s != state["time_budget_s"]:
                self.on_event(f"resuming with the run's own time budget, {state['time_budget_s'] / 60:.1f} minutes")
            self.budget_s = state["time_budget_s"]
        # The recorded plan is the schedule the checkpoint's scheduler state follows.
        self.plan = plan
        self.total_steps = plan["total_steps"] if plan is not None else self.step_cap
        self._set_fade()
        self._train_time_before = float(state.get("train_time_s") or 0.0)
        if self.tuner is not None and state.get("thread_tuner"):
            self.tuner.load_state(state["thread_tuner"])
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.scaler.load_state_dict(state["scaler"])
        _set_rng_state(state["rng"])
        self.step = int(state["step"])
        self.best = state.get("best")
        self.val_history = list(state.get("val_history", []))

    # -- run ------------------------------------------------------------------------------
    def _check_run_dir(self) -> None:
        last = self.ckpt_dir / "last.pt"
        if self.opts.resume:
            if not last.exists():
                raise ConquerError(f"--resume: no checkpoint to resume from ({last} does not exist)")
        elif last.exists() or (self.run_dir / "metrics.jsonl").exists():
            raise ConquerError(f"{self.run_dir} already holds a run: pass --resume to continue it, or choose another --name")

    def _prepare_run_dir(self) -> None:
        config_file = self.run_dir / "config.toml"
        if self.opts.resume:
            return
        if self.rank == 0:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            tmp = config_file.with_name(".config.toml.tmp")
            tmp.write_text(config_to_toml(self.cfg))
            os.replace(tmp, config_file)

    def _loader(self, epoch: int, start: int) -> DataLoader:
        t = self.cfg.train
        sampler = EpochBatchSampler(len(self.dataset), t.batch_size, t.seed, epoch, start, self.rank, self.world_size)
        return DataLoader(self.dataset, batch_sampler=sampler, num_workers=t.workers, worker_init_fn=worker_init,
                          collate_fn=partial(collate, coder=self.model.coder), pin_memory=self.device.type == "cuda")

    # -- time budget ----------------------------------------------------------------------
    def train_time(self) -> float:
        """Training seconds so far (resumed parts included, validation excluded)."""
        if self._t_run is None:
            return self._train_time_before
        return self._train_time_before + (self.clock() - self._t_run) - self._val_s

    def _set_fade(self) -> None:
        # GT-Aug fade: the last gt_aug_fade_epochs epochs before the run's last step (a
        # fraction when the step count is not a whole number of epochs, so that a planned
        # or --max-steps run fades where it ends, not at the end of an epoch it never reaches).
        self.dataset.total_epochs = self.total_steps / self.spe
        self.dataset.steps_per_epoch = self.spe

    def _fade_flags(self, total_epochs: float, epoch: int, start: int) -> list[bool]:
        """Whether GT-Aug is on for steps ``start..`` of ``epoch`` if the run lasted ``total_epochs``."""
        saved = self.dataset.total_epochs
        self.dataset.total_epochs = total_epochs
        try:
            return [self.dataset.gt_aug_active(epoch, s) for s in range(start, self.spe)]
        finally:
            self.dataset.total_epochs = saved

    def _agree(self, values: list[float]) -> list[float]:
        """Rank 0's values on every rank (every rank must plan the same step count)."""
        if self.world_size == 1:
            return values
        x = torch.tensor(values, dtype=torch.float64, device=self.device)
        dist.broadcast(x, src=0)
        return x.tolist()

    def fix_plan(self, step_time_s: float | None, timed_steps: int) -> dict:
        """Fix ``total_steps`` for the budget from the measured step time (None: not timed,
        the cap is kept); rebuilds the schedule and the fade. Returns the plan."""
        elapsed = self.train_time()
        if step_time_s is None:
            total = self.step_cap
        else:
            step_time_s, elapsed = self._agree([step_time_s, elapsed])
            remaining = max(self.budget_s - elapsed, 0.0)
            fits = math.floor(remaining / step_time_s) if step_time_s > 0 else self.step_cap
            total = max(min(self.step_cap, self.step + fits), self.step + 1)
        self.plan = {"budget_s": self.budget_s, "step_time_s": step_time_s, "timed_steps": timed_steps,
                     "total_steps": int(total), "planned_at_step": self.step, "step_cap": self.step_cap,
                     "elapsed_s": elapsed}
        if total != self.total_steps:
            self.total_steps = int(total)
            self.scheduler = rebuild_scheduler(self.optimizer, self.cfg.train.optim, self.total_steps, self.step)
            self._set_fade()
        return self.plan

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

    def train_step(self, batch: dict) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """One optimiser step on one (local) batch; returns the loss and its parts."""
        t = self.cfg.train
        batch = to_device(batch, self.device)
        num_boxes = global_num_boxes(sum(len(x["labels"]) for x in batch["targets"]), self.device)
        with torch.autocast(device_type=self.device.type, dtype=torch.float16, enabled=self.use_amp):
            outputs = self.ddp_model(batch)
        loss, parts, _ = self.criterion(_float32(outputs), batch["targets"], num_boxes)
        _check_finite(loss, parts, self.step + 1, self.ckpt_dir / "last.pt")
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        if t.optim.grad_clip > 0:
            self.scaler.unscale_(self.optimizer)
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), t.optim.grad_clip)
        self.last_lr = self.optimizer.param_groups[0]["lr"]  # this step's lr (the scheduler moves on below)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.model.update_ema()  # ConQueR's EMA decoder follows the step (no-op for Voxel-DETR)
        self.scheduler.step()
        self.step += 1
        return loss.detach(), parts

    def validate(self, model: VoxelDETR) -> dict:
        """Predict on --val with ``model`` and evaluate; returns L1/L2 mAP/mAPH."""
        from conquer.eval.evaluate import EvalConfig, run_eval
        from conquer.eval.selection import covering_source
        from conquer.inference import predict_split

        pred_path = self.run_dir / "eval" / "predictions.parquet"
        selection = EvalConfig()
        # What the file keeps must serve the validation's selection (as eval --checkpoint).
        top_n, floor = covering_source(selection, self.cfg.predict.top_n, self.cfg.predict.score_floor)
        predict_split(model, self.cfg, self.opts.val, pred_path, self.device, batch_size=self.cfg.train.batch_size,
                      top_n=top_n, score_floor=floor)
        result = run_eval(pred_path, self.run_dir / "eval", selection, cache=self.opts.val,
                          meta={"checkpoint_step": self.step})
        m = next(iter(result.variants.values()))
        record = {"step": self.step, **{f"{lv}/{k}": m[lv][k] for lv in ("LEVEL_1", "LEVEL_2") for k in ("mAP", "mAPH")}}
        self.val_history.append(record)
        return record

    def eval_model(self) -> VoxelDETR:
        """The model to validate / keep as best.pt: with ``train.precise_bn_batches`` a copy
        whose BatchNorm statistics are re-estimated on that many training batches (the
        training state itself is untouched, so resumes stay exact)."""
        n = self.cfg.train.precise_bn_batches
        if n <= 0:
            return self.model
        import copy
        import itertools

        from conquer.train.precise_bn import update_bn_stats

        model = copy.deepcopy(self.model)
        # A fixed, far-away epoch index: the same batches whenever this step is validated.
        loader = self._loader(epoch=10**6 + self.step, start=0)
        update_bn_stats(model, itertools.islice(iter(loader), n), forward=lambda m, b: m(to_device(b, self.device)))
        return model

    def run(self) -> TrainResult:
        self._prepare_run_dir()
        if self.opts.resume:
            self.restore(self.ckpt_dir / "last.pt")
            self._truncate_metrics(self.run_dir / "metrics.jsonl")
            self.on_event(f"resumed at step {self.step} of {self.total_steps}")
        t = self.cfg.train
        metrics_file = self.run_dir / "metrics.jsonl"
        if self.rank == 0:
            _append_jsonl(metrics_file, {"step": self.step, "threads": self.thread_policy.to_dict()})
        self.on_event(f"threads: {self.thread_policy.describe()}")
        self._t_run, self._val_s = self.clock(), 0.0
        t_start = self._t_run
        stopped = None
        last_ckpt: Path | None = self.ckpt_dir / "last.pt" if self.opts.resume else None
        window_t, window_frames = self.clock(), 0
        self._start_budget_timing(metrics_file)
        self._logged_threads = None
        self.model.train()
        while self.step < self.total_steps and stopped is None:
            epoch, start = divmod(self.step, self.spe)
            restart_loader = False
            for batch in self._loader(epoch, start):
                loss, parts = self._tuned_train_step(batch, metrics_file)
                if self.budget_s is not None and self.plan is None:
                    restart_loader = self._budget_after_step(metrics_file, epoch)
                window_frames += len(batch["frame_ids"]) * self.world_size
                now = self.clock()
                fps = window_frames / max(now - window_t, 1e-9)
                lr = self.last_lr
                info = StepInfo(self.step, self.total_steps, epoch, float(loss), lr, fps)
                if self.step % t.log_every == 0 or self.step == self.total_steps:
                    info.parts = {k: float(v) for k, v in parts.items()}
                    if self.rank == 0:
                        _append_jsonl(metrics_file, {"step": self.step, "epoch": epoch, "loss": float(loss), "lr": lr,
                                                     "frames_per_s": fps, **info.parts})
                        self._tb_scalars({"loss": float(loss), "lr": lr, "frames_per_s": fps,
                                          **{f"loss/{k}": v for k, v in info.parts.items()}})
                    window_t, window_frames = now, 0
                if t.keep_every and self.step % t.keep_every == 0:
                    self.save(f"step_{self.step}.pt")
                done = self.step >= self.total_steps
                over_time = self.opts.time_limit_s is not None and now - t_start >= self.opts.time_limit_s
                end_of_epoch = self.step % self.spe == 0
                if end_of_epoch or done or over_time:
                    epoch_done = self.step // self.spe
                    if done or (t.eval_every_epochs and end_of_epoch and epoch_done % t.eval_every_epochs == 0):
                        t_val = self.clock()
                        self._validate_and_keep_best(metrics_file)
                        self._val_s += self.clock() - t_val  # the budget counts training time only
                        window_t, window_frames = self.clock(), 0  # frames/s without validation time
                if self.step % t.checkpoint_every == 0 or done or over_time:
                    last_ckpt = self.save("last.pt") or last_ckpt
                self.on_step(info)
                if over_time and not done:
                    stopped = f"time limit reached at step {self.step} of {self.total_steps}"
                    if self.budget_s is not None:
                        stopped += ": the budget's plan was not met" if self.plan else ", before the budget's plan was fixed"
                    self.on_event(stopped + " (checkpoint written; --resume continues)")
                    break
                if done or restart_loader:
                    break
        if self.tb is not None:
            self.tb.close()
        plan_met = None if self.budget_s is None else self.plan is not None and self.step >= self.plan["total_steps"]
        if plan_met:
            self.on_event(f"plan met: {self.step} steps in {self.train_time() / 60:.2f} minutes of training "
                          f"(budget {self.budget_s / 60:.2f})")
        best = self.ckpt_dir / "best.pt"
        return TrainResult(self.run_dir, self.step, last_ckpt, best if best.exists() else None, self.val_history, stopped,
                           plan=self.plan, plan_met=plan_met, train_time_s=self.train_time(),
                           threads=self.thread_policy.to_dict())

    def _tuned_train_step(self, batch: dict, metrics_file: Path) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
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
                _append_jsonl(metrics_file, {"step": self.step, "threads_tuned": chosen})
            self.on_event(f"threads: {chosen} (fastest of {', '.join(map(str, self.tuner.candidates))} "
                          f"at step {self.step})")
        return out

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
        """Time the budget's steps and fix the plan after the last one; True when the loader
        must restart (its workers hold the fade of the old plan for the rest of ``epoch``)."""
        timed = self.opts.plan_timed_steps
        n = self.step - self._plan_first_step
        if n == self._plan_warmup:
            self._timing_t0 = self.train_time()
            return False
        if n != self._plan_warmup + timed or self._timing_t0 is None:
            return False
        old_epochs = self.dataset.total_epochs
        self._record_plan(metrics_file, self.fix_plan((self.train_time() - self._timing_t0) / timed, timed))
        next_epoch, next_start = divmod(self.step, self.spe)
        return next_epoch == epoch and self.cfg.train.workers > 0 and (
            self._fade_flags(old_epochs, epoch, next_start)
            != self._fade_flags(self.dataset.total_epochs, epoch, next_start))

    def _record_plan(self, metrics_file: Path, plan: dict) -> None:
        if self.rank == 0:
            _append_jsonl(metrics_file, {"step": self.step, "plan": plan})
        self.on_event(self._plan_message())

    def _tb_scalars(self, values: dict[str, float]) -> None:
        if not self.opts.tensorboard or self.rank != 0:
            return
        if self.tb is None:
            self.tb = self._summary_writer(log_dir=str(self.run_dir / "tensorboard"), purge_step=self.step)
        for k, v in values.items():
            self.tb.add_scalar(k, v, self.step)

    def _truncate_metrics(self, path: Path) -> None:
        """Drop log lines written after the checkpoint we resume from (they will be redone)."""
        if self.rank != 0 or not path.exists():
            return
        kept = [line for line in path.read_text().splitlines() if line.strip() and json.loads(line).get("step", 0) <= self.step]
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text("".join(line + "\n" for line in kept))
        os.replace(tmp, path)

    def _validate_and_keep_best(self, metrics_file: Path) -> None:
        if self.opts.val is None or self.rank != 0:
            return
        model = self.eval_model()
        record = self.validate(model)
        _append_jsonl(metrics_file, {"step": self.step, "val": record})
        self._tb_scalars({f"val/{k}": v for k, v in record.items() if k != "step" and v is not None})
        self.on_event(f"val step {self.step}: L2 mAP {record['LEVEL_2/mAP'] or 0:.4f} mAPH {record['LEVEL_2/mAPH'] or 0:.4f}")
        score = record["LEVEL_2/mAPH"]
        if score is not None and (self.best is None or score > self.best):
            self.best = score
            state = self.state()
            state["model"] = model.state_dict()
            save_checkpoint(self.ckpt_dir / "best.pt", state)
        self.model.train()


def _float32(outputs: dict) -> dict:
    """AMP outputs back to float32 for the losses (matching and GIoU are precision-sensitive)."""
    def conv(x):
        if isinstance(x, torch.Tensor) and x.is_floating_point():
            return x.float()
        if isinstance(x, dict):
            return {k: conv(v) for k, v in x.items()}
        if isinstance(x, list):
            return [conv(v) for v in x]
        return x
    return conv(outputs)


def replace_train(cfg: Config, **changes) -> Config:
    """A copy of ``cfg`` with ``train`` fields changed (CLI overrides)."""
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **changes))
