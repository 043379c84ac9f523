"""Valid WOD v1 segments of synthetic scenes: the project's embedded default data.

Each segment is a TFRecord of real ``Frame`` protos (:mod:`conquer.synth.frame`) whose
range images are ray cast from a scene -- ground plane, Vehicles, Pedestrians (in
groups), Cyclists, poles, signs and walls -- along each pixel's ray exactly as the
official conversion maps pixels to rays, so reading the segment with the official
``frame_utils`` (or :mod:`conquer.wod.frame`) gives the ray-cast hit points back. Objects
move between frames; the ego drives straight at the preset speed.

Modules, in the order a segment is made:

- :mod:`~conquer.synth.presets` -- the fixed, pinned scene families (``PRESETS``).
- :mod:`~conquer.synth.scene` -- one segment's objects at t = 0 (:func:`make_scene`),
  placed by :mod:`~conquer.synth.placer`, ray cast as :mod:`~conquer.synth.surfaces`.
- :mod:`~conquer.synth.motion` -- the ego and the objects at a frame time.
- :mod:`~conquer.synth.lidar` -- the five lidars; :mod:`~conquer.synth.raycast` and
  :mod:`~conquer.synth.range_images` -- one lidar's two returns.
- :mod:`~conquer.synth.frame` -- one frame as a serialized ``Frame``.
- :mod:`~conquer.synth.segment` -- segment files, seeds and :func:`synthesize`.
"""

from conquer.synth.frame import LABEL_MARGIN, render_frame
from conquer.synth.lidar import LidarSpec, make_lidars
from conquer.synth.motion import FRAME_INTERVAL_S, ego_pose
from conquer.synth.presets import CALIBRATIONS, PRESETS, SHAPES, TRAFFIC, SynthPreset, get_preset
from conquer.synth.range_images import RenderedLidar, render_lidar
from conquer.synth.raycast import raycast
from conquer.synth.scene import Scene, lane_heading, make_scene
from conquer.synth.segment import segment_name, segment_path, segment_seed, synthesize, write_segment
from conquer.synth.surfaces import Surfaces, object_surfaces, place_surfaces

__all__ = [
    "CALIBRATIONS",
    "FRAME_INTERVAL_S",
    "LABEL_MARGIN",
    "PRESETS",
    "SHAPES",
    "TRAFFIC",
    "LidarSpec",
    "RenderedLidar",
    "Scene",
    "Surfaces",
    "SynthPreset",
    "ego_pose",
    "get_preset",
    "lane_heading",
    "make_lidars",
    "make_scene",
    "object_surfaces",
    "place_surfaces",
    "raycast",
    "render_frame",
    "render_lidar",
    "segment_name",
    "segment_path",
    "segment_seed",
    "synthesize",
    "write_segment",
]
