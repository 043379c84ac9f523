"""The paper's comparison tables from eval records: main, NMS effects, sparsity, ablations.

Values are in percent (AP x 100) with one decimal, as the paper prints them; a row of
runs that differ only in the seed shows mean±std over them. Every table is also a CSV
block (``tables.csv``: a ``table`` column names it).
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass, field

import numpy as np

from conquer.classes import CLASS_NAMES
from conquer.config.changes import flatten
from conquer.eval.selection import SCORE_01, Selection
from conquer.report.collect import EvalRecord, seed_groups
from conquer.report.paper import paper_row

#: The paper's ablation tables: the config keys each one varies.
ABLATIONS: dict[str, tuple[str, ...]] = {
    "Components of Query Contrast": ("model.query_contrast.enabled", "model.query_contrast.multi_positive",
                                     "model.denoising.enabled"),
    "Similarity": ("model.query_contrast.similarity",),
    "Noised groups": ("model.noised_gts.groups", "model.query_contrast.include_original_gts"),
    "Projection": ("model.query_contrast.projection",),
    "Layer to contrast": ("model.query_contrast.layer",),
    "Number of queries": ("model.transformer.num_queries",),
    "EMA momentum": ("model.ema.momentum",),
    "Temperature": ("model.query_contrast.tau",),
    "Positives / negatives / reduction (paper vs code)": ("model.query_contrast.positives",
                                                          "model.query_contrast.negatives",
                                                          "model.query_contrast.group_reduction"),
    "Embedding, GT-side head, denoising (code vs ours)": ("model.query_contrast.embed_input",
                                                          "model.query_contrast.gt_head",
                                                          "model.denoising.negative_groups",
                                                          "model.denoising.cls_weight", "model.denoising.bbox_weight",
                                                          "model.denoising.giou_weight",
                                                          "model.denoising.heading_weight"),
}


@dataclass
class Table:
    title: str
    header: list[str]
    rows: list[list[str]] = field(default_factory=list)
    note: str = ""

    def markdown(self) -> str:
        lines = [f"## {self.title}", ""]
        if self.note:
            lines += [self.note, ""]
        lines.append("| " + " | ".join(self.header) + " |")
        lines.append("|" + "|".join("---" for _ in self.header) + "|")
        lines += ["| " + " | ".join(r) + " |" for r in self.rows]
        return "\n".join(lines) + "\n"


def pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.1f}"


def stat(values: list[float | None], scale: float = 100.0, signed: bool = False) -> str:
    """One value as the paper prints it (x ``scale``, one decimal), or ``mean±std`` over seeds
    (sample std); ``-`` if any seed lacks the value."""
    if not values or any(v is None for v in values):
        return "-"
    a = np.asarray(values, np.float64) * scale
    mean = f"{a.mean():+.1f}" if signed else f"{a.mean():.1f}"
    return mean if len(a) == 1 else f"{mean}±{a.std(ddof=1):.1f}"


def _block(r: EvalRecord, level: str, cls: str, key: str) -> float | None:
    return (r.metrics[level].get(cls) or {}).get(key)


def _ap_aph(group: list[EvalRecord], level: str, cls: str) -> str:
    if any(not r.metrics[level].get(cls) for r in group):
        return "-"
    return f"{stat([_block(r, level, cls, 'AP') for r in group])}/{stat([_block(r, level, cls, 'APH') for r in group])}"


def seeds_cell(group: list[EvalRecord]) -> str:
    """``n`` and the seeds, e.g. ``3 (0,1,2)``; ``1`` for a single run."""
    if len(group) == 1:
        return "1"
    return f"{len(group)} ({','.join('?' if r.seed is None else str(r.seed) for r in group)})"


def _ordered_groups(records: list[EvalRecord]) -> list[list[EvalRecord]]:
    return sorted(seed_groups(records), key=lambda g: (g[0].is_conquer, g[0].label, g[0].selection_label, g[0].nms))


def main_table(records: list[EvalRecord], paper: bool) -> Table:
    header = ["model", "run", "selection", "seeds"]
    header += [f"{c} L1" for c in CLASS_NAMES] + [f"{c} L2" for c in CLASS_NAMES]
    header += ["mAP/mAPH L1", "mAP/mAPH L2"]
    if paper:
        header.append("paper, WOD val (mAP/mAPH L2)")
    t = Table("Main comparison (AP/APH, %)", header,
              note="WOD metric, LEVEL_1 / LEVEL_2; rows name a run by its config and how it differs from its family's "
                   "default. Runs differing only in the seed are one row: mean±std over the seeds (n in `seeds`).")
    for g in _ordered_groups(records):
        r = g[0]
        row = [r.model_label, r.label, r.variant_label, seeds_cell(g)]
        row += [_ap_aph(g, "LEVEL_1", c) for c in CLASS_NAMES] + [_ap_aph(g, "LEVEL_2", c) for c in CLASS_NAMES]
        row += [f"{stat([x.metrics[lv]['mAP'] for x in g])}/{stat([x.metrics[lv]['mAPH'] for x in g])}"
                for lv in ("LEVEL_1", "LEVEL_2")]
        if paper:
            p = paper_row(r.model_label, r.config, r.selection_id)
            row.append("-" if p is None else f"{p['mAP']:.1f}/{p['mAPH']:.1f}")
        t.rows.append(row)
    return t


def nms_pairs(records: list[EvalRecord]) -> list[tuple[EvalRecord, EvalRecord]]:
    """(without NMS, with NMS) twins: the same run and selection, one per NMS class set."""
    off = {(r.run_key, r.selection_id): r for r in records if not r.nms}
    pairs = [(off[(r.run_key, r.selection_id.without_nms())], r) for r in records
             if r.nms and (r.run_key, r.selection_id.without_nms()) in off]
    return sorted(pairs, key=lambda p: (p[1].is_conquer, p[1].label, p[1].selection_label, p[1].nms))


def nms_table(records: list[EvalRecord]) -> Table | None:
    """Per class APH/L2 without and with NMS, for every run + selection evaluated both ways
    (a seed group: mean±std of each side and of the per-seed deltas)."""
    header = ["model", "run", "selection", "NMS", "seeds"]
    for c in CLASS_NAMES:
        header += [f"{c} w/o", f"{c} with", f"{c} delta"]
    header += ["mAPH w/o", "mAPH with", "mAPH delta"]
    t = Table("NMS effects (APH/L2, %)", header,
              note="Per-class BEV NMS (IoU 0.7 unless named, paper appendix) on the classes named, after dropping "
                   "their predictions below the NMS score; delta = with - without.")
    twin = {on.path: off for off, on in nms_pairs(records)}
    for g in _ordered_groups([r for r in records if r.path in twin]):
        on = g[0]
        offs = [twin[r.path] for r in g]
        row = [on.model_label, on.label, on.selection_label, on.nms_label, seeds_cell(g)]

        def triple(get) -> list[str]:
            a, b = [get(x) for x in offs], [get(x) for x in g]
            d = None if any(v is None for v in a + b) else [y - x for x, y in zip(a, b)]
            return [stat(a), stat(b), "-" if d is None else stat(d, signed=True)]

        for c in CLASS_NAMES:
            row += triple(lambda r, c=c: _block(r, "LEVEL_2", c, "APH"))
        row += triple(lambda r: r.metrics["LEVEL_2"]["mAPH"])
        t.rows.append(row)
    return t if t.rows else None


def sparsity_table(records: list[EvalRecord]) -> Table:
    header = ["model", "run", "selection", "seeds", "preds/scene", "FP/scene", "duplicate FP/scene"]
    header += [f"{c} APH/L2" for c in CLASS_NAMES] + ["mAPH/L2"]
    t = Table("Sparsity (predictions per scene, false positives)", header,
              note="Paper: Voxel-DETR keeps the top 300 per scene; ConQueR at score >= 0.1 keeps 131 on WOD val "
                   "(CenterPoint with NMS: 192). A duplicate FP overlaps (IoU >= 0.5) a GT another prediction matched.")
    for g in _ordered_groups(records):
        r = g[0]
        sp = [x.metrics["sparsity"] for x in g]
        row = [r.model_label, r.label, r.variant_label, seeds_cell(g)]
        row += [stat([s[k] for s in sp], scale=1.0) for k in
                ("predictions_per_scene_mean", "false_positives_per_scene", "duplicate_false_positives_per_scene")]
        row += [stat([_block(x, "LEVEL_2", c, "APH") for x in g]) for c in CLASS_NAMES]
        row.append(stat([x.metrics["LEVEL_2"]["mAPH"] for x in g]))
        t.rows.append(row)
    return t


def ablation_tables(records: list[EvalRecord], selection: Selection = SCORE_01) -> list[Table]:
    """One table per ablation whose variants were run: the reference row (no difference)
    and every run differing from it only in that ablation's keys. Selection: ``selection``
    without NMS (the paper's ConQueR setting)."""
    pool = [r for r in records if r.selection_id == selection and r.config is not None]
    if not any(r.diff for r in pool):
        return []
    tables = []
    for title, keys in ABLATIONS.items():
        rows = [r for r in pool if r.diff and set(r.diff) <= set(keys)]
        if not rows:
            continue
        refs = [r for r in pool if not r.diff and r.config_name == rows[0].config_name]
        shown = sorted({k for r in rows for k in r.diff})
        header = [k.split(".")[-1] for k in shown] + ["run"] + [f"{c} APH/L2" for c in CLASS_NAMES] + ["mAPH/L2"]
        t = Table(f"Ablation: {title}", header,
                  note=f"Selection {selection.label()}, no NMS; the first row is the default.")
        for r in refs + rows:
            flat = flatten(r.config)
            t.rows.append([str(flat.get(k)) for k in shown] + [r.label]
                          + [pct((r.metrics["LEVEL_2"].get(c) or {}).get("APH")) for c in CLASS_NAMES]
                          + [pct(r.metrics["LEVEL_2"]["mAPH"])])
        tables.append(t)
    return tables


def all_tables(records: list[EvalRecord], paper: bool = True) -> list[Table]:
    tables = [main_table(records, paper)]
    nms = nms_table(records)
    if nms is not None:
        tables.append(nms)
    tables.append(sparsity_table(records))
    tables += ablation_tables(records)
    return tables


def to_markdown(tables: list[Table], title: str, extra: str = "") -> str:
    return f"# {title}\n\n" + extra + "\n".join(t.markdown() for t in tables)


def to_csv(tables: list[Table]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    for t in tables:
        w.writerow(["table"] + t.header)
        for r in t.rows:
            w.writerow([t.title] + r)
        w.writerow([])
    return buf.getvalue()
