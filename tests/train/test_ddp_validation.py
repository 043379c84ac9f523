"""Shared validation (gloo, 2 CPU processes): every rank predicts its share of the val frames, rank 0
joins them; the run validates what one process with the same global batch validates."""

from __future__ import annotations

import dataclasses
import json
import os
import socket
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
import torch.multiprocessing as mp

from conquer.box_table import PREDICT_META
from conquer.checkpoint import save_checkpoint
from conquer.config import Config, replace_train
from conquer.models.detector import ConQueR
from conquer.train.trainer import Trainer, TrainOptions
from conquer.train.validation import frame_share

STEPS = 2


def _cfg(cfg: Config, batch_size: int) -> Config:
    # lr 0: the weights stay as initialised, so both runs validate the same model (training-mode
    # BatchNorm normalises each rank's shard on its own, so any step would part the two runs).
    # Precise BN then recomputes the statistics on the same global batches in both.
    cfg = replace_train(cfg, batch_size=batch_size, workers=0, log_every=1, checkpoint_every=STEPS,
                        eval_every_epochs=0, precise_bn_batches=2)
    return replace_train(cfg, optim=dataclasses.replace(cfg.train.optim, lr=0.0))


def _confident_init(cfg: Config, path: Path) -> Path:
    """Initial weights whose decoder scores clear eval's 0.1 threshold (a fresh model's focal
    prior scores ~0.01, so nothing would be selected): false positives to count and rank."""
    torch.manual_seed(0)
    model = ConQueR(cfg)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.startswith("decoder.heads.") and name.endswith("cls.layers.2.bias"):
                p += 4.0
    return save_checkpoint(path, {"model": model.state_dict()})


def _train(cfg: Config, train: Path, val: Path, run_dir: Path, init: Path) -> list[dict]:
    opts = TrainOptions(cache=train, run_dir=run_dir, val=val, max_steps=STEPS, device="cpu", threads=1, init=init)
    return Trainer(cfg, opts).run().val_history


def _worker(rank: int, world: int, port: int, cfg: Config, train: str, val: str, run_dir: str, init: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank), LOCAL_WORLD_SIZE=str(world))
    history = _train(cfg, Path(train), Path(val), Path(run_dir), Path(init))
    Path(run_dir, f"history{rank}.json").write_text(json.dumps(history))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_frame_shares_cover_the_split_in_order():
    for n, world in [(9, 2), (3, 4), (40, 8), (0, 2)]:
        shares = [frame_share(n, r, world) for r in range(world)]
        assert [i for s in shares for i in s] == list(range(n))


def _flat(tree, prefix: str = "") -> dict:
    """A nested metrics.json as {"a/b/c": leaf}."""
    if not isinstance(tree, dict):
        return {prefix: tree}
    return {k: v for key, sub in tree.items() for k, v in _flat(sub, f"{prefix}/{key}").items()}


def _rows(path: Path) -> dict[str, np.ndarray]:
    """A prediction file's columns, rows ordered by frame (in the file's order), label and position.

    Within a frame the file orders pairs by score; this untrained model's scores are
    near-tied, and another batching (2 frames per batch in one process, 1 per rank) moves
    them by ~1e-7, enough to swap neighbours: the rows are compared in an order that
    does not depend on the scores (positions rounded to 1 cm, far below the BEV cells).
    """
    table = pq.read_table(path)
    cols = {n: table.column(n).to_numpy(zero_copy_only=False) for n in table.column_names}
    _, first = np.unique(cols["frame_id"], return_index=True)
    frame_rank = {f: r for r, f in enumerate(cols["frame_id"][np.sort(first)])}
    frame = np.array([frame_rank[f] for f in cols["frame_id"]])
    order = np.lexsort((np.round(cols["y"], 2), np.round(cols["x"], 2), cols["label"], frame))
    return {n: c[order] for n, c in cols.items()}


def test_two_ranks_validate_as_one_process(tiny_cache, tmp_path):
    cfg, train = tiny_cache("train")
    _, val = tiny_cache("val")
    init = _confident_init(cfg, tmp_path / "init.pt")
    one = _train(_cfg(cfg, 2), train, val, tmp_path / "one", init)
    two = tmp_path / "two"
    mp.start_processes(_worker, args=(2, _free_port(), _cfg(cfg, 1), str(train), str(val), str(two), str(init)),
                       nprocs=2, join=True, start_method="spawn")
    histories = [json.loads((two / f"history{r}.json").read_text()) for r in range(2)]
    assert histories[0] == histories[1]  # every rank has rank 0's result
    assert [r["step"] for r in one] == [r["step"] for r in histories[0]] == [STEPS]
    for key, value in one[0].items():
        assert histories[0][0][key] == pytest.approx(value, abs=1e-6), key
    one_val, two_val = tmp_path / "one" / "val", two / "val"
    a, b = (pq.read_schema(d / "predictions.parquet") for d in (one_val, two_val))
    assert a == b and a.metadata == b.metadata and PREDICT_META in a.metadata
    assert not (two_val / "parts").exists()
    rows_one, rows_two = _rows(one_val / "predictions.parquet"), _rows(two_val / "predictions.parquet")
    assert len(rows_one["score"]) == len(rows_two["score"]) == 9 * 300
    for name, x in rows_one.items():
        if x.dtype.kind == "f":
            np.testing.assert_allclose(rows_two[name], x, rtol=1e-6, atol=1e-6, err_msg=name)
        else:
            assert (rows_two[name] == x).all(), name
    # Every number eval wrote (AP, counts of predictions and false positives, ...), but the file's path and hash.
    m1, m2 = (_flat(json.loads((d / "score0.1" / "metrics.json").read_text())) for d in (one_val, two_val))
    for key in ("/meta/predictions", "/meta/predictions_sha256"):
        assert m1.pop(key) != m2.pop(key)
    assert m1.keys() == m2.keys() and m1["/sparsity/false_positives/Vehicle"] > 0
    for key, value in m1.items():
        assert m2[key] == (pytest.approx(value, abs=1e-6) if isinstance(value, float) else value), key
