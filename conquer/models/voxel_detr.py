"""Voxel-DETR: sparse 3D ResNet -> BEV FPN -> BoxAttention encoder -> k proposals ->
decoder with iterative box refinement; a prediction head after every decoder layer.

Two-stage (Deformable DETR): a class-agnostic head on the encoder memory scores every
BEV cell and regresses a box (relative to a cell anchor); k of those boxes become the
queries (:func:`select_queries`: the top-k as the paper, or 3 x 3 peaks / rotated-NMS
survivors first). Query content starts at zero; before each decoder layer the previous boxes and
class part (the agnostic score copied to every class for the first layer, then the
previous layer's sigmoid probabilities) go through a 3-layer MLP: the box embedding, a
positional term on the attention queries / keys (released code) or added into the query
features (``box_embedding = "residual"``). The boxes that steer the next layer (its
attention and box MLP) are detached; with ``look_forward_twice`` (released code, DINO) each
layer's prediction refines the previous layer's box with its gradient, so a layer's loss
also trains the layer before.

ConQueR (training only): the noised GT groups (:mod:`conquer.models.gt_groups`) decoded
after the queries for the denoising, and by the EMA decoder for the Query Contrast
(:mod:`conquer.models.query_contrast`). The forward's outputs are typed
(:mod:`conquer.models.outputs`): what the losses read, in one file.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from conquer.classes import CLASS_TYPES
from conquer.config import Config
from conquer.models.bev_fpn import BEVFPN
from conquer.models.box_refinement import box_input, refine
from conquer.models.direction_reading import build_direction_head, read_directions
from conquer.models.ema_decoder import EMADecoder
from conquer.models.gt_groups import GTGroups, group_attention_mask, make_groups
from conquer.models.outputs import ContrastOutput, DenoisingOutput, HeadOutput, ModelOutput
from conquer.models.query_contrast import QueryContrast
from conquer.models.sparse_resnet import SparseResNet3d
from conquer.models.transformer import MLP, DecoderLayer, Encoder
from conquer.ops.box_coder import (
    CODE_SIZE,
    BoxCoder,
    best_heading,
    wrap_angle,
)
from conquer.ops.nms import rotated_nms


def select_queries(logits: Tensor, shape: tuple[int, int], k: int, mode: str = "topk",
                   boxes: Tensor | None = None, nms_iou: float = 0.3, candidates: int = 4) -> Tensor:
    """Indices [B, k] of the BEV cells whose proposals become queries.

    ``logits`` [B, H*W] are the class-agnostic proposal scores over the ``shape`` = (H, W)
    map. ``"topk"``: the k best. ``"local_max"``: cells that are the maximum of their 3 x 3
    neighbourhood first, then the others, each group by score. ``"nms"``: among the best
    ``candidates * k`` cells, the survivors of rotated BEV NMS at ``nms_iou`` on their
    proposal ``boxes`` [B, H*W, 7] (metric) first, then the suppressed, each by score.
    """
    k = min(k, logits.shape[1])
    if mode == "topk":
        return logits.detach().topk(k, dim=1).indices
    # At least float32: under AMP, fp16 scores plus the bonus below would tie close scores.
    key = logits.detach().to(torch.promote_types(logits.dtype, torch.float32))
    bonus = key.max() - key.min() + 1.0  # lifts a cell above every cell without it
    if mode == "local_max":
        grid = key.reshape(-1, 1, *shape)
        peak = (grid == F.max_pool2d(grid, 3, stride=1, padding=1)).flatten(1)
        return (key + peak.to(key) * bonus).topk(k, dim=1).indices
    if mode != "nms":
        raise ValueError(f"unknown proposal selection {mode!r}")
    if boxes is None:
        raise ValueError("proposal_selection = 'nms' needs the proposal boxes")
    b = key.shape[0]
    cand_key, cand = key.topk(min(candidates * k, key.shape[1]), dim=1)  # [B, C]
    cand_boxes = torch.gather(boxes.detach(), 1, cand[..., None].expand(-1, -1, boxes.shape[-1]))
    frame = torch.arange(b, device=key.device)[:, None].expand_as(cand)
    keep = rotated_nms(cand_boxes.reshape(-1, boxes.shape[-1]), cand_key.flatten(), frame.flatten(), nms_iou,
                       "bev").reshape(b, -1)
    return torch.gather(cand, 1, (cand_key + keep.to(key) * bonus).topk(k, dim=1).indices)


def _append_groups(ref: Tensor, cls_part: Tensor, tgt: Tensor, extra: dict) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The queries' boxes, class parts and content with the extra groups' after them, and
    the groups' attention mask (see :meth:`VoxelDETR.decode`)."""
    b, g = extra["ref"].shape[:2]
    tgt = torch.cat([tgt, extra.get("tgt", ref.new_zeros(b, g, tgt.shape[-1]))], dim=1)
    return (torch.cat([ref, extra["ref"]], dim=1), torch.cat([cls_part, extra["cls_part"]], dim=1), tgt,
            extra.get("attn_mask"))


