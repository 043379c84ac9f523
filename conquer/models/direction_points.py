"""A box's heading from the voxels inside it: one PointNet scoring ``J`` candidate headings.

A pedestrian is half a metre across and nearly as long as it is wide: its box says little
about which way it faces, neither the axis nor the front, and its halves fall inside one BEV
cell of any map the detector reads. The voxels themselves (the mean of the points in each
0.1-0.3 m voxel) still show the body: a torso taller at one end, a cabin set back, a rider
over the front wheel.

For a box ``(centre, l, w, h, heading)`` this head takes the ``k`` voxels nearest its centre
in BEV and, for each of ``J`` candidate headings ``heading + 2 pi j / J``, expresses them in
that heading's frame (``u`` ahead, ``v`` left, ``dz`` up, their distance from the centre,
intensity, whether they lie within the box's circle), and scores the candidate with a
PointNet (a shared MLP per voxel, a max over the box's voxels, an MLP that also sees the
box's size and class scores: a Vehicle's taller half is its back, a Cyclist's its front).
The same network scores every candidate, so turning the box by one step turns the scores
by one step: what it learns about "the front is ahead" holds for every heading (the cyclic
group's equivariance, as the turn by pi of an antisymmetric direction head). The corrected
heading is the best candidate (:func:`conquer.ops.box_coder.best_heading`); training is a
cross-entropy over the candidates, the target the one nearest the GT's heading
(:func:`conquer.ops.box_coder.heading_bin`), on the
queries matched to a GT and on the GT boxes themselves shown at random headings.

It reads the input voxels, so its gradient trains only itself.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from conquer.models.transformer import MLP

#: Per voxel and candidate: u, v, dz, distance from the centre (m), intensity, within the box (0 / 1).
POINT_FEATURES = 6


class BoxPointsHeading(nn.Module):
    """Scores of ``bins`` candidate headings of boxes, from the voxels around them.

    Args:
        num_classes: the class scores each box comes with.
        bins: candidate headings, ``2 pi / bins`` apart.
        neighbours: voxels read per box (the nearest in BEV to its centre).
        hidden: width of the per-voxel and the scoring MLPs.
        margin: metres beyond the box's circle (and above / below it) still counted as within.
    """

    def __init__(self, num_classes: int, bins: int = 16, neighbours: int = 48, hidden: int = 32,
                 margin: float = 0.1):
        super().__init__()
        self.bins = int(bins)
        self.neighbours = int(neighbours)
        self.margin = float(margin)
        self.point = MLP(POINT_FEATURES, hidden, hidden, 2)
        self.score = MLP(hidden + 3 + num_classes, hidden, 1, 3)

    def forward(self, voxels: Tensor, valid: Tensor, boxes: Tensor, classes: Tensor) -> Tensor:
        """Scores [B, Q, J] of the candidate headings ``heading + 2 pi j / J`` of the metric
        ``boxes`` [B, Q, 7] with class scores ``classes`` [B, Q, K] (probabilities or one-hot),
        from each frame's ``voxels`` [B, V, 5] (mean x, y, z, intensity, elongation; ``valid``
        [B, V] marks the real ones)."""
        b, q = boxes.shape[:2]
        if voxels.shape[1] == 0:  # no voxels anywhere: only the box is left to read
            voxels, valid = boxes.new_zeros(b, 1, 5), torch.zeros(b, 1, dtype=torch.bool, device=boxes.device)
        k = min(self.neighbours, voxels.shape[1])
        d2 = torch.cdist(boxes[..., :2], voxels[..., :2]).masked_fill(~valid[:, None, :], float("inf"))  # [B, Q, V]
        idx = d2.topk(k, dim=2, largest=False).indices  # [B, Q, K]
        near = torch.gather(voxels[:, None].expand(b, q, -1, -1), 2, idx[..., None].expand(-1, -1, -1, 5))
        real = torch.gather(valid[:, None].expand(b, q, -1), 2, idx)
        dx, dy = near[..., 0] - boxes[..., 0:1], near[..., 1] - boxes[..., 1:2]  # [B, Q, K]
        dz = near[..., 2] - boxes[..., 2:3]
        r = torch.hypot(dx, dy)
        # Within the box's circle (the same for every candidate heading) and its height.
        within = real & (r <= torch.hypot(boxes[..., 3:4], boxes[..., 4:5]) / 2 + self.margin)
        within &= dz.abs() <= boxes[..., 5:6] / 2 + self.margin
        turn = torch.arange(self.bins, device=boxes.device, dtype=boxes.dtype) * (2 * math.pi / self.bins)
        phi = boxes[..., 6:7, None] + turn  # [B, Q, 1, J]
        cos, sin = phi.cos(), phi.sin()
        u = dx[..., None] * cos + dy[..., None] * sin  # [B, Q, K, J]
        v = dy[..., None] * cos - dx[..., None] * sin
        per_voxel = [dz, r, near[..., 3], within.to(r)]  # [B, Q, K] each, the same for every candidate
        feats = torch.stack([u, v, *(x[..., None].expand_as(u) for x in per_voxel)], dim=-1)  # [B, Q, K, J, F]
        # max over the box's voxels of relu(x), voxels outside counting 0, is relu(max over the
        # voxels inside): the voxels outside get -inf added, and the ReLU runs on the pooled
        # [B, Q, J, H]. The same values as masking after a ReLU over [B, Q, K, J, H], at a
        # fraction of the cost (max's backward is one scatter; amax's splits ties over a mask).
        outside = torch.zeros_like(r).masked_fill(~within, float("-inf"))  # [B, Q, K]
        per = torch.relu((self.point(feats) + outside[..., None, None]).max(dim=2).values)  # [B, Q, J, H]
        box = torch.cat([boxes[..., 3:6], classes.to(boxes)], dim=-1)[..., None, :].expand(-1, -1, self.bins, -1)
        return self.score(torch.cat([per, box], dim=-1))[..., 0]


def frame_voxels(batch: dict, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """The batch's voxel features per frame, padded: ([B, V_max, C], valid [B, V_max])."""
    feats, frame = batch["voxel_features"].to(dtype), batch["voxel_coords"][:, 0].long()
    b = batch["batch_size"]
    counts = torch.bincount(frame, minlength=b)
    slot = torch.arange(len(frame), device=feats.device) - (torch.cumsum(counts, 0) - counts)[frame]
    out = feats.new_zeros(b, int(counts.max()) if len(frame) else 0, feats.shape[1])
    valid = torch.zeros(out.shape[:2], dtype=torch.bool, device=feats.device)
    out[frame, slot], valid[frame, slot] = feats, True
    return out, valid
