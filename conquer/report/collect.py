"""Find eval results (``metrics.json`` variant folders) and describe each: run, model, selection.

A run's label is its config name plus how its config differs from the run it is
compared with (e.g. ``conquer_tiny [model.query_contrast.tau=0.5]``), read from the config that
``conquer eval --checkpoint`` stores in ``metrics.json``'s ``meta``. The training seed is
not part of the label: runs that differ only in ``train.seed`` share it and form a seed
group (:func:`seed_groups`), which the tables show as mean +- std over the seeds.

Predictions evaluated without a config (``conquer eval --predictions``, any detector) are
named by ``meta.label`` (``--label``, by default the prediction file's name), model and run.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from conquer.config.changes import dict_changes
from conquer.errors import ConquerError
from conquer.eval.selection import Selection


@dataclass
class EvalRecord:
    """One variant folder: ``metrics.json`` (+ ``pr.parquet``, ``predictions.parquet``)."""

    path: Path
    metrics: dict
    config: dict | None = None
    label: str = ""
    diff: dict[str, Any] = field(default_factory=dict)

    @property
    def meta(self) -> dict:
        return self.metrics.get("meta", {})

    @property
    def config_name(self) -> str:
        named = self.meta.get("config_name") or (self.config or {}).get("name") or self.given_label
        return named or run_folder(self.path).name

    @property
    def given_label(self) -> str | None:
        """The name eval recorded for predictions without a config: ``meta.label``, else the
        prediction file's stem (metrics of older versions); None with a config."""
        if self.config is not None:
            return None
        m = self.meta
        return m.get("label") or (Path(m["predictions"]).stem if m.get("predictions") else None)

    @property
    def selection(self) -> dict:
        return self.meta.get("selection", {})

    @property
    def nms(self) -> tuple[str, ...]:
        return tuple(self.selection.get("nms_classes") or ())

    @property
    def selection_id(self) -> Selection:
        """What this variant kept, as a value: what the report matches selections by."""
        return Selection.from_dict(self.selection)

    @property
    def selection_label(self) -> str:
        """``top-300`` / ``score >= 0.1`` / ``all`` (without the NMS part), for printing."""
        return self.selection_id.base_label()

    @property
    def nms_label(self) -> str:
        """``NMS ped,cyc at score >= 0.1`` (with the IoU / mode where not the defaults), "" without NMS."""
        return self.selection_id.nms_label()

    @property
    def variant_label(self) -> str:
        """``score >= 0.1 + NMS ped,cyc at score >= 0.1`` etc.: the selection with its NMS settings, for printing."""
        return self.selection_id.label()

    @property
    def is_conquer(self) -> bool:
        """Whether the stored config trains ConQueR (its denoising or Query Contrast on; an eval
        recorded before the split of ``model.contrast``: its ``enabled``)."""
        model = (self.config or {}).get("model", {})
        return any(bool((model.get(s) or {}).get("enabled")) for s in ("query_contrast", "denoising", "contrast"))

    @property
    def model_label(self) -> str:
        """ConQueR / Voxel-DETR from the config; without one, the name eval recorded (a file
        of any detector is no Voxel-DETR)."""
        if self.config is None:
            return self.given_label or "unknown model"
        return "ConQueR" if self.is_conquer else "Voxel-DETR"

    @property
    def seed(self) -> int | None:
        """The training seed from the stored config (None without one)."""
        return ((self.config or {}).get("train", {}) or {}).get("seed")

    @property
    def training(self) -> dict:
        """How the evaluated model was trained (``steps``, ``epochs``, ``train_time_s``, ``threads``;
        eval records it from the checkpoint); only ``steps`` for an eval of an older version,
        empty for predictions without a checkpoint."""
        facts = dict(self.meta.get("training") or {})
        if facts.get("steps") is None and self.meta.get("checkpoint_step") is not None:
            facts["steps"] = self.meta["checkpoint_step"]
        return facts

    @property
    def run_key(self) -> str:
        """What identifies the evaluated model: checkpoint file, its step and config digest
        (two runs of one config, or best.pt / last.pt of one run, stay apart), else the
        predictions' hash and the label they were given (one file under two names is two rows)."""
        m = self.meta
        if m.get("checkpoint"):
            return f"{m['checkpoint']}@{m.get('checkpoint_step')}:{m.get('config_sha256')}"
        key = m.get("predictions_sha256") or str(self.path.parent)
        return f"{key}:{m['label']}" if m.get("label") else key


