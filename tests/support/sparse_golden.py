"""Golden outputs of the sparse layers, for backend parity without both backends on one machine.

Each case (a layer kind the model uses, and the tiny config's backbone) runs on inputs and weights
drawn from numpy's PCG64 (stable across numpy and torch versions, and independent of either
backend's weight init), forward and backward (the gradient of ``sum(dense(out) * G)`` for a fixed
``G``, w.r.t. the input features and the weights). Outputs are compared as dense grids, which do
not depend on the order a backend gives its output sites in.

``tests/golden/sparse_layers.npz`` holds what spconv computes on the CPU; write it again with
``python -m tests.support.sparse_golden`` (with spconv as the backend) when a case changes.
``tests/ops/test_sparse_golden.py`` checks spconv on the CPU against it, and
``tests/cuda/test_sparse_parity.py`` every backend that serves CUDA, fp32 and AMP.
"""

from __future__ import annotations

import types
from pathlib import Path

import numpy as np
import torch

GOLDEN = Path(__file__).resolve().parents[1] / "golden" / "sparse_layers.npz"
REPO = Path(__file__).resolve().parents[2]
#: Layer cases: the grid (z, y, x), batch and sites of their input.
LAYER_GRID, LAYER_BATCH, LAYER_SITES, LAYER_IN, LAYER_OUT = (9, 24, 24), 2, 600, 4, 8
#: The backbone case: the tiny config's backbone on a smaller grid (x, y, z), so its maps stay small.
BACKBONE_GRID, BACKBONE_SITES = (64, 64, 20), 1500
LAYERS = ("subm", "strided", "z_reduce", "dense")


def _rng(case: str) -> np.random.Generator:
    return np.random.default_rng(sum(map(ord, case)))


def _sites(rng: np.random.Generator, grid: tuple[int, int, int], batch: int, n: int) -> np.ndarray:
    """``n`` distinct (batch, z, y, x) sites [n, 4] int32."""
    d, h, w = grid
    flat = rng.choice(batch * d * h * w, size=n, replace=False)
    b, rest = np.divmod(flat, d * h * w)
    z, rest = np.divmod(rest, h * w)
    y, x = np.divmod(rest, w)
    return np.stack([b, z, y, x], 1).astype(np.int32)


def _layer(api: types.ModuleType, case: str) -> torch.nn.Module:
    if case == "subm":
        return api.SubMConv3d(LAYER_IN, LAYER_OUT, 3, padding=1, bias=False, indice_key="golden")
    if case == "strided":
        return api.SparseConv3d(LAYER_IN, LAYER_OUT, 3, stride=2, padding=1, bias=False)
    if case == "z_reduce":  # the backbone's height-halving conv before the BEV fold
        return api.SparseConv3d(LAYER_IN, LAYER_OUT, (3, 1, 1), stride=(2, 1, 1), padding=(1, 0, 0), bias=False)
    return api.SparseSequential()  # "dense": the input alone, made dense


def fill_parameters(module: torch.nn.Module, rng: np.random.Generator) -> None:
    """Every parameter and BatchNorm statistic from ``rng``, in state-dict order (a conv's weight
    uniform in +-1/sqrt(fan-in), BN weights and variances near 1, shifts and means near 0)."""
    state = module.state_dict()
    for key, value in state.items():
        if not value.is_floating_point():
            continue
        shape = tuple(value.shape)
        if key.endswith("running_var") or (key.endswith("weight") and len(shape) == 1):
            draw = rng.uniform(0.5, 1.5, shape)
        elif len(shape) == 1:
            draw = rng.uniform(-0.2, 0.2, shape)
        else:
            fan_in = int(np.prod(shape[1:]))
            draw = rng.uniform(-1.0, 1.0, shape) / np.sqrt(fan_in)
        state[key] = torch.from_numpy(draw.astype(np.float32))
    module.load_state_dict(state)


def layer_inputs(case: str) -> dict[str, np.ndarray]:
    """The case's input sites, features and output weighting ``G`` (drawn once per case)."""
    rng = _rng(case)
    sites = _sites(rng, LAYER_GRID, LAYER_BATCH, LAYER_SITES)
    feats = rng.standard_normal((LAYER_SITES, LAYER_IN)).astype(np.float32)
    return {"sites": sites, "features": feats, "seed_rng": rng.integers(0, 2**31, 2)}


