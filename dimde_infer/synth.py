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
"""
from __future__ import annotations

import json
import math
import shutil
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterator, NamedTuple

import cv2
import numpy as np

from dimde_infer.atomic import atomic_path, atomic_write_text, atomic_write_with
from dimde_infer.errors import DimdeError, InputError

FORMAT = "dimde-synth/1"
CLASSES = ("vehicle", "pedestrian", "animal")
SPEEDS = ("low", "medium", "high")
# width (X), height (Y), length (Z) in metres of an object whose heading is +Z.
CLASS_SIZE = {"vehicle": (1.8, 1.5, 4.0), "pedestrian": (0.6, 1.8, 0.6), "animal": (0.5, 0.8, 1.2)}
# m/s for low / medium / high.
CLASS_SPEED = {"vehicle": (4.0, 9.0, 16.0), "pedestrian": (0.8, 1.5, 3.0), "animal": (0.6, 2.0, 6.0)}
LANE_WIDTH = 3.5
ROAD_HALF = 1.5 * LANE_WIDTH          # three lanes: X in [-5.25, 5.25]
CURB = 0.2
SIDEWALK_OUTER = 7.75                 # sidewalks from |X| = 5.45 to 7.75
_SKY, _GROUND, _BACKDROP, _FIRST_BOX = 0, 1, 2, 3
_KIND_BUILDING, _KIND_VEHICLE, _KIND_PEDESTRIAN, _KIND_ANIMAL, _KIND_POLE = 0, 1, 2, 3, 4
_CLASS_KIND = {"vehicle": _KIND_VEHICLE, "pedestrian": _KIND_PEDESTRIAN, "animal": _KIND_ANIMAL}


@dataclass(frozen=True)
class _ScenarioSpec:
    """How many moving objects, of which classes and speeds, a scenario asks for."""

    n_range: tuple[int, int]
    classes: tuple[str, ...]
    speeds: tuple[str, ...]
    same_speed_prob: float
    description: str


SCENARIOS: dict[str, _ScenarioSpec] = {
    "static": _ScenarioSpec((0, 0), CLASSES, SPEEDS, 0.0, "moving camera, no moving objects"),
    "mixed": _ScenarioSpec((0, 10), CLASSES, SPEEDS, 0.15,
                           "0-10 moving objects of mixed classes and speeds, random by seed (default)"),
    "targets3": _ScenarioSpec((3, 3), CLASSES, SPEEDS, 0.0, "3 moving objects, mixed classes and speeds"),
    "targets5": _ScenarioSpec((5, 5), CLASSES, SPEEDS, 0.0, "5 moving objects, mixed classes and speeds"),
    "targets10": _ScenarioSpec((10, 10), CLASSES, SPEEDS, 0.0, "10 moving objects, mixed classes and speeds"),
    "speed-low": _ScenarioSpec((4, 4), CLASSES, ("low",), 0.0, "4 moving objects, all at low speed"),
    "speed-medium": _ScenarioSpec((4, 4), CLASSES, ("medium",), 0.0, "4 moving objects, all at medium speed"),
    "speed-high": _ScenarioSpec((4, 4), CLASSES, ("high",), 0.0, "4 moving objects, all at high speed"),
    "vehicle": _ScenarioSpec((4, 4), ("vehicle",), SPEEDS, 0.0, "4 moving vehicles, mixed speeds"),
    "pedestrian": _ScenarioSpec((4, 4), ("pedestrian",), SPEEDS, 0.0, "4 moving pedestrians, mixed speeds"),
    "animal": _ScenarioSpec((4, 4), ("animal",), SPEEDS, 0.0, "4 moving animals, mixed speeds"),
    "same-speed": _ScenarioSpec((1, 1), ("vehicle",), ("medium",), 1.0,
                                "a car ahead in the camera's lane moving at the camera's speed"),
}


def scenario_descriptions() -> dict[str, str]:
    """Scenario name -> one-line description, in a stable order."""
    return {name: spec.description for name, spec in SCENARIOS.items()}


@dataclass(frozen=True)
class SynthConfig:
    """What to render: image size (pixels), length (frames), scene content and camera (metres, m/frame)."""

    height: int = 192
    width: int = 640
    frames: int = 30
    fps: float = 10.0
    seed: int = 0
    scenario: str = "mixed"
    n_objects: int | None = None          # None: from the scenario
    speed: str | None = None              # "low" | "medium" | "high" | None (from the scenario)
    object_class: str = "mixed"           # "vehicle" | "pedestrian" | "animal" | "mixed" (from the scenario)
    camera_speed: float = 0.8             # metres per frame (8 m/s at 10 fps)
    camera_height: float = 1.65           # metres above the ground
    fx_ratio: float = 0.58                # fx = fx_ratio * width (KITTI-like)
    fy_ratio: float | None = None         # fy = fy_ratio * height; None: square pixels (fy = fx)
    lighting: float = 1.0                 # global brightness gain (a random +-15 % per scene on top)
    max_depth: float = 150.0              # metres; farther hits get depth 0 (invalid)
    backdrop_distance: float = 80.0       # metres beyond the last camera position; <= 0: no backdrop

    def __post_init__(self) -> None:
        """Reject values that cannot make a sequence, with a one-line message."""
        if self.scenario not in SCENARIOS:
            raise DimdeError(f"unknown scenario {self.scenario!r}; choose one of: {', '.join(SCENARIOS)}")
        if not (8 <= self.height <= 8192 and 8 <= self.width <= 8192):
            raise DimdeError(f"image size {self.width}x{self.height} out of range (8..8192 pixels per side)")
        if self.frames < 1:
            raise DimdeError(f"frames must be >= 1, got {self.frames}")
        if not self.fps > 0:
            raise DimdeError(f"fps must be > 0, got {self.fps}")
        if self.speed is not None and self.speed not in SPEEDS:
            raise DimdeError(f"unknown speed {self.speed!r}; choose one of: {', '.join(SPEEDS)}")
        if self.object_class not in CLASSES + ("mixed",):
            raise DimdeError(f"unknown object class {self.object_class!r}; choose one of: "
                             f"{', '.join(CLASSES + ('mixed',))}")
        if self.n_objects is not None and not 0 <= self.n_objects <= 30:
            raise DimdeError(f"n_objects must be in 0..30, got {self.n_objects}")
        if not 0 <= self.camera_speed <= 5:
            raise DimdeError(f"camera_speed must be in 0..5 m/frame, got {self.camera_speed}")
        if not 0.3 <= self.camera_height <= 10:
            raise DimdeError(f"camera_height must be in 0.3..10 m, got {self.camera_height}")
        if not self.fx_ratio > 0 or (self.fy_ratio is not None and not self.fy_ratio > 0):
            raise DimdeError("focal ratios must be > 0")
        if not self.lighting > 0:
            raise DimdeError(f"lighting must be > 0, got {self.lighting}")
        if not self.max_depth > 1:
            raise DimdeError(f"max_depth must be > 1 m, got {self.max_depth}")


@dataclass(frozen=True)
class Sequence:
    """A rendered sequence: frames uint8 [F,H,W,3] BGR, depth float32 [F,H,W] metres (0 invalid),
    dynamic uint8 [F,H,W] (0 static, k object k), K float64 [3,3] pixels, poses float64 [F,4,4]
    camera-to-world, meta (JSON-able dict)."""

    frames: np.ndarray
    depth: np.ndarray
    dynamic: np.ndarray
    K: np.ndarray
    poses: np.ndarray
    meta: dict


class SynthFrame(NamedTuple):
    """One rendered frame: frame uint8 [H,W,3] BGR, depth float32 [H,W] metres, dynamic uint8 [H,W],
    pose float64 [4,4] camera-to-world."""

    frame: np.ndarray
    depth: np.ndarray
    dynamic: np.ndarray
    pose: np.ndarray


@dataclass(frozen=True)
class _Box:
    """A textured box standing on the ground: centre at frame 0 (m), half extents (m), yaw (rad),
    velocity (m/frame, world), kind, dynamic id (0 static), colours and texture salt."""

    centre0: tuple[float, float, float]
    half: tuple[float, float, float]
    yaw: float
    velocity: tuple[float, float, float]
    kind: int
    dyn_id: int
    colour: tuple[float, float, float]
    colour2: tuple[float, float, float]
    variant: int
    period: float
    salt: int
    info: dict = field(default_factory=dict)


@dataclass(frozen=True)
class _Camera:
    """Camera path parameters: speed (m/frame), height (m), wobble amplitudes (m, rad) and phases."""

    speed: float
    height: float
    sway: float
    bounce: float
    yaw_amp: float
    pitch_amp: float
    periods: tuple[float, float, float, float]
    phases: tuple[float, float, float, float]


@dataclass(frozen=True)
class _Scene:
    """Everything a frame needs: intrinsics, boxes, backdrop, lighting and camera path."""

    height: int
    width: int
    K: np.ndarray
    camera: _Camera
    boxes: tuple[_Box, ...]
    backdrop_z: float | None
    skyline: tuple[tuple[float, float, float], ...]   # (amplitude m, frequency rad/m, phase) terms
    skyline_base: float
    sun: tuple[float, float, float]
    ambient: float
    gain: float
    ground_salt: int
    max_depth: float


# ----------------------------------------------------------------------------------------- scene


def intrinsics(cfg: SynthConfig) -> np.ndarray:
    """Pinhole K (pixels, float64 [3,3]) with the principal point at the image centre."""
    fx = cfg.fx_ratio * cfg.width
    fy = fx if cfg.fy_ratio is None else cfg.fy_ratio * cfg.height
    return np.array([[fx, 0.0, 0.5 * cfg.width], [0.0, fy, 0.5 * cfg.height], [0.0, 0.0, 1.0]])


def _make_camera(cfg: SynthConfig, rng: np.random.Generator) -> _Camera:
    """Random wobble of the driving camera (amplitudes in metres and radians, periods in frames)."""
    periods = tuple(float(p) for p in rng.uniform([25, 17, 30, 40], [60, 35, 70, 90]) * cfg.fps / 10.0)
    phases = tuple(float(p) for p in rng.uniform(0, 2 * math.pi, 4))
    return _Camera(speed=cfg.camera_speed, height=cfg.camera_height, sway=float(rng.uniform(0.03, 0.15)),
                   bounce=float(rng.uniform(0.005, 0.02)), yaw_amp=math.radians(rng.uniform(0.3, 1.0)),
                   pitch_amp=math.radians(rng.uniform(0.1, 0.4)), periods=periods, phases=phases)


def camera_pose(cam: _Camera, t: float) -> np.ndarray:
    """Camera-to-world pose (float64 [4,4], metres) at frame t: forward motion plus wobble."""
    w = [math.sin(2 * math.pi * t / p + ph) for p, ph in zip(cam.periods, cam.phases)]
    yaw, pitch = cam.yaw_amp * w[2], cam.pitch_amp * w[1]
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    r_yaw = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    r_pitch = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    pose = np.eye(4)
    pose[:3, :3] = r_yaw @ r_pitch
    pose[:3, 3] = [cam.sway * w[0], -cam.height + cam.bounce * w[3], cam.speed * t]
    return pose


_BUILDING_COLOURS = np.array([[0.62, 0.74, 0.80], [0.70, 0.70, 0.70], [0.35, 0.45, 0.70], [0.55, 0.80, 0.85],
                              [0.25, 0.30, 0.60], [0.30, 0.40, 0.50], [0.60, 0.55, 0.50], [0.80, 0.82, 0.78]])
_CAR_COLOURS = np.array([[0.15, 0.15, 0.75], [0.70, 0.30, 0.15], [0.88, 0.88, 0.88], [0.12, 0.12, 0.12],
                         [0.65, 0.65, 0.62], [0.10, 0.75, 0.85], [0.25, 0.50, 0.20], [0.45, 0.20, 0.45]])
_CLOTH_COLOURS = np.array([[0.60, 0.25, 0.10], [0.15, 0.15, 0.15], [0.20, 0.20, 0.70], [0.85, 0.85, 0.85],
                           [0.20, 0.55, 0.25], [0.10, 0.60, 0.80], [0.45, 0.35, 0.30], [0.55, 0.30, 0.60]])
_FUR_COLOURS = np.array([[0.20, 0.35, 0.50], [0.45, 0.50, 0.55], [0.12, 0.15, 0.20], [0.55, 0.70, 0.80],
                         [0.30, 0.45, 0.65]])


def _jitter_colour(rng: np.random.Generator, palette: np.ndarray) -> tuple[float, float, float]:
    """A palette colour (BGR in [0,1]) with a small random variation."""
    c = palette[rng.integers(len(palette))] * rng.uniform(0.85, 1.15) + rng.uniform(-0.04, 0.04, 3)
    return tuple(float(x) for x in np.clip(c, 0.03, 0.97))


def _make_buildings(rng: np.random.Generator, z_min: float, z_max: float) -> list[_Box]:
    """Static buildings along both sides of the road between z_min and z_max (metres)."""
    boxes: list[_Box] = []
    for side in (-1.0, 1.0):
        z = z_min
        while z < z_max:
            if rng.random() < 0.2:
                z += float(rng.uniform(2.0, 8.0))            # a gap between buildings
            length = float(rng.uniform(6.0, 22.0))
            inner = SIDEWALK_OUTER + float(rng.uniform(0.3, 9.0))
            thick = float(rng.uniform(8.0, 14.0))
            height = float(rng.uniform(4.0, 22.0))
            centre = (side * (inner + 0.5 * thick), -0.5 * height, z + 0.5 * length)
            boxes.append(_Box(centre0=centre, half=(0.5 * thick, 0.5 * height, 0.5 * length), yaw=0.0,
                              velocity=(0.0, 0.0, 0.0), kind=_KIND_BUILDING, dyn_id=0,
                              colour=_jitter_colour(rng, _BUILDING_COLOURS),
                              colour2=_jitter_colour(rng, _BUILDING_COLOURS * 0.35),
                              variant=int(rng.integers(3)), period=float(rng.uniform(2.4, 4.0)),
                              salt=int(rng.integers(1, 2**31))))
            z += length
        # lamp posts on the sidewalk every ~25 m (thin static structures)
        z = z_min + float(rng.uniform(0, 25))
        while z < z_max:
            boxes.append(_Box(centre0=(side * 6.9, -2.5, z), half=(0.09, 2.5, 0.09), yaw=0.0,
                              velocity=(0.0, 0.0, 0.0), kind=_KIND_POLE, dyn_id=0, colour=(0.35, 0.37, 0.38),
                              colour2=(0.2, 0.2, 0.2), variant=0, period=1.0, salt=int(rng.integers(1, 2**31))))
            z += float(rng.uniform(20.0, 30.0))
    return boxes


def _resolve_objects(cfg: SynthConfig, rng: np.random.Generator) -> tuple[int, list[str], list[str], bool]:
    """Number, classes and speed names of the moving objects, and whether the first is a same-speed car."""
    spec = SCENARIOS[cfg.scenario]
    n = cfg.n_objects if cfg.n_objects is not None else int(rng.integers(spec.n_range[0], spec.n_range[1] + 1))
    same = n > 0 and rng.random() < spec.same_speed_prob
    classes = list(spec.classes) if cfg.object_class == "mixed" else [cfg.object_class]
    speeds = list(spec.speeds) if cfg.speed is None else [cfg.speed]
    cls = [classes[int(rng.integers(len(classes)))] for _ in range(n)]
    spd = [speeds[int(rng.integers(len(speeds)))] for _ in range(n)]
    if same:
        cls[0] = "vehicle"
    return n, cls, spd, same


def _footprint_half(half: tuple[float, float, float], yaw: float) -> tuple[float, float]:
    """Half extents (X, Z) in metres of the axis-aligned bounding rectangle of a yawed footprint."""
    c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
    return c * half[0] + s * half[2], s * half[0] + c * half[2]


def _overlaps(a: tuple[np.ndarray, tuple[float, float]], b: tuple[np.ndarray, tuple[float, float]],
              margin: float) -> bool:
    """Whether two moving footprints (centres [F,3] m, half extents) come closer than margin at any frame."""
    (ca, ha), (cb, hb) = a, b
    dx = np.abs(ca[:, 0] - cb[:, 0]) < ha[0] + hb[0] + margin
    dz = np.abs(ca[:, 2] - cb[:, 2]) < ha[1] + hb[1] + margin
    return bool(np.any(dx & dz))


def _visible_frames(centres: np.ndarray, poses: np.ndarray, K: np.ndarray, size: tuple[int, int],
                    max_depth: float) -> int:
    """Frames in which a point track (world centres [F,3], m) projects inside the image, 1.5 m..0.6 max_depth."""
    rel = centres - poses[:, :3, 3]
    cam = np.einsum("fji,fj->fi", poses[:, :3, :3], rel)
    z = cam[:, 2]
    ok = (z > 1.5) & (z < 0.6 * max_depth)
    u = K[0, 0] * cam[:, 0] / np.maximum(z, 1e-6) + K[0, 2]
    v = K[1, 1] * cam[:, 1] / np.maximum(z, 1e-6) + K[1, 2]
    h, w = size
    return int(np.sum(ok & (u >= 0) & (u < w) & (v >= 0) & (v < h)))


def _propose(cls: str, speed_name: str, same: bool, cfg: SynthConfig, rng: np.random.Generator,
             cam_z_mid: float, t_mid: float) -> tuple[tuple[float, float, float], float, float, str]:
    """A random trajectory for one object: (position at t_mid (m), yaw (rad), speed (m/frame), motion)."""
    speed = CLASS_SPEED[cls][SPEEDS.index(speed_name)] * float(rng.uniform(0.85, 1.15)) / cfg.fps
    if same:
        return (0.0, 0.0, cam_z_mid + float(rng.uniform(9.0, 15.0))), 0.0, cfg.camera_speed, "same-speed"
    ahead = cam_z_mid + float(rng.uniform(8.0, 45.0))
    r = rng.random()
    if cls == "vehicle":
        if r < 0.75:
            lane = [-LANE_WIDTH, 0.0, LANE_WIDTH][int(rng.integers(3))]
            yaw = math.pi if lane < 0 else 0.0
            return (lane + float(rng.uniform(-0.3, 0.3)), 0.0, ahead), yaw, speed, \
                "oncoming" if lane < 0 else "along"
        yaw = (math.pi / 2 if rng.random() < 0.5 else -math.pi / 2) + float(rng.uniform(-0.2, 0.2))
        return (float(rng.uniform(-4.0, 4.0)), 0.0, ahead), yaw, speed, "across"
    if r < 0.45:                                              # along a sidewalk / verge
        side = 1.0 if rng.random() < 0.5 else -1.0
        yaw = 0.0 if rng.random() < 0.5 else math.pi
        return (side * float(rng.uniform(5.8, 7.4)), 0.0, ahead), yaw + float(rng.uniform(-0.1, 0.1)), speed, \
            "along" if yaw == 0.0 else "oncoming"
    yaw = (math.pi / 2 if rng.random() < 0.5 else -math.pi / 2) + float(rng.uniform(-0.45, 0.45))
    return (float(rng.uniform(-6.0, 6.0)), 0.0, ahead), yaw, speed, "across"


def _make_objects(cfg: SynthConfig, rng: np.random.Generator, poses: np.ndarray, K: np.ndarray) -> list[_Box]:
    """Moving objects placed by rejection sampling: no collisions with the camera car, each other or buildings."""
    n, classes, speeds, same = _resolve_objects(cfg, rng)
    frames = np.arange(cfg.frames, dtype=np.float64)
    cam_track = (poses[:, :3, 3], (0.9 + 0.3, 2.0 + 0.8))      # the camera's car, with a margin
    need = max(1, min(int(math.ceil(0.4 * cfg.frames)), 20))
    placed: list[tuple[np.ndarray, tuple[float, float]]] = []
    boxes: list[_Box] = []
    for i in range(n):
        cls, spd = classes[i], speeds[i]
        w, h, length = CLASS_SIZE[cls]
        half = (0.5 * w * float(rng.uniform(0.9, 1.1)), 0.5 * h * float(rng.uniform(0.9, 1.1)),
                0.5 * length * float(rng.uniform(0.9, 1.1)))
        best = None
        for attempt in range(80):
            t_mid = float(rng.uniform(0.25, 0.75)) * (cfg.frames - 1)
            cam_z_mid = float(np.interp(t_mid, frames, poses[:, 2, 3]))
            pos, yaw, v, motion = _propose(cls, spd, same and i == 0, cfg, rng, cam_z_mid, t_mid)
            vel = np.array([math.sin(yaw), 0.0, math.cos(yaw)]) * v
            p0 = np.array([pos[0], -half[1], pos[2]]) - vel * t_mid
            if motion == "same-speed":
                p0 = np.array([pos[0], -half[1], poses[0, 2, 3] + (pos[2] - cam_z_mid)])
                vel = np.array([0.0, 0.0, v])
            track = p0[None] + frames[:, None] * vel[None]
            fp = _footprint_half(half, yaw)
            if np.any(np.abs(track[:, 0]) + fp[0] > SIDEWALK_OUTER + 0.25):
                continue                                      # would walk into a building
            if _overlaps((track, fp), cam_track, 0.0) or any(_overlaps((track, fp), o, 0.4) for o in placed):
                continue
            vis = _visible_frames(track, poses, K, (cfg.height, cfg.width), cfg.max_depth)
            if best is None or vis > best[0]:
                best = (vis, p0, yaw, vel, motion, track, fp)
            if vis >= need:
                break
        if best is None or best[0] == 0:
            continue                                          # no room for this object
        vis, p0, yaw, vel, motion, track, fp = best
        placed.append((track, fp))
        k = len(boxes) + 1
        palette = {"vehicle": _CAR_COLOURS, "pedestrian": _CLOTH_COLOURS, "animal": _FUR_COLOURS}[cls]
        info = {"id": k, "class": cls, "speed": "same" if motion == "same-speed" else spd,
                "speed_mps": float(np.linalg.norm(vel) * cfg.fps), "motion": motion,
                "size_m": [2 * half[0], 2 * half[1], 2 * half[2]], "yaw_rad": yaw,
                "position0_m": [float(x) for x in p0], "velocity_m_per_frame": [float(x) for x in vel],
                "visible_frames": vis}
        boxes.append(_Box(centre0=tuple(float(x) for x in p0), half=half, yaw=yaw,
                          velocity=tuple(float(x) for x in vel), kind=_CLASS_KIND[cls], dyn_id=k,
                          colour=_jitter_colour(rng, palette), colour2=_jitter_colour(rng, _CLOTH_COLOURS),
                          variant=int(rng.integers(3)), period=float(rng.uniform(0.15, 0.4)),
                          salt=int(rng.integers(1, 2**31)), info=info))
    return boxes


def build_scene(cfg: SynthConfig) -> _Scene:
    """The static street, camera path, lighting and moving objects for a config (deterministic by seed)."""
    seeds = np.random.SeedSequence(cfg.seed).spawn(4)
    rng_cam, rng_bld, rng_light, rng_obj = (np.random.default_rng(s) for s in seeds)
    cam = _make_camera(cfg, rng_cam)
    K = intrinsics(cfg)
    poses = np.stack([camera_pose(cam, t) for t in range(cfg.frames)])
    z_last = float(poses[-1, 2, 3])
    backdrop_z = z_last + cfg.backdrop_distance if cfg.backdrop_distance > 0 else None
    z_far = backdrop_z if backdrop_z is not None else z_last + cfg.max_depth
    buildings = _make_buildings(rng_bld, -40.0, z_far)
    skyline = tuple((float(a), float(f), float(p)) for a, f, p in zip(
        rng_light.uniform(1.0, 6.0, 3), rng_light.uniform(0.01, 0.08, 3), rng_light.uniform(0, 2 * math.pi, 3)))
    skyline_base = float(rng_light.uniform(8.0, 25.0))
    elev, azim = math.radians(rng_light.uniform(25, 65)), rng_light.uniform(0, 2 * math.pi)
    sun = (math.cos(elev) * math.sin(azim), -math.sin(elev), math.cos(elev) * math.cos(azim))
    ambient = float(rng_light.uniform(0.45, 0.62))
    gain = cfg.lighting * float(rng_light.uniform(0.85, 1.15))
    ground_salt = int(rng_light.integers(1, 2**31))
    objects = _make_objects(cfg, rng_obj, poses, K)
    return _Scene(height=cfg.height, width=cfg.width, K=K, camera=cam, boxes=tuple(buildings + objects),
                  backdrop_z=backdrop_z, skyline=skyline, skyline_base=skyline_base, sun=sun, ambient=ambient,
                  gain=gain, ground_salt=ground_salt, max_depth=cfg.max_depth)


# -------------------------------------------------------------------------------------- textures

_M1, _M2, _M3, _M4 = (np.uint32(0x9E3779B1), np.uint32(0x85EBCA77), np.uint32(0xC2B2AE3D),
                      np.uint32(0x27D4EB2F))


def _hash01(hx: np.ndarray, hy: np.ndarray, salt: np.ndarray | np.uint32) -> np.ndarray:
    """Hash of pre-multiplied uint32 lattice coordinates to float32 in [0, 1)."""
    h = hx ^ hy ^ salt
    h ^= h >> np.uint32(15)
    h *= _M3
    h ^= h >> np.uint32(13)
    h *= _M4
    h ^= h >> np.uint32(16)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / 16777216.0)


def _value_noise(u: np.ndarray, v: np.ndarray, cell: float, salt: np.ndarray | np.uint32) -> np.ndarray:
    """Smooth value noise in [0, 1) at lattice spacing `cell` (metres) of coordinates u, v (metres), float32 [N]."""
    x, y = u * np.float32(1.0 / cell), v * np.float32(1.0 / cell)
    fx, fy = np.floor(x), np.floor(y)
    tx, ty = x - fx, y - fy
    hx0 = fx.astype(np.int32).view(np.uint32) * _M1
    hy0 = fy.astype(np.int32).view(np.uint32) * _M2
    hx1, hy1 = hx0 + _M1, hy0 + _M2
    a, b = _hash01(hx0, hy0, salt), _hash01(hx1, hy0, salt)
    c, d = _hash01(hx0, hy1, salt), _hash01(hx1, hy1, salt)
    sx = tx * tx * (3.0 - 2.0 * tx)
    sy = ty * ty * (3.0 - 2.0 * ty)
    ab = a + (b - a) * sx
    cd = c + (d - c) * sx
    return ab + (cd - ab) * sy


def _fbm(u: np.ndarray, v: np.ndarray, fp: np.ndarray, cells: tuple[float, ...], salt: np.ndarray | int,
         persistence: float = 0.65) -> np.ndarray:
    """Multi-octave value noise (float32 [N], mean 0.5); octaves with cells under 2 footprints fade to the mean."""
    salt = salt if isinstance(salt, np.ndarray) else np.uint32(salt)
    out = np.zeros(u.shape, np.float32)
    amp, norm = 1.0, 0.0
    for k, cell in enumerate(cells):
        norm += amp
        # fade: full weight below fp = cell / 2, none above fp = cell (anti-aliasing without mipmaps)
        w = np.clip(2.0 - 2.0 * fp * np.float32(1.0 / cell), 0.0, 1.0).astype(np.float32)
        sel = np.flatnonzero(w > 0)
        if sel.size:
            s_k = salt[sel] if isinstance(salt, np.ndarray) else salt
            s_k = s_k ^ np.uint32(((k + 1) * 0x68E31DA4) & 0xFFFFFFFF)
            if sel.size == u.size:
                out += amp * w * (_value_noise(u, v, cell, s_k) - 0.5)
            else:
                out[sel] += amp * w[sel] * (_value_noise(u[sel], v[sel], cell, s_k) - 0.5)
        amp *= persistence
    return 0.5 + out / norm


def _pulse(x: np.ndarray, duty: float, width: np.ndarray) -> np.ndarray:
    """Box-filtered pulse train (period 1, 'on' for x mod 1 < duty) over filter width (periods), in [0,1]."""
    w = np.maximum(width, 1e-3).astype(np.float32)
    y = x - np.floor(x)

    def integral(z: np.ndarray) -> np.ndarray:
        return np.floor(z) * duty + np.minimum(z - np.floor(z), duty)

    return np.clip((integral(y + 0.5 * w) - integral(y - 0.5 * w)) / w, 0.0, 1.0)


def _band(x: np.ndarray, lo: float, hi: float, width: np.ndarray) -> np.ndarray:
    """Box-filtered indicator of lo <= x < hi (same units as x) over filter width, in [0,1]."""
    w = np.maximum(width, 1e-4)
    return np.clip((np.minimum(x + 0.5 * w, hi) - np.maximum(x - 0.5 * w, lo)) / w, 0.0, 1.0)


def _mix(base: np.ndarray, other: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Blend colours [N,3] by alpha [N] (1 = other)."""
    return base + (other - base) * alpha[:, None]