class PredictionHead(nn.Module):
    """Class logits + box deltas of one decoder layer: two 3-layer MLPs (released code)."""

    def __init__(self, d_model: int, num_classes: int, sigmoid_heading: bool = False):
        super().__init__()
        self.sigmoid_heading = sigmoid_heading  # model.transformer.heading_code = "sigmoid"
        self.cls = MLP(d_model, d_model, num_classes, 3)
        self.box = MLP(d_model, d_model, CODE_SIZE, 3)
        nn.init.constant_(self.cls.layers[-1].bias, -math.log((1 - 0.01) / 0.01))  # prior 0.01 (RetinaNet)
        nn.init.zeros_(self.box.layers[-1].weight)
        nn.init.zeros_(self.box.layers[-1].bias)

    def forward(self, hidden: Tensor, ref: Tensor) -> HeadOutput:
        """Head outputs for ``hidden`` [..., C] and reference codes ``ref`` [..., 8].

        ``logits`` [..., K]; ``codes`` [..., 8] the refined boxes; ``delta`` [..., 8] the box
        MLP's raw output (refinement deltas, the direction logit in slot 7); ``direction``
        [...] the logit that the box must turn by pi (trained with ``heading_regression =
        "axis"``); Query Contrast's layer choices: ``embed`` [..., K + 8] the prediction,
        logits and refined codes (as the released code's cat(outputs_class, outputs_coord)),
        ``penult`` [..., 2C] the MLPs' second-to-last activations.
        """
        cls_hidden, logits = self.cls.forward_with_hidden(hidden)
        box_hidden, delta = self.box.forward_with_hidden(hidden)
        codes = refine(ref, delta, self.sigmoid_heading)
        embed = torch.cat([logits, box_input(codes, self.sigmoid_heading)], dim=-1)
        return HeadOutput(logits=logits, codes=codes, delta=delta, direction=delta[..., 7], embed=embed,
                          penult=torch.cat([cls_hidden, box_hidden], dim=-1))


