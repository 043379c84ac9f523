"""Running the trainer in tests and reading its metrics."""

from __future__ import annotations

import json
from pathlib import Path

from conquer.train.trainer import Trainer, TrainOptions


def read_records(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def run_trainer(cfg, caches, run_dir, **kw):
    opts = TrainOptions(cache=caches[0], run_dir=run_dir, **kw)
    return Trainer(cfg, opts).run()
