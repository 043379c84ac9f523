"""The noised GT groups (DN-DETR): copies of every GT box, noised, that the online decoder
denoises after the queries (behind an attention mask) and the EMA decoder embeds for the
Query Contrast.

Each of ``model.noised_gts.groups`` groups holds one noised copy of every GT of a scene; with
the denoising's negative groups (DINO's contrastive denoising) each has a twin noised further,
trained to background; the Query Contrast may add the original GTs as one more group.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from conquer.config import NoisedGTConfig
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


def noise_boxes(boxes: Tensor, cfg: NoisedGTConfig, generator: torch.Generator | None = None,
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


def make_groups(targets: list[dict], cfg: NoisedGTConfig, coder: BoxCoder, num_classes: int,
                dtype: torch.dtype, *, negatives: bool, originals: bool,
                generator: torch.Generator | None = None) -> GTGroups | None:
    """The batch's GT groups: ``cfg.groups`` noised copies, their negative twins when the
    denoising uses them (``negatives``), then the original GTs when the Query Contrast uses
    them (``originals``). None without GTs."""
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
    if negatives:  # one negative twin per noised group, in its block
        noised += [True] * cfg.groups
        negative += [True] * cfg.groups
        block += list(range(cfg.groups))
    if originals:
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
