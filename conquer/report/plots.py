"""The report's plots (matplotlib, Agg): PR curves, predictions-per-scene histograms, NMS bars."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

from conquer.classes import CLASS_NAMES
from conquer.files import atomic_path
from conquer.report.collect import EvalRecord


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path) -> Path:
    """Save a figure as PNG atomically (temp file + rename) and close it."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    _plt().close(fig)
    return path


def _name(r: EvalRecord) -> str:
    return f"{r.label} | {r.variant_label}"


def pr_curves(records: list[EvalRecord], out: Path) -> Path:
    """Per-class precision-recall at LEVEL_2, one line per run + selection."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(CLASS_NAMES), figsize=(5 * len(CLASS_NAMES), 4.4), squeeze=False)
    for r in records:
        pr_file = r.path / "pr.parquet"
        if not pr_file.exists():
            continue
        table = pq.read_table(pr_file)
        for ax, cls in zip(axes[0], CLASS_NAMES):
            t = table.filter(pc.and_(pc.equal(table.column("class"), cls), pc.equal(table.column("level"), 2)))
            if t.num_rows == 0:
                continue
            recall, precision = t.column("recall").to_numpy(), t.column("precision").to_numpy()
            order = np.argsort(recall, kind="stable")
            ax.plot(recall[order], precision[order], label=_name(r), lw=1.2)
    for ax, cls in zip(axes[0], CLASS_NAMES):
        ax.set_title(f"{cls}, LEVEL_2")
        ax.set_xlabel("recall")
        ax.set_ylabel("precision")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
    handles, labels = axes[0][0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=7)
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    return save_figure(fig, out)


def predictions_per_scene(records: list[EvalRecord], out: Path) -> Path:
    """Histogram of predictions per frame for each run + selection (from its predictions.parquet)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for r in records:
        f = r.path / "predictions.parquet"
        if not f.exists():
            continue
        ids = pq.read_table(f, columns=["frame_id"]).column(0)
        per_frame = np.array([c["counts"] for c in pc.value_counts(ids).to_pylist()], dtype=np.int64)
        empty = r.metrics["sparsity"]["frames"] - len(per_frame)
        per_frame = np.concatenate([per_frame, np.zeros(max(empty, 0), np.int64)])
        ax.hist(per_frame, bins=30, histtype="step", lw=1.4, label=f"{_name(r)} (mean {per_frame.mean():.0f})")
    ax.set_xlabel("predictions per scene")
    ax.set_ylabel("scenes")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return save_figure(fig, out)


def nms_bars(records: list[EvalRecord], out: Path) -> Path | None:
    """APH/L2 per class without and with NMS, grouped bars per run + selection."""
    from conquer.report.tables import nms_pairs

    pairs = nms_pairs(records)
    if not pairs:
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, len(pairs), figsize=(4.8 * len(pairs), 4), squeeze=False)
    x = np.arange(len(CLASS_NAMES))
    for ax, (off, on) in zip(axes[0], pairs):
        for shift, rec, name in ((-0.2, off, "without NMS"), (0.2, on, f"NMS {','.join(on.nms)}")):
            vals = [100 * ((rec.metrics["LEVEL_2"].get(c) or {}).get("APH") or 0.0) for c in CLASS_NAMES]
            ax.bar(x + shift, vals, width=0.4, label=name)
        ax.set_xticks(x, CLASS_NAMES)
        ax.set_ylabel("APH/L2 (%)")
        ax.set_title(f"{on.label}\n{on.selection_label}", fontsize=8)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, out)
