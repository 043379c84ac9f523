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
from conquer.losses.criterion import SetCriterion
from conquer.models.detector import ConQueR
from conquer.models.direction_head import BoxEndsDirection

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
    model = ConQueR(cfg).train()
    assert model.direction_stride == 2 and 2 in model.backbone.out_strides
    batch = collate([_sample(cfg, 1), _sample(cfg, 2)], model.coder)
    out = model(batch)
    assert out.enc.direction is None
    logits, valid = out.direction_gt.logits, out.direction_gt.valid
    assert logits.shape == valid.shape == (2, 4) and valid.all()
    for h in out.heads:
        assert h.direction.shape == h.logits.shape[:2]
    torch.nn.functional.softplus(logits[valid]).sum().backward()
    stem = next(model.backbone.stem.parameters())
    assert stem.grad is not None and stem.grad.abs().sum() > 0
    # In the criterion: the GT term and per-class direction sums.
    crit = SetCriterion(cfg.model, model.coder)
    result = crit(model(batch), batch["targets"], 8)
    assert result.terms["gt/direction"] > 0 and any(k.startswith("dirstat/") for k in result.stats)
    assert not any(k.startswith("dirstat/") for k in result.terms)  # statistics beside the losses


def test_the_ends_head_needs_the_axis_regression():
    cfg = _ends_cfg()
    with pytest.raises(ConfigError, match="heading_regression"):
        dataclasses.replace(cfg.model, loss=dataclasses.replace(cfg.model.loss, heading_regression="code"))


def _object(seed: int = 3) -> torch.Tensor:
    """Voxels of an object: a tall back (u < 0) and a low front, in a box at the origin heading +x."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(40, generator=g, dtype=torch.float64) * 2 - 1
    z = torch.where(u < 0, torch.rand(40, generator=g, dtype=torch.float64) * 1.7,
                    torch.rand(40, generator=g, dtype=torch.float64) * 0.8)
    return torch.stack([u * 0.4, torch.rand(40, generator=g, dtype=torch.float64) * 0.6 - 0.3, z,
                        torch.rand(40, generator=g, dtype=torch.float64), torch.zeros(40, dtype=torch.float64)], -1)


def test_the_points_head_turns_its_scores_with_the_box():
    """The same PointNet scores every candidate heading, so moving and turning the object and
    its box together leaves the scores as they were, and turning the box alone by k steps
    rolls them by k: the heading it picks is the same whatever heading the box came with."""
    from conquer.models.direction_points import BoxPointsHeading
    from conquer.ops.box_coder import best_heading

    torch.manual_seed(0)
    head = BoxPointsHeading(3, bins=8, neighbours=16, hidden=16).double()
    pts, valid = _object(), torch.ones(1, 40, dtype=torch.bool)
    box = torch.tensor([[[0.0, 0.0, 0.85, 0.8, 0.6, 1.7, 0.3]]], dtype=torch.float64)
    cls = torch.tensor([[[0.0, 1.0, 0.0]]], dtype=torch.float64)
    scores = head(pts[None], valid, box, cls)
    assert scores.shape == (1, 1, 8) and scores.std() > 1e-6
    angle, shift = 1.1, torch.tensor([5.0, -3.0], dtype=torch.float64)
    rot = torch.tensor([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]], dtype=torch.float64)
    moved = pts.clone()
    moved[:, :2] = pts[:, :2] @ rot.T + shift
    moved_box = box.clone()
    moved_box[..., :2] += shift
    moved_box[..., 6] += angle
    torch.testing.assert_close(head(moved[None], valid, moved_box, cls), scores, rtol=0, atol=1e-10)
    stepped = box.clone()
    stepped[..., 6] += 3 * 2 * math.pi / 8
    torch.testing.assert_close(head(pts[None], valid, stepped, cls), scores.roll(-3, -1), rtol=0, atol=1e-10)
    torch.testing.assert_close(best_heading(stepped[..., 6], head(pts[None], valid, stepped, cls)),
                               best_heading(box[..., 6], scores), rtol=0, atol=1e-10)
    assert (head(pts[None], valid, box, cls.roll(1, -1)) - scores).abs().max() > 1e-6  # the class is read


def test_voxel_detr_with_the_points_head():
    """The last layer's boxes get heading scores; in training the GT boxes, each shown at a
    random heading, with their own heading's candidate as the target; the head's gradient
    stays in the head; predict() gives the best candidate heading."""
    from conquer.ops.box_coder import best_heading, heading_bin

    cfg = _ends_cfg()
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(
        cfg.model, direction=dataclasses.replace(cfg.model.direction, head="points")))
    torch.manual_seed(0)
    model = ConQueR(cfg).train()
    assert model.direction_stride is None
    batch = collate([_sample(cfg, 1), _sample(cfg, 2)], model.coder)
    out = model(batch)
    scores, target, valid = out.heading_gt.scores, out.heading_gt.target, out.heading_gt.valid
    bins = cfg.model.direction.bins
    assert scores.shape == (2, 4, bins) and target.shape == (2, 4) and valid.all() and out.enc.direction is None
    assert ((target >= 0) & (target < bins)).all()
    assert out.heads[-1].heading_scores.shape == (*out.heads[-1].logits.shape[:2], bins)
    assert all(h.direction is None and h.heading_scores is None for h in out.heads[:-1])
    torch.nn.functional.cross_entropy(scores[valid], target[valid]).backward()
    assert all(p.grad is not None for p in model.direction_head.parameters())
    assert all(p.grad is None for p in model.backbone.parameters())  # it reads the input voxels
    crit = SetCriterion(cfg.model, model.coder)
    result = crit(model(batch), batch["targets"], 8)
    parts = result.terms
    assert parts["gt/direction"] > 0 and "dec2/direction" in parts and "dec0/direction" not in parts
    assert {k.rsplit("/", 1)[1] for k in result.stats} == {"n", "correct", "aph"}
    model.eval()
    with torch.no_grad():
        head = model(batch).heads[-1]
        pred = model.predict(batch, max_detections=5)[0]
    top = head.logits[0].sigmoid().flatten().topk(5).indices // head.logits.shape[-1]
    want = best_heading(model.coder.decode(head.codes[0, top])[:, 6], head.heading_scores[0, top])
    torch.testing.assert_close(pred["boxes"][:, 6], want)
    # The target is the candidate nearest the GT: a quarter turn away at 16 bins is bin 4 (or 12 back).
    assert heading_bin(torch.tensor([0.0]), torch.tensor([math.pi / 2]), 16).item() == 4
    assert heading_bin(torch.tensor([0.0]), torch.tensor([-math.pi / 2]), 16).item() == 12
