"""Validation during training: predict the --val split, evaluate it as ``conquer eval`` does.

With several ranks each predicts a contiguous share of the frames into a part file beside
the predictions (``parts/``); rank 0 joins the parts in the split's order into the one
``predictions.parquet`` (the rows and metadata one process writes), evaluates it and
gives the result to every rank. The run folder must therefore be visible to every rank.
"""

from __future__ import annotations

import copy
import itertools
import shutil
from collections.abc import Callable, Iterable
from functools import partial
from pathlib import Path

import pyarrow as pa
import torch

from conquer.box_table import PREDICT_META, PredictionSource, read_parquet, write_parquet_atomic
from conquer.config import Config
from conquer.errors import ConquerError
from conquer.models.detector import ConQueR
from conquer.train.batch import to_device
from conquer.train.distributed import barrier, broadcast_buffers, rank0_object, world
from conquer.train.precise_bn import update_bn_stats


def frame_share(num_frames: int, rank: int, world_size: int) -> range:
    """The frames rank ``rank`` predicts: a contiguous share, so that joining the shares in
    rank order gives the split's order."""
    return range(rank * num_frames // world_size, (rank + 1) * num_frames // world_size)


def join_parts(parts: list[Path], out: Path) -> Path:
    """The part files, in order, as one prediction file ``out`` (what one process writes:
    the rows in the same order, one chunk, the metadata of the first part with the
    largest ``pairs_per_frame`` of the parts)."""
    for part in parts:
        if not part.exists():
            raise ConquerError(f"{part}: a rank's validation predictions are not visible to rank 0 "
                               "(the run folder must be shared by every rank)")
    tables = [read_parquet(p, "validation predictions part") for p in parts]
    sources = [PredictionSource.from_metadata(t.schema.metadata, p) for t, p in zip(tables, parts)]
    meta = dict(tables[0].schema.metadata or {})
    if all(s is not None for s in sources):
        s0 = sources[0]
        pairs = max(s.pairs_per_frame for s in sources)
        meta[PREDICT_META] = PredictionSource(s0.top_n, s0.score_floor, pairs).to_json()
    table = pa.concat_tables([t.replace_schema_metadata(None) for t in tables]).combine_chunks()
    write_parquet_atomic(table.replace_schema_metadata(meta), out)
    return out


def predict_shared(model: ConQueR, cfg: Config, val: Path, pred_path: Path, device: torch.device,
                   top_n: int, floor: float) -> None:
    """Predict ``val`` into ``pred_path``: in one process directly, with several ranks each its
    share into a part, joined by rank 0 (every rank returns once the file is complete)."""
    from conquer.data.cache import CacheSplit
    from conquer.inference import predict_split

    rank, world_size = world()
    predict = partial(predict_split, model, cfg, val, device=device, batch_size=cfg.train.batch_size, top_n=top_n,
                      score_floor=floor)
    if world_size == 1:
        predict(pred_path)
        return
    n = len(CacheSplit(val, expect=cfg.voxel).frame_ids)
    parts_dir = pred_path.parent / "parts"
    # Ranks without frames (more ranks than frames) write no part: an empty one would
    # carry a made-up pairs_per_frame into the joined file.
    parts = [parts_dir / f"rank{r}-of-{world_size}.parquet" for r in range(world_size) if frame_share(n, r, world_size)]
    if frame_share(n, rank, world_size):
        predict(parts_dir / f"rank{rank}-of-{world_size}.parquet", frames=frame_share(n, rank, world_size))
    barrier()
    if rank == 0:
        join_parts(parts, pred_path)
        shutil.rmtree(parts_dir, ignore_errors=True)


def validate_split(model: ConQueR, cfg: Config, val: Path, out_dir: Path, device: torch.device, step: int) -> dict:
    """Predict ``val`` with ``model`` into ``out_dir`` and evaluate; returns L1/L2 mAP/mAPH at
    ``step`` (rank 0's evaluation, on every rank)."""
    from conquer.eval.evaluate import run_eval
    from conquer.eval.selection import EvalConfig, covering_source

    pred_path = out_dir / "predictions.parquet"
    evaluation = EvalConfig()
    # What the file keeps must serve the validation's selection (as eval --checkpoint).
    top_n, floor = covering_source(evaluation.selection, cfg.predict.top_n, cfg.predict.score_floor)
    predict_shared(model, cfg, val, pred_path, device, top_n, floor)
    record = None
    if world()[0] == 0:
        result = run_eval(pred_path, out_dir, evaluation, cache=val, meta={"checkpoint_step": step})
        m = next(iter(result.variants.values()))
        record = {"step": step, **{f"{lv}/{k}": m[lv][k] for lv in ("LEVEL_1", "LEVEL_2") for k in ("mAP", "mAPH")}}
    return rank0_object(record, device)


def precise_bn_copy(model: ConQueR, batches: Iterable[dict], device: torch.device) -> ConQueR:
    """A copy of ``model`` whose BatchNorm statistics are re-estimated on ``batches`` (the
    model itself is untouched, so a training run's state, and its resume, stay exact)."""
    out = copy.deepcopy(model)
    update_bn_stats(out, batches, forward=lambda m, b: m(to_device(b, device)))
    return out


def shared_precise_bn_copy(model: ConQueR, batches: Callable[[], Iterable[dict]],
                           device: torch.device) -> ConQueR:
    """:func:`precise_bn_copy` on rank 0, its statistics given to every rank (the weights
    already agree under DDP), so that every rank validates the same model."""
    out = precise_bn_copy(model, batches(), device) if world()[0] == 0 else copy.deepcopy(model)
    broadcast_buffers(out)  # a no-op in one process
    return out


def validation_line(record: dict) -> str:
    """The log line of one validation."""
    return (f"val step {record['step']}: L2 mAP {record['LEVEL_2/mAP'] or 0:.4f} "
            f"mAPH {record['LEVEL_2/mAPH'] or 0:.4f}")


def precise_bn_model(model: ConQueR, batches: int, loader: Callable[[], Iterable[dict]],
                     device: torch.device) -> ConQueR:
    """The model to validate / keep as best.pt: with ``train.precise_bn_batches`` = ``batches`` > 0
    a copy whose BatchNorm statistics are re-estimated on the first that many of ``loader()``'s
    batches (the same on every rank: :func:`shared_precise_bn_copy`); else the model itself."""
    if batches <= 0:
        return model
    return shared_precise_bn_copy(model, lambda: itertools.islice(iter(loader()), batches), device)
