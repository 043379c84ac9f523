from __future__ import annotations

import numpy as np

from conquer.ops.boxes import box_corners_bev, count_points_in_boxes, points_in_boxes_mask


def test_points_in_boxes_against_naive_loop():
    rng = np.random.default_rng(0)
    boxes = np.concatenate(
        [rng.uniform(-10, 10, (12, 3)), rng.uniform(0.5, 5, (12, 3)), rng.uniform(-np.pi, np.pi, (12, 1))], axis=1
    )
    pts = rng.uniform(-12, 12, (3000, 3))
    mask = points_in_boxes_mask(pts, boxes)
    for j, (x, y, z, l, w, h, yaw) in enumerate(boxes):  # reference: one box at a time
        d = pts - [x, y, z]
        lx = d[:, 0] * np.cos(yaw) + d[:, 1] * np.sin(yaw)
        ly = -d[:, 0] * np.sin(yaw) + d[:, 1] * np.cos(yaw)
        inside = (np.abs(lx) <= l / 2) & (np.abs(ly) <= w / 2) & (np.abs(d[:, 2]) <= h / 2)
        np.testing.assert_array_equal(mask[:, j], inside)
    assert mask.any()
    np.testing.assert_array_equal(count_points_in_boxes(pts, boxes), mask.sum(0))


def test_corners():
    c = box_corners_bev(np.array([[1.0, 2.0, 0, 4.0, 2.0, 1.0, np.pi / 2]]))
    np.testing.assert_allclose(c[0], [[0, 4], [0, 0], [2, 0], [2, 4]], atol=1e-12)
