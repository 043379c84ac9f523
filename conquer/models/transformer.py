"""BoxAttention transformer of Voxel-DETR: encoder over BEV cells, decoder over box queries.

Encoder layer: BoxAttention from every BEV cell (reference window centred on the cell,
no rotation) to the BEV map, then an FFN (post-norm, as DETR). Decoder layer: self-
attention among queries (optionally masked, for the extra query groups of Query
Contrast), BoxAttention with rotation from each query's current box to the encoder
memory, FFN.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from conquer.models.box_attention import BoxAttention


class MLP(nn.Module):
    """``num_layers`` linear layers with ReLU in between (DETR's box head)."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int, num_layers: int):
        super().__init__()
        dims = [in_dim] + [hidden] * (num_layers - 1) + [out_dim]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))

    def forward(self, x: Tensor) -> Tensor:
        return self.forward_with_hidden(x)[1]

    def forward_with_hidden(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(the input of the last layer, the output)."""
        for layer in self.layers[:-1]:
            x = F.relu(layer(x))
        return x, self.layers[-1](x)


def sine_embedding(xy: Tensor, channels: int, temperature: float = 10000.0) -> Tensor:
    """DETR's sine positional embedding of normalised (x, y) [..., 2] -> [..., channels]."""
    half = channels // 2
    dim_t = torch.arange(half // 2, dtype=xy.dtype, device=xy.device)
    dim_t = temperature ** (2 * dim_t / half)
    parts = []
    for k in range(2):
        pos = xy[..., k : k + 1] * 2 * math.pi / dim_t
        parts.append(torch.stack([pos.sin(), pos.cos()], dim=-1).flatten(-2))
    out = torch.cat(parts, dim=-1)
    return F.pad(out, (0, channels - out.shape[-1]))


class FFN(nn.Module):
    def __init__(self, d_model: int, ffn_dim: int, dropout: float):
        super().__init__()
        self.lin1 = nn.Linear(d_model, ffn_dim)
        self.lin2 = nn.Linear(ffn_dim, d_model)
        self.drop = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(d_model)

    def forward(self, x: Tensor) -> Tensor:
        return self.norm(x + self.drop(self.lin2(self.drop(F.relu(self.lin1(x))))))


class EncoderLayer(nn.Module):
    def __init__(self, d_model: int, num_heads: int, ffn_dim: int, dropout: float, points: int,
                 attn_init: str = "code", size_rule: str = "exp"):
        super().__init__()
        self.attn = BoxAttention(d_model, num_heads, points, with_rotation=False, init=attn_init, size_rule=size_rule)
        self.norm = nn.LayerNorm(d_model)
        self.drop = nn.Dropout(dropout)
        self.ffn = FFN(d_model, ffn_dim, dropout)

    def forward(self, src: Tensor, pos: Tensor, ref: Tensor, shape: tuple[int, int]) -> Tensor:
        """src, pos: [B, H*W, C]; ref: [B, H*W, 4] windows -> [B, H*W, C]."""
        b, _, c = src.shape
        h, w = shape
        value = src.transpose(1, 2).reshape(b, c, h, w)
        src = self.norm(src + self.drop(self.attn(src + pos, value, ref)))
        return self.ffn(src)


class DecoderLayer(nn.Module):
    def __init__(self, d_model: int, num_heads: int, ffn_dim: int, dropout: float, points: int,
                 attn_init: str = "code", size_rule: str = "exp"):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d_model, num_heads, dropout=dropout, batch_first=True)
        self.norm1 = nn.LayerNorm(d_model)
        self.cross_attn = BoxAttention(d_model, num_heads, points, with_rotation=True, init=attn_init,
                                       size_rule=size_rule)
        self.norm2 = nn.LayerNorm(d_model)
        self.drop = nn.Dropout(dropout)
        self.ffn = FFN(d_model, ffn_dim, dropout)

    def forward(self, tgt: Tensor, memory: Tensor, ref: Tensor, attn_mask: Tensor | None = None,
                pos: Tensor | None = None) -> Tensor:
        """tgt: [B, Q, C] query content; memory: [B, C, H, W]; ref: [B, Q, 5]; attn_mask: [Q, Q]
        bool (True = may not attend); pos: [B, Q, C] positional term (the box embedding) or None.

        ``pos`` is DETR's query_pos: added to the self-attention queries and keys and to the
        cross-attention query only; the self-attention values, the residuals and the FFN see
        the content alone."""
        qk = tgt if pos is None else tgt + pos
        tgt = self.norm1(tgt + self.drop(self.self_attn(qk, qk, tgt, attn_mask=attn_mask, need_weights=False)[0]))
        query = tgt if pos is None else tgt + pos
        tgt = self.norm2(tgt + self.drop(self.cross_attn(query, memory, ref)))
        return self.ffn(tgt)


class Encoder(nn.Module):
    """Stack of encoder layers over the BEV cells."""

    def __init__(self, num_layers: int, d_model: int, num_heads: int, ffn_dim: int, dropout: float, points: int,
                 window_cells: float, attn_init: str = "code", size_rule: str = "exp"):
        super().__init__()
        self.layers = nn.ModuleList(
            EncoderLayer(d_model, num_heads, ffn_dim, dropout, points, attn_init, size_rule) for _ in range(num_layers)
        )
        self.window_cells = window_cells

    def forward(self, bev: Tensor) -> tuple[Tensor, Tensor]:
        """bev [B, C, H, W] -> (memory [B, H*W, C], cell centres [H*W, 2] normalised)."""
        b, c, h, w = bev.shape
        ys, xs = torch.meshgrid(
            (torch.arange(h, dtype=bev.dtype, device=bev.device) + 0.5) / h,
            (torch.arange(w, dtype=bev.dtype, device=bev.device) + 0.5) / w,
            indexing="ij",
        )
        centres = torch.stack([xs, ys], dim=-1).reshape(-1, 2)
        pos = sine_embedding(centres, c)[None].expand(b, -1, -1)
        size = torch.tensor([self.window_cells / w, self.window_cells / h], dtype=bev.dtype, device=bev.device)
        ref = torch.cat([centres, size.expand(len(centres), 2)], dim=-1)[None].expand(b, -1, -1)
        src = bev.flatten(2).transpose(1, 2)
        for layer in self.layers:
            src = layer(src, pos, ref, (h, w))
        return src, centres
