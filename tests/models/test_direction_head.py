"""The box-ends direction head: exactly antisymmetric under a half turn, reads the two ends,
trains its features, and replaces the box MLP's direction slot in Voxel-DETR."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from conquer.config import load_config
from conquer.data.dataset import Sample, collate
from conquer.errors import ConfigError
from conquer.losses.detection import DetectionCriterion
from conquer.models.direction_head import BoxEndsDirection
from conquer.models.voxel_detr import VoxelDETR

REPO = Path(__file__).resolve().parents[2]


def _boxes(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    centre = torch.rand(1, n, 2, generator=g, dtype=torch.float64) * 0.6 + 0.2
    size = torch.rand(1, n, 2, generator=g, dtype=torch.float64) * 0.1 + 0.02
    angle = (torch.rand(1, n, 1, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    return torch.cat([centre, size, angle], -1)


def _head(**kw) -> BoxEndsDirection:
    torch.manual_seed(0)
    return BoxEndsDirection(in_channels=6, channels=8, points=(2, 3), hidden=16, **kw).double().eval()


@pytest.mark.parametrize("min_half", [0.0, 0.05])
def test_a_half_turn_gives_exactly_the_opposite_logit(min_half):
    head = _head(min_half_length=min_half)
    fmap = head.project(torch.randn(1, 6, 20, 20, dtype=torch.float64))
    boxes = _boxes(12, seed=1)
    turned = boxes.clone()
    turned[..., 4] += math.pi
    a, b = head(fmap, boxes), head(fmap, turned)
    assert a.shape == (1, 12) and a.abs().min() > 1e-6
    torch.testing.assert_close(b, -a, rtol=0, atol=1e-12)


def test_it_reads_the_ends_of_the_box():
    """A feature blob in the box's front half: the ends term says so, and the blob at the
    other end (the map turned by pi about the box centre) says the opposite."""
    head = _head()
    with torch.no_grad():
        torch.nn.init.zeros_(head.front.layers[-1].weight)
        torch.nn.init.zeros_(head.front.layers[-1].bias)  # the centre term off: the ends alone
        fmap = torch.zeros(1, 8, 40, 40, dtype=torch.float64)
        fmap[:, :, 19:21, 20:23] = 1.0  # the front (+x) half of a box centred on (0.5, 0.5)
        box = torch.tensor([[[0.5, 0.5, 0.15, 0.05, 0.0]]], dtype=torch.float64)
        blank = head(torch.zeros_like(fmap), box)
        facing = head(fmap, box)
        flipped = head(torch.flip(fmap, dims=[-1, -2]), box)  # the map's centre is the box's
    assert blank.abs().item() < 1e-12  # an empty map: no preference
    assert abs(facing.item()) > 1e-6
    torch.testing.assert_close(flipped, -facing, rtol=0, atol=1e-9)


def test_the_centre_term_is_a_front_vector_dotted_with_the_heading():
    """On a uniform map the two halves read alike: the logit is -f(centre) . (cos h, sin h), a
    sinusoid of the heading, zero where the heading is across the front vector."""
    head = _head()
    fmap = torch.full((1, 8, 40, 40), 0.7, dtype=torch.float64)
    angles = torch.linspace(-math.pi, math.pi, 13, dtype=torch.float64)
    boxes = torch.tensor([0.5, 0.5, 0.15, 0.05, 0.0], dtype=torch.float64).repeat(1, 13, 1)
    boxes[0, :, 4] = angles
    with torch.no_grad():
        got = head(fmap, boxes)[0]
        vec = head.front(torch.full((8,), 0.7, dtype=torch.float64))
    torch.testing.assert_close(got, -(vec[0] * angles.cos() + vec[1] * angles.sin()), rtol=0, atol=1e-12)


def test_gradient_reaches_the_features():
    head = _head()
    raw = torch.randn(1, 6, 20, 20, dtype=torch.float64, requires_grad=True)
    head(head.project(raw), _boxes(5, seed=2)).sum().backward()
    assert raw.grad is not None and raw.grad.abs().sum() > 0
    # Every weight learns; the last layer's bias cancels in the difference of the two orderings.
    assert all(lin.weight.grad.abs().sum() > 0 for lin in head.score.layers)


def _ends_cfg():
    cfg = load_config(REPO / "configs" / "voxel_detr_tiny.toml")
    return dataclasses.replace(cfg, model=dataclasses.replace(
        cfg.model, direction=dataclasses.replace(cfg.model.direction, head="ends")))


def _sample(cfg, seed: int) -> Sample:
    rng = np.random.default_rng(seed)
    nx, ny, nz = cfg.voxel.grid_size
    coords = np.unique(np.stack([rng.integers(0, nz, 3000), rng.integers(0, ny, 3000), rng.integers(0, nx, 3000)],
                                1), axis=0).astype(np.int32)
    boxes = np.concatenate([rng.uniform(-20, 20, (4, 2)), np.full((4, 1), 0.9), rng.uniform(0.8, 4.5, (4, 3)),
                            rng.uniform(-3, 3, (4, 1))], 1).astype(np.float32)
    return Sample("s/1", coords, rng.normal(size=(len(coords), 5)).astype(np.float32), boxes, rng.integers(0, 3, 4))


def test_voxel_detr_with_the_ends_head_trains_the_backbone_through_it():
    """The head reads the finest backbone stage: its GT-box loss alone reaches the backbone's
    first layer; every decoder layer's direction comes from it, the proposals have none."""
    cfg = _ends_cfg()
    torch.manual_seed(0)
    model = VoxelDETR(cfg).train()
    assert model.direction_stride == 2 and 2 in model.backbone.out_strides
    batch = collate([_sample(cfg, 1), _sample(cfg, 2)], model.coder)
    out = model(batch)
    assert "direction" not in out["enc"]
    logits, valid = out["direction_gt"]
    assert logits.shape == valid.shape == (2, 4) and valid.all()
    for h in out["heads"]:
        assert h["direction"].shape == h["logits"].shape[:2]
    torch.nn.functional.softplus(logits[valid]).sum().backward()
    stem = next(model.backbone.stem.parameters())
    assert stem.grad is not None and stem.grad.abs().sum() > 0
    # In the criterion: the GT term and per-class direction sums.
    crit = DetectionCriterion(model.num_classes, cfg.model.loss, model.coder)
    _, parts, _ = crit(model(batch), batch["targets"], 8)
    assert parts["gt/direction"] > 0 and any(k.startswith("dirstat/") for k in parts)


def test_the_ends_head_needs_the_axis_regression():
    cfg = _ends_cfg()
    with pytest.raises(ConfigError, match="heading_regression"):
        dataclasses.replace(cfg.model, loss=dataclasses.replace(cfg.model.loss, heading_regression="code"))
