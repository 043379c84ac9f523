"""Random detection frames that stress the metric (used by the eval tests and benchmarks), and their box tables.

Crowded pedestrians, overlapping boxes, heading flips near +/-pi, empty frames, frames
with predictions but no GT, scores tied at the cutoffs, tiny and huge boxes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from conquer.box_table import BOX_COLUMNS

_SIZES = {1: (4.5, 1.9, 1.6), 2: (0.8, 0.8, 1.75), 4: (1.8, 0.7, 1.7)}


def _predictions(rng: np.random.Generator, num_frames: int, gt_frame: np.ndarray, gt_box: np.ndarray,
                 gt_type: np.ndarray, dims: np.ndarray, types: np.ndarray,
                 preds_per_frame: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(frame, box, type, score) of the predictions: noisy copies of the GTs and clutter."""
    m = len(gt_frame)
    # Predictions: 0..3 noisy copies of each GT (duplicates), plus clutter.
    copies = rng.choice([0, 1, 2, 3], m, p=[0.15, 0.45, 0.3, 0.1])
    src = np.repeat(np.arange(m), copies)
    k = len(src)
    quality = rng.random(k)  # 0 = near-perfect copy, 1 = poor one
    noise = np.concatenate(
        [rng.normal(0, 0.25, (k, 2)), rng.normal(0, 0.1, (k, 1)), rng.normal(0, 0.08, (k, 3)) * dims[src],
         rng.normal(0, 0.15, (k, 1))], 1
    ) * (0.15 + 1.5 * quality[:, None] ** 2)
    pd_box = gt_box[src].astype(np.float64) + noise
    flip = rng.random(k) < 0.08
    pd_box[flip, 6] += np.pi  # heading flips
    pd_type = gt_type[src].copy()
    wrong = rng.random(k) < 0.03
    pd_type[wrong] = rng.choice(types, wrong.sum())
    pd_frame = gt_frame[src]
    # Clutter: predictions far from any GT, in every frame (also GT-less ones).
    n_fp = rng.poisson(preds_per_frame * 0.2, num_frames)
    f_frame = np.repeat(np.arange(num_frames), n_fp)
    f_type = rng.choice(types, len(f_frame))
    f_dims = np.array([_SIZES[t] for t in f_type]) * rng.uniform(0.8, 1.2, (len(f_frame), 3))
    f_box = np.concatenate(
        [rng.uniform(-75, 75, (len(f_frame), 2)), f_dims[:, 2:3] / 2, f_dims,
         rng.uniform(-np.pi, np.pi, (len(f_frame), 1))], 1
    )
    huge = rng.random(len(f_frame)) < 0.005
    f_box[huge, 3:6] = 2e6
    pd_box = np.concatenate([pd_box, f_box]).astype(np.float32)
    pd_type = np.concatenate([pd_type, f_type])
    pd_frame = np.concatenate([pd_frame, f_frame])
    # Good copies tend to score high, clutter low; both overlap in the middle.
    score = np.concatenate([np.clip(1.0 - quality + rng.normal(0, 0.2, k), 0, 1),
                            np.clip(rng.beta(1.5, 4.0, len(f_frame)), 0, 1)])
    tied = rng.random(len(score)) < 0.1
    score[tied] = rng.integers(0, 101, tied.sum()) * 0.01  # exactly at cutoffs
    return pd_frame, pd_box, pd_type, score


