from __future__ import annotations

from pathlib import Path

import pytest

from conquer.config import Config, config_from_dict, load_config
from conquer.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("path", sorted((REPO / "configs").glob("*.toml")), ids=lambda p: p.name)
def test_shipped_configs_load(path):
    cfg = load_config(path)
    assert isinstance(cfg, Config)


def test_paper_voxel_grid():
    cfg = load_config(REPO / "configs" / "voxel_detr_wod.toml")
    assert cfg.voxel.grid_size == (1504, 1504, 40)
    assert cfg.voxel.returns == (1, 2) and cfg.voxel.max_points_per_voxel == 5


@pytest.mark.parametrize(
    "data, message",
    [
        ({"voxel": {"voxel_sizes": [1, 1, 1]}}, "unknown config key voxel.voxel_sizes; did you mean voxel.voxel_size"),
        ({"bogus": 1}, "unknown config key bogus"),
        ({"voxel": {"max_points_per_voxel": "5"}}, "voxel.max_points_per_voxel: expected an integer"),
        ({"voxel": {"max_points_per_voxel": 5.5}}, "expected an integer"),
        ({"voxel": {"voxel_size": [0.1, 0.1]}}, "expected 3 values"),
        ({"voxel": {"voxel_size": "0.1"}}, "expected a list"),
        ({"voxel": {"intensity_transform": "log"}}, "must be one of"),
        ({"voxel": {"returns": [3]}}, "voxel.returns"),
        ({"voxel": {"point_cloud_range": [0, 0, 0, -1, 1, 1]}}, "max must exceed"),
        ({"voxel": {"voxel_size": [0.3, 0.3, 0.15]}}, "not a whole number of voxels"),
        ({"voxel": 3}, "expected a table"),
        ({"prepare": {"gt_database_classes": ["Truck"]}}, "unknown class"),
        ({"model": {"transformer": {"proposal_selection": "greedy"}}}, "must be one of"),
        ({"model": {"transformer": {"proposal_nms_iou": 0.0}}}, "proposal_nms_iou: must be in"),
        ({"model": {"transformer": {"proposal_nms_candidates": 0}}}, "proposal_nms_candidates: must be >= 1"),
        ({"model": {"loss": {"heading_regression": "cos"}}}, "must be one of"),
    ],
)
def test_bad_values(data, message):
    with pytest.raises(ConfigError, match=message):
        config_from_dict(data)


def test_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("voxel = [")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
    bad.write_text("[voxel]\nmax_points = 3\n")
    with pytest.raises(ConfigError, match=r"bad.toml: unknown config key voxel.max_points"):
        load_config(bad)


def test_fingerprint_tracks_voxel_fields():
    a = config_from_dict({})
    b = config_from_dict({"voxel": {"max_points_per_voxel": 4}})
    c = config_from_dict({"name": "other", "prepare": {"gt_database_min_points": 10}})
    assert a.voxel.fingerprint() != b.voxel.fingerprint()
    assert a.voxel.fingerprint() == c.voxel.fingerprint()


def test_base_file_and_overrides(tmp_path):
    from conquer.config import parse_override

    (tmp_path / "a.toml").write_text('name = "a"\n[model.transformer]\nd_model = 32\nnum_heads = 4\n'
                                     '[model.backbone]\nfpn_channels = 32\n')
    (tmp_path / "b.toml").write_text('base = "a.toml"\nname = "b"\n[model.transformer]\nnum_heads = 2\n')
    cfg = load_config(tmp_path / "b.toml")
    assert (cfg.name, cfg.model.transformer.d_model, cfg.model.transformer.num_heads) == ("b", 32, 2)
    cfg = load_config(tmp_path / "b.toml", dict([parse_override("model.query_contrast.tau=0.5"),
                                                 parse_override("model.query_contrast.similarity=giou")]))
    assert cfg.model.query_contrast.tau == 0.5 and cfg.model.query_contrast.similarity == "giou"
    # A misspelt override is named as one (not as the file's), with the nearest valid key.
    with pytest.raises(ConfigError, match=r"^override model.query_contrast.taux \(--set\): no config key "
                                          r"model.query_contrast.taux; did you mean model.query_contrast.tau\?$"):
        load_config(tmp_path / "b.toml", {"model.query_contrast.taux": 1.0})
    with pytest.raises(ConfigError, match=r"no config key model.query_contrst; did you mean model.query_contrast\?"):
        load_config(tmp_path / "b.toml", {"model.query_contrst.tau": 1.0})
    with pytest.raises(ConfigError, match=r"model.query_contrast.tau is a value, not a section"):
        load_config(tmp_path / "b.toml", {"model.query_contrast.tau.x": 1.0})
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        parse_override("model.query_contrast.tau")
    (tmp_path / "c.toml").write_text('base = "d.toml"\n')
    (tmp_path / "d.toml").write_text('base = "c.toml"\n')
    with pytest.raises(ConfigError, match="cycle"):
        load_config(tmp_path / "c.toml")
    (tmp_path / "e.toml").write_text('base = "missing.toml"\n')
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "e.toml")


