"""Bird's-eye view of one frame: points by height, GT boxes, predictions by outcome (the paper's Fig. 1).

Predictions coloured by ``conquer eval``'s outcome column: TP green, FP red, duplicate
FP (an FP on a GT another prediction matched) orange; without an outcome column, blue.
Every box has a heading tick from its centre to the middle of its front edge.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

from conquer.data.cache import CacheSplit
from conquer.errors import ConquerError
from conquer.ops.boxes import box_corners_bev
from conquer.report.plots import save_figure

OUTCOME_COLOURS = {"TP": "#2ca02c", "FP": "#d62728", "duplicate_FP": "#ff7f0e"}


def frame_predictions(path: str | Path, frame_id: str) -> dict[str, np.ndarray]:
    """The rows of a prediction parquet for one frame: boxes [N, 7], scores, outcomes."""
    table = pq.read_table(path, filters=[("frame_id", "==", frame_id)])
    boxes = np.stack([table.column(c).to_numpy() for c in ("x", "y", "z", "length", "width", "height", "heading")], 1) \
        if table.num_rows else np.zeros((0, 7))
    outcome = table.column("outcome").to_pylist() if "outcome" in table.column_names else [None] * table.num_rows
    return {"boxes": boxes, "scores": table.column("score").to_numpy(), "outcome": outcome}


def crowded_frame(split: CacheSplit) -> str:
    """The frame with the most ground-truth objects (first of ties)."""
    table = split.labels_table()
    counts = pc.value_counts(table.column("frame_id")).to_pylist()
    if not counts:
        return split.frame_ids[0]
    best = max(c["counts"] for c in counts)
    ids = {c["values"] for c in counts if c["counts"] == best}
    return next(f for f in split.frame_ids if f in ids)


def resolve_frame(split: CacheSplit, frame: str) -> int:
    """A frame given as its id, its index in the split, or ``crowded``."""
    if frame == "crowded":
        frame = crowded_frame(split)
    if frame in split.frame_ids:
        return split.frame_ids.index(frame)
    if frame.isdigit() and int(frame) < len(split.frame_ids):
        return int(frame)
    raise ConquerError(f"frame {frame!r} is not in {split.path} ({len(split.frame_ids)} frames; give an id, an index "
                       "or 'crowded')")


def _draw_boxes(ax, boxes: np.ndarray, colours: list[str], width: float, style: str = "-") -> None:
    from matplotlib.collections import LineCollection

    if not len(boxes):
        return
    corners = np.asarray(box_corners_bev(np.asarray(boxes, dtype=np.float64)))  # [N, 4, 2]
    closed = np.concatenate([corners, corners[:, :1]], axis=1)
    ax.add_collection(LineCollection(closed, colors=colours, linewidths=width, linestyles=style))
    centre = boxes[:, :2]
    front = centre + 0.5 * boxes[:, 3:4] * np.stack([np.cos(boxes[:, 6]), np.sin(boxes[:, 6])], 1)
    ax.add_collection(LineCollection(np.stack([centre, front], 1), colors=colours, linewidths=width))


def draw_frame(ax, split: CacheSplit, index: int, predictions: str | Path | None = None, title: str | None = None,
               extent: float | None = None) -> dict[str, int]:
    """Draw frame ``index`` of ``split`` on a matplotlib axis; returns outcome counts."""
    frame = split.read_frame(index, voxels=False)
    pts = frame.points
    if extent is None:  # frame the objects (ground rings reach far beyond them)
        if frame.labels is not None and len(frame.labels["boxes"]):
            extent = float(np.abs(frame.labels["boxes"][:, :2]).max()) + 8.0
        else:
            extent = float(np.percentile(np.abs(pts[:, :2]), 99.5)) + 5.0 if len(pts) else 50.0
    keep = (np.abs(pts[:, 0]) < extent) & (np.abs(pts[:, 1]) < extent)
    ax.scatter(pts[keep, 0], pts[keep, 1], c=pts[keep, 2], s=0.2, cmap="viridis", vmin=-2, vmax=4, linewidths=0)
    counts: dict[str, int] = {}
    if frame.labels is not None:
        counts["GT"] = len(frame.labels["boxes"])
    if predictions is not None:
        p = frame_predictions(predictions, frame.frame_id)
        outcome = np.asarray([o or "prediction" for o in p["outcome"]], dtype=object)
        # FPs first, then duplicates and TPs on top, so the rarer outcomes stay visible.
        for kind in ("FP", "prediction", "duplicate_FP", "TP"):
            sel = outcome == kind
            if sel.any():
                _draw_boxes(ax, p["boxes"][sel], [OUTCOME_COLOURS.get(kind, "#1f77b4")] * int(sel.sum()),
                            1.3 if kind in ("TP", "duplicate_FP") else 0.7)
                counts[kind] = int(sel.sum())
    if frame.labels is not None:  # GT last: dashed outlines over the predictions
        gt = frame.labels["boxes"]
        _draw_boxes(ax, gt, ["#111111"] * len(gt), 1.2, "--")
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent, extent)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    summary = ", ".join(f"{k} {v}" for k, v in counts.items())
    ax.set_title((title + "\n" if title else "") + f"{frame.frame_id}\n{summary}", fontsize=8)
    return counts


def show(cache: str | Path, frame: str, out: str | Path, predictions: list[tuple[str, Path]] | None = None) -> dict:
    """A PNG of one frame; several prediction files are drawn side by side (one panel each)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    split = CacheSplit(cache)
    index = resolve_frame(split, frame)
    panels = predictions or [("", None)]
    fig, axes = plt.subplots(1, len(panels), figsize=(6.5 * len(panels), 6.8), squeeze=False)
    counts = {}
    for ax, (title, path) in zip(axes[0], panels):
        counts[title] = draw_frame(ax, split, index, path, title or None)
    handles = [Line2D([], [], color="#111111", ls="--", label="ground truth")]
    handles += [Line2D([], [], color=c, label=k.replace("_", " ")) for k, c in OUTCOME_COLOURS.items()]
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=8)
    fig.tight_layout(rect=(0, 0.05, 1, 0.97))
    save_figure(fig, Path(out))
    return {"frame_id": split.frame_ids[index], "counts": counts}
