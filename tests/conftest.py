"""Shared fixtures: small synthetic WOD segments generated once per test session."""

from __future__ import annotations

import os
from pathlib import Path

# `make test` runs two xdist workers on two cores. With torch's default of one thread per
# core each worker's two OpenMP threads spin at every barrier for a partner the other
# worker has descheduled (the contention conquer.train.threads describes): one thread per
# worker, as OMP_NUM_THREADS, which the trainer's thread policy honours. A user's value wins.
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))

import pytest

from conquer.config import config_from_dict
from conquer.synth import PRESETS, synthesize

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def tiny_segments(tmp_path_factory) -> list[Path]:
    """Three tiny-preset segments of three frames each."""
    out = tmp_path_factory.mktemp("tiny_raw")
    return synthesize(out, segments=3, frames=3, preset=PRESETS["tiny"], seed=7)


@pytest.fixture(scope="session")
def tiny_cache(tiny_segments, tmp_path_factory):
    """``tiny_cache(split)``: the tiny segments prepared with the tiny config as that split,
    once per session and split; returns (config, split folder)."""
    from conquer.config import load_config
    from conquer.data.prepare import prepare

    cfg = load_config(REPO / "configs" / "voxel_detr_tiny.toml")
    made: dict[str, Path] = {}

    def get(split: str):
        if split not in made:
            root = tmp_path_factory.mktemp(f"tiny_cache_{split}")
            prepare(tiny_segments[0].parent, root, split=split, cfg=cfg)
            made[split] = root / split
        return cfg, made[split]

    return get


@pytest.fixture(scope="session")
def demo_segment(tmp_path_factory) -> Path:
    """One demo-preset segment of two frames (64-beam TOP)."""
    out = tmp_path_factory.mktemp("demo_raw")
    return synthesize(out, segments=1, frames=2, preset=PRESETS["demo"], seed=11)[0]


@pytest.fixture
def small_cfg():
    """A coarse voxel config covering the tiny preset's 30 m scenes."""
    return config_from_dict(
        {
            "name": "test",
            "voxel": {
                "point_cloud_range": [-32.0, -32.0, -2.0, 32.0, 32.0, 4.0],
                "voxel_size": [0.5, 0.5, 0.5],
            },
        }
    )
