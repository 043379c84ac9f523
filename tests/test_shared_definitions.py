from __future__ import annotations

import numpy as np
import pytest

from conquer.classes import CLASS_NAMES, index_to_type, type_to_index
from conquer.frame_id import make_frame_id, split_frame_id


def test_type_mapping():
    np.testing.assert_array_equal(type_to_index([1, 2, 4, 3, 0, 9]), [0, 1, 2, -1, -1, -1])
    np.testing.assert_array_equal(index_to_type([0, 1, 2]), [1, 2, 4])
    assert CLASS_NAMES == ("Vehicle", "Pedestrian", "Cyclist")


def test_frame_id():
    fid = make_frame_id("1005081002024129653_5313_150_5333_150", 1557845367000000)
    assert fid == "1005081002024129653_5313_150_5333_150/1557845367000000"
    assert split_frame_id(fid) == ("1005081002024129653_5313_150_5333_150", 1557845367000000)
    with pytest.raises(ValueError):
        split_frame_id("no-timestamp")
    with pytest.raises(ValueError):
        make_frame_id("a/b", 1)