def _ground_colour(x: np.ndarray, z: np.ndarray, fp: np.ndarray, salt: int) -> np.ndarray:
    """Road, lane markings, curbs, sidewalk and verge colour (BGR [N,3]) at ground points (X, Z metres)."""
    ax = np.abs(x)
    grain = _fbm(x, z, fp, (2.0, 0.5, 0.12, 0.03), salt)
    asphalt = np.array([0.33, 0.33, 0.34], np.float32) * (0.55 + 0.9 * grain)[:, None]
    slabs = 1.0 - 0.35 * np.maximum(_pulse(x / 1.2, 0.04, fp / 1.2), _pulse(z / 1.2, 0.04, fp / 1.2))
    walk = np.array([0.62, 0.66, 0.68], np.float32) * ((0.7 + 0.6 * grain) * slabs)[:, None]
    grass_n = _fbm(x, z, fp, (1.0, 0.25, 0.06), np.uint32(salt ^ 0x5A5A5A))
    grass = np.array([0.18, 0.45, 0.32], np.float32) * (0.45 + 1.1 * grass_n)[:, None]
    col = _mix(asphalt, walk, _band(ax, ROAD_HALF + CURB, SIDEWALK_OUTER, fp))
    col = _mix(col, np.full_like(col, 0.75), _band(ax, ROAD_HALF, ROAD_HALF + CURB, fp))
    col = _mix(col, grass, _band(ax, SIDEWALK_OUTER, 1e9, fp))
    white = np.full_like(col, 0.9)
    edge = _band(ax, ROAD_HALF - 0.35, ROAD_HALF - 0.2, fp)
    dashes = _band(ax, 0.5 * LANE_WIDTH - 0.075, 0.5 * LANE_WIDTH + 0.075, fp) * _pulse(z / 9.0, 1 / 3, fp / 9.0)
    return _mix(col, white, np.maximum(edge, dashes))


