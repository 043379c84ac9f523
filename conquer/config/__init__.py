"""Typed configs, loaded from TOML files in ``configs/`` and validated before any work.

Every hyper-parameter of a model, its data and its training lives in a dataclass field here,
with its default and the source of that default (paper or released code) in the comment; the
TOML files override them. An eval's settings are a call's options, not a run's: they are
:mod:`conquer.eval.selection`'s (``Selection``, ``EvalConfig``), light enough for the CLI.
Each section checks itself when built (``__post_init__``: its ``Literal`` choices and its
ranges), so a config made in code is held to the same rules as one read from a file.
Unknown keys and values of the wrong type are a :class:`~conquer.errors.ConfigError`
naming the file and the key.

Modules: :mod:`~conquer.config.data` (voxel grid, prepare), :mod:`~conquer.config.model`
(backbone, transformer, loss, matcher, direction), :mod:`~conquer.config.conquer_parts` (noised GTs,
denoising, Query Contrast, EMA), :mod:`~conquer.config.train` (optimiser, augmentation, loop,
predict), :mod:`~conquer.config.experiment` (:class:`Config`),
:mod:`~conquer.config.loading` (TOML, ``base`` files, overrides).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from conquer.lazy_exports import lazy_exports

__getattr__, __dir__ = lazy_exports(__name__, {
    "conquer_parts": ("DenoisingConfig", "EmaConfig", "NoisedGTConfig", "QueryContrastConfig"),
    "data": ("PrepareConfig", "VoxelConfig"),
    "experiment": ("Config", "replace_train"),
    "loading": ("apply_overrides", "config_files", "config_from_dict", "config_to_toml", "load_config",
                "merge_dicts", "parse_override"),
    "model": ("BackboneConfig", "DirectionConfig", "LossConfig", "MatcherConfig", "ModelConfig", "TransformerConfig"),
    "train": ("AugmentConfig", "OptimConfig", "PredictConfig", "TrainConfig"),
})

if TYPE_CHECKING:
    from conquer.config.conquer_parts import DenoisingConfig, EmaConfig, NoisedGTConfig, QueryContrastConfig
    from conquer.config.data import PrepareConfig, VoxelConfig
    from conquer.config.experiment import Config, replace_train
    from conquer.config.loading import (
        apply_overrides,
        config_files,
        config_from_dict,
        config_to_toml,
        load_config,
        merge_dicts,
        parse_override,
    )
    from conquer.config.model import (
        BackboneConfig,
        DirectionConfig,
        LossConfig,
        MatcherConfig,
        ModelConfig,
        TransformerConfig,
    )
    from conquer.config.train import AugmentConfig, OptimConfig, PredictConfig, TrainConfig

__all__ = [
    "AugmentConfig", "BackboneConfig", "Config", "DenoisingConfig", "DirectionConfig", "EmaConfig", "LossConfig",
    "MatcherConfig", "ModelConfig", "NoisedGTConfig", "OptimConfig", "PredictConfig", "PrepareConfig",
    "QueryContrastConfig", "TrainConfig", "TransformerConfig", "VoxelConfig", "apply_overrides", "config_files",
    "config_from_dict", "config_to_toml", "load_config", "merge_dicts", "parse_override", "replace_train",
]
