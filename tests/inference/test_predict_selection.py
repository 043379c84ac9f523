"""`conquer predict` keeps the top N pairs and every pair above the floor, so that both eval
selections (top-N, score >= threshold) equal the same selection over all of a model's pairs."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from conquer.checkpoint import load_checkpoint, save_checkpoint
from conquer.config import config_from_dict, load_config
from conquer.data.dataset import CacheDataset, collate
from conquer.data.prepare import prepare
from conquer.models.detector import ConQueR
from conquer_cli.app import main

REPO = Path(__file__).resolve().parents[2]
QUERIES = 150  # 450 (query, class) pairs per frame: more than the default top 300


@pytest.fixture(scope="module")
def setup(tiny_segments, tmp_path_factory):
    """A checkpoint whose scores put at least 350 of a frame's 450 pairs above 0.1, its val
    split, and every pair's score per frame straight from ``model.predict``."""
    root = tmp_path_factory.mktemp("predict_selection")
    cfg = load_config(REPO / "configs" / "voxel_detr_tiny.toml")
    t = dataclasses.replace(cfg.model.transformer, num_queries=QUERIES)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, transformer=t))
    prepare(tiny_segments[0].parent, root, split="val", cfg=cfg)
    torch.manual_seed(0)
    model = ConQueR(cfg).eval()
    ds = CacheDataset(root / "val", cfg.voxel, cfg.model.max_voxels_eval)
    # Spread the scores predict uses, then shift them so that every frame has at least 350
    # pairs above 0.1 (a bias shift moves every logit by the same amount).
    last = model.decoder.heads[-1].cls.layers[-1]
    last.weight.data.mul_(10)
    last.bias.data.zero_()
    worst = min(s[349] for s in _all_pairs(model, ds).values())
    last.bias.data.fill_(float(torch.logit(torch.tensor(0.1)) - torch.logit(torch.tensor(float(worst)))) + 1e-3)
    ckpt = save_checkpoint(root / "model.pt", {"config": cfg.to_dict(), "model": model.state_dict(), "step": 0})
    return root / "val", ckpt, _all_pairs(model, ds)


@torch.no_grad()
def _all_pairs(model: ConQueR, ds: CacheDataset) -> dict[str, np.ndarray]:
    """Every (query, class) pair's score per frame, best first, in predict's batches of 4."""
    out: dict[str, np.ndarray] = {}
    for start in range(0, len(ds), 4):
        batch = collate([ds[i] for i in range(start, min(start + 4, len(ds)))], model.coder)
        for fid, p in zip(batch["frame_ids"], model.predict(batch, max_detections=3 * QUERIES)):
            out[fid] = np.sort(p["scores"].numpy())[::-1]
    return out


def _cli(argv: list[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--quiet", *argv])
    assert exc.value.code == 0


def _scores_by_frame(path: Path) -> dict[str, np.ndarray]:
    t = pq.read_table(path, columns=["frame_id", "score"])
    fid, score = np.asarray(t.column("frame_id").to_pylist()), t.column("score").to_numpy()
    return {f: np.sort(score[fid == f])[::-1] for f in np.unique(fid)}


def _assert_same(got: dict[str, np.ndarray], want: dict[str, np.ndarray]) -> None:
    want = {f: s for f, s in want.items() if len(s)}
    assert sorted(got) == sorted(want)
    for f in want:
        np.testing.assert_array_equal(got[f], want[f], err_msg=f)


def test_file_holds_top_n_and_every_pair_above_the_floor(setup, tmp_path):
    val, ckpt, direct = setup
    above = {f: s[s >= np.float32(0.1)] for f, s in direct.items()}
    # The case under test: frames with more than 300 pairs above 0.1, and pairs below it.
    assert max(len(s) for s in above.values()) > 300
    assert all(len(s) < 3 * QUERIES for s in above.values())
    _cli(["predict", "--checkpoint", str(ckpt), "--cache", str(val), "--out", str(tmp_path / "p.parquet")])
    table = pq.read_table(tmp_path / "p.parquet")
    assert table.column_names == ["frame_id", "x", "y", "z", "length", "width", "height", "heading", "score", "label"]
    union = {f: s[(np.arange(len(s)) < 300) | (s >= np.float32(0.1))] for f, s in direct.items()}
    _assert_same(_scores_by_frame(tmp_path / "p.parquet"), union)
    record = json.loads(table.schema.metadata[b"conquer.predict"])
    assert record == {"top_n": 300, "score_floor": 0.1, "pairs_per_frame": 3 * QUERIES}
    # Both eval variants from the one file equal the selection over all pairs.
    base = ["eval", "--predictions", str(tmp_path / "p.parquet"), "--cache", str(val)]
    _cli([*base, "--out", str(tmp_path / "e1")])
    _assert_same(_scores_by_frame(tmp_path / "e1" / "score0.1" / "predictions.parquet"), above)
    _cli([*base, "--score-threshold", "0", "--top-n", "300", "--out", str(tmp_path / "e2")])
    top300 = {f: s[:300] for f, s in direct.items()}
    _assert_same(_scores_by_frame(tmp_path / "e2" / "top300" / "predictions.parquet"), top300)


def test_eval_checkpoint_predicts_what_its_selection_needs(setup, tmp_path):
    val, ckpt, direct = setup
    # Below the default floor: eval --checkpoint lowers it for its own prediction.
    _cli(["eval", "--checkpoint", str(ckpt), "--cache", str(val), "--score-threshold", "0.05",
          "--out", str(tmp_path / "e")])
    record = json.loads(pq.read_schema(tmp_path / "e" / "predictions.parquet").metadata[b"conquer.predict"])
    assert record["score_floor"] == 0.05 and record["top_n"] == 300
    want = {f: s[s >= np.float32(0.05)] for f, s in direct.items()}
    assert max(len(s) for s in want.values()) > 300
    _assert_same(_scores_by_frame(tmp_path / "e" / "score0.05" / "predictions.parquet"), want)


def test_predict_prints_its_rows_and_records_its_checkpoint(setup, tmp_path, capsys):
    val, ckpt, direct = setup
    out = tmp_path / "p.parquet"
    with pytest.raises(SystemExit) as exc:
        main(["predict", "--checkpoint", str(ckpt), "--cache", str(val), "--out", str(out)])
    assert exc.value.code == 0
    rows = pq.read_metadata(out).num_rows
    assert f"predictions -> {out} ({rows:,} rows, {len(direct)} frames)" in capsys.readouterr().out
    digest = config_from_dict(load_checkpoint(ckpt)["config"]).digest()
    origin = {"checkpoint": str(ckpt), "checkpoint_step": 0, "config_sha256": digest}
    metadata = pq.read_schema(out).metadata
    assert json.loads(metadata[b"conquer.checkpoint"]) == origin
    assert json.loads(metadata[b"conquer.predict"])["top_n"] == 300  # the selection record is unchanged
    # eval --predictions of the file carries the checkpoint into its metrics, named by the file.
    _cli(["eval", "--predictions", str(out), "--cache", str(val), "--out", str(tmp_path / "e")])
    meta = json.loads((tmp_path / "e" / "score0.1" / "metrics.json").read_text())["meta"]
    assert {k: meta[k] for k in origin} == origin and meta["label"] == "p" and "config" not in meta
