"""Fixed, documented presets for the synthetic WOD segments.

A preset fixes everything that makes the data easy or hard: object counts per class,
crowding, clutter, sensor resolution, scene radius. ``tests/synth/test_synth_presets.py``
pins every value and the measured statistics of each preset, so later work cannot make
the data easier to reach a training target. Add a new preset rather than editing one.

``tiny``, ``demo`` and ``full`` draw every object as one box: a box looks the same from
the front and the back, so their headings are only known up to pi. ``oriented`` is
``demo`` with objects that have a front (Vehicles and Cyclists made of parts) and moving
traffic that follows its side of the road, so a detector can learn the heading direction;
``fronts`` is ``oriented`` with Pedestrians that have a front too (a torso and a leading leg).
``wod`` is ``full`` placed ~5e4 m from the world origin with irregular, tilted ("real")
calibrations, as real WOD frames are: a float32 shortcut in a point conversion shows there.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

from conquer.errors import ConquerError

#: ``conquer synth --format``: WOD v1 (.tfrecord) or v2 (parquet components).
SEGMENT_FORMATS = ("v1", "v2")
#: Values of :attr:`SynthPreset.shapes`, :attr:`SynthPreset.traffic` and :attr:`SynthPreset.calibrations`.
SHAPES = ("boxes", "parts", "bodies")
TRAFFIC = ("random", "lanes")
CALIBRATIONS = ("simple", "real")


@dataclass(frozen=True)
class SynthPreset:
    """Parameters of one family of synthetic scenes (per segment unless noted)."""

    name: str
    description: str
    #: TOP lidar range image rows x columns (real WOD: 64 x 2650).
    top_rows: int
    top_cols: int
    #: Each side lidar's range image rows x columns (real WOD: 200 x 600).
    side_rows: int
    side_cols: int
    #: Objects are placed at BEV distance [min_distance, scene_radius] m from the ego start.
    scene_radius: float
    min_distance: float
    #: Inclusive ranges of the number of objects of each class in a segment.
    vehicles: tuple[int, int]
    pedestrians: tuple[int, int]
    cyclists: tuple[int, int]
    #: Pedestrians come in groups of 1..max_group_size people (crowding).
    max_group_size: int
    #: Unlabelled poles, labelled signs (dropped by the reader) and walls.
    poles: int
    signs: int
    walls: int
    #: Fraction of vehicles / pedestrians / cyclists that move.
    moving_fraction: float
    #: Ego speed in m/s.
    ego_speed: float
    #: Range noise (std, metres) and probability of a second return behind porous objects.
    range_noise: float
    second_return_prob: float
    #: One no-label-zone rectangle per segment of this size (m), or 0 for none.
    nlz_size: float
    #: Object geometry. "boxes": every object is one box (front and back look alike).
    #: "parts": a Vehicle is a lower body plus a cabin set back from a longer bonnet, a
    #: Cyclist a narrow bike plus a rider over the front wheel; the rest stay boxes.
    #: "bodies": "parts" with a Pedestrian's torso over the back and a leading leg ahead of it.
    shapes: str = "boxes"
    #: Headings of Vehicles and Cyclists. "random": along the road axis either way (20%
    #: any heading), moving or not. "lanes": moving ones drive their side's lane direction
    #: (right-hand traffic); parked ones as "random".
    traffic: str = "random"
    #: Where the scene's origin (the ego start) lies in the WOD world frame, m. Scenes are built
    #: and ray cast in their own frame; only what a frame stores in world coordinates (the
    #: vehicle pose, the TOP pixel pose, the no-label zone) is shifted. Real WOD poses lie ~5e4 m out.
    world_origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: Lidar calibrations. "simple": TOP inclinations on a smooth curve, side lidars mounted
    #: level. "real": TOP inclinations irregular beam by beam and every extrinsic slightly
    #: tilted, as real calibrations are (see :func:`conquer.synth.lidar.make_lidars`).
    calibrations: str = "simple"

    def __post_init__(self) -> None:
        for field, value, known in (
            ("shapes", self.shapes, SHAPES),
            ("traffic", self.traffic, TRAFFIC),
            ("calibrations", self.calibrations, CALIBRATIONS),
        ):
            if value not in known:
                raise ConquerError(f"synth preset {self.name!r}: unknown {field} {value!r} (known: {', '.join(known)})")
        try:
            origin = () if isinstance(self.world_origin, str) else tuple(float(v) for v in self.world_origin)
        except (TypeError, ValueError):
            origin = ()
        if len(origin) != 3 or not all(math.isfinite(v) for v in origin):
            raise ConquerError(
                f"synth preset {self.name!r}: world_origin must be 3 finite numbers x, y, z, got {self.world_origin!r}"
            )
        object.__setattr__(self, "world_origin", origin)  # frozen: store plain floats however it was given

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS: dict[str, SynthPreset] = {
    p.name: p
    for p in (
        SynthPreset(
            name="tiny",
            description="unit tests: low resolution, few objects, seconds per segment",
            top_rows=16,
            top_cols=256,
            side_rows=8,
            side_cols=64,
            scene_radius=30.0,
            min_distance=4.0,
            vehicles=(3, 5),
            pedestrians=(3, 5),
            cyclists=(1, 2),
            max_group_size=3,
            poles=3,
            signs=1,
            walls=1,
            moving_fraction=0.5,
            ego_speed=5.0,
            range_noise=0.01,
            second_return_prob=0.3,
            nlz_size=6.0,
        ),
        SynthPreset(
            name="demo",
            description="CPU demo / training target: 64-beam TOP at reduced azimuth resolution, 40 m scenes",
            top_rows=64,
            top_cols=1024,
            side_rows=32,
            side_cols=128,
            scene_radius=40.0,
            min_distance=4.0,
            vehicles=(6, 10),
            pedestrians=(6, 12),
            cyclists=(2, 4),
            max_group_size=4,
            poles=8,
            signs=2,
            walls=2,
            moving_fraction=0.5,
            ego_speed=5.0,
            range_noise=0.01,
            second_return_prob=0.2,
            nlz_size=8.0,
        ),
        SynthPreset(
            name="full",
            description="benchmarks: real WOD sensor resolution and a crowded 75 m scene",
            top_rows=64,
            top_cols=2650,
            side_rows=200,
            side_cols=600,
            scene_radius=75.0,
            min_distance=4.0,
            vehicles=(30, 45),
            pedestrians=(15, 30),
            cyclists=(2, 5),
            max_group_size=6,
            poles=25,
            signs=6,
            walls=6,
            moving_fraction=0.5,
            ego_speed=8.0,
            range_noise=0.01,
            second_return_prob=0.2,
            nlz_size=10.0,
        ),
    )
}


# demo's values exactly (its scenes, sensors and noise), with objects that have a front.
PRESETS["oriented"] = replace(
    PRESETS["demo"],
    name="oriented",
    description=(
        "demo's scenes with objects that have a front: vehicles with a cabin set back from a lower "
        "bonnet, cyclists with the rider over the front wheel, moving traffic following the lane "
        "direction of its side of the road"
    ),
    shapes="parts",
    traffic="lanes",
)

# oriented's values exactly, with Pedestrians that have a front as well: every class can tell
# its front from its back.
PRESETS["fronts"] = replace(
    PRESETS["oriented"],
    name="fronts",
    description=(
        "oriented's scenes with pedestrians that have a front too: a torso over the back of the box "
        "and a leading leg and arm ahead of it"
    ),
    shapes="bodies",
)

# full's values exactly (its scenes, sensors and noise), placed far from the world origin with
# real-looking calibrations. The origin is an arbitrary fixed, non-round point at WOD's distance.
PRESETS["wod"] = replace(
    PRESETS["full"],
    name="wod",
    description=(
        "benchmarks / conformance at real WOD poses: full's scenes ~5e4 m from the world origin, "
        "irregular TOP beam inclinations and tilted lidar extrinsics"
    ),
    world_origin=(-48213.7, 31877.2, 121.4),
    calibrations="real",
)


def get_preset(name: str) -> SynthPreset:
    """Preset by name, with a clear error listing the known ones."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ConquerError(f"unknown synth preset {name!r} (known: {', '.join(PRESETS)})") from None
