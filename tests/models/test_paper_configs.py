"""The paper-size configs build the paper's model: the released code's backbone layout,
a neck that fuses pyramid levels, and every docs/fidelity.md row true of the configs."""

from __future__ import annotations

import re
import sys

if sys.version_info >= (3, 11):  # tomli is the same parser for Python 3.10
    import tomllib
else:
    import tomli as tomllib
from pathlib import Path

import pytest

from conquer.config import load_config
from conquer.models.structure import describe
from conquer.models.voxel_detr import VoxelDETR

REPO = Path(__file__).resolve().parents[2]
PAPER_CONFIGS = ["voxel_detr_wod", "conquer_wod", "voxel_detr_wide_wod", "conquer_wide_wod"]


@pytest.mark.parametrize("name", PAPER_CONFIGS)
def test_paper_configs_build_the_papers_layout(name):
    cfg = load_config(REPO / "configs" / f"{name}.toml")
    s = describe(VoxelDETR(cfg))
    assert s.problems() == []
    assert s.stage_strides == (4, 8, 16)  # Fig. 2: 1/4, 1/8, 1/16 maps into the FPN
    wide = "wide" in name
    assert s.stage_channels == ((128, 256, 512) if wide else (64, 128, 256))
    assert s.output_stride == (4 if wide else 8)
    assert s.neck_inputs == ((4, 8, 16) if wide else (8, 16))
    assert s.stage_shapes[1] == (6, 188, 188)


def test_tiny_config_has_the_same_layout():
    """The tiny config: the same stages, z-reducing convs and neck, its stem unstrided (its
    voxels are 3.2x the paper's), decoding P2 fused from two levels."""
    model = VoxelDETR(load_config(REPO / "configs" / "voxel_detr_tiny.toml"))
    s = describe(model)
    assert s.stage_strides == (2, 4, 8) and s.neck_inputs == (4, 8) and s.output_stride == 4
    assert sorted(int(k) for k in model.backbone.z_reduce) == [4, 8]
    assert s.problems() == ["the coarsest stage is at stride 8, not 16"]


