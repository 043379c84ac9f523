"""The whole experiment config: its sections (each validated on construction) under one name."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from conquer.config.data import PrepareConfig, VoxelConfig
from conquer.config.model import ModelConfig
from conquer.config.train import PredictConfig, TrainConfig
from conquer.files import sha256_json


@dataclass(frozen=True)
class Config:
    """A whole experiment config: one section per stage that reads it."""

    name: str = "unnamed"
    voxel: VoxelConfig = field(default_factory=VoxelConfig)
    prepare: PrepareConfig = field(default_factory=PrepareConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    predict: PredictConfig = field(default_factory=PredictConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def digest(self) -> str:
        """Stable hash of the whole config (16 hex digits), e.g. for eval's ``meta``."""
        return sha256_json(self.to_dict())[:16]


def replace_train(cfg: Config, **changes) -> Config:
    """A copy of ``cfg`` with ``train`` fields changed (CLI overrides)."""
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **changes))
