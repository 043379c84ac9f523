"""The encoder (class-agnostic proposal) head's matching: among the query cells or all cells."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from conquer.config import LossConfig, ModelConfig
from conquer.losses.criterion import SetCriterion
from conquer.models.outputs import ModelOutput, ModelOutputError
from conquer.ops.box_coder import BoxCoder
from tests.support.outputs import head

CODER = BoxCoder((-40, -40, -2, 40, 40, 4))
SELECTED = [0, 1, 2]
PERFECT = 5  # not selected, but its proposal is the GT's box


def _frame() -> tuple[ModelOutput, list[dict]]:
    """One frame of 8 cells, one GT; cells 0-2 became queries with poor boxes, cell 5 did not
    and has the GT's box exactly (the best match over all cells)."""
    boxes = torch.tensor([[3.0, -5.0, 0.8, 4.5, 1.9, 1.6, 0.4]], dtype=torch.float64)
    gt = CODER.encode(boxes)
    g = torch.Generator().manual_seed(0)
    codes = gt.expand(8, 8).clone()
    codes[:, :2] += 0.05 + 0.05 * torch.rand(8, 2, generator=g, dtype=torch.float64)  # 4-8 m off
    codes[PERFECT] = gt[0]
    logits = torch.zeros(1, 8, 1, dtype=torch.float64)
    out = ModelOutput(heads=[], enc=head(logits, codes[None]), query_index=torch.tensor([SELECTED]))
    targets = [{"labels": torch.tensor([1]), "boxes": boxes, "codes": gt}]
    return out, targets


def _with_cell(out: ModelOutput, logit: float | None = None, code: torch.Tensor | None = None) -> ModelOutput:
    enc = dataclasses.replace(out.enc, logits=out.enc.logits.clone(), codes=out.enc.codes.clone())
    if logit is not None:
        enc.logits[0, PERFECT, 0] = logit
    if code is not None:
        enc.codes[0, PERFECT] = code
    return dataclasses.replace(out, enc=enc)


def test_topk_matching_sees_only_the_selected_cells():
    """Default ("topk", released code): the GT is matched to a query cell, and an unselected
    cell's box never enters the loss; its logit does, as background (focal over every cell)."""
    crit = SetCriterion(ModelConfig(loss=LossConfig()), CODER)
    out, targets = _frame()
    result = crit(out, targets, 1.0)
    total, parts, idx = result.total, result.terms, result.indices
    cells, gts = idx["enc"][0]
    assert cells.tolist()[0] in SELECTED and gts.tolist() == [0]
    moved = CODER.encode(torch.tensor([[-20.0, 10.0, 1.0, 1.0, 1.0, 1.0, -1.0]], dtype=torch.float64))[0]
    result = crit(_with_cell(out, code=moved), targets, 1.0)
    total2, idx2 = result.total, result.indices
    assert total2.item() == total.item() and idx2["enc"][0][0].tolist() == cells.tolist()
    # Its logit: the matching and the box terms stay, the class loss sees a background cell.
    result = crit(_with_cell(out, logit=-6.0), targets, 1.0)
    parts3, idx3 = result.terms, result.indices
    assert idx3["enc"][0][0].tolist() == cells.tolist()
    assert parts3["enc/bbox"] == parts["enc/bbox"] and parts3["enc/giou"] == parts["enc/giou"]
    assert parts3["enc/cls"] < parts["enc/cls"]


def test_all_cells_matching_is_the_old_assignment():
    crit = SetCriterion(ModelConfig(loss=LossConfig(encoder_matching="all_cells")), CODER)
    out, targets = _frame()
    result = crit(out, targets, 1.0)
    parts, idx = result.terms, result.indices
    assert idx["enc"][0][0].tolist() == [PERFECT]
    assert parts["enc/bbox"].item() < 1e-12  # matched to the exact box
    # The same as matching the head over every cell directly (the previous criterion).
    agnostic = [{**t, "labels": torch.zeros_like(t["labels"])} for t in targets]
    ref = crit.head_terms("enc", out.enc.logits, out.enc.codes, agnostic, 1.0,
                          crit.matcher(out.enc.logits, out.enc.codes, agnostic))
    assert all(torch.equal(ref[k], parts[k]) for k in ref)
    # No query_index needed; "topk" asks for it by name.
    crit(dataclasses.replace(out, query_index=None), targets, 1.0)
    with pytest.raises(ModelOutputError, match="lacks query_index"):
        SetCriterion(ModelConfig(loss=LossConfig()), CODER)(dataclasses.replace(out, query_index=None), targets, 1.0)


def test_encoder_positives_count_within_the_candidates():
    """``encoder_positives`` > 1 gives each GT that many cells among the matching's candidates."""
    out, targets = _frame()
    for mode, allowed in (("topk", set(SELECTED)), ("all_cells", set(range(8)))):
        crit = SetCriterion(ModelConfig(loss=LossConfig(encoder_matching=mode, encoder_positives=2)), CODER)
        cells = crit(out, targets, 1.0).indices["enc"][0][0].tolist()
        assert len(cells) == 2 and set(cells) <= allowed
        assert (PERFECT in cells) == (mode == "all_cells")


def test_topk_matching_needs_the_query_index():
    crit = SetCriterion(ModelConfig(loss=LossConfig()), CODER)
    out, targets = _frame()
    with pytest.raises(ValueError, match="query_index"):
        crit(dataclasses.replace(out, query_index=None), targets, 1.0)
    assert LossConfig().encoder_matching == "topk"  # the released code's
