"""How each compared run was trained: steps, epochs, wall time; and whether two sides of a
comparison were trained alike (the paper compares its models at equal epochs).

Steps and epochs are what a comparison must hold equal; the wall time is the machine's and
is shown for information only.
"""

from __future__ import annotations

from conquer.report.collect import EvalRecord
from conquer.report.tables import Table


def _runs(records: list[EvalRecord]) -> list[EvalRecord]:
    """One record per evaluated model (its first variant), in a stable order."""
    seen: dict[str, EvalRecord] = {}
    for r in sorted(records, key=lambda r: (r.is_conquer, r.label, str(r.seed), r.run_key)):
        seen.setdefault(r.run_key, r)
    return list(seen.values())


def _minutes(seconds: float | None) -> str:
    return "-" if seconds is None else f"{seconds / 60:.1f}"


def training_table(records: list[EvalRecord]) -> Table | None:
    """One row per evaluated model trained here (eval recorded its training); None if none."""
    runs = [r for r in _runs(records) if r.training.get("steps") is not None]
    if not runs:
        return None
    t = Table("Training of the compared runs", ["model", "run", "seed", "steps", "epochs", "training wall time (min)",
                                                "threads"],
              note="Comparisons hold steps and epochs equal (as the paper: equal epochs); the wall time is this "
                   "machine's, for information.")
    for r in runs:
        f = r.training
        epochs = f.get("epochs")
        t.rows.append([r.model_label, r.label, "-" if r.seed is None else str(r.seed), str(f["steps"]),
                       "-" if epochs is None else f"{epochs:g}", _minutes(f.get("train_time_s")),
                       str(f.get("threads") if f.get("threads") is not None else "-")])
    return t


def _values(group: list[EvalRecord], key: str) -> list:
    return sorted({r.training.get(key) for r in group}, key=str)


def unequal_training(a: list[EvalRecord], b: list[EvalRecord]) -> str | None:
    """``"unequal training (X vs Y steps)"`` when the two seed groups were trained for other
    numbers of steps or epochs (each side's values, ``/``-joined when its seeds differ); None
    when they agree, or when a side does not record its training (predictions of any detector)."""
    for key, unit in (("steps", "steps"), ("epochs", "epochs")):
        va, vb = _values(a, key), _values(b, key)
        if None in va or None in vb:
            if key == "steps":
                return None
            continue
        if va != vb:
            return f"unequal training ({'/'.join(f'{v:g}' for v in va)} vs {'/'.join(f'{v:g}' for v in vb)} {unit})"
    return None