def _facade_colour(u: np.ndarray, v: np.ndarray, fp: np.ndarray, axis: np.ndarray, p: dict) -> np.ndarray:
    """Building wall colour (BGR [N,3]) at face coordinates u (along, m), v (height above ground, m)."""
    noise = _fbm(u, v, fp, (3.0, 0.8, 0.2, 0.05), p["salt"])
    variant = p["variant"]
    brick_rows = v / 0.3
    odd = (np.floor(brick_rows) % 2) * 0.5
    mortar = np.maximum(_pulse(brick_rows, 0.12, fp / 0.3), _pulse(u / 0.6 + odd, 0.06, fp / 0.6))
    panels = np.maximum(_pulse(u / 1.5, 0.03, fp / 1.5), _pulse(v / 3.0, 0.02, fp / 3.0))
    pattern = np.where(variant == 1, mortar, np.where(variant == 2, panels, 0.0))
    shade = (0.7 + 0.6 * noise) * (1.0 - 0.3 * pattern)
    col = p["colour"] * shade[:, None]
    period = p["period"]
    win = _pulse(u / period, 0.45, fp / period) * _pulse((v - 0.9) / 3.0, 0.55, fp / 3.0)
    win *= _band(v, 0.9, p["top"] - 0.8, fp)
    glass = p["colour2"] * (0.6 + 0.8 * _fbm(u, v, fp, (1.0, 0.25), p["salt"] ^ 0x1234))[:, None]
    return _mix(col, glass, win)


