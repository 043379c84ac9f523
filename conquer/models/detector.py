"""ConQueR's detector: sparse 3D ResNet -> BEV FPN -> BoxAttention encoder -> k proposals ->
decoder with iterative box refinement (:mod:`conquer.models.decoder`); a prediction head after
every decoder layer. With ConQueR's sections off it is Voxel-DETR.

Two-stage (Deformable DETR): a class-agnostic head on the encoder memory scores every BEV cell
and regresses a box (relative to a cell anchor); k of those boxes become the queries
(:func:`~conquer.models.proposal_queries.select_queries`: the top-k as the paper, or 3 x 3 peaks
/ rotated-NMS survivors first), their content zero.

ConQueR (training only): the noised GT groups (:mod:`conquer.models.gt_groups`) decoded after
the queries for the denoising, and by the EMA decoder (:mod:`conquer.models.ema_decoder`) for
the Query Contrast (:mod:`conquer.models.query_contrast`). The direction head
(:mod:`conquer.models.direction_reading`) reads the decoded boxes. The forward's outputs are
typed (:mod:`conquer.models.outputs`): what the losses read, in one file; boxes come from
:class:`~conquer.models.post_process.PostProcess`.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from conquer.config import Config
from conquer.models.bev_fpn import BEVFPN
from conquer.models.decoder import Decoder
from conquer.models.direction_reading import DirectionReading, build_direction_head, read_directions
from conquer.models.ema_decoder import ema_copy, ema_update, embed_groups
from conquer.models.gt_groups import GTGroups, group_attention_mask, make_groups
from conquer.models.outputs import DenoisingOutput, HeadOutput, ModelOutput, QueryContrastOutput
from conquer.models.post_process import PostProcess
from conquer.models.prediction_head import PredictionHead
from conquer.models.proposal_queries import select_queries
from conquer.models.query_contrast import QueryContrast
from conquer.models.sparse_resnet import SparseResNet3d
from conquer.models.transformer import Encoder
from conquer.ops.box_coder import CODE_SIZE, BoxCoder


class ConQueR(nn.Module):
    """Voxel-DETR with ConQueR's training additions (the noised GT groups, the EMA decoder, the
    Query Contrast's embeddings), each built where its config section is on: all off, the
    Voxel-DETR baseline. All sizes from :class:`~conquer.config.Config`."""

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
        self.decoder = Decoder(m, self.coder)
        in_ch = self.backbone.out_channels[self.direction_stride] if self.direction_stride else t.d_model
        self.direction_head = build_direction_head(cfg, in_ch)
        # ConQueR's Query Contrast (built last: its EMA decoder copies the decoder above).
        qc = m.query_contrast
        self.ema_decoder = ema_copy(self.decoder) if qc.enabled else None
        self.query_contrast = (QueryContrast(qc, t.d_model, m.num_classes, box_width)
                               if qc.enabled else None)
        self.num_queries = t.num_queries
        self.proposal_cells = t.proposal_size_cells
        self._anchor_z, self._anchor_h = self._proposal_anchor(t.proposal_anchor)
        self.post_process = PostProcess(self.coder, m.loss.heading_regression)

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
        groups = self.gt_groups(batch, memory.dtype)
        if groups is None:
            out = ModelOutput(heads=self.decoder(memory, ref, cls_part), enc=enc, query_index=top,
                              unused=self.unused_term())
        else:
            heads, denoising = self.decode_with_groups(memory, ref, cls_part, groups)
            out = ModelOutput(heads=heads, enc=enc, query_index=top, gt_groups=groups, denoising=denoising,
                              query_contrast=self.query_contrast_sides(memory, heads, groups))
        if self.direction_head is not None:
            out = self.read_directions(out, maps, memory, batch).apply(out)
        return out

    def gt_groups(self, batch: dict, dtype: torch.dtype) -> GTGroups | None:
        """ConQueR's noised GT groups of a training batch (None: not ConQueR, not training, or no targets)."""
        m = self.cfg.model
        if not (m.uses_gt_groups and self.training and batch.get("targets") is not None):
            return None
        return make_groups(batch["targets"], m.noised_gts, self.coder, self.num_classes, dtype,
                           negatives=m.denoising.enabled and m.denoising.negative_groups,
                           originals=m.query_contrast.uses_original_gts)

    def unused_term(self) -> Tensor | None:
        """In training without groups: 0 x the Query Contrast's parameters, for the loss to add
        (DDP wants every parameter in every step's graph); None otherwise."""
        if self.query_contrast is None or not self.training:
            return None
        return self.query_contrast.unused_term()

    def decode_with_groups(self, memory: Tensor, ref: Tensor, cls_part: Tensor,
                           groups: GTGroups) -> tuple[list[HeadOutput], DenoisingOutput | None]:
        """The queries' layers, and with the denoising its groups (positives and negatives)
        decoded after them behind an attention mask (queries never see the groups, each group
        only its block)."""
        if not self.cfg.model.denoising.enabled:
            return self.decoder(memory, ref, cls_part), None
        q = ref.shape[1]
        noised = [j for j, is_noised in enumerate(groups.noised) if is_noised]
        codes, cls = groups.select(noised)
        mask = group_attention_mask(q, len(noised), groups.num_slots, ref.device, [groups.block[j] for j in noised])
        outs = self.decoder(memory, torch.cat([ref, codes], dim=1), torch.cat([cls_part, cls], dim=1), mask=mask)
        return ([o.rows(slice(None, q)) for o in outs],
                DenoisingOutput([o.rows(slice(q, None)) for o in outs], [groups.negative[j] for j in noised]))

    def query_contrast_sides(self, memory: Tensor, heads: list[HeadOutput],
                             groups: GTGroups) -> QueryContrastOutput | None:
        """The Query Contrast's two sides: the queries' outputs and the EMA decoder's of the GT groups."""
        if self.query_contrast is None:
            return None
        which = self.query_contrast.contrast_groups(groups)
        ema = embed_groups(self.ema_decoder, self.decoder, memory, groups, which, self.query_contrast.cfg.gt_head)
        return self.query_contrast(heads, ema, which)

    def read_directions(self, out: ModelOutput, maps: dict[int, Tensor], memory: Tensor,
                        batch: dict) -> DirectionReading:
        """The direction head's reading of the decoded boxes (and in training of the GT boxes),
        on its backbone map or the encoder memory."""
        fmap = maps[self.direction_stride] if self.direction_stride else memory
        return read_directions(self.direction_head, self.coder, out.heads, fmap, batch, self.num_classes,
                               self.input_proj[0].weight.dtype, self.training)

    def update_ema(self) -> None:
        """After each optimiser step: move the EMA decoder towards the online one (ConQueR)."""
        if self.ema_decoder is not None:
            ema_update(self.ema_decoder, self.decoder, self.cfg.model.ema.momentum)

    @torch.no_grad()
    def predict(self, batch: dict, max_detections: int | None = None) -> list[dict[str, Tensor]]:
        """Per frame the boxes of the last decoder layer (:class:`~conquer.models.post_process.PostProcess`)."""
        return self.post_process(self.forward(batch).heads[-1], max_detections)


def count_parameters(model: nn.Module) -> dict[str, int]:
    """Parameters per top-level part and in total."""
    parts: dict[str, int] = {}
    for name, p in model.named_parameters():
        key = name.split(".")[0]
        parts[key] = parts.get(key, 0) + p.numel()
    parts["total"] = sum(parts.values())
    return parts
