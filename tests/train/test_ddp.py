"""DDP on CPU (gloo): two processes give the gradients of one process on the combined batch."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from conquer.config import load_config
from conquer.data.dataset import collate
from conquer.losses.criterion import SetCriterion
from conquer.models.detector import ConQueR
from conquer.train.trainer import global_num_boxes
from tests.models.test_detector import _sample

REPO = Path(__file__).resolve().parents[2]


def _model(cfg) -> ConQueR:
    torch.manual_seed(0)
    # float64: the comparison then measures the distributed arithmetic, not float32
    # summation order (float32 differs by ~1e-5 on the FPN bias, a sum over all BEV cells).
    model = ConQueR(cfg).double()
    model.train()
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.eval()  # frozen BN: per-sample computations are independent of the batch split
    return model


def _config():
    """The tiny config with the "ends" direction head: the "points" head shows each GT box at a
    random heading, a draw that depends on how the batch is split across processes."""
    return load_config(REPO / "configs" / "voxel_detr_tiny.toml", {"model.direction.head": "ends"})


SAMPLES = [(11, 3), (12, 6)]  # (seed, GT count): unequal counts exercise the normalisation


def _loss(model, batch, num_boxes):
    crit = SetCriterion(model.cfg.model, model.coder)
    return crit(model(batch), batch["targets"], num_boxes).total


def _worker(rank: int, world: int, port: int, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        cfg = _config()
        model = _model(cfg)
        ddp = torch.nn.parallel.DistributedDataParallel(model)
        batch = collate([_sample(cfg, seed=SAMPLES[rank][0], n_gt=SAMPLES[rank][1])], model.coder)
        num_boxes = global_num_boxes(len(batch["targets"][0]["labels"]), torch.device("cpu"))
        crit = SetCriterion(cfg.model, model.coder)
        loss = crit(ddp(batch), batch["targets"], num_boxes).total
        loss.backward()
        if rank == 0:
            torch.save({n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}, out)
    finally:
        dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_match_one_process_on_the_combined_batch(tmp_path):
    out = tmp_path / "grads.pt"
    mp.start_processes(_worker, args=(2, _free_port(), str(out)), nprocs=2, join=True, start_method="spawn")
    ddp_grads = torch.load(out)

    torch.set_num_threads(1)
    cfg = _config()
    model = _model(cfg)
    batch = collate([_sample(cfg, seed=seed, n_gt=n) for seed, n in SAMPLES], model.coder)
    loss = _loss(model, batch, sum(n for _, n in SAMPLES))
    loss.backward()
    ref = {n: p.grad for n, p in model.named_parameters() if p.grad is not None}
    assert set(ref) == set(ddp_grads)
    worst = max(((ref[n] - ddp_grads[n]).abs().max() / ref[n].abs().max().clamp(min=1e-12)).item() for n in ref)
    abs_worst = max((ref[n] - ddp_grads[n]).abs().max().item() for n in ref)
    assert abs_worst < 1e-5 and worst < 1e-7, (abs_worst, worst)


def test_global_num_boxes_without_a_process_group():
    assert global_num_boxes(7, torch.device("cpu")) == 7.0
    assert global_num_boxes(0, torch.device("cpu")) == 1.0  # never divide by zero


def _count_worker(rank: int, world: int, port: int, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        value = global_num_boxes([2, 9, 0][rank], torch.device("cpu"))
        if rank == 0:
            Path(out).write_text(str(value))
    finally:
        dist.destroy_process_group()


def test_global_num_boxes_is_the_mean_over_ranks(tmp_path):
    out = tmp_path / "n.txt"
    mp.start_processes(_count_worker, args=(3, _free_port(), str(out)), nprocs=3, join=True, start_method="spawn")
    assert float(out.read_text()) == pytest.approx(11 / 3)