def _vehicle_colour(u: np.ndarray, v: np.ndarray, fp: np.ndarray, axis: np.ndarray, p: dict) -> np.ndarray:
    """Car body, windows, wheels and lights (BGR [N,3]); u along the face, v height above the ground (m)."""
    noise = _fbm(u, v, fp, (0.6, 0.15, 0.04), p["salt"])
    col = p["colour"] * (0.8 + 0.4 * noise)[:, None]
    vertical = axis != 1
    h = p["height"]
    glass = _band(v, 0.6 * h, 0.9 * h, fp) * vertical
    dark = np.array([0.12, 0.1, 0.1], np.float32) * (0.7 + 0.6 * noise)[:, None]
    col = _mix(col, dark, glass)
    side = (axis == 0)
    length = p["length"]
    wheels = (_band(u, 0.35, 1.05, fp) + _band(u, length - 1.05, length - 0.35, fp)) * _band(v, 0.0, 0.6, fp)
    col = _mix(col, np.full_like(col, 0.06), wheels * side)
    ends = (axis == 2)
    width = p["width"]
    lights = (_band(u, 0.1, 0.4, fp) + _band(u, width - 0.4, width - 0.1, fp)) * _band(v, 0.55, 0.75, fp)
    # the front face (local +Z, the heading) has white lamps, the back red ones
    lamp = np.where((p["sign"] > 0)[:, None], np.array([0.85, 0.9, 0.95], np.float32),
                    np.array([0.1, 0.1, 0.8], np.float32))
    col = _mix(col, lamp, lights * ends)
    bumper = _band(v, 0.0, 0.25, fp) * vertical
    return _mix(col, np.full_like(col, 0.1), 0.8 * bumper)