def run_layer(api: types.ModuleType, case: str, device: torch.device, amp: bool = False) -> dict[str, np.ndarray]:
    """Forward (dense output) and backward (input-feature and weight gradients) of one layer case."""
    inputs = layer_inputs(case)
    rng = np.random.default_rng(inputs["seed_rng"])
    layer = _layer(api, case)
    fill_parameters(layer, rng)
    layer = layer.to(device).train()
    feats = torch.from_numpy(inputs["features"]).to(device).requires_grad_(True)
    x = api.SparseConvTensor(feats, torch.from_numpy(inputs["sites"]).to(device), list(LAYER_GRID), LAYER_BATCH)
    with torch.autocast(device.type, enabled=amp):
        dense = layer(x).dense()
    weighting = torch.from_numpy(rng.standard_normal(tuple(dense.shape)).astype(np.float32)).to(device)
    (dense.float() * weighting).sum().backward()
    out = {"out": dense.float(), "grad_features": feats.grad}
    if case != "dense":
        out["grad_weight"] = layer.weight.grad
    return {k: v.detach().cpu().numpy() for k, v in out.items()}


def backbone(device: torch.device) -> torch.nn.Module:
    """The tiny config's backbone (its layout, on :data:`BACKBONE_GRID`) with weights from PCG64."""
    from conquer.config import load_config
    from conquer.models.sparse_resnet import SparseResNet3d

    b = load_config(REPO / "configs" / "voxel_detr_tiny.toml").model.backbone
    model = SparseResNet3d(5, b.stem_channels, b.stage_channels, b.blocks_per_stage, BACKBONE_GRID,
                           stem_stride=b.stem_stride, z_pad=b.z_pad, z_reduce=b.z_reduce, bn_eps=b.bn_eps)
    fill_parameters(model, _rng("backbone"))
    return model.to(device).eval()  # BN from its (drawn) statistics: no batch dependence


def run_backbone(device: torch.device, amp: bool = False) -> dict[str, np.ndarray]:
    """The backbone's dense BEV maps, and the gradients of the input features and of the first
    and last convs' weights."""
    rng = _rng("backbone-inputs")
    nx, ny, nz = BACKBONE_GRID
    sites = _sites(rng, (nz, ny, nx), 1, BACKBONE_SITES)
    feats = torch.from_numpy(rng.standard_normal((BACKBONE_SITES, 5)).astype(np.float32)).to(device)
    feats.requires_grad_(True)
    model = backbone(device)
    with torch.autocast(device.type, enabled=amp):
        maps = model(feats, torch.from_numpy(sites).to(device), batch_size=1)
    loss = sum((m.float() * torch.from_numpy(rng.standard_normal(tuple(m.shape)).astype(np.float32)).to(device)).sum()
               for _, m in sorted(maps.items()))
    loss.backward()
    convs = [(name, p) for name, p in model.named_parameters() if p.dim() == 5]
    out = {f"out_{s}": m.float() for s, m in maps.items()}
    out.update(grad_features=feats.grad, grad_first=convs[0][1].grad, grad_last=convs[-1][1].grad)
    return {k: v.detach().cpu().numpy() for k, v in out.items()}


def compute_all(api: types.ModuleType, device: torch.device, amp: bool = False) -> dict[str, np.ndarray]:
    """Every case, flattened to ``case/name`` keys."""
    out = {f"{case}/{k}": v for case in LAYERS for k, v in run_layer(api, case, device, amp).items()}
    out.update({f"backbone/{k}": v for k, v in run_backbone(device, amp).items()})
    return out


def relative_error(got: np.ndarray, want: np.ndarray) -> float:
    """``max |got - want| / max |want|``: the error on the scale of the output, which near-zero
    entries (cancellations summed in another order) do not blow up."""
    scale = float(np.max(np.abs(want))) or 1.0
    return float(np.max(np.abs(got.astype(np.float64) - want))) / scale


def main() -> None:
    from conquer.ops.sparse_backend import BACKEND, spconv

    if BACKEND.name != "spconv":
        raise SystemExit(f"the golden outputs are spconv's on the CPU; the backend is {BACKEND.name}")
    results = compute_all(spconv, torch.device("cpu"))
    GOLDEN.parent.mkdir(parents=True, exist_ok=True)
    tmp = GOLDEN.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, spconv_version=np.array(BACKEND.version), **results)
    tmp.replace(GOLDEN)
    print(f"wrote {GOLDEN} ({GOLDEN.stat().st_size / 1024:.0f} KiB, {len(results)} arrays, spconv {BACKEND.version})")


if __name__ == "__main__":
    main()