class VoxelDETR(nn.Module):
    """The Voxel-DETR detector (all sizes from :class:`~conquer.config.Config`)."""

    def __init__(self, cfg: Config):
        super().__init__()
        m, v = cfg.model, cfg.voxel
        b, t = m.backbone, m.transformer
        self.cfg = cfg
        self.num_classes = m.num_classes
        self.coder = BoxCoder(v.point_cloud_range, m.z_code_range)
        # The FPN fuses the output level with every coarser one (top-down), so those are
        # the maps the backbone returns (and the direction head's, where it reads one).
        strides = [s for s in b.stage_strides if s >= b.bev_stride]
        self.direction_stride = m.direction_stride
        self.backbone = SparseResNet3d(
            in_channels=5,
            stem_channels=b.stem_channels,
            stage_channels=b.stage_channels,
            blocks_per_stage=b.blocks_per_stage,
            grid_size=v.grid_size,
            out_strides=sorted(set(strides) | ({self.direction_stride} if self.direction_stride else set())),
            stem_stride=b.stem_stride,
            z_pad=b.z_pad,
            z_reduce=b.z_reduce,
            bn_eps=b.bn_eps,
            bn_momentum=b.bn_momentum,
        )
        self.fpn = BEVFPN([self.backbone.out_channels[s] for s in strides], strides, b.fpn_channels, b.bev_stride,
                          b.fpn_norm)
        # Code (voxel_detr.py:43-54): 1x1 conv + GroupNorm(32) from the neck to the
        # transformer, xavier-initialised.
        self.input_proj = nn.Sequential(nn.Conv2d(b.fpn_channels, t.d_model, 1), nn.GroupNorm(32, t.d_model))
        nn.init.xavier_uniform_(self.input_proj[0].weight, gain=1)
        nn.init.zeros_(self.input_proj[0].bias)
        self.encoder = Encoder(t.encoder_layers, t.d_model, t.num_heads, t.ffn_dim, t.dropout, t.box_points,
                               t.encoder_window_cells, t.box_attention_init, t.box_attention_size)
        self.enc_proj = (nn.Sequential(nn.Linear(t.d_model, t.d_model), nn.LayerNorm(t.d_model))
                         if t.proposal_projection == "linear_norm" else nn.Identity())
        self.sigmoid_heading = t.heading_code == "sigmoid"
        box_width = CODE_SIZE - 1 if self.sigmoid_heading else CODE_SIZE  # what box_input gives
        self.enc_head = PredictionHead(t.d_model, 1, self.sigmoid_heading)  # class-agnostic proposals
        self.decoder_layers = nn.ModuleList(
            DecoderLayer(t.d_model, t.num_heads, t.ffn_dim, t.dropout, t.box_points, t.box_attention_init,
                         t.box_attention_size)
            for _ in range(t.decoder_layers)
        )
        self.query_pos = nn.ModuleList(MLP(m.num_classes + box_width, t.d_model, t.d_model, 3)
                                       for _ in range(t.decoder_layers))
        self.heads = nn.ModuleList(PredictionHead(t.d_model, m.num_classes, self.sigmoid_heading)
                                   for _ in range(t.decoder_layers))
        in_ch = self.backbone.out_channels[self.direction_stride] if self.direction_stride else t.d_model
        self.direction_head = build_direction_head(cfg, in_ch)
        # ConQueR's Query Contrast (built last: its EMA decoder copies the layers above).
        qc = m.query_contrast
        self.ema_decoder = EMADecoder(self) if qc.enabled else None
        self.query_contrast = (QueryContrast(qc, t.d_model, m.num_classes, box_width)
                               if qc.enabled else None)
        self.num_queries = t.num_queries
        self.proposal_cells = t.proposal_size_cells
        self._anchor_z, self._anchor_h = self._proposal_anchor(t.proposal_anchor)

    def _proposal_anchor(self, kind: str) -> tuple[float, float]:
        """The proposals' z and height codes."""
        if kind == "code":
            return 0.5, 0.5  # the sigmoid's centre for both (code: transformer.py:53-54)
        # A 1.7 m tall object standing on z = 0 (the WOD vehicle frame's ground).
        z0, dz = float(self.coder.lo[2]), float(self.coder.extent[2])
        return (0.85 - z0) / dz, 1.7 / dz

    # -- stages ---------------------------------------------------------------------------
    def bev(self, batch: dict) -> Tensor:
        """Sparse voxels -> the BEV map the transformer reads, [B, C, H, W]."""
        return self.neck(self.backbone_maps(batch))

    def neck(self, maps: dict[int, Tensor]) -> Tensor:
        """The backbone's BEV maps -> the BEV map the transformer reads, [B, C, H, W]."""
        return self.input_proj(self.fpn(maps))

    def backbone_maps(self, batch: dict) -> dict[int, Tensor]:
        """Sparse voxels -> the backbone's dense BEV maps ``{stride: [B, C_s, H_s, W_s]}``."""
        # the model's dtype (float64 in exactness tests)
        feats = batch["voxel_features"].to(self.input_proj[0].weight.dtype)
        coords = batch["voxel_coords"].int()
        if self.cfg.model.backbone.voxel_xy == "offset":
            v = self.cfg.voxel
            centre_x = (coords[:, 3].to(feats) + 0.5) * v.voxel_size[0] + v.point_cloud_range[0]
            centre_y = (coords[:, 2].to(feats) + 0.5) * v.voxel_size[1] + v.point_cloud_range[1]
            feats = torch.cat([feats[:, :1] - centre_x[:, None], feats[:, 1:2] - centre_y[:, None], feats[:, 2:]],
                              dim=1)
        return self.backbone(feats, coords, batch["batch_size"])

    def proposals(self, bev: Tensor) -> tuple[Tensor, HeadOutput]:
        """Encoder + class-agnostic head: (memory map [B, C, H, W], head output over all cells)."""
        b, c, h, w = bev.shape
        memory, centres = self.encoder(bev)
        anchors = torch.zeros(h * w, CODE_SIZE, dtype=bev.dtype, device=bev.device)
        anchors[:, 0:2] = centres
        anchors[:, 2] = self._anchor_z
        anchors[:, 3] = self.proposal_cells / w
        anchors[:, 4] = self.proposal_cells / h
        anchors[:, 5] = self._anchor_h
        # Heading 0: (sin, cos) = (0, 1). With the code's sigmoid heading: its code 0
        # (transformer.py:54), the saturated end, here as heading pi (code 1, the same axis).
        anchors[:, 7] = -1.0 if self.sigmoid_heading else 1.0
        enc = self.enc_head(self.enc_proj(memory), anchors[None].expand(b, -1, -1))
        memory_map = memory.transpose(1, 2).reshape(b, c, h, w)
        return memory_map, enc

    def decode(
        self,
        memory: Tensor,
        ref: Tensor,
        cls_part: Tensor,
        tgt: Tensor | None = None,
        extra: dict | None = None,
        stack: nn.Module | None = None,
        mask: Tensor | None = None,
    ) -> list[HeadOutput]:
        """Run the decoder layers with iterative refinement.

        Before each layer the previous boxes and class part go through that layer's box MLP;
        ``model.transformer.box_embedding`` says where the result enters the layer.

        Args:
            memory: [B, C, H, W] encoder memory.
            ref: [B, Q, 8] initial box codes of the queries (detached).
            cls_part: [B, Q, K] class part of the first layer's query embedding input.
            tgt: [B, Q, C] initial content (zeros by default).
            extra: optional extra query groups appended after the queries, with keys
                ``ref`` [B, G, 8], ``cls_part`` [B, G, K], optional ``tgt``, and
                ``attn_mask`` [Q+G, Q+G] bool (True = may not attend).
            stack: the module whose ``decoder_layers``, ``query_pos`` and ``heads`` run
                (default: this model's; Query Contrast passes the EMA decoder).
            mask: [Q, Q] self-attention mask without ``extra`` (True = may not attend).

        Returns:
            one :class:`HeadOutput` per layer, rows Q(+G), ``hidden`` the layer's output state.
        """
        if tgt is None:
            tgt = ref.new_zeros(*ref.shape[:2], memory.shape[1])
        if extra is not None:
            ref, cls_part, tgt, mask = _append_groups(ref, cls_part, tgt, extra)
        stack = self if stack is None else stack
        positional = self.cfg.model.transformer.box_embedding == "positional"
        look_twice = self.cfg.model.transformer.look_forward_twice
        prev = ref  # the box this layer's prediction refines (with its gradient: look forward twice)
        outs = []
        for i, (layer, box_mlp, head) in enumerate(zip(stack.decoder_layers, stack.query_pos, stack.heads)):
            # The previous boxes (class part + box) through a 3-layer MLP: the box embedding.
            emb = box_mlp(torch.cat([cls_part, box_input(ref, self.sigmoid_heading)], dim=-1))
            if positional and i > 0:
                # Released code: a positional term on q / k and the cross-attention query.
                tgt = layer(tgt, memory, self.coder.bev_reference(ref), mask, pos=emb)
            else:
                # "residual": added into the content before every layer. The first layer of
                # "positional" too: the content is still empty there, and the released code
                # makes the embedding the content (value and residual) of its first layer.
                tgt = layer(tgt + emb, memory, self.coder.bev_reference(ref), mask)
            out = head(tgt, prev if look_twice else ref)
            out.hidden = tgt
            outs.append(out)
            prev = out.codes
            ref = prev.detach()
            cls_part = out.logits.sigmoid().detach()
        return outs

    def queries(self, memory: Tensor, enc: HeadOutput) -> tuple[Tensor, Tensor, Tensor]:
        """The proposals that become queries: (cell indices [B, k], their box codes [B, k, 8]
        and the first layer's class part [B, k, K], both detached)."""
        t = self.cfg.model.transformer
        boxes = self.coder.decode(enc.codes.detach()) if t.proposal_selection == "nms" else None
        top = select_queries(enc.logits[..., 0], memory.shape[-2:], self.num_queries, t.proposal_selection,
                             boxes, t.proposal_nms_iou, t.proposal_nms_candidates)
        ref = torch.gather(enc.codes, 1, top[..., None].expand(-1, -1, CODE_SIZE)).detach()
        score = torch.gather(enc.logits[..., 0], 1, top).sigmoid().detach()
        return top, ref, score[..., None].expand(-1, -1, self.num_classes)

    def forward(self, batch: dict) -> ModelOutput:
        """Training / inference forward (:class:`ModelOutput`): the proposals, the decoder
        layers' predictions, and in training ConQueR's groups and the direction head's GT reading."""
        maps = self.backbone_maps(batch)
        memory, enc = self.proposals(self.neck(maps))
        top, ref, cls_part = self.queries(memory, enc)
        m = self.cfg.model
        groups = None
        if m.uses_gt_groups and self.training and batch.get("targets") is not None:
            groups = make_groups(batch["targets"], m.noised_gts, self.coder, self.num_classes, memory.dtype,
                                 negatives=m.denoising.enabled and m.denoising.negative_groups,
                                 originals=m.query_contrast.uses_original_gts)
        if groups is None:
            out = ModelOutput(heads=self.decode(memory, ref, cls_part), enc=enc, query_index=top)
            if self.query_contrast is not None and self.training:
                out.heads[-1].logits = out.heads[-1].logits + self.query_contrast.unused_term()
        else:
            heads, denoising = self.decode_with_groups(memory, ref, cls_part, groups)
            out = ModelOutput(heads=heads, enc=enc, query_index=top, gt_groups=groups, denoising=denoising,
                              contrast=self.contrast_sides(memory, heads, groups))
        if self.direction_head is not None:
            read_directions(self, out, maps[self.direction_stride] if self.direction_stride else memory, batch)
        return out

    def decode_with_groups(self, memory: Tensor, ref: Tensor, cls_part: Tensor,
                            groups: GTGroups) -> tuple[list[HeadOutput], DenoisingOutput | None]:
        """The queries' layers, and with the denoising its groups (positives and negatives)
        decoded after them behind an attention mask (queries never see the groups, each group
        only its block)."""
        if not self.cfg.model.denoising.enabled:
            return self.decode(memory, ref, cls_part), None
        q = ref.shape[1]
        dn = [j for j, noised in enumerate(groups.noised) if noised]
        codes, cls = groups.select(dn)
        mask = group_attention_mask(q, len(dn), groups.num_slots, ref.device, [groups.block[j] for j in dn])
        outs = self.decode(memory, ref, cls_part, extra={"ref": codes, "cls_part": cls, "attn_mask": mask})
        return ([o.rows(slice(None, q)) for o in outs],
                DenoisingOutput([o.rows(slice(q, None)) for o in outs], [groups.negative[j] for j in dn]))

    def contrast_sides(self, memory: Tensor, heads: list[HeadOutput], groups: GTGroups) -> ContrastOutput | None:
        """The Query Contrast's two sides: the queries' outputs and the EMA decoder's of the GT groups."""
        if self.query_contrast is None:
            return None
        which = self.query_contrast.contrast_groups(groups)
        ema = self.ema_decoder.embed_groups(self, memory, groups, which, self.query_contrast.cfg.gt_head)
        return self.query_contrast(heads, ema, which)

    def update_ema(self) -> None:
        """After each optimiser step: move the EMA decoder towards the online one (ConQueR)."""
        if self.ema_decoder is not None:
            self.ema_decoder.update(self, self.cfg.model.ema.momentum)

    @torch.no_grad()
    def predict(self, batch: dict, max_detections: int | None = None) -> list[dict[str, Tensor]]:
        """Per frame: the last layer's top (query, class) pairs by sigmoid score.

        Returns per frame ``boxes`` [N, 7] (metric, vehicle frame), ``scores`` [N],
        ``labels`` [N] (WOD type codes); selection (threshold / NMS / top-N) is eval's. With
        ``heading_regression = "axis"`` a box whose direction logit is > 0 is turned by pi, or
        (the "points" direction head) turned to the heading the head reads.
        """
        out = self.forward(batch).heads[-1]
        probs = out.logits.sigmoid()  # [B, Q, K]
        b, q, k = probs.shape
        n = min(max_detections or q, q * k)
        scores, flat = probs.reshape(b, -1).topk(n, dim=1)
        query, cls = flat // k, flat % k
        codes = torch.gather(out.codes, 1, query[..., None].expand(-1, -1, CODE_SIZE))
        boxes = self.coder.decode(codes)
        if out.heading_scores is not None:  # the "points" head: the candidate heading it scores best
            scores_j = out.heading_scores
            boxes[..., 6] = best_heading(boxes[..., 6], torch.gather(
                scores_j, 1, query[..., None].expand(-1, -1, scores_j.shape[-1])))
        elif self.cfg.model.loss.heading_regression == "axis":
            turn = torch.gather(out.direction, 1, query) > 0
            boxes[..., 6] = wrap_angle(boxes[..., 6] + turn.to(boxes) * math.pi)
        types = torch.as_tensor(CLASS_TYPES, device=cls.device)[cls]
        return [{"boxes": boxes[i], "scores": scores[i], "labels": types[i]} for i in range(b)]


def count_parameters(model: nn.Module) -> dict[str, int]:
    """Parameters per top-level part and in total."""
    parts: dict[str, int] = {}
    for name, p in model.named_parameters():
        key = name.split(".")[0]
        parts[key] = parts.get(key, 0) + p.numel()
    parts["total"] = sum(parts.values())
    return parts