def _pedestrian_colour(u: np.ndarray, v: np.ndarray, fp: np.ndarray, axis: np.ndarray, p: dict) -> np.ndarray:
    """Head, shirt and trousers (BGR [N,3]) by height v above the ground (m)."""
    noise = _fbm(u, v, fp, (0.3, 0.08, 0.02), p["salt"])
    h = p["height"]
    shirt = p["colour"] * (0.7 + 0.6 * noise)[:, None]
    trousers = p["colour2"] * (0.7 + 0.6 * noise)[:, None]
    skin = np.array([0.45, 0.6, 0.8], np.float32) * (0.85 + 0.3 * noise)[:, None]
    col = _mix(shirt, trousers, _band(v, -1.0, 0.47 * h, fp))
    stripes = _pulse(v / p["period"], 0.3, fp / p["period"]) * (p["variant"] == 1)
    col = col * (1.0 - 0.3 * stripes)[:, None]
    return _mix(col, skin, _band(v, 0.87 * h, 10.0, fp))


def _animal_colour(u: np.ndarray, v: np.ndarray, fp: np.ndarray, axis: np.ndarray, p: dict) -> np.ndarray:
    """Fur with patches or stripes (BGR [N,3])."""
    noise = _fbm(u, v, fp, (0.4, 0.1, 0.025), p["salt"])
    patches = _fbm(u, v, fp, (0.25,), p["salt"] ^ 0x777)
    col = p["colour"] * (0.6 + 0.8 * noise)[:, None]
    spots = np.clip((patches - 0.55) * 8.0, 0.0, 1.0) * (p["variant"] != 2)
    stripes = _pulse(u / p["period"], 0.35, fp / p["period"]) * (p["variant"] == 2)
    return col * (1.0 - 0.6 * np.maximum(spots, stripes))[:, None]


def _pole_colour(u: np.ndarray, v: np.ndarray, fp: np.ndarray, axis: np.ndarray, p: dict) -> np.ndarray:
    """Painted metal pole (BGR [N,3]) with a dark base."""
    noise = _fbm(u, v, fp, (0.5, 0.1), p["salt"])
    col = p["colour"] * (0.8 + 0.4 * noise)[:, None]
    return _mix(col, np.full_like(col, 0.12), _band(v, 0.0, 0.4, fp))


_MATERIALS = {_KIND_BUILDING: _facade_colour, _KIND_VEHICLE: _vehicle_colour,
              _KIND_PEDESTRIAN: _pedestrian_colour, _KIND_ANIMAL: _animal_colour, _KIND_POLE: _pole_colour}


# ------------------------------------------------------------------------------------- rendering


@dataclass(frozen=True)
class _BoxTable:
    """Per-box parameters as arrays (index = box number) for vectorised lookups per pixel."""

    half: np.ndarray       # float32 [B,3] m
    cos: np.ndarray        # float32 [B]
    sin: np.ndarray        # float32 [B]
    kind: np.ndarray       # int32 [B]
    dyn: np.ndarray        # uint8 [B + 3] dynamic id per surface id (sky, ground, backdrop, boxes)
    colour: np.ndarray     # float32 [B,3]
    colour2: np.ndarray    # float32 [B,3]
    variant: np.ndarray    # int32 [B]
    period: np.ndarray     # float32 [B]
    salt: np.ndarray       # uint32 [B]


