from __future__ import annotations

import numpy as np
import pytest
import torch

from conquer.ops.nms import pair_iou, rotated_nms


def _naive_nms(boxes, scores, group, thr, mode):
    """Textbook greedy NMS, one box at a time (the reference)."""
    order = sorted(range(len(boxes)), key=lambda k: -scores[k])
    kept: list[int] = []
    keep = np.zeros(len(boxes), dtype=bool)
    for k in order:
        ok = True
        for q in kept:
            if group[q] != group[k]:
                continue
            iou = pair_iou(torch.tensor(boxes[q : q + 1]), torch.tensor(boxes[k : k + 1]), mode).item()
            if iou > thr:
                ok = False
                break
        if ok:
            kept.append(k)
            keep[k] = True
    return keep


@pytest.mark.parametrize("mode", ["bev", "3d"])
@pytest.mark.parametrize("seed", range(4))
def test_matches_naive_greedy(mode, seed):
    rng = np.random.default_rng(seed)
    n = 120
    spread = 3.0 if seed % 2 else 8.0  # dense scenes make long suppression chains
    boxes = np.concatenate(
        [rng.uniform(-spread, spread, (n, 2)), rng.uniform(0, 1, (n, 1)), rng.uniform(0.5, 3, (n, 3)),
         rng.uniform(-3, 3, (n, 1))], 1
    )
    scores = rng.random(n)
    group = rng.integers(0, 3, n)
    thr = 0.2 if mode == "3d" else 0.3
    got = rotated_nms(torch.tensor(boxes), torch.tensor(scores), torch.tensor(group), thr, mode).numpy()
    want = _naive_nms(boxes, scores, group, thr, mode)
    np.testing.assert_array_equal(got, want)
    assert 0 < got.sum() < n


def test_groups_do_not_interact():
    box = torch.tensor([[0.0, 0, 0, 4, 2, 1.5, 0]] * 2)
    keep = rotated_nms(box, torch.tensor([0.9, 0.8]), torch.tensor([0, 1]))
    assert keep.tolist() == [True, True]
    keep = rotated_nms(box, torch.tensor([0.9, 0.8]), torch.tensor([0, 0]))
    assert keep.tolist() == [True, False]


@pytest.mark.parametrize("mode", ["bev", "3d"])
def test_numpy_and_torch_inputs_keep_the_same_boxes(mode):
    """Eval runs NMS on numpy arrays (no torch), the model on tensors: one code, the same result."""
    rng = np.random.default_rng(7)
    n = 400
    boxes = np.concatenate([rng.uniform(-6, 6, (n, 2)), rng.uniform(0, 1, (n, 1)), rng.uniform(0.5, 3, (n, 3)),
                            rng.uniform(-3, 3, (n, 1))], 1)
    scores = rng.random(n).astype(np.float32)
    group = rng.integers(0, 5, n)
    got_np = rotated_nms(boxes, scores, group, 0.3, mode)
    got_torch = rotated_nms(torch.from_numpy(boxes), torch.from_numpy(scores), torch.from_numpy(group), 0.3, mode)
    assert isinstance(got_np, np.ndarray) and got_np.dtype == bool
    assert 0 < got_np.sum() < n
    np.testing.assert_array_equal(got_np, got_torch.numpy())
