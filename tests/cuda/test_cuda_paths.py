"""CUDA against CPU on the same inputs: spconv, BoxAttention, a detector forward; AMP
training steps stay finite. Skipped without a GPU (see conftest.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from conquer.config import load_config
from conquer.models.box_attention import BoxAttention
from conquer.models.detector import ConQueR
from conquer.models.sparse_resnet import SparseResNet3d
from conquer.ops.sparse_backend import BACKEND
from tests.cuda.conftest import DEVICE_NAME

pytestmark = pytest.mark.cuda
REPO = Path(__file__).resolve().parents[2]
DEVICE = torch.device(DEVICE_NAME)
GRID = (128, 128, 16)
#: Tests that run the sparse layers on the CPU too (the reference side): not under spconv-triton, whose
#: parity test_sparse_parity.py checks against golden spconv CPU outputs instead.
needs_cpu_sparse = pytest.mark.skipif(not BACKEND.cpu, reason=f"{BACKEND.name} has no CPU path: "
                                      "tests/cuda/test_sparse_parity.py compares it with spconv's CPU outputs")


def _voxels(n: int = 4000, batch_size: int = 2, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    nx, ny, nz = GRID
    coords = []
    for b in range(batch_size):
        flat = torch.randperm(nz * ny * nx, generator=g)[: n // batch_size]
        coords.append(torch.stack([torch.full_like(flat, b), flat // (ny * nx), flat // nx % ny, flat % nx], 1))
    return torch.randn(n, 5, generator=g), torch.cat(coords).int()


@needs_cpu_sparse
def test_sparse_backbone_cuda_matches_cpu():
    torch.manual_seed(0)
    model = SparseResNet3d(5, (16, 16, 32), (64, 128, 256), (2, 2, 2), grid_size=GRID).eval()
    feats, coords = _voxels()
    with torch.no_grad():
        cpu = model(feats, coords, batch_size=2)
        gpu = model.to(DEVICE)(feats.to(DEVICE), coords.to(DEVICE), batch_size=2)
    for s in cpu:
        torch.testing.assert_close(gpu[s].cpu(), cpu[s], rtol=1e-3, atol=1e-4)


@pytest.mark.parametrize("rotation", [False, True])
def test_box_attention_cuda_matches_cpu(rotation):
    torch.manual_seed(0)
    module = BoxAttention(d_model=64, num_heads=4, num_points=5, with_rotation=rotation)
    g = torch.Generator().manual_seed(1)
    query, value = torch.randn(2, 50, 64, generator=g), torch.randn(2, 64, 32, 40, generator=g)
    parts = [torch.rand(2, 50, 2, generator=g), torch.rand(2, 50, 2, generator=g) * 0.3 + 0.05]
    if rotation:
        parts.append((torch.rand(2, 50, 1, generator=g) * 2 - 1) * torch.pi)
    ref = torch.cat(parts, -1)
    with torch.no_grad():
        cpu = module(query, value, ref)
        gpu = module.to(DEVICE)(query.to(DEVICE), value.to(DEVICE), ref.to(DEVICE))
    torch.testing.assert_close(gpu.cpu(), cpu, rtol=1e-4, atol=1e-5)


@needs_cpu_sparse
@pytest.mark.parametrize("config", ["voxel_detr_tiny", "conquer_tiny"])
def test_detector_forward_cuda_matches_cpu(config):
    cfg = load_config(REPO / "configs" / f"{config}.toml")
    torch.manual_seed(0)
    model = ConQueR(cfg).eval()
    nx, ny, nz = cfg.voxel.grid_size
    g = torch.Generator().manual_seed(2)
    flat = torch.randperm(nx * ny * nz, generator=g)[:3000]
    coords = torch.stack([torch.zeros_like(flat), flat // (ny * nx), flat // nx % ny, flat % nx], 1).int()
    batch = {"voxel_coords": coords, "voxel_features": torch.randn(3000, 5, generator=g), "batch_size": 1}
    with torch.no_grad():
        cpu = model.predict(batch, max_detections=100)
        model = model.to(DEVICE)
        gpu = model.predict({**batch, "voxel_coords": coords.to(DEVICE),
                             "voxel_features": batch["voxel_features"].to(DEVICE)}, max_detections=100)
    # Sorted: near-equal scores may swap places between devices.
    torch.testing.assert_close(gpu[0]["scores"].cpu().sort().values, cpu[0]["scores"].sort().values,
                               rtol=1e-3, atol=1e-4)


@pytest.mark.parametrize("config", ["voxel_detr_tiny", "conquer_tiny"])
def test_amp_training_steps_are_finite(config, tiny_cache, tmp_path):
    from conquer.config import replace_train
    from conquer.train.trainer import Trainer, TrainOptions

    _, split = tiny_cache("train")  # conquer_tiny shares voxel_detr_tiny's voxel grid
    cfg = replace_train(load_config(REPO / "configs" / f"{config}.toml"), batch_size=2, workers=0, amp=True)
    trainer = Trainer(cfg, TrainOptions(cache=split, run_dir=tmp_path / config, max_steps=4, device=DEVICE_NAME))
    assert trainer.use_amp == (DEVICE_NAME == "cuda")
    result = trainer.run()
    assert result.steps == 4 and result.last_checkpoint.exists()
