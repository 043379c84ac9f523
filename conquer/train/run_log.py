"""A run's logs: ``metrics.jsonl`` (one JSON object per line) and, optionally, TensorBoard."""

from __future__ import annotations

import json
from pathlib import Path

from conquer.errors import ConquerError
from conquer.files import write_text_atomic


def append_jsonl(path: Path, record: dict) -> None:
    """Append one record as a line of JSON."""
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def truncate_jsonl(path: Path, step: int) -> None:
    """Drop the records logged after ``step`` (a resume redoes them)."""
    if not path.exists():
        return
    kept = [line for line in path.read_text().splitlines() if line.strip() and json.loads(line).get("step", 0) <= step]
    write_text_atomic(path, "".join(line + "\n" for line in kept))


class TensorBoardLog:
    """Scalars to ``log_dir`` as TensorBoard events, the writer opened on the first scalar."""

    def __init__(self, log_dir: Path):
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            raise ConquerError("--tensorboard needs the tensorboard package: pip install tensorboard "
                               "(or pip install -e '.[tensorboard]')") from None
        self._writer_class = SummaryWriter
        self.log_dir = log_dir
        self._writer = None

    def scalars(self, values: dict[str, float], step: int) -> None:
        if self._writer is None:
            # purge_step: a resumed run replaces the events logged after its checkpoint.
            self._writer = self._writer_class(log_dir=str(self.log_dir), purge_step=step)
        for k, v in values.items():
            self._writer.add_scalar(k, v, step)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