def test_derived_paper_configs_state_only_their_differences():
    """Each variant is ``base`` + a few keys; the base is complete (every section present)."""
    base = tomllib.loads((REPO / "configs" / "voxel_detr_wod.toml").read_text())
    assert {"voxel", "prepare", "model", "train"} <= set(base)
    assert {"backbone", "transformer", "loss"} <= set(base["model"])

    def leaves(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from leaves(v, f"{prefix}{k}.")
            else:
                yield f"{prefix}{k}"

    for name in PAPER_CONFIGS[1:]:
        data = tomllib.loads((REPO / "configs" / f"{name}.toml").read_text())
        assert "base" in data, name
        keys = [k for k in leaves(data) if k not in ("base", "name")]
        assert len(keys) <= 8, (name, keys)


def test_conquer_configs_are_voxel_detr_plus_the_same_differences():
    """ConQueR = Voxel-DETR + Query Contrast (+ the code's ConQueR clipping), at both widths."""
    def flat(name):
        out = {}

        def walk(d, prefix=""):
            for k, v in d.items():
                walk(v, f"{prefix}{k}.") if isinstance(v, dict) else out.__setitem__(f"{prefix}{k}", v)

        walk(load_config(REPO / "configs" / f"{name}.toml").to_dict())
        return out

    for vd, qc in (("voxel_detr_wod", "conquer_wod"), ("voxel_detr_wide_wod", "conquer_wide_wod")):
        a, b = flat(vd), flat(qc)
        diff = {k: (a[k], b[k]) for k in a if a[k] != b[k]}
        assert diff == {"name": (vd, qc), "model.query_contrast.enabled": (False, True),
                        "model.denoising.enabled": (False, True), "train.optim.grad_clip": (10.0, 0.0)}


def _flat(name: str) -> dict:
    out = {}

    def walk(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")
            else:
                out[f"{prefix}{k}"] = list(v) if isinstance(v, tuple) else v

    walk(load_config(REPO / "configs" / f"{name}.toml").to_dict())
    return out


def _fidelity_rows() -> list[list[str]]:
    text = (REPO / "docs" / "fidelity.md").read_text()
    rows = [line for line in text.split("\n## ", 1)[0].splitlines() if line.startswith("|")]
    assert rows[0].startswith("| item | paper | released code") and rows[1].startswith("|---")
    return [[c.strip() for c in row.strip("|").split(" | ")] for row in rows[2:]]


def _expected_values(cell: str) -> dict[str, dict[str, object]]:
    """A row's config cell -> {paper config: {key: value}}: a plain ``key = value`` holds in
    all four configs, ``name, name: key = value`` in those named (overriding the plain one)."""
    plain: dict[str, object] = {}
    named: dict[str, dict[str, object]] = {}
    for names, key, raw in re.findall(r"`(?:([a-z_, ]+): )?([a-z_.]+) = ([^`]+)`", cell):
        value = tomllib.loads(f"v = {raw}")["v"]
        if names:
            for name in (n.strip() for n in names.split(",")):
                assert name in PAPER_CONFIGS, f"{name!r} is not a paper config"
                named.setdefault(name, {})[key] = value
        else:
            plain[key] = value
    return {name: {**plain, **named.get(name, {})} for name in PAPER_CONFIGS}


def test_every_fidelity_row_is_true_of_the_four_paper_configs():
    """docs/fidelity.md: each row's config cell equals the four resolved paper configs; a row
    without a config value (``-``) says why; every recipe item of the table is present."""
    rows = _fidelity_rows()
    configs = {name: _flat(name) for name in PAPER_CONFIGS}
    checked = 0
    for row in rows:
        assert len(row) == 6, row
        item, cell, why = row[0], row[4], row[5]
        if cell == "-":
            assert len(why) > 20, f"row {item!r}: not a config value, and no reason given"
            continue
        expected = _expected_values(cell)
        assert any(expected.values()), f"row {item!r} names no config value"
        for name, values in expected.items():
            for key, value in values.items():
                assert key in configs[name], f"row {item!r}: no config key {key}"
                got = configs[name][key]
                assert got == value, f"row {item!r}: {name} {key} = {got!r}, table: {value!r}"
                checked += 1
    assert checked >= 4 * 90
    items = {row[0] for row in rows}
    assert {"QC over T copies, weight", "fade strategy", "precision", "look forward twice", "z, height coding",
            "points per voxel", "GT-Aug paste", "proposal head input", "sampling grid heading", "box noise",
            "BoxAttention offsets", "sparse BatchNorm", "GT-Aug sampling order", "QC negatives", "label noise",
            "QC positives", "3D GIoU"} <= items


def test_neck_has_the_codes_norms_and_projection():
    """FPN convs without bias, each followed by BN; a 1x1 conv + GroupNorm(32) into the transformer."""
    from torch import nn

    model = VoxelDETR(load_config(REPO / "configs" / "voxel_detr_wod.toml"))
    convs = [m for m in model.fpn.modules() if isinstance(m, nn.Conv2d)]
    bns = [m for m in model.fpn.modules() if isinstance(m, nn.BatchNorm2d)]
    assert len(convs) == 3 and len(bns) == 3 and all(c.bias is None for c in convs)
    conv, gn = model.input_proj
    assert isinstance(conv, nn.Conv2d) and conv.kernel_size == (1, 1) and conv.in_channels == 256
    assert isinstance(gn, nn.GroupNorm) and gn.num_groups == 32
    # The backbone's returned maps are z-reduced: 6 x 128 and 2 x 256 channels (released code: 384, 512).
    assert model.backbone.out_channels == {8: 384, 16: 512}


@pytest.mark.parametrize("name", PAPER_CONFIGS)
def test_gt_aug_fades_for_the_last_of_six_epochs(name):
    """Both of the code's models paste GT-Aug for epochs 1-5 and not in the 6th (ConQueR's
    env.py:14-15; Voxel-DETR's env.py:13 fades 1/6 of all iterations, the same last epoch)."""
    from conquer.train.run_span import RunSpan

    cfg = load_config(REPO / "configs" / f"{name}.toml").train
    assert cfg.epochs == 6
    span = RunSpan(total_steps=cfg.epochs * 120, steps_per_epoch=120, fade_epochs=cfg.augment.gt_aug_fade_epochs)
    on = [span.gt_aug_steps(e, 0) for e in range(cfg.epochs)]
    assert all(all(epoch) for epoch in on[:5]) and not any(on[5])


@pytest.mark.parametrize("name", PAPER_CONFIGS)
def test_paper_configs_train_in_fp32(name):
    """The released code trains without autocast (efg/config/default.yaml:49-50)."""
    assert load_config(REPO / "configs" / f"{name}.toml").train.amp is False