def test_sections_check_themselves_however_they_are_built():
    """A section built in code (or by dataclasses.replace) is held to the rules a file is."""
    import dataclasses

    from conquer.config import AugmentConfig, TransformerConfig, VoxelConfig

    with pytest.raises(ConfigError, match="model.transformer.proposal_selection: must be one of"):
        TransformerConfig(proposal_selection="best")
    with pytest.raises(ConfigError, match="not a whole number of voxels"):
        dataclasses.replace(VoxelConfig(), voxel_size=(0.3, 0.3, 0.15))
    with pytest.raises(ConfigError, match=r"train.augment.flip_axes: must be one of 'x', 'y', got 'z'"):
        AugmentConfig(flip_axes=("x", "z"))
    with pytest.raises(ConfigError, match="must equal model.transformer.d_model"):
        config_from_dict({"model": {"transformer": {"d_model": 64, "num_heads": 4}}})
    assert TransformerConfig(proposal_selection="nms").proposal_selection == "nms"


def test_a_retired_key_of_an_old_run_config_still_loads():
    old = config_from_dict({"prepare": {"frames_per_row_group": 1, "gt_database_min_points": 7}})
    assert old.prepare.gt_database_min_points == 7
    with pytest.raises(ConfigError, match="unknown config key prepare.frames_per_rowgroup"):
        config_from_dict({"prepare": {"frames_per_rowgroup": 1}})



def test_a_shipped_config_loads_by_name_from_any_folder(tmp_path, monkeypatch):
    from conquer.config import config_files

    monkeypatch.chdir(tmp_path)  # no configs/ here: the names mean the shipped files
    by_file = load_config(REPO / "configs" / "conquer_tiny.toml")
    for spelling in ("conquer_tiny", "conquer_tiny.toml", "configs/conquer_tiny.toml"):
        assert load_config(spelling) == by_file
    assert config_files("conquer_tiny") == [(REPO / "configs" / f).resolve()
                                            for f in ("conquer_tiny.toml", "voxel_detr_tiny.toml")]


def test_a_file_in_the_working_folder_wins_and_may_build_on_a_shipped_config(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "conquer_tiny.toml").write_text('base = "conquer_tiny"\nname = "mine"\n')
    cfg = load_config("conquer_tiny.toml")
    assert cfg.name == "mine" and cfg.model.query_contrast.enabled
    (tmp_path / "voxel_detr_tiny.toml").write_text('name = "local"\n')  # a file beside it beats the shipped base
    (tmp_path / "b.toml").write_text('base = "voxel_detr_tiny.toml"\n')
    assert load_config("b.toml").name == "local"
    (tmp_path / "c.toml").write_text('base = "nope.toml"\n')
    with pytest.raises(ConfigError, match=r"c.toml: base: config file not found: .*nope.toml \(shipped configs: "):
        load_config("c.toml")


def test_an_unknown_config_name_lists_the_shipped_ones(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError) as err:
        load_config("voxel_detr_tinyy")
    message = str(err.value)
    assert message.startswith("config file not found: voxel_detr_tinyy (shipped configs: conquer_tiny, ")
    assert "voxel_detr_tiny, voxel_detr_wide_wod, voxel_detr_wod, voxel_detr_wod_released;" in message
    assert "\n" not in message
    with pytest.raises(ConfigError, match="config file not found: other/conquer_tiny.toml"):
        load_config("other/conquer_tiny.toml")  # a path elsewhere is not a name


@pytest.mark.parametrize("old,new", [
    ("model.contrast.tau", "model.query_contrast.tau"),
    ("model.contrast.ema_momentum", "model.ema.momentum"),
    ("model.contrast.groups", "model.noised_gts.groups"),
    ("model.contrast.contrast", "model.query_contrast.enabled"),
    ("model.contrast.denoising", "model.denoising.enabled"),
    ("model.contrast.dn_negatives", "model.denoising.negative_groups"),
    ("model.contrast.dn_weights", "model.denoising.cls_weight"),
    ("model.contrast.denoising_weight", "model.denoising.bbox_weight"),
    ("model.contrast.contrast_layer", "model.query_contrast.layer"),
    ("model.contrast.enabled", "model.query_contrast.enabled and model.denoising.enabled"),
])
def test_the_former_contrast_keys_are_refused_naming_the_new_key(tmp_path, old, new):
    """No silent alias: an old key in a file or an override is an error that names where it lives now."""
    import re

    section, key = old.rsplit(".", 1)
    value = '"ones"' if key == "dn_weights" else ("true" if key in ("enabled", "contrast", "denoising",
                                                                        "dn_negatives") else "1")
    (tmp_path / "old.toml").write_text(f'base = "conquer_tiny"\n[{section}]\n{key} = {value}\n')
    with pytest.raises(ConfigError, match=f"{re.escape(old)} is now .*{re.escape(new)}"):
        load_config(tmp_path / "old.toml")
    overridden = f"override {re.escape(old)} \\(--set\\): {re.escape(old)} is now .*{re.escape(new)}"
    with pytest.raises(ConfigError, match=overridden):
        load_config("conquer_tiny", {old: 1})
    # Every former key has a new home that exists.
    from conquer.config.conquer_parts import RENAMED
    from conquer.config.loading import check_override_key

    for target in RENAMED.values():
        for k in re.findall(r"model\.[a-z_]+\.[a-z_]+", target):
            check_override_key(k)