def random_frames(num_frames: int, seed: int = 0, gt_per_frame: float = 18.0, pred_per_gt: float = 1.9) -> dict:
    """Ground truth and predictions of ``num_frames`` random frames as flat arrays.

    Returns a dict with ``gt_*`` (frame, box [M, 7] float32, type, num_points,
    difficulty) and ``pd_*`` (frame, box, type, score float32) arrays.
    """
    rng = np.random.default_rng(seed)
    types = np.array([1, 2, 4])
    n_gt = rng.poisson(gt_per_frame, num_frames)
    n_gt[rng.random(num_frames) < 0.05] = 0  # empty frames (some still get predictions)
    gt_frame = np.repeat(np.arange(num_frames), n_gt)
    m = len(gt_frame)
    gt_type = rng.choice(types, m, p=[0.55, 0.38, 0.07])
    base = np.array([_SIZES[t] for t in gt_type])
    dims = base * rng.uniform(0.8, 1.25, (m, 3))
    centers = np.stack([rng.uniform(-75, 75, m), rng.uniform(-75, 75, m), dims[:, 2] / 2 + rng.normal(0, 0.2, m)], 1)
    # Crowds: a third of the pedestrians stand next to the previous pedestrian.
    ped = np.flatnonzero(gt_type == 2)
    crowd = ped[1:][rng.random(len(ped) - 1) < 0.35]
    prev = ped[np.searchsorted(ped, crowd) - 1]
    same_frame = gt_frame[prev] == gt_frame[crowd]
    crowd, prev = crowd[same_frame], prev[same_frame]
    centers[crowd, :2] = centers[prev, :2] + rng.normal(0, 0.6, (len(crowd), 2))
    heading = rng.uniform(-np.pi, np.pi, m)
    heading[rng.random(m) < 0.05] = np.pi * rng.choice([-1.0, 1.0]) - rng.normal(0, 1e-3)  # near +/-pi
    tiny = rng.random(m) < 0.01
    dims[tiny] = rng.uniform(0.001, 0.02, (tiny.sum(), 3))
    gt_box = np.concatenate([centers, dims, heading[:, None]], 1).astype(np.float32)
    num_points = rng.choice([0, 1, 3, 5, 6, 20, 100, 1000], m, p=[0.05, 0.05, 0.05, 0.05, 0.05, 0.25, 0.3, 0.2])
    difficulty = np.where(rng.random(m) < 0.15, 2, 0)

    pd_frame, pd_box, pd_type, score = _predictions(rng, num_frames, gt_frame, gt_box, gt_type, dims, types,
                                                    pred_per_gt * gt_per_frame)
    return {
        "gt_frame": gt_frame, "gt_box": gt_box, "gt_type": gt_type, "gt_num_points": num_points,
        "gt_difficulty": difficulty,
        "pd_frame": pd_frame, "pd_box": pd_box, "pd_type": pd_type, "pd_score": score.astype(np.float32),
    }


def ground_truth_table(d: dict, frame_ids: list[str], with_ids: bool = True) -> pa.Table:
    """The ground truth of :func:`random_frames` as a GT box table; ``with_ids``: ids ``obj<row>``."""
    columns = {"frame_id": [frame_ids[i] for i in d["gt_frame"]],
               **{c: d["gt_box"][:, k] for k, c in enumerate(BOX_COLUMNS)},
               "label": d["gt_type"], "num_points": d["gt_num_points"], "difficulty": d["gt_difficulty"]}
    if with_ids:
        columns["id"] = [f"obj{i}" for i in range(len(d["gt_frame"]))]
    return pa.table(columns)


def prediction_table(d: dict, frame_ids: list[str]) -> pa.Table:
    """The predictions of :func:`random_frames` as a prediction box table."""
    return pa.table({"frame_id": [frame_ids[i] for i in d["pd_frame"]],
                     **{c: d["pd_box"][:, k] for k, c in enumerate(BOX_COLUMNS)},
                     "score": d["pd_score"], "label": d["pd_type"]})


def write_eval_files(folder: Path, frame_ids: list[str], seed: int) -> tuple[pa.Table, pa.Table]:
    """:func:`random_frames` over ``frame_ids`` written as ``folder/gt.parquet`` (with the frame
    list) and ``folder/pred.parquet``; returns (predictions, ground truth)."""
    from conquer.box_table import write_ground_truth

    d = random_frames(len(frame_ids), seed=seed)
    gt = ground_truth_table(d, frame_ids)
    write_ground_truth(gt, frame_ids, folder / "gt.parquet")
    pred = prediction_table(d, frame_ids)
    pq.write_table(pred, folder / "pred.parquet")
    return pred, gt
