"""The training loop: run directory, checkpoints, exact resume, validation, DDP.

``runs/<name>/``::

    config.toml          the resolved config (every value, defaults included)
    checkpoints/         last.pt (every ``checkpoint_every`` steps and at the end),
                         step_<N>.pt (every ``keep_every``), best.pt (best val mAPH/L2)
    metrics.jsonl        one JSON object per logged step (loss parts, lr, frames/s) and
                         per validation (``"val"``: L1/L2 mAP/mAPH)
    eval/                the last validation's ``conquer eval`` output
    tensorboard/         with ``--tensorboard``: the same scalars as TensorBoard events

Resume restores model, optimiser, scheduler, AMP scaler, RNG states and the position in
the data order (epoch, batch), so an interrupted run continues exactly where it stopped.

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
from conquer.train.optim import build_optimizer, build_scheduler
from conquer.train.sampler import EpochBatchSampler, steps_per_epoch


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
        self.total_steps = opts.max_steps if opts.max_steps else t.epochs * self.spe
        self.planned_epochs = math.ceil(self.total_steps / self.spe)
        self.dataset.total_epochs = self.planned_epochs  # GT-Aug fade: the last epoch(s) of this run
        self.dataset.steps_per_epoch = self.spe
        seed_everything(t.seed)
        self.model = VoxelDETR(cfg).to(self.device)
        self.criterion = build_criterion(self.model.num_classes, cfg.model.loss, self.model.coder, cfg.model.contrast)
        self.optimizer = build_optimizer(self.model, t.optim)
        self.scheduler = build_scheduler(self.optimizer, t.optim, self.total_steps)
        self.use_amp = t.amp and self.device.type == "cuda"
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.use_amp)
        self.step = 0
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
        if state.get("total_steps") != self.total_steps:
            raise TrainingError(
                f"{path} planned {state.get('total_steps')} steps, this call plans {self.total_steps}: resume with "
                "the same --max-steps / epochs (the schedule depends on it)")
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
        return DataLoader(self.dataset, batch_sampler=sampler, num_workers=t.workers,
                          collate_fn=partial(collate, coder=self.model.coder), pin_memory=self.device.type == "cuda")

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
        t_start = time.perf_counter()
        stopped = None
        last_ckpt: Path | None = self.ckpt_dir / "last.pt" if self.opts.resume else None
        window_t, window_frames = time.perf_counter(), 0
        self.model.train()
        while self.step < self.total_steps and stopped is None:
            epoch, start = divmod(self.step, self.spe)
            for batch in self._loader(epoch, start):
                loss, parts = self.train_step(batch)
                window_frames += len(batch["frame_ids"]) * self.world_size
                now = time.perf_counter()
                fps = window_frames / max(now - window_t, 1e-9)
                lr = self.optimizer.param_groups[0]["lr"]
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
                        self._validate_and_keep_best(metrics_file)
                        window_t, window_frames = time.perf_counter(), 0  # frames/s without validation time
                if self.step % t.checkpoint_every == 0 or done or over_time:
                    last_ckpt = self.save("last.pt") or last_ckpt
                self.on_step(info)
                if over_time and not done:
                    stopped = f"time limit reached at step {self.step}"
                    self.on_event(stopped + " (checkpoint written; --resume continues)")
                    break
                if done:
                    break
        if self.tb is not None:
            self.tb.close()
        best = self.ckpt_dir / "best.pt"
        return TrainResult(self.run_dir, self.step, last_ckpt, best if best.exists() else None, self.val_history, stopped)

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