def run_folder(variant: Path) -> Path:
    """The run folder of a variant folder: ``runs/X`` for ``runs/X/eval/<checkpoint>/<selection>/<variant>``
    (eval's layout), ``runs/X/eval/<checkpoint>/<variant>`` and ``runs/X/eval/<variant>`` (those of earlier
    versions) and ``runs/X/val/<variant>`` (training's validation); else the folder above the eval folder."""
    for up in list(variant.parents)[:3]:
        if up.name in ("eval", "val"):
            return up.parent
    return variant.parent.parent


#: Keys that name a run or only affect how long / where it ran, not what it is; the seed
#: makes runs of one setting a seed group instead.
_IGNORED = ("name", "train.workers", "train.log_every", "train.checkpoint_every", "train.keep_every",
            "train.eval_every_epochs", "train.seed")


def config_diff(config: dict, reference: dict) -> dict[str, Any]:
    """Flattened keys whose values differ from ``reference`` (``name`` and bookkeeping ignored)."""
    return {k: mine for k, (_, mine) in dict_changes(reference, config).items() if k not in _IGNORED}


def collect(inputs: list[Path]) -> list[EvalRecord]:
    """Every variant folder under ``inputs`` (variant folders, eval folders or any folder above), at any depth:
    ``runs/X/eval/best/<variant>``, the older ``runs/X/eval/<variant>`` and training's ``runs/X/val/<variant>``."""
    found: list[Path] = []
    for p in inputs:
        p = Path(p)
        if not p.exists():
            raise ConquerError(f"report input not found: {p}")
        if (p / "metrics.json").is_file():
            found.append(p / "metrics.json")
        else:
            found += sorted(p.rglob("metrics.json"))
    records = []
    for f in dict.fromkeys(found):
        try:
            metrics = json.loads(f.read_text())
        except (OSError, ValueError) as exc:  # ValueError: bad JSON or bytes that are not UTF-8
            raise ConquerError(f"{f}: not a readable metrics file ({exc.__class__.__name__})") from None
        if "LEVEL_2" not in metrics or "sparsity" not in metrics:
            raise ConquerError(f"{f}: not a `conquer eval` metrics.json (no LEVEL_2 / sparsity)")
        records.append(EvalRecord(f.parent, metrics, metrics.get("meta", {}).get("config")))
    if not records:
        raise ConquerError(f"no metrics.json under {', '.join(map(str, inputs))}: run `conquer eval` first")
    label_runs(records)
    return records


def label_runs(records: list[EvalRecord]) -> None:
    """Label each run by config name + its difference from the baseline of its family
    (the Voxel-DETR / ConQueR run with the fewest differences to the others)."""
    by_run: dict[str, EvalRecord] = {}
    for r in records:
        by_run.setdefault(r.run_key, r)
    names: dict[str, list[EvalRecord]] = {}
    for r in by_run.values():
        names.setdefault(r.config_name, []).append(r)
    for name, runs in names.items():
        configs = [r for r in runs if r.config is not None]
        if len(runs) == 1 or not configs:
            for r in runs:
                r.label = name
            continue
        # The reference of a family: the run differing least from the others (the default).
        ref = min(configs, key=lambda r: sum(len(config_diff(r.config, o.config)) for o in configs))
        for r in runs:
            r.diff = config_diff(r.config, ref.config) if r.config is not None else {}
            r.label = name + (" [" + ", ".join(f"{k}={_fmt(v)}" for k, v in r.diff.items()) + "]" if r.diff else "")
    # Same label and seed, different models (two runs of one config and seed, or best.pt
    # and last.pt of one run): add the run folder. Other seeds of a label are its seed group.
    labels: dict[tuple[str, int | None], set[str]] = {}
    for r in by_run.values():
        labels.setdefault((r.label, r.seed), set()).add(r.run_key)
    for r in by_run.values():
        if len(labels[(r.label, r.seed)]) > 1 and r.meta.get("checkpoint"):
            ckpt = Path(r.meta["checkpoint"])
            r.label += f" ({ckpt.parent.parent.name}/{ckpt.name})"
    for r in records:
        head = by_run[r.run_key]
        r.label, r.diff = head.label, head.diff


def _fmt(v: Any) -> str:
    if isinstance(v, tuple):
        return "[" + ",".join(map(str, v)) + "]"
    return str(v)


def seed_groups(records: list[EvalRecord]) -> list[list[EvalRecord]]:
    """Records of one label and selection (variant), one per seed, in seed order; a group
    keeps the first record of each seed (a seed evaluated twice is one run)."""
    groups: dict[tuple, dict] = {}
    for r in records:
        seeds = groups.setdefault((r.label, r.variant_label, r.is_conquer), {})
        seeds.setdefault(r.seed, r)
    return [[g[k] for k in sorted(g, key=lambda x: (x is None, x or 0))] for g in groups.values()]
