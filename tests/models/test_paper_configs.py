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
from conquer.models.detector import ConQueR
from conquer.models.structure import describe

REPO = Path(__file__).resolve().parents[2]
PAPER_CONFIGS = ["voxel_detr_wod", "conquer_wod", "voxel_detr_wide_wod", "conquer_wide_wod"]


@pytest.mark.parametrize("name", PAPER_CONFIGS)
def test_paper_configs_build_the_papers_layout(name):
    cfg = load_config(REPO / "configs" / f"{name}.toml")
    s = describe(ConQueR(cfg))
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
    model = ConQueR(load_config(REPO / "configs" / "voxel_detr_tiny.toml"))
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


RELEASED_CONFIGS = ["voxel_detr_wod_released", "conquer_wod_released"]
FAMILIES = {"paper": PAPER_CONFIGS, "released": RELEASED_CONFIGS}
#: The rows of docs/fidelity.md's table: a row added or removed is a decision this count records.
FIDELITY_ROWS = 57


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


def fidelity_rows() -> list[list[str]]:
    """The table of docs/fidelity.md, one list of 7 cells per row."""
    text = (REPO / "docs" / "fidelity.md").read_text()
    lines = text.split("\n## ", 1)[0].splitlines()
    rows = [line for line in lines if line.startswith("|")]
    assert rows[0].startswith("| item | paper | released code (file:line) | paper configs | paper configs' values "
                              "| released configs' values |")
    assert rows[1].startswith("|---")
    cells = [[c.strip() for c in row.strip().strip("|").split(" | ")] for row in rows[2:]]
    for row in cells:
        assert len(row) == 7, f"row {row[0]!r}: {len(row)} cells, not 7"
    return cells


_VALUE = re.compile(r"`(?:([a-z_, ]+): )?([a-z_.]+) = ([^`]+)`")


def expected_values(cell: str, family: list[str]) -> dict[str, dict[str, object]]:
    """A values cell -> {config: {key: value}}: a plain ``key = value`` holds in every config of
    the family, ``name, name: key = value`` in those named (overriding the plain one). Text
    around the values is not allowed: a cell the pattern does not read whole fails."""
    leftover = _VALUE.sub("", cell).strip()
    assert leftover == "", f"unreadable text {leftover!r} in values cell {cell!r}"
    plain: dict[str, object] = {}
    named: dict[str, dict[str, object]] = {}
    for names, key, raw in _VALUE.findall(cell):
        value = tomllib.loads(f"v = {raw}")["v"]
        if names:
            for name in (n.strip() for n in names.split(",")):
                assert name in family, f"{name!r} is not a config of the family {family}"
                named.setdefault(name, {})[key] = value
        else:
            plain[key] = value
    return {name: {**plain, **named.get(name, {})} for name in family}


def table_keys() -> set[str]:
    """Every config key a row of the table names (either family)."""
    return {key for row in fidelity_rows() for cell in row[4:6] for _, key, _ in _VALUE.findall(cell)}


def test_every_fidelity_row_is_true_of_both_families():
    """docs/fidelity.md: each row's two values cells equal the resolved configs of their family
    (every key, every config); both cells name the same keys (a switch exists for both); a row
    without values (``-`` in both) says why; the row count is exact."""
    rows = fidelity_rows()
    assert len(rows) == FIDELITY_ROWS
    assert len({row[0] for row in rows}) == len(rows), "two rows with one item name"
    configs = {name: _flat(name) for names in FAMILIES.values() for name in names}
    checked = 0
    for row in rows:
        item, why = row[0], row[6]
        if row[4] == "-" or row[5] == "-":
            assert row[4] == row[5] == "-", f"row {item!r}: a value in one family only"
            assert len(why) > 20, f"row {item!r}: not a config value, and no reason given"
            continue
        keys = []
        for (family, names), cell in zip(FAMILIES.items(), row[4:6]):
            expected = expected_values(cell, names)
            keys.append({k for v in expected.values() for k in v})
            for name, values in expected.items():
                for key, value in values.items():
                    assert key in configs[name], f"row {item!r}: no config key {key}"
                    got = configs[name][key]
                    assert got == value, f"row {item!r}: {name} {key} = {got!r}, table ({family}): {value!r}"
                    checked += 1
        assert keys[0] == keys[1], f"row {item!r}: the families name different keys {keys[0] ^ keys[1]}"
    assert checked > 6 * 90  # the four paper configs' and the two released configs' values


def family_differences() -> dict[str, dict[str, tuple]]:
    """Per released config, every key whose value differs from its paper twin's: {config: {key: (paper, released)}}."""
    out = {}
    for paper, released in zip(PAPER_CONFIGS, RELEASED_CONFIGS):
        a, b = _flat(paper), _flat(released)
        out[released] = {k: (a[k], b[k]) for k in a if a[k] != b[k] and k != "name"}
    return out


def test_every_family_difference_is_a_row():
    """A key on which the released configs differ from the paper configs is named in the table."""
    keys = table_keys()
    for released, diff in family_differences().items():
        missing = sorted(set(diff) - keys)
        assert not missing, f"{released} differs in {missing}, which no docs/fidelity.md row names"


def test_neck_has_the_codes_norms_and_projection():
    """FPN convs without bias, each followed by BN; a 1x1 conv + GroupNorm(32) into the transformer."""
    from torch import nn

    model = ConQueR(load_config(REPO / "configs" / "voxel_detr_wod.toml"))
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
