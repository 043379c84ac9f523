"""Query Contrast (ConQueR): noised GT groups, the EMA decoder, the embedding MLPs.

During training, every GT of a scene gets ``T`` noised copies (DN-DETR style). The copies
go through

* the **online** decoder, concatenated after the queries behind an attention mask
  (queries never see the groups, each group sees only itself and its negative twin):
  their outputs feed the auxiliary denoising loss (recover each GT from its copies; the
  negative twins, noised further, learn background: DINO's contrastive denoising);
* the **EMA** copy of every decoder layer and prediction head (no gradients, reading
  the online encoder memory): the noised positives' hidden states, through the online
  heads without gradient (or the EMA heads), are the contrast's GT side.

Embeddings (per decoder layer): a prediction head's output (``last_ffn``: class logits +
refined box codes, or + the raw box deltas; or the decoder layer's output, or the heads'
second-to-last layer) -> the shared MLP ``h`` (GTs and queries alike) -> the projector
``g`` (queries only, or both, or neither). The InfoNCE loss on them is in
:mod:`conquer.losses.contrast`.

Inference is Voxel-DETR's: no groups, no EMA decoder.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from conquer.config import ContrastConfig
from conquer.models.transformer import MLP
from conquer.ops.box_coder import MIN_SIZE, BoxCoder


@dataclass
class GTGroups:
    """GT groups of one batch, ``n`` groups of ``M`` slots (``M`` = most GTs in a sample).

    Slot ``(b, j, m)`` is group ``j``'s copy of GT ``m`` of sample ``b``; slots with
    ``m >= len(targets[b])`` are padding (``valid`` False).
    """

    codes: Tensor  # [B, n, M, 8] (noised) box codes: the groups' reference boxes
    cls_part: Tensor  # [B, n, M, K] one-hot (noised) labels
    labels: Tensor  # [B, M] original class index (0 on padding)
    target_codes: Tensor  # [B, M, 8] original codes
    target_boxes: Tensor  # [B, M, 7] original metric boxes
    valid: Tensor  # [B, M] bool
    noised: list[bool]  # per group: a noised copy (True) or the original GTs
    negative: list[bool]  # per group: a denoising negative (noised beyond the positives, trained to background)
    block: list[int]  # per group: its attention block (a negative shares its positive twin's)

    @property
    def num_slots(self) -> int:
        return self.codes.shape[2]

    def select(self, groups: list[int]) -> tuple[Tensor, Tensor]:
        """(codes [B, len(groups) * M, 8], cls_part [B, len(groups) * M, K]) of those groups."""
        idx = torch.as_tensor(groups, device=self.codes.device, dtype=torch.long)
        b = self.codes.shape[0]
        return (self.codes[:, idx].reshape(b, -1, self.codes.shape[-1]),
                self.cls_part[:, idx].reshape(b, -1, self.cls_part.shape[-1]))


def noise_boxes(boxes: Tensor, cfg: ContrastConfig, generator: torch.Generator | None = None,
                negative: Tensor | None = None) -> Tensor:
    """Noised copies of metric boxes [..., 7] (shifts in each box's own frame).

    ``dn_detr`` (paper): centre moved by up to ``scale / 2`` x size along each box axis,
    size scaled by ``1 +/- scale``. ``corners`` (released code): each face moved by up
    to ``scale`` x size / 2, so centre and size change together. Both: heading moved by up
    to ``heading_noise_turns`` turns.

    ``negative`` (bool, broadcastable to ``boxes[..., 0]``) marks contrastive-denoising
    negatives: each of their noise draws has a magnitude in [1, 2) x the bound above
    instead of [0, 1) (DINO; the released code's ``rand_part += 1``), so they lie beyond
    every positive copy.
    """
    s = cfg.box_noise_scale
    size = boxes[..., 3:6]
    far = None if negative is None else negative.to(boxes.device)

    def uniform(shape: torch.Size, far: Tensor | None) -> Tensor:
        u = torch.rand(shape, generator=generator, device=boxes.device, dtype=boxes.dtype) * 2 - 1
        if far is None:
            return u
        return torch.where(far, u + torch.where(u < 0, -1.0, 1.0).to(u), u)  # |u| + 1, same sign

    far3 = None if far is None else far[..., None]
    if cfg.box_noise == "dn_detr":
        shift = uniform(size.shape, far3) * size * (s / 2)
        new_size = size * (1 + uniform(size.shape, far3) * s)
    else:
        lo, hi = uniform(size.shape, far3) * size * (s / 2), uniform(size.shape, far3) * size * (s / 2)
        shift = (lo + hi) / 2
        new_size = size + hi - lo
    new_size = torch.maximum(new_size, size * 0.05)  # never degenerate
    heading = boxes[..., 6]
    c, sn = heading.cos(), heading.sin()
    dx = shift[..., 0] * c - shift[..., 1] * sn
    dy = shift[..., 0] * sn + shift[..., 1] * c
    dh = uniform(heading.shape, far)
    heading = heading + dh * cfg.heading_noise_turns * 2 * math.pi
    centre = boxes[..., 0:3] + torch.stack([dx, dy, shift[..., 2]], dim=-1)
    return torch.cat([centre, new_size, heading[..., None]], dim=-1)


def make_groups(targets: list[dict], cfg: ContrastConfig, coder: BoxCoder, num_classes: int,
                dtype: torch.dtype, generator: torch.Generator | None = None) -> GTGroups | None:
    """The batch's GT groups: ``cfg.groups`` noised copies, their negative twins when the
    denoising uses them (``denoising`` and ``dn_negatives``), then the original GTs when the
    contrast uses them (``include_original_gts``, or ``multi_positive`` off). None without GTs."""
    m = max((len(t["labels"]) for t in targets), default=0)
    if m == 0:
        return None
    b = len(targets)
    device = targets[0]["boxes"].device
    boxes = torch.zeros(b, m, 7, dtype=torch.float64, device=device)
    boxes[..., 3:6] = 1.0  # padding: a unit box at the range's corner (never in a loss)
    labels = torch.zeros(b, m, dtype=torch.long, device=device)
    valid = torch.zeros(b, m, dtype=torch.bool, device=device)
    for i, t in enumerate(targets):  # B samples: their GTs into the padded block
        n = len(t["labels"])
        boxes[i, :n] = t["boxes"].double()
        labels[i, :n] = t["labels"]
        valid[i, :n] = True
    noised = [True] * cfg.groups
    negative = [False] * cfg.groups
    block = list(range(cfg.groups))
    if cfg.denoising and cfg.dn_negatives:  # one negative twin per noised group, in its block
        noised += [True] * cfg.groups
        negative += [True] * cfg.groups
        block += list(range(cfg.groups))
    if cfg.include_original_gts or not cfg.multi_positive:
        noised.append(False)
        negative.append(False)
        block.append(len(set(block)))
    reps = boxes[:, None].expand(b, len(noised), m, 7)
    copies = noise_boxes(reps, cfg, generator, torch.as_tensor(negative, device=device)[None, :, None])
    keep = torch.as_tensor(noised, device=device)[None, :, None, None]
    copies = torch.where(keep, copies, reps)
    # Negatives get label noise too (the released code flips every copy's label, cdn.py:39-43).
    flip = torch.rand(b, len(noised), m, generator=generator, device=device) < cfg.label_flip_prob
    flip &= keep[..., 0]
    random_labels = torch.randint(0, num_classes, (b, len(noised), m), generator=generator, device=device)
    noisy_labels = torch.where(flip, random_labels, labels[:, None].expand(b, len(noised), m))
    codes = coder.encode(copies)
    # Keep the references inside the range and the sizes valid (the sigmoid space's domain).
    codes = torch.cat([codes[..., :3].clamp(0.0, 1.0), codes[..., 3:6].clamp(MIN_SIZE, 1.0), codes[..., 6:]], dim=-1)
    return GTGroups(
        codes=codes.to(dtype),
        cls_part=nn.functional.one_hot(noisy_labels, num_classes).to(dtype),
        labels=labels,
        target_codes=coder.encode(boxes).to(dtype),
        target_boxes=boxes.to(dtype),
        valid=valid,
        noised=noised,
        negative=negative,
        block=block,
    )


def group_attention_mask(num_queries: int, num_groups: int, slots: int, device: torch.device,
                         blocks: list[int] | None = None) -> Tensor:
    """[Q + n*M, Q + n*M] bool, True = may not attend: queries and groups never see each
    other (as the released code; DN-DETR lets its groups see the queries), each group
    sees only its block: ``blocks`` [n] gives each group's (default: its own), so a
    denoising negative and its positive twin see each other (the released code's CDN
    groups, cdn.py:93-107)."""
    block_of = torch.arange(num_groups) if blocks is None else torch.as_tensor(blocks)
    group_of = torch.cat([torch.full((num_queries,), -1, device=device),
                          block_of.to(device).repeat_interleave(slots)])
    return group_of[:, None] != group_of[None, :]


class EMADecoder(nn.Module):
    """An exponential-moving-average copy of the decoder layers, box MLPs and prediction heads."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.decoder_layers = copy.deepcopy(model.decoder_layers)
        self.query_pos = copy.deepcopy(model.query_pos)
        self.heads = copy.deepcopy(model.heads)
        for p in self.parameters():
            p.requires_grad_(False)

    def _online(self, model: nn.Module) -> list[nn.Module]:
        return [model.decoder_layers, model.query_pos, model.heads]

    @torch.no_grad()
    def update(self, model: nn.Module, momentum: float) -> None:
        """``ema = momentum * ema + (1 - momentum) * online`` (momentum 0: a copy)."""
        mine = [self.decoder_layers, self.query_pos, self.heads]
        ema = [p for m in mine for p in m.parameters()]
        online = [p.detach() for m in self._online(model) for p in m.parameters()]
        torch._foreach_mul_(ema, momentum)
        torch._foreach_add_(ema, online, alpha=1.0 - momentum)
        for e, o in zip((b for m in mine for b in m.buffers()), (b for m in self._online(model) for b in m.buffers())):
            e.copy_(o)


def embed_dim_in(cfg: ContrastConfig, d_model: int, num_classes: int) -> int:
    """Width of the features the contrast embeds, for its layer choice."""
    from conquer.ops.box_coder import CODE_SIZE

    return {"last_ffn": num_classes + CODE_SIZE, "last_decoder": d_model,
            "second_last_ffn": 2 * d_model}[cfg.contrast_layer]


class QueryContrast(nn.Module):
    """Everything ConQueR adds to Voxel-DETR: EMA decoder, shared MLP ``h``, projector ``g``."""

    FEATURE_KEY = {"last_ffn": "embed", "last_decoder": "hidden", "second_last_ffn": "penult"}

    def __init__(self, model: nn.Module, cfg: ContrastConfig, d_model: int, num_classes: int):
        super().__init__()
        self.cfg = cfg
        dim = cfg.embed_dim or d_model
        self.ema = EMADecoder(model)
        # Only what the loss uses gets built (DDP wants every parameter in every step's graph):
        # the GIoU similarity compares boxes, not embeddings.
        uses_embeddings = cfg.contrast and cfg.similarity != "giou"
        self.h = MLP(embed_dim_in(cfg, d_model, num_classes), dim, dim, 2) if uses_embeddings else None
        self.g = MLP(dim, dim, dim, 2) if uses_embeddings and cfg.projection != "none" else None
        self.feature = self.FEATURE_KEY[cfg.contrast_layer]

    def features(self, out: dict[str, Tensor]) -> Tensor:
        """The features a layer's output dict contributes to the contrast, [B, N, D]:
        ``embed`` (logits + refined codes) or, with ``embed_input = "delta"``, logits + the
        box MLP's raw output, for ``last_ffn``; else the decoder / head activations."""
        if self.cfg.contrast_layer == "last_ffn" and self.cfg.embed_input == "delta":
            return torch.cat([out["logits"], out["delta"]], dim=-1)
        return out[self.feature]

    def contrast_groups(self, groups: GTGroups) -> list[int]:
        """Groups whose EMA embeddings are positives: the noised ones (multi-positive) and the
        original GTs where :func:`make_groups` added them (included, or the only positives);
        never the denoising negatives."""
        return [j for j, (noised, neg) in enumerate(zip(groups.noised, groups.negative))
                if not neg and (not noised or self.cfg.multi_positive)]

    def embed_queries(self, x: Tensor) -> Tensor:
        if self.h is None:
            return x
        e = self.h(x)
        return self.g(e) if self.g is not None else e

    def embed_gts(self, x: Tensor) -> Tensor:
        if self.h is None:
            return x
        e = self.h(x)
        return self.g(e) if self.g is not None and self.cfg.projection == "both" else e

    def unused_term(self) -> Tensor | float:
        """0 x the embedding MLPs' parameters: keeps them in the graph of a batch without GTs
        (no groups), so DDP ranks agree on which parameters get gradients."""
        params = [p for m in (self.h, self.g) if m is not None for p in m.parameters()]
        return sum(p.sum() for p in params) * 0.0 if params else 0.0

    def forward(self, model: nn.Module, memory: Tensor, ref: Tensor, cls_part: Tensor,
                groups: GTGroups) -> tuple[list[dict], dict]:
        """Decode queries (+ noised groups, positives and negatives, for denoising) online
        and the contrast groups with the EMA copy; returns (query outputs per layer, the
        groups' outputs: ``dn_groups`` / ``dn_negative`` the denoising groups and which are
        negatives, ``online`` their outputs [B, n_dn * M, ...] per layer; ``query_embed`` /
        ``gt_embed`` [B, Q, E] / [B, n_c * M, E] and ``ema_codes`` [B, n_c * M, 8] per layer)."""
        q = ref.shape[1]
        m = groups.num_slots
        dn_groups = [j for j, n in enumerate(groups.noised) if n] if self.cfg.denoising else []
        if dn_groups:
            codes, cls = groups.select(dn_groups)
            mask = group_attention_mask(q, len(dn_groups), m, ref.device, [groups.block[j] for j in dn_groups])
            outs = model.decode(memory, ref, cls_part, extra={"ref": codes, "cls_part": cls, "attn_mask": mask})
            heads = [{k: v[:, :q] for k, v in o.items()} for o in outs]
            online = [{k: v[:, q:] for k, v in o.items()} for o in outs]
        else:
            heads = model.decode(memory, ref, cls_part)
            online = None
        out: dict = {"info": groups, "dn_groups": dn_groups, "online": online,
                     "dn_negative": [groups.negative[j] for j in dn_groups]}
        if self.cfg.contrast:
            cg = self.contrast_groups(groups)
            codes, cls = groups.select(cg)
            with torch.no_grad():
                mask = group_attention_mask(0, len(cg), m, ref.device)
                ema = model.decode(memory.detach(), codes, cls, extra=None, stack=self.ema, mask=mask)
                if self.cfg.gt_head == "online":
                    # The released code's GT side: the online heads, without gradient, on the
                    # EMA hidden states, each refining the box its EMA layer started from
                    # (the EMA heads' boxes between layers).
                    refs = [codes] + [e["codes"] for e in ema[:-1]]
                    ema = [{**head(e["hidden"], r), "hidden": e["hidden"]}
                           for head, e, r in zip(model.heads, ema, refs)]
            out.update(
                contrast_groups=cg,
                ema_codes=[e["codes"] for e in ema],
                query_embed=[self.embed_queries(self.features(h)) for h in heads],
                gt_embed=[self.embed_gts(self.features(e)) for e in ema],
            )
        return heads, out
