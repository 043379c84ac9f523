"""Fine-tuning: a new run's model starts from another checkpoint's weights (``--init``).

Only the weights are taken: the optimiser, schedule, step and RNG start afresh, as in
OpenPCDet's ``--pretrained_model`` / detectron2's ``MODEL.WEIGHTS``. Parameters whose name
or shape differ between the two models are left at their initialisation and listed (e.g.
ConQueR from a Voxel-DETR checkpoint: the Query Contrast's MLPs and the EMA decoder are missing).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from conquer.checkpoint import load_checkpoint
from conquer.models.ema_decoder import ema_update


@dataclass
class InitReport:
    """What ``--init`` loaded and what it left out."""

    source: Path
    loaded: int
    missing: list[str] = field(default_factory=list)  # in the model, not in the checkpoint
    unexpected: list[str] = field(default_factory=list)  # in the checkpoint, not in the model
    shape_mismatch: list[str] = field(default_factory=list)  # in both, with other shapes
    ema_from_loaded: bool = False  # the EMA decoder (absent from the checkpoint) copied from the loaded one

    def to_dict(self) -> dict:
        """For metrics.jsonl: the source and the names left out."""
        return {"source": str(self.source), "loaded": self.loaded, "missing": self.missing,
                "unexpected": self.unexpected, "shape_mismatch": self.shape_mismatch,
                "ema_from_loaded": self.ema_from_loaded}

    def describe(self, shown: int = 4) -> str:
        def some(names: list[str]) -> str:
            more = f", ... (+{len(names) - shown})" if len(names) > shown else ""
            return f"{len(names)}" + (f" ({', '.join(names[:shown])}{more})" if names else "")

        return (f"initial weights from {self.source}: {self.loaded} tensors loaded; missing {some(self.missing)}; "
                f"unexpected {some(self.unexpected)}; other shape {some(self.shape_mismatch)}"
                + ("; the EMA decoder starts as a copy of the loaded decoder" if self.ema_from_loaded else ""))


def load_initial_weights(model: torch.nn.Module, path: str | Path, device: torch.device) -> InitReport:
    """Copy the weights of checkpoint ``path`` into ``model`` where names and shapes agree."""
    state = load_checkpoint(path, map_location=device)["model"]
    own = model.state_dict()
    same = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    report = InitReport(
        source=Path(path),
        loaded=len(same),
        missing=sorted(k for k in own if k not in state),
        unexpected=sorted(k for k in state if k not in own),
        shape_mismatch=sorted(k for k in state if k in own and own[k].shape != state[k].shape),
    )
    model.load_state_dict(same, strict=False)
    ema = getattr(model, "ema_decoder", None)
    if ema is not None and any(k.startswith("ema_decoder.") for k in report.missing):
        # As at construction, the EMA decoder starts equal to the online one (now the loaded one).
        ema_update(ema, model.decoder, 0.0)
        report.ema_from_loaded = True
    return report
