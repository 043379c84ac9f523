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

import importlib

# The package's names, loaded from their modules on first use (PEP 562): ``conquer.synth.presets``
# (what the CLI's help text reads) then costs its own import only, not the renderer's.
_WHERE = {
    "frame": ("LABEL_MARGIN", "render_frame"),
    "lidar": ("LidarSpec", "make_lidars"),
    "motion": ("FRAME_INTERVAL_S", "ego_pose"),
    "presets": ("CALIBRATIONS", "PRESETS", "SHAPES", "TRAFFIC", "SynthPreset", "get_preset"),
    "range_images": ("RenderedLidar", "render_lidar"),
    "raycast": ("raycast",),
    "scene": ("Scene", "lane_heading", "make_scene"),
    "segment": ("segment_name", "segment_path", "segment_seed", "synthesize", "write_segment"),
    "surfaces": ("Surfaces", "object_surfaces", "place_surfaces"),
}
_MODULE_OF = {name: module for module, names in _WHERE.items() for name in names}
__all__ = sorted(_MODULE_OF)


def __getattr__(name: str):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'conquer.synth' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"conquer.synth.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
