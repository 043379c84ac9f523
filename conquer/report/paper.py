"""The paper's published numbers (Waymo Open Dataset val, single frame), for the report's
optional "paper, WOD val" column and its claims table. Source: the paper's result tables and its
sparsity figures (predictions per scene).
"""

from __future__ import annotations

from conquer.eval.selection import SCORE_01, TOP_300, Selection

#: (model, wide, NMS on ped,cyc) -> LEVEL_2 mAP / mAPH and per-class AP / APH where published.
PAPER_L2 = {
    ("Voxel-DETR", False, False): {"mAP": 68.8, "mAPH": 66.1, "selection": TOP_300,
                                   "Vehicle": (67.8, 67.2), "Pedestrian": (69.7, 63.1), "Cyclist": (69.0, 67.9)},
    ("ConQueR", False, False): {"mAP": 70.3, "mAPH": 67.7, "selection": SCORE_01,
                                "Vehicle": (68.7, 68.2), "Pedestrian": (70.9, 64.7), "Cyclist": (71.4, 70.1)},
    # The "dagger" rows: 2x wider sparse ResNet, 1/4-downscaled BEV; "ddagger" adds NMS on ped,cyc.
    ("ConQueR", True, False): {"mAP": 73.1, "mAPH": 70.6, "selection": SCORE_01},
    ("ConQueR", True, True): {"mAP": 74.0, "mAPH": 71.6, "selection": SCORE_01},
}
#: Predictions per scene (the sparsity claim): ConQueR by score >= 0.1, Voxel-DETR top-N, CenterPoint with NMS.
PAPER_PREDS_PER_SCENE = {"ConQueR": 131, "Voxel-DETR": 300, "CenterPoint": 192}


def paper_row(model: str, config: dict | None, selection: Selection) -> dict | None:
    """The paper's numbers for a row of ours, or None when the paper has no such row.

    Rows map by model (Voxel-DETR / ConQueR), width (the wide "dagger" model: its config
    name says ``wide``), NMS (only ped,cyc is published) and the paper's selection for
    that model (Voxel-DETR top-300, ConQueR score >= 0.1).
    """
    name = (config or {}).get("name", "")
    wide = "wide" in name
    nms = bool(selection.nms_classes)
    row = PAPER_L2.get((model, wide, nms))
    want = row and (row["selection"].with_nms(("ped", "cyc")) if nms else row["selection"])
    return row if row is not None and selection == want else None
