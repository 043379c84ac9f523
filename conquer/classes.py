"""WOD object types and their mapping to model class indices (defined once, used everywhere)."""

from __future__ import annotations

import numpy as np

# Label.Type codes of WOD's label.proto.
TYPE_UNKNOWN = 0
TYPE_VEHICLE = 1
TYPE_PEDESTRIAN = 2
TYPE_SIGN = 3
TYPE_CYCLIST = 4

#: The detected classes, in model class-index order (index 0 = Vehicle, ...).
CLASS_NAMES: tuple[str, ...] = ("Vehicle", "Pedestrian", "Cyclist")
#: WOD type code of each model class index.
CLASS_TYPES: tuple[int, ...] = (TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_CYCLIST)
#: Short names used on the command line (``--nms ped,cyc``).
CLASS_SHORT: tuple[str, ...] = ("veh", "ped", "cyc")

KEPT_TYPES = frozenset(CLASS_TYPES)

_TYPE_TO_INDEX = np.full(8, -1, dtype=np.int64)
_TYPE_TO_INDEX[list(CLASS_TYPES)] = np.arange(len(CLASS_TYPES))


def type_to_index(types: np.ndarray) -> np.ndarray:
    """Map WOD type codes to model class indices (-1 for types we do not detect)."""
    types = np.asarray(types, dtype=np.int64)
    out = np.full(types.shape, -1, dtype=np.int64)
    ok = (types >= 0) & (types < len(_TYPE_TO_INDEX))
    out[ok] = _TYPE_TO_INDEX[types[ok]]
    return out


def index_to_type(indices: np.ndarray) -> np.ndarray:
    """Map model class indices (0..2) to WOD type codes."""
    return np.asarray(CLASS_TYPES, dtype=np.int64)[np.asarray(indices, dtype=np.int64)]
