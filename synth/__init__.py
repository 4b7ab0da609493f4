"""Synthetic driving sequences with exact ground truth, rendered by vectorised ray casting (NumPy + OpenCV).

The world (metres): X right, Y down, Z forward (the axes of the first camera); the ground is the plane
Y = 0, the camera drives forward along the road (+Z) at ``camera_height`` with a slight yaw/pitch
wobble and lateral sway. The road has three 3.5 m lanes (the camera's lane is centred on X = 0),
sidewalks, verges, textured buildings on both sides at varying setbacks and heights, a far backdrop of
hills (depth 0 = sky above it), and independently moving objects: textured boxes standing on the
ground (vehicle 1.8 x 1.5 x 4.0 m, pedestrian 0.6 x 1.8 x 0.6 m, animal 0.5 x 0.8 x 1.2 m as
width x height x length), moving along the road, against it or across it (yaw-rotated for diagonal
crossings). Textures are procedural (multi-octave value noise, stripes, bricks, windows; a colour per
surface) and indexed by the hit point's world coordinates (object coordinates for moving objects), so a
static point keeps its colour from frame to frame; octaves finer than a pixel's footprint are faded out.
With ``shadows`` the boxes cast sun shadows on the ground (ground only: not on other boxes). With
``photos`` (images, videos or folders) tiles of real-photo detail scale each surface's colour (``photos``);
with ``parked_cars`` static cars line both curbs (dynamic id 0).

Ground truth per frame: depth = z in camera coordinates (metres, float32 [H, W], 0 = invalid: sky or
farther than ``max_depth``), dynamic (uint8 [H, W], 0 static, k = k-th moving object, the same k in every
frame), K (float64 3x3, pixel centres at integer coordinates), pose (float64 4x4 camera-to-world).

Scenarios (``SynthConfig.scenario``; ``n_objects``, ``speed`` and ``object_class`` override them):
  static        moving camera, no moving objects
  mixed         (default) 0-10 moving objects of mixed classes and speeds, random by seed; sometimes a
                car ahead moving at the camera's speed
  targets3      3 moving objects (mixed classes and speeds); also targets5, targets10
  speed-low     4 moving objects, all at low speed; also speed-medium, speed-high
  vehicle       4 moving vehicles (mixed speeds); also pedestrian, animal
  same-speed    a car ahead in the camera's lane moving at the camera's speed (the hard case: ~zero
                image motion)

Speeds (m/s) per class, low / medium / high: vehicle 4 / 9 / 16, pedestrian 0.8 / 1.5 / 3.0,
animal 0.6 / 2.0 / 6.0 (each jittered by +-15 %). The camera moves ``camera_speed`` metres per frame.

Everything is deterministic for a seed. The background (buildings, lighting, camera path) depends on the
seed only, not on the scenario: ``static`` and ``targets5`` with the same seed share the same street.

Files (docs/ARCHITECTURE.md, "Ground-truth sequence"): ``video.mp4`` (mp4v), ``frames/NNNNNN.png``
(lossless), ``gt.npz`` (depth, dynamic, K, poses), ``meta.json`` (written last).

Modules: scene (config, scenarios, cameras, objects), textures, photos (real-photo detail), render (ray casting), sequence (API and files).
"""
from __future__ import annotations

from .scene import CLASSES, CLASS_SIZE, CLASS_SPEED, CURB, CameraRanges, FORMAT, LANE_WIDTH, LAYOUTS, ROAD_HALF, SCENARIOS, SIDEWALK_OUTER, SPEEDS, Sequence, SynthConfig, SynthFrame, TRAINING_SCENARIOS, fx_ratio_for_fov, intrinsics, random_camera, scenario_descriptions, training_config  # noqa: F401
from .sequence import generate, iter_frames, read_sequence, render_frames, sequence_meta, write_sequence  # noqa: F401