def _box_table(boxes: tuple[_Box, ...]) -> _BoxTable:
    """Stack the boxes' parameters for per-pixel lookups."""
    arr = lambda vals, dt: np.array(vals, dtype=dt)  # noqa: E731
    return _BoxTable(half=arr([b.half for b in boxes], np.float32).reshape(-1, 3),
                     cos=arr([math.cos(b.yaw) for b in boxes], np.float32),
                     sin=arr([math.sin(b.yaw) for b in boxes], np.float32),
                     kind=arr([b.kind for b in boxes], np.int32),
                     dyn=arr([0, 0, 0] + [b.dyn_id for b in boxes], np.uint8),
                     colour=arr([b.colour for b in boxes], np.float32).reshape(-1, 3),
                     colour2=arr([b.colour2 for b in boxes], np.float32).reshape(-1, 3),
                     variant=arr([b.variant for b in boxes], np.int32),
                     period=arr([b.period for b in boxes], np.float32),
                     salt=arr([b.salt for b in boxes], np.uint32))


def _box_rect(corners_w: np.ndarray, pose: np.ndarray, K: np.ndarray, size: tuple[int, int]
              ) -> tuple[int, int, int, int] | None:
    """Image rectangle (y0, y1, x0, x1) that contains a box's projection (corners [8,3] world m), or None."""
    h, w = size
    cam = (corners_w - pose[:3, 3]) @ pose[:3, :3]
    z = cam[:, 2]
    if np.all(z <= 0.05):
        return None
    if np.any(z <= 0.05):
        return 0, h, 0, w                                    # straddles the camera plane: test every pixel
    u = K[0, 0] * cam[:, 0] / z + K[0, 2]
    v = K[1, 1] * cam[:, 1] / z + K[1, 2]
    x0, x1 = max(int(math.floor(u.min())) - 1, 0), min(int(math.ceil(u.max())) + 2, w)
    y0, y1 = max(int(math.floor(v.min())) - 1, 0), min(int(math.ceil(v.max())) + 2, h)
    if x0 >= x1 or y0 >= y1:
        return None
    return y0, y1, x0, x1


_CORNER_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)


def _box_corners(box: _Box, t: int) -> np.ndarray:
    """World corners [8,3] (m) of a box at frame t."""
    c, s = math.cos(box.yaw), math.sin(box.yaw)
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    centre = np.array(box.centre0) + t * np.array(box.velocity)
    return centre + (_CORNER_SIGNS * np.array(box.half)) @ rot.T


