"""Box attention (BoxeR, Nguyen et al., CVPR 2022), as used by Voxel-DETR / ConQueR.

Box attention is deformable attention whose sampling points are not free offsets but a
fixed ``n x n`` grid laid inside a per-head box: each query predicts, per head, how to
move and resize (and, in the rotated variant, turn) its reference box, the grid is
placed in that box, the BEV value map is sampled bilinearly at the grid points, and
the samples are averaged with per-query softmax weights.

Coordinates are normalised BEV coordinates: ``x`` in [0, 1] along the map width
``W`` (columns), ``y`` in [0, 1] along the map height ``H`` (rows), pixel ``(r, c)``
covering ``[c/W, (c+1)/W] x [r/H, (r+1)/H]`` (``grid_sample``'s ``align_corners=False``
convention). Boxes are ``(cx, cy, w, h[, angle])`` with ``w`` along ``x`` and ``h``
along ``y`` before rotation; ``angle`` is in radians, turning ``+x`` towards ``+y``.
The rotation is done in normalised coordinates, which is a true rotation only when the
BEV extent is square in metres (it is for the WOD ranges used here).

Box refinement (per query, per head; ``o`` = the predicted offsets)::

    centre = ref_centre + o_xy / 8 * ref_wh                     # BoxeR's 1/8 scaling
    size   = ref_wh * exp(clamp(o_wh / 8, -log 16, log 16))
    angle  = ref_angle + o_angle * unit                          # rotated variant only

``unit`` is 2 pi / 16 (1/16 of a turn, the released code's ``offset_angles / 16`` in turns)
with ``init = "code"``, 1 radian with ``init = "zero"``.

BoxeR refines the size additively (``ref_wh * (1 + o_wh / 8)``, then ``relu``); the
exponential agrees with it to first order around ``o = 0`` (same initial gradients)
but can never produce a zero or negative size, where the ``relu`` would collapse the
grid to one point and stop the size gradient. The clamp bounds a box to 1/16..16x its
reference so that a bad step cannot blow the grid up to the whole map.
"""

from __future__ import annotations

import math
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor, nn

# Largest size change (in log space) a head may apply to its reference box: 16x.
_MAX_LOG_SCALE = math.log(16.0)
# Offsets are predicted in units of 1/8 of the reference box (BoxeR).
_OFFSET_SCALE = 0.125


def box_grid(num_points: int, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None) -> Tensor:
    """Cell centres of a regular ``num_points x num_points`` grid on the unit box.

    Returns:
        [num_points**2, 2] ``(u, v)`` in [-0.5, 0.5]; point ``k = i * num_points + j``
        has ``u`` (along the box width) from column ``j`` and ``v`` (along the box
        height) from row ``i``.
    """
    centres = (torch.arange(num_points, dtype=dtype, device=device) + 0.5) / num_points - 0.5
    v, u = torch.meshgrid(centres, centres, indexing="ij")
    return torch.stack([u, v], dim=-1).reshape(-1, 2)


