"""The boxes ray cast for a scene's objects: one per object, or the parts of one.

With the preset's ``shapes = "boxes"`` each object is a single box, which looks the same
from the front and the back. With ``"parts"`` a Vehicle is a lower body (full length and
width, bonnet and boot level) plus a narrower cabin set back so the bonnet is longer than
the boot, and a Cyclist is a narrow bike (full length, lower part) plus a rider over the
front wheel (front half, full height); the rest stay single boxes. ``"bodies"`` is
``"parts"`` with Pedestrians that have a front too: a torso over the back 60 % of the box
(full width and height) and, ahead of it, a leading leg and arm up to half the height
(a walker in mid-stride, as a lidar sees one from the side). The parts of an object fill
its box's extent, so its label box holds every point that hits it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from conquer.classes import TYPE_CYCLIST, TYPE_PEDESTRIAN, TYPE_SIGN, TYPE_VEHICLE

#: Type code of unlabelled surfaces (poles, walls).
CLUTTER = 0


def _part_table(pedestrians: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Parts of each type code, as fractions of the object's (length, width, height); with
    ``pedestrians`` Pedestrians get their torso and leading leg.

    Returns (offset [T, 2, 3], dims [T, 2, 3], used [T, 2]): up to two parts per type, the
    part centre in the object frame (+x the front) and its size. Types without an entry
    are one part filling the box.
    """
    n_types = max(TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_CYCLIST, TYPE_SIGN, CLUTTER) + 1
    offset = np.zeros((n_types, 2, 3))
    dims = np.ones((n_types, 2, 3))
    used = np.zeros((n_types, 2), dtype=bool)
    used[:, 0] = True
    # Vehicle: body up to bonnet / boot level; cabin over [-0.4, 0.1] of the length, so
    # the bonnet (0.4 L) is four times the boot (0.1 L) and the front is visible.
    body_h, cabin = 0.52, (-0.4, 0.1)
    offset[TYPE_VEHICLE, 0] = (0.0, 0.0, -0.5 + body_h / 2)
    dims[TYPE_VEHICLE, 0] = (1.0, 1.0, body_h)
    offset[TYPE_VEHICLE, 1] = ((cabin[0] + cabin[1]) / 2, 0.0, body_h / 2)
    dims[TYPE_VEHICLE, 1] = (cabin[1] - cabin[0], 0.9, 1.0 - body_h)
    used[TYPE_VEHICLE, 1] = True
    # Cyclist: a narrow bike below the saddle; the rider sits over the front wheel.
    bike_h = 0.55
    offset[TYPE_CYCLIST, 0] = (0.0, 0.0, -0.5 + bike_h / 2)
    dims[TYPE_CYCLIST, 0] = (1.0, 0.5, bike_h)
    offset[TYPE_CYCLIST, 1] = (0.25, 0.0, 0.0)
    dims[TYPE_CYCLIST, 1] = (0.5, 1.0, 1.0)
    used[TYPE_CYCLIST, 1] = True
    if pedestrians:
        # Pedestrian: the torso over [-0.5, 0.1] of the length, the leading leg and arm over
        # [0.1, 0.5], up to half the height and 60 % of the width.
        torso, leg_h = (-0.5, 0.1), 0.5
        offset[TYPE_PEDESTRIAN, 0] = ((torso[0] + torso[1]) / 2, 0.0, 0.0)
        dims[TYPE_PEDESTRIAN, 0] = (torso[1] - torso[0], 1.0, 1.0)
        offset[TYPE_PEDESTRIAN, 1] = ((torso[1] + 0.5) / 2, 0.0, -0.5 + leg_h / 2)
        dims[TYPE_PEDESTRIAN, 1] = (0.5 - torso[1], 0.6, leg_h)
        used[TYPE_PEDESTRIAN, 1] = True
    return offset, dims, used


@dataclass
class Surfaces:
    """The boxes that are ray cast for a scene's objects (arrays over surfaces).

    Each object owns one or more surfaces, the surfaces of one object contiguous and
    ordered by owner; offsets are in the owner's frame, so they turn with its heading.
    """

    owner: np.ndarray  # [S] index of the owning object, ascending
    offset: np.ndarray  # [S, 3] surface centre relative to the owner's centre, owner frame
    dims: np.ndarray  # [S, 3] surface length, width, height


def object_surfaces(kind: np.ndarray, dims: np.ndarray, shapes: str) -> Surfaces:
    """Expand objects (kind [M], dims [M, 3]) into their surfaces for ``shapes``.

    "boxes" gives exactly the objects (offset 0, the same dims), so those presets' ray
    casts do not change; "parts" splits Vehicles and Cyclists, "bodies" Pedestrians too
    (see :func:`_part_table`).
    """
    m = len(kind)
    if shapes == "boxes":
        return Surfaces(owner=np.arange(m), offset=np.zeros((m, 3)), dims=dims)
    if shapes not in ("parts", "bodies"):
        raise ValueError(f"unknown shapes {shapes!r} (known: boxes, parts, bodies)")
    frac_offset, frac_dims, used = _part_table(pedestrians=shapes == "bodies")
    keep = used[kind]  # [M, 2]; row-major flattening keeps each owner's parts together
    owner = np.broadcast_to(np.arange(m)[:, None], keep.shape)[keep]
    return Surfaces(
        owner=owner,
        offset=frac_offset[kind][keep] * dims[owner],
        dims=frac_dims[kind][keep] * dims[owner],
    )


def place_surfaces(surfaces: Surfaces, center: np.ndarray, heading: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Surface centres [S, 3] and headings [S] from their owners' center [M, 3] and heading [M]."""
    h = heading[surfaces.owner]
    c, s = np.cos(h), np.sin(h)
    off = surfaces.offset
    turned = np.stack([c * off[:, 0] - s * off[:, 1], s * off[:, 0] + c * off[:, 1], off[:, 2]], axis=1)
    return center[surfaces.owner] + turned, h