class _Renderer:
    """Casts one ray per pixel into a scene; holds the per-scene constant arrays (camera rays, tables)."""

    def __init__(self, scene: _Scene) -> None:
        """Precompute camera-frame ray directions (z = 1) and the box table."""
        self.scene = scene
        h, w = scene.height, scene.width
        K = scene.K
        self.rx = ((np.arange(w, dtype=np.float64) - K[0, 2]) / K[0, 0]).astype(np.float32)[None, :]
        self.ry = ((np.arange(h, dtype=np.float64) - K[1, 2]) / K[1, 1]).astype(np.float32)[:, None]
        self.ray_norm = np.sqrt(self.rx ** 2 + self.ry ** 2 + 1.0).astype(np.float32)   # [H,W]
        self.table = _box_table(scene.boxes)
        self.focal = float(0.5 * (K[0, 0] + K[1, 1]))

    def render(self, t: int, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Frame t: (BGR uint8 [H,W,3], depth float32 [H,W] m, dynamic uint8 [H,W])."""
        sc = self.scene
        h, w = sc.height, sc.width
        R = pose[:3, :3].astype(np.float32)
        C = pose[:3, 3]
        d = [R[i, 0] * self.rx + R[i, 1] * self.ry + R[i, 2] for i in range(3)]     # world rays [H,W]
        for di in d:
            di[di == 0] = 1e-12
        inv = [np.float32(1.0) / di for di in d]
        tbest = np.full((h, w), np.inf, np.float32)
        sid = np.zeros((h, w), np.int32)
        # ground plane Y = 0 (camera above it at C_y < 0): t = -C_y / d_y for rays going down
        tg = np.float32(-C[1]) * inv[1]
        hit = d[1] > 0
        np.copyto(tbest, tg, where=hit)
        sid[hit] = _GROUND
        if sc.backdrop_z is not None:
            self._backdrop(C, d, inv, tbest, sid)
        for b, box in enumerate(sc.boxes):
            self._box(b, box, t, pose, C, d, inv, tbest, sid)
        depth = np.where((sid != _SKY) & (tbest <= sc.max_depth), tbest, 0.0).astype(np.float32)
        dyn = self.table.dyn[sid]
        image = self._shade(C, d, tbest, sid, t)
        return image, depth, dyn

    def _backdrop(self, C: np.ndarray, d: list, inv: list, tbest: np.ndarray, sid: np.ndarray) -> None:
        """Hills: the vertical plane Z = backdrop_z, below a smooth skyline (m)."""
        sc = self.scene
        tb = np.float32(sc.backdrop_z - C[2]) * inv[2]
        x = np.float32(C[0]) + tb * d[0]
        y = np.float32(C[1]) + tb * d[1]
        top = -self._skyline(x)
        hit = (d[2] > 0) & (tb < tbest) & (y >= top)
        np.copyto(tbest, tb, where=hit)
        sid[hit] = _BACKDROP

    def _skyline(self, x: np.ndarray) -> np.ndarray:
        """Height (m, up) of the backdrop's top edge at world X (m)."""
        sc = self.scene
        out = np.full(x.shape, sc.skyline_base, np.float32)
        for a, f, ph in sc.skyline:
            out += np.float32(a) * np.sin(np.float32(f) * x + np.float32(ph))
        return out

    def _box(self, b: int, box: _Box, t: int, pose: np.ndarray, C: np.ndarray, d: list, inv: list,
             tbest: np.ndarray, sid: np.ndarray) -> None:
        """Slab test of one box against the rays of its image rectangle; keeps the nearest hits."""
        sc = self.scene
        rect = _box_rect(_box_corners(box, t), pose, sc.K, (sc.height, sc.width))
        if rect is None:
            return
        y0, y1, x0, x1 = rect
        centre = np.array(box.centre0) + t * np.array(box.velocity)
        o = C - centre
        c, s = math.cos(box.yaw), math.sin(box.yaw)
        if abs(s) < 1e-12 and c > 0:
            ol = o
            il = [iv[y0:y1, x0:x1] for iv in inv]
        else:                                                   # rotate rays into the box frame (R_y^T)
            ol = np.array([c * o[0] - s * o[2], o[1], s * o[0] + c * o[2]])
            dx, dz = d[0][y0:y1, x0:x1], d[2][y0:y1, x0:x1]
            lx = np.float32(c) * dx - np.float32(s) * dz
            lz = np.float32(s) * dx + np.float32(c) * dz
            lx[lx == 0] = 1e-12
            lz[lz == 0] = 1e-12
            il = [np.float32(1.0) / lx, inv[1][y0:y1, x0:x1], np.float32(1.0) / lz]
        tnear = tfar = None
        for k in range(3):
            t1 = np.float32(-box.half[k] - ol[k]) * il[k]
            t2 = np.float32(box.half[k] - ol[k]) * il[k]
            lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
            tnear = lo if tnear is None else np.maximum(tnear, lo)
            tfar = hi if tfar is None else np.minimum(tfar, hi)
        tb = tbest[y0:y1, x0:x1]
        hit = (tnear <= tfar) & (tnear > 1e-3) & (tnear < tb)
        np.copyto(tb, tnear, where=hit)
        sid[y0:y1, x0:x1][hit] = _FIRST_BOX + b

    def _shade(self, C: np.ndarray, d: list, tbest: np.ndarray, sid: np.ndarray, t: int) -> np.ndarray:
        """Colour every pixel: sky gradient, textured ground, backdrop and boxes, Lambertian sun light."""
        sc = self.scene
        h, w = sc.height, sc.width
        flat_sid = sid.ravel()
        dflat = [di.ravel() for di in d]
        norm = self.ray_norm.ravel()
        out = np.empty((h * w, 3), np.float32)
        sun = np.array(sc.sun, np.float32)
        # sky: horizon haze to zenith blue by ray elevation (depends on direction only)
        sky = np.flatnonzero(flat_sid == _SKY)
        if sky.size:
            elev = np.clip(-dflat[1][sky] / norm[sky], 0.0, 1.0)
            horizon, zenith = np.array([0.92, 0.86, 0.80], np.float32), np.array([0.85, 0.55, 0.30], np.float32)
            out[sky] = horizon + (zenith - horizon) * np.sqrt(elev)[:, None]
        light = lambda ndotl: (sc.ambient + (1.0 - sc.ambient) * np.maximum(ndotl, 0.0)) * sc.gain  # noqa: E731
        ground = np.flatnonzero(flat_sid == _GROUND)
        if ground.size:
            tg = tbest.ravel()[ground]
            x = np.float32(C[0]) + tg * dflat[0][ground]
            z = np.float32(C[2]) + tg * dflat[2][ground]
            cos = np.abs(dflat[1][ground]) / norm[ground]
            fp = self._footprint(tg * norm[ground], cos)
            out[ground] = _ground_colour(x, z, fp, sc.ground_salt) * light(-sun[1])
        back = np.flatnonzero(flat_sid == _BACKDROP)
        if back.size:
            tb = tbest.ravel()[back]
            x = np.float32(C[0]) + tb * dflat[0][back]
            up = -(np.float32(C[1]) + tb * dflat[1][back])
            fp = self._footprint(tb * norm[back], np.abs(dflat[2][back]) / norm[back])
            noise = _fbm(x, up, fp, (12.0, 3.0, 0.8, 0.2), sc.ground_salt ^ 0xBADC0DE)
            hills = np.array([0.35, 0.50, 0.40], np.float32) * (0.6 + 0.8 * noise)[:, None]
            haze = np.array([0.80, 0.75, 0.70], np.float32)
            frac = np.clip(up / (sc.skyline_base + 6.0), 0.0, 1.0)[:, None]
            out[back] = (hills + (haze - hills) * (0.3 + 0.4 * frac)) * light(-sun[2])
        boxes = np.flatnonzero(flat_sid >= _FIRST_BOX)
        if boxes.size:
            self._shade_boxes(boxes, flat_sid[boxes] - _FIRST_BOX, C, dflat, tbest.ravel(), norm, t, sun,
                              light, out)
        img = np.clip(out * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return img.reshape(h, w, 3)

    def _footprint(self, dist: np.ndarray, cos: np.ndarray) -> np.ndarray:
        """World size (m) of a pixel at distance dist (m) on a surface seen at incidence cosine cos."""
        return (dist / np.float32(self.focal)) / np.sqrt(np.maximum(cos, 0.03))

    def _shade_boxes(self, pix: np.ndarray, bidx: np.ndarray, C: np.ndarray, dflat: list, tflat: np.ndarray,
                     norm: np.ndarray, t: int, sun: np.ndarray, light: Callable, out: np.ndarray) -> None:
        """Texture and light the box pixels (pix [N] flat indices, bidx [N] box numbers)."""
        tab = self.table
        sc = self.scene
        centres = np.array([np.array(b.centre0) + t * np.array(b.velocity) for b in sc.boxes], np.float64)
        tt = tflat[pix]
        # hit point relative to the box centre, in float64 then float32 (world coordinates can be large)
        rel = [(C[k] - centres[bidx, k]) + tt.astype(np.float64) * dflat[k][pix] for k in range(3)]
        c, s = tab.cos[bidx], tab.sin[bidx]
        lx = (c * rel[0] - s * rel[2]).astype(np.float32)
        ly = rel[1].astype(np.float32)
        lz = (s * rel[0] + c * rel[2]).astype(np.float32)
        half = tab.half[bidx]
        ratios = np.stack([np.abs(lx) / half[:, 0], np.abs(ly) / half[:, 1], np.abs(lz) / half[:, 2]], 1)
        axis = np.argmax(ratios, axis=1)
        local = np.stack([lx, ly, lz], 1)
        sign = np.sign(np.take_along_axis(local, axis[:, None], 1)[:, 0]).astype(np.float32)
        # face coordinates: u horizontal along the face from one edge, v height above the box bottom (m)
        v = np.where(axis == 1, lz + half[:, 2], half[:, 1] - ly)
        u = np.where(axis == 0, lz + half[:, 2], lx + half[:, 0])
        # world normal: R_y (sign e_axis)
        nl = np.zeros((pix.size, 3), np.float32)
        nl[np.arange(pix.size), axis] = sign
        nx = c * nl[:, 0] + s * nl[:, 2]
        nz = -s * nl[:, 0] + c * nl[:, 2]
        ny = nl[:, 1]
        cos = np.abs(nx * dflat[0][pix] + ny * dflat[1][pix] + nz * dflat[2][pix]) / norm[pix]
        fp = self._footprint(tt * norm[pix], cos)
        shade = light(nx * sun[0] + ny * sun[1] + nz * sun[2])
        kinds = tab.kind[bidx]
        for kind, fn in _MATERIALS.items():
            sel = np.flatnonzero(kinds == kind)
            if not sel.size:
                continue
            bi = bidx[sel]
            params = {"salt": tab.salt[bi], "variant": tab.variant[bi], "colour": tab.colour[bi],
                      "colour2": tab.colour2[bi], "period": tab.period[bi], "top": 2 * half[sel, 1],
                      "height": 2 * half[sel, 1], "length": 2 * half[sel, 2], "width": 2 * half[sel, 0],
                      "sign": sign[sel]}
            out[pix[sel]] = fn(u[sel], v[sel], fp[sel], axis[sel], params) * shade[sel, None]


# ------------------------------------------------------------------------------------------- API


def _meta(cfg: SynthConfig, scene: _Scene) -> dict:
    """JSON-able description of a sequence: config, sizes, intrinsics, classes, speeds, objects."""
    objects = [b.info for b in scene.boxes if b.dyn_id > 0]
    return {"format": FORMAT, "generator": "dimde_infer.synth", "scenario": cfg.scenario, "seed": cfg.seed,
            "frames": cfg.frames, "height": cfg.height, "width": cfg.width, "fps": cfg.fps,
            "camera_speed_m_per_frame": cfg.camera_speed, "camera_height_m": cfg.camera_height,
            "max_depth_m": cfg.max_depth, "n_objects": len(objects),
            "classes": sorted({o["class"] for o in objects}), "speeds": [o["speed"] for o in objects],
            "objects": objects, "lighting_gain": scene.gain,
            "world": "X right, Y down, Z forward (metres); ground Y = 0; poses camera-to-world",
            "config": asdict(cfg)}


def iter_frames(cfg: SynthConfig) -> Iterator[SynthFrame]:
    """Render the sequence one frame at a time (memory stays flat for long sequences)."""
    scene = build_scene(cfg)
    renderer = _Renderer(scene)
    for t in range(cfg.frames):
        pose = camera_pose(scene.camera, t)
        image, depth, dyn = renderer.render(t, pose)
        yield SynthFrame(image, depth, dyn, pose)


def sequence_meta(cfg: SynthConfig) -> dict:
    """The meta.json content of the sequence a config describes (without rendering it)."""
    return _meta(cfg, build_scene(cfg))


def generate(cfg: SynthConfig) -> Sequence:
    """Render a whole sequence in memory (frames, exact depth, dynamic ids, K, poses, meta)."""
    scene = build_scene(cfg)
    renderer = _Renderer(scene)
    f, h, w = cfg.frames, cfg.height, cfg.width
    frames = np.empty((f, h, w, 3), np.uint8)
    depth = np.empty((f, h, w), np.float32)
    dyn = np.empty((f, h, w), np.uint8)
    poses = np.empty((f, 4, 4), np.float64)
    for t in range(f):
        poses[t] = camera_pose(scene.camera, t)
        frames[t], depth[t], dyn[t] = renderer.render(t, poses[t])
    return Sequence(frames=frames, depth=depth, dynamic=dyn, K=scene.K.copy(), poses=poses,
                    meta=_meta(cfg, scene))


# ------------------------------------------------------------------------------------------ files


def _prepare_dir(out_dir: Path, overwrite: bool) -> None:
    """Create out_dir; refuse a non-empty one unless overwrite (then drop its old frames/)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise DimdeError(f"output {out_dir} exists and is not a folder")
    if out_dir.exists() and any(out_dir.iterdir()):
        if not overwrite:
            raise DimdeError(f"output folder {out_dir} is not empty (use --force to overwrite)")
        if (out_dir / "frames").is_dir():
            shutil.rmtree(out_dir / "frames")
    (out_dir / "frames").mkdir(parents=True, exist_ok=True)


def _write_png(path: Path, image: np.ndarray) -> None:
    """Write a lossless PNG whole or not at all."""
    def write(tmp: Path) -> None:
        if not cv2.imwrite(str(tmp), image):
            raise OSError(f"cannot write {path}")
    atomic_write_with(path, write, suffix=".png")


def write_sequence(seq_or_cfg: Sequence | SynthConfig, out_dir: str | Path, overwrite: bool = False,
                   progress: Callable[[int], None] | None = None) -> Path:
    """Write video.mp4, frames/NNNNNN.png, gt.npz and meta.json (last) into out_dir; returns out_dir.

    A SynthConfig is rendered frame by frame (frames and depth are streamed to disk; memory stays flat).
    `progress(n)` is called after each frame written.
    """
    out_dir = Path(out_dir)
    if not isinstance(seq_or_cfg, (Sequence, SynthConfig)):
        raise TypeError("write_sequence needs a Sequence or a SynthConfig")
    _prepare_dir(out_dir, overwrite)
    if isinstance(seq_or_cfg, SynthConfig):
        cfg = seq_or_cfg
        scene = build_scene(cfg)
        renderer = _Renderer(scene)
        f, h, w, fps = cfg.frames, cfg.height, cfg.width, cfg.fps
        K, meta = scene.K, _meta(cfg, scene)

        def frames() -> Iterator[SynthFrame]:
            for t in range(f):
                pose = camera_pose(scene.camera, t)
                yield SynthFrame(*renderer.render(t, pose), pose)
    else:
        seq = seq_or_cfg
        f, h, w = seq.depth.shape
        fps, K, meta = float(seq.meta.get("fps", 10.0)), seq.K, seq.meta

        def frames() -> Iterator[SynthFrame]:
            for t in range(f):
                yield SynthFrame(seq.frames[t], seq.depth[t], seq.dynamic[t], seq.poses[t])
    with tempfile.TemporaryDirectory(prefix=".synth-", dir=out_dir) as tmp_dir, \
            atomic_path(out_dir / "video.mp4", suffix=".mp4") as video_tmp:
        depth = np.lib.format.open_memmap(Path(tmp_dir) / "depth.npy", "w+", np.float32, (f, h, w))
        dyn = np.lib.format.open_memmap(Path(tmp_dir) / "dynamic.npy", "w+", np.uint8, (f, h, w))
        poses = np.empty((f, 4, 4), np.float64)
        writer = cv2.VideoWriter(str(video_tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        if not writer.isOpened():
            raise DimdeError(f"cannot open an mp4v video writer for {w}x{h} in {out_dir}")
        try:
            for t, fr in enumerate(frames()):
                writer.write(np.ascontiguousarray(fr.frame))
                _write_png(out_dir / "frames" / f"{t:06d}.png", fr.frame)
                depth[t], dyn[t], poses[t] = fr.depth, fr.dynamic, fr.pose
                if progress is not None:
                    progress(1)
        finally:
            writer.release()
        depth.flush()
        dyn.flush()
        atomic_write_with(out_dir / "gt.npz", lambda p: np.savez_compressed(
            p, depth=depth, dynamic=dyn, K=np.asarray(K, np.float64), poses=poses), suffix=".npz")
        del depth, dyn
    atomic_write_text(out_dir / "meta.json", json.dumps(meta, indent=2))
    return out_dir


def _read_video(path: Path) -> np.ndarray:
    """All frames of a video as uint8 [F,H,W,3] BGR."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(f"cannot open video {path}")
    frames = []
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            frames.append(frame)
    finally:
        cap.release()
    if not frames:
        raise InputError(f"video {path} has no readable frames")
    return np.stack(frames)


def _read_frames(folder: Path) -> np.ndarray:
    """All PNG frames of a folder, in name order, as uint8 [F,H,W,3] BGR."""
    files = sorted(folder.glob("*.png"))
    images = []
    for p in files:
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(f"cannot read frame {p}")
        images.append(img)
    if not images:
        raise InputError(f"no PNG frames in {folder}")
    if len({im.shape for im in images}) != 1:
        raise InputError(f"frames in {folder} differ in size")
    return np.stack(images)


def read_sequence(path: str | Path) -> Sequence:
    """Read a ground-truth sequence folder (frames/ if present, else video.mp4; gt.npz; meta.json)."""
    path = Path(path)
    if not path.is_dir():
        raise InputError(f"sequence folder {path} does not exist or is not a folder")
    gt_path = path / "gt.npz"
    if not gt_path.is_file():
        raise InputError(f"{path} is not a ground-truth sequence: gt.npz is missing")
    try:
        with np.load(gt_path, allow_pickle=False) as gt:
            missing = [k for k in ("depth", "dynamic", "K", "poses") if k not in gt.files]
            if missing:
                raise InputError(f"{gt_path} lacks {', '.join(missing)}")
            depth, dyn = gt["depth"].astype(np.float32), gt["dynamic"].astype(np.uint8)
            K, poses = gt["K"].astype(np.float64), gt["poses"].astype(np.float64)
    except InputError:
        raise
    except Exception as exc:  # a truncated or foreign file
        raise InputError(f"cannot read {gt_path}: {exc}") from None
    if depth.ndim != 3 or dyn.shape != depth.shape or K.shape != (3, 3) or poses.shape != (depth.shape[0], 4, 4):
        raise InputError(f"{gt_path} has inconsistent shapes: depth {depth.shape}, dynamic {dyn.shape}, "
                         f"K {K.shape}, poses {poses.shape}")
    meta: dict = {}
    if (path / "meta.json").is_file():
        try:
            meta = json.loads((path / "meta.json").read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise InputError(f"cannot read {path / 'meta.json'}: {exc}") from None
    if (path / "frames").is_dir() and any((path / "frames").glob("*.png")):
        frames = _read_frames(path / "frames")
    elif (path / "video.mp4").is_file():
        frames = _read_video(path / "video.mp4")
    else:
        raise InputError(f"{path} has neither frames/*.png nor video.mp4")
    if frames.shape[:3] != depth.shape:
        raise InputError(f"{path}: frames {frames.shape[:3]} do not match the ground truth {depth.shape}")
    return Sequence(frames=frames, depth=depth, dynamic=dyn, K=K, poses=poses, meta=meta)