class BoxAttention(nn.Module):
    """Multi-head box attention over one BEV feature map.

    Per head: ``num_points x num_points`` bilinear samples of the value map inside a
    refined box, softmax-weighted by the query. ``value_proj`` projects the map, each
    head reads ``d_model / num_heads`` of its channels, the head outputs are
    concatenated and ``out_proj`` mixes them.

    Learning rate: the box-offset layer is the attribute ``sampling_offsets`` (class
    attribute ``offset_lr_key``); training gives every parameter whose name contains
    that key a 0.1x learning rate (as Deformable DETR / BoxeR do), because large steps
    on the offsets move the sampling points erratically.

    Initialisation: ``sampling_offsets``' weight is zero and its bias U(0, 1) with ``init =
    "code"`` (EFG ``modules/box_attention.py:52-60``: each head starts from its own shifted,
    enlarged and turned copy of the reference box) or zero with ``init = "zero"`` (every
    head starts on the reference box); ``linear_attn`` is zero (uniform weights over the
    points), the projections are Xavier-uniform with zero bias.

    Memory: the samples are materialised as ``[B * num_heads, d_model / num_heads, Q,
    num_points**2]``; for encoder use with ``Q = H * W`` this is the dominant cost
    (``B * d_model * H * W * num_points**2`` elements).

    Args:
        d_model: channels of the queries and of the value map.
        num_heads: attention heads; must divide ``d_model``.
        num_points: side of the sampling grid (``num_points**2`` points per head).
        with_rotation: boxes carry an angle and each head predicts an angle offset
            (decoder); without it boxes are axis-aligned (encoder).
        init: ``"code"`` or ``"zero"``: the offsets' initial bias and angle unit (above).
        size_rule: ``"exp"`` (ours) or ``"additive_relu"`` (BoxeR, the released code): the size refinement (above).
    """

    offset_lr_key: ClassVar[str] = "sampling_offsets"

    def __init__(
        self, d_model: int = 256, num_heads: int = 8, num_points: int = 5, with_rotation: bool = False,
        init: str = "code", size_rule: str = "exp",
    ) -> None:
        super().__init__()
        if d_model % num_heads != 0:
            raise ValueError(f"d_model ({d_model}) must be divisible by num_heads ({num_heads})")
        if num_points < 1:
            raise ValueError(f"num_points must be >= 1, got {num_points}")
        if init not in ("code", "zero"):
            raise ValueError(f"init must be 'code' or 'zero', got {init!r}")
        if size_rule not in ("exp", "additive_relu"):
            raise ValueError(f"size_rule must be 'exp' or 'additive_relu', got {size_rule!r}")
        self.init = init
        self.size_rule = size_rule
        self.angle_unit = 2 * math.pi / 16 if init == "code" else 1.0
        self.d_model = d_model
        self.num_heads = num_heads
        self.num_points = num_points
        self.with_rotation = with_rotation
        # (dx, dy, dw, dh[, dangle]) per head.
        self.num_box_params = 5 if with_rotation else 4
        self.sampling_offsets = nn.Linear(d_model, num_heads * self.num_box_params)
        self.linear_attn = nn.Linear(d_model, num_heads * num_points * num_points)
        self.value_proj = nn.Linear(d_model, d_model)
        self.out_proj = nn.Linear(d_model, d_model)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Offsets with zero weight (bias by ``init``), zero attention logits, Xavier projections."""
        nn.init.zeros_(self.sampling_offsets.weight)
        if self.init == "code":
            nn.init.uniform_(self.sampling_offsets.bias)
        else:
            nn.init.zeros_(self.sampling_offsets.bias)
        nn.init.zeros_(self.linear_attn.weight)
        nn.init.zeros_(self.linear_attn.bias)
        for proj in (self.value_proj, self.out_proj):
            nn.init.xavier_uniform_(proj.weight)
            nn.init.zeros_(proj.bias)

    def sampling_boxes(self, query: Tensor, ref_boxes: Tensor) -> Tensor:
        """Refine the reference boxes with the per-head offsets predicted from the query.

        Args:
            query: [B, Q, d_model].
            ref_boxes: [B, Q, 4] ``(cx, cy, w, h)``, or [B, Q, 5] with ``angle`` when
                ``with_rotation``; normalised coordinates.

        Returns:
            [B, Q, num_heads, 4 or 5] refined boxes, same layout as ``ref_boxes``.
        """
        b, q = query.shape[:2]
        offsets = self.sampling_offsets(query).view(b, q, self.num_heads, self.num_box_params)
        ref = ref_boxes.unsqueeze(2)  # broadcast over heads
        ref_wh = ref[..., 2:4]
        centre = ref[..., :2] + _OFFSET_SCALE * offsets[..., :2] * ref_wh
        if self.size_rule == "additive_relu":  # BoxeR / the released code (box_attention.py:84-91)
            size = torch.relu(ref_wh + _OFFSET_SCALE * offsets[..., 2:4] * ref_wh)
        else:
            log_scale = torch.clamp(_OFFSET_SCALE * offsets[..., 2:4], -_MAX_LOG_SCALE, _MAX_LOG_SCALE)
            size = ref_wh * torch.exp(log_scale)
        parts = [centre, size]
        if self.with_rotation:
            parts.append(ref[..., 4:5] + offsets[..., 4:5] * self.angle_unit)
        return torch.cat(parts, dim=-1)

    def sampling_locations(self, query: Tensor, ref_boxes: Tensor) -> Tensor:
        """Normalised ``(x, y)`` of every sampling point.

        Args:
            query: [B, Q, d_model].
            ref_boxes: [B, Q, 4 or 5], see :meth:`sampling_boxes`.

        Returns:
            [B, Q, num_heads, num_points**2, 2].
        """
        boxes = self.sampling_boxes(query, ref_boxes)
        centre = boxes[..., None, 0:2]  # [B, Q, heads, 1, 2]
        # Built per call (num_points**2 values) in the boxes' dtype, so float64 runs are
        # exact and there is no buffer to keep in step with the state dict.
        grid = box_grid(self.num_points, boxes.dtype, boxes.device)
        local = grid * boxes[..., None, 2:4]  # grid scaled to the box: [B, Q, heads, P, 2]
        if not self.with_rotation:
            return centre + local
        angle = boxes[..., 4:5]  # [B, Q, heads, 1], broadcasts over the points
        cos, sin = torch.cos(angle), torch.sin(angle)
        u, v = local[..., 0], local[..., 1]
        rotated = torch.stack([u * cos - v * sin, u * sin + v * cos], dim=-1)
        return centre + rotated

    def forward(
        self,
        query: Tensor,
        value: Tensor,
        ref_boxes: Tensor,
        key_padding_mask: Tensor | None = None,
    ) -> Tensor:
        """Attend from every query to the points of its per-head boxes.

        Args:
            query: [B, Q, d_model] query features (encoder: the BEV cells, ``Q = H * W``).
            value: [B, d_model, H, W] BEV feature map.
            ref_boxes: [B, Q, 4] ``(cx, cy, w, h)`` or, with rotation, [B, Q, 5]
                ``(cx, cy, w, h, angle)``; normalised coordinates, angle in radians.
            key_padding_mask: optional [B, H, W] bool, True where the map is padding;
                those cells read as zero, like the area outside the map.

        Returns:
            [B, Q, d_model].
        """
        b, q, c = query.shape
        _, cv, h, w = value.shape
        if c != self.d_model or cv != self.d_model:
            raise ValueError(f"expected d_model={self.d_model} channels, got query {c} and value {cv}")
        if ref_boxes.shape != (b, q, self.num_box_params):
            raise ValueError(
                f"ref_boxes must be [B, Q, {self.num_box_params}] = {(b, q, self.num_box_params)}"
                f" (with_rotation={self.with_rotation}), got {tuple(ref_boxes.shape)}"
            )
        nh, ch = self.num_heads, self.d_model // self.num_heads
        p = self.num_points * self.num_points

        # Project the map channels-last (a 1x1 conv), zero the padding, split into heads
        # stacked on the batch axis so that one grid_sample serves all heads.
        v = self.value_proj(value.permute(0, 2, 3, 1))  # [B, H, W, C]
        if key_padding_mask is not None:
            v = v.masked_fill(key_padding_mask[..., None], 0.0)
        v = v.view(b, h, w, nh, ch).permute(0, 3, 4, 1, 2).reshape(b * nh, ch, h, w)

        # [0, 1] -> grid_sample's [-1, 1] (align_corners=False: -1 and 1 are the outer map edges).
        loc = self.sampling_locations(query, ref_boxes)  # [B, Q, heads, P, 2]
        grid = (2.0 * loc - 1.0).permute(0, 2, 1, 3, 4).reshape(b * nh, q, p, 2)
        # [B*heads, ch, Q, P]
        samples = F.grid_sample(v, grid, mode="bilinear", padding_mode="zeros", align_corners=False)

        attn = self.linear_attn(query).view(b, q, nh, p).softmax(dim=-1)
        attn = attn.permute(0, 2, 1, 3).reshape(b * nh, q, p)
        out = torch.einsum("ncqp,nqp->nqc", samples, attn)  # [B*heads, Q, ch]
        out = out.view(b, nh, q, ch).permute(0, 2, 1, 3).reshape(b, q, self.d_model)
        return self.out_proj(out)
