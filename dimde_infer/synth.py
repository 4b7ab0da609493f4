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
    camera_pitch: float = 0.0             # degrees, mean pitch of the camera (+: looking down), wobble on top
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
        if self.seed < 0:
            raise DimdeError(f"seed must be >= 0, got {self.seed}")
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
        if not -20 <= self.camera_pitch <= 20:
            raise DimdeError(f"camera_pitch must be in -20..20 degrees, got {self.camera_pitch}")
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
    pitch0: float                         # radians, mean pitch (+: looking down)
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
    noise_seed: int
    max_depth: float


# ----------------------------------------------------------------------------------------- scene


def fx_ratio_for_fov(fov_deg: float) -> float:
    """fx / width (pixels per pixel of width) for a horizontal field of view in degrees."""
    return 0.5 / math.tan(math.radians(fov_deg) / 2.0)


@dataclass(frozen=True)
class CameraRanges:
    """Ranges a randomised training camera is drawn from: height (m), horizontal FOV (deg), pitch (deg,
    +: down), speed (m/frame), lighting gain; uniform in each."""

    height: tuple[float, float] = (1.2, 2.4)
    fov: tuple[float, float] = (40.0, 95.0)
    pitch: tuple[float, float] = (-4.0, 4.0)
    speed: tuple[float, float] = (0.3, 1.6)
    lighting: tuple[float, float] = (0.65, 1.35)


def random_camera(seed: int, ranges: CameraRanges = CameraRanges()) -> dict[str, float]:
    """SynthConfig fields of a randomised camera (height, fx_ratio, pitch, speed, lighting), deterministic by seed."""
    rng = np.random.default_rng([seed, 0xCA3E])
    return {"camera_height": float(rng.uniform(*ranges.height)),
            "fx_ratio": fx_ratio_for_fov(float(rng.uniform(*ranges.fov))),
            "camera_pitch": float(rng.uniform(*ranges.pitch)),
            "camera_speed": float(rng.uniform(*ranges.speed)),
            "lighting": float(rng.uniform(*ranges.lighting))}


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
                   pitch_amp=math.radians(rng.uniform(0.1, 0.4)),
                   pitch0=-math.radians(cfg.camera_pitch), periods=periods, phases=phases)


def _camera_pose(cam: _Camera, t: float) -> np.ndarray:
    """Camera-to-world pose (float64 [4,4], metres) at frame t: forward motion plus wobble."""
    w = [math.sin(2 * math.pi * t / p + ph) for p, ph in zip(cam.periods, cam.phases)]
    yaw, pitch = cam.yaw_amp * w[2], cam.pitch0 + cam.pitch_amp * w[1]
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
            boxes.append(_Box(centre0=(side * 7.55, -2.5, z), half=(0.09, 2.5, 0.09), yaw=0.0,
                              velocity=(0.0, 0.0, 0.0), kind=_KIND_POLE, dyn_id=0, colour=(0.35, 0.37, 0.38),
                              colour2=(0.2, 0.2, 0.2), variant=0, period=1.0, salt=int(rng.integers(1, 2**31))))
            z += float(rng.uniform(20.0, 30.0))
    return boxes


def _resolve_objects(cfg: SynthConfig, rng: np.random.Generator) -> tuple[int, list[str], list[str], bool]:
    """Number, classes and speed names of the moving objects, and whether the first is a same-speed car."""
    spec = SCENARIOS[cfg.scenario]
    n = cfg.n_objects if cfg.n_objects is not None else int(rng.integers(spec.n_range[0], spec.n_range[1] + 1))
    # the same-speed case is a car: not with an object class other than vehicles
    same = n > 0 and cfg.object_class in ("mixed", "vehicle") and rng.random() < spec.same_speed_prob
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
        return (0.0, 0.0, cam_z_mid + float(rng.uniform(10.0, 18.0))), 0.0, cfg.camera_speed, "same-speed"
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
        return (side * float(rng.uniform(5.8, 7.0)), 0.0, ahead), yaw + float(rng.uniform(-0.1, 0.1)), speed, \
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
        for _ in range(80):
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
            if np.any(np.abs(track[:, 0]) + fp[0] > SIDEWALK_OUTER - 0.3):
                continue                                      # would walk into a lamp post or a building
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


def _build_scene(cfg: SynthConfig) -> _Scene:
    """The static street, camera path, lighting and moving objects for a config (deterministic by seed)."""
    seeds = np.random.SeedSequence(cfg.seed).spawn(4)
    rng_cam, rng_bld, rng_light, rng_obj = (np.random.default_rng(s) for s in seeds)
    cam = _make_camera(cfg, rng_cam)
    K = intrinsics(cfg)
    poses = np.stack([_camera_pose(cam, t) for t in range(cfg.frames)])
    z_last = float(poses[-1, 2, 3])
    backdrop_z = z_last + cfg.backdrop_distance if cfg.backdrop_distance > 0 else None
    z_far = backdrop_z if backdrop_z is not None else z_last + cfg.max_depth
    buildings = _make_buildings(rng_bld, -40.0, z_far)
    skyline = tuple((float(a), float(f), float(p)) for a, f, p in zip(
        rng_light.uniform(0.5, 4.0, 3), rng_light.uniform(0.01, 0.08, 3), rng_light.uniform(0, 2 * math.pi, 3)))
    skyline_base = float(rng_light.uniform(4.0, 14.0))
    elev, azim = math.radians(rng_light.uniform(25, 65)), rng_light.uniform(0, 2 * math.pi)
    sun = (math.cos(elev) * math.sin(azim), -math.sin(elev), math.cos(elev) * math.cos(azim))
    ambient = float(rng_light.uniform(0.45, 0.62))
    gain = cfg.lighting * float(rng_light.uniform(0.85, 1.15))
    ground_salt = int(rng_light.integers(1, 2**31))
    noise_seed = int(rng_light.integers(0, 2**31))
    objects = _make_objects(cfg, rng_obj, poses, K)
    return _Scene(height=cfg.height, width=cfg.width, K=K, camera=cam, boxes=tuple(buildings + objects),
                  backdrop_z=backdrop_z, skyline=skyline, skyline_base=skyline_base, sun=sun, ambient=ambient,
                  gain=gain, ground_salt=ground_salt, noise_seed=noise_seed,
                  max_depth=cfg.max_depth)


# -------------------------------------------------------------------------------------- textures

_LATTICE = 128                                # lattice cells per noise-table period
_TEXELS = 4                                   # table texels per lattice cell (bicubic pre-upsampling)
_CELLS = tuple(4.0 / 3 ** k for k in range(5))   # octave lattice spacings (m): 4, 1.33, 0.44, 0.15, 0.05
_NOISE_PERIOD = _LATTICE * _CELLS[0]          # 512 m: a whole number of periods of every octave


def _noise_table(seed: int) -> np.ndarray:
    """Tileable smooth value-noise table, float32 [512, 512], zero mean (a bicubically upsampled lattice)."""
    lattice = np.random.default_rng(seed).random((_LATTICE, _LATTICE), dtype=np.float32) - 0.5
    n = _LATTICE * _TEXELS
    up = cv2.resize(np.tile(lattice, (3, 3)), (3 * n, 3 * n), interpolation=cv2.INTER_CUBIC)
    return np.ascontiguousarray(up[n:2 * n, n:2 * n])


def _remap_flat(table: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear wrap-around samples of table at texel coords x, y (float32 [N], inside the table) -> [N]."""
    n = x.size
    cols = 4096
    rows = -(-n // cols)
    xy = np.zeros((2, rows * cols), np.float32)      # remap wants 2-D maps under 32767 per side
    xy[0, :n], xy[1, :n] = x, y
    out = cv2.remap(table, xy[0].reshape(rows, cols), xy[1].reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_WRAP)
    return out.ravel()[:n]


def _octaves(table: np.ndarray, u: np.ndarray, v: np.ndarray, fp: np.ndarray) -> list[np.ndarray]:
    """Value-noise octaves at texture coords u, v (metres), float32 [N] each, zero mean, ~0.2 std.

    Octave k has lattice spacing _CELLS[k]; it fades out where the pixel footprint fp (metres) exceeds half a
    cell (none left at one cell), which anti-aliases distant texture without mipmaps. Octaves that only a few
    near pixels need are evaluated on those pixels alone.
    """
    # wrap once in metres: every octave's period divides _NOISE_PERIOD, so the texture is unchanged
    inv_period = np.float32(1.0 / _NOISE_PERIOD)
    u = u - np.float32(_NOISE_PERIOD) * np.floor(u * inv_period)
    v = v - np.float32(_NOISE_PERIOD) * np.floor(v * inv_period)
    size = np.float32(table.shape[0])
    out = []
    for k, cell in enumerate(_CELLS):
        w = np.clip(np.float32(2.0) - fp * np.float32(2.0 / cell), 0.0, 1.0)
        sel = np.flatnonzero(w) if k >= 2 else None
        if sel is not None and sel.size > 0.6 * w.size:
            sel = None
        uk, vk = (u, v) if sel is None else (np.take(u, sel), np.take(v, sel))
        noise = np.zeros_like(u)
        if uk.size:
            scale = np.float32(_TEXELS / cell)
            x = uk * scale + np.float32(151.3 * k)
            y = vk * scale + np.float32(89.9 * k)
            if _NOISE_PERIOD / cell * _TEXELS + 151.3 * k > size:   # wrap into the table: remap is much
                x -= size * np.floor(x * (1 / size))               # slower on out-of-range coordinates
                y -= size * np.floor(y * (1 / size))
            if sel is None:
                noise = _remap_flat(table, x, y) * w
            else:
                noise[sel] = _remap_flat(table, x, y) * np.take(w, sel)
        out.append(noise)
    return out


def _fbm(octaves: list[np.ndarray], weights: tuple[float, ...]) -> np.ndarray:
    """Weighted sum of octaves (one weight per _CELLS entry), scaled to about unit standard deviation."""
    out = np.zeros_like(octaves[0])
    for o, w in zip(octaves, weights):
        if w:
            out += np.float32(w) * o
    return out * np.float32(4.0 / math.sqrt(sum(w * w for w in weights)))


def _pulse(x: np.ndarray, duty: float, width: np.ndarray) -> np.ndarray:
    """Box-filtered pulse train (period 1, 'on' for x mod 1 < duty) over filter width (periods), in [0,1]."""
    w = np.maximum(width, np.float32(1e-3))
    y = x - np.floor(x)

    def integral(z: np.ndarray) -> np.ndarray:
        fz = np.floor(z)
        return fz * np.float32(duty) + np.minimum(z - fz, np.float32(duty))

    return np.clip((integral(y + 0.5 * w) - integral(y - 0.5 * w)) / w, 0.0, 1.0)


def _band(x: np.ndarray, lo: float | np.ndarray, hi: float | np.ndarray, width: np.ndarray) -> np.ndarray:
    """Box-filtered indicator of lo <= x < hi (same units as x) over filter width, in [0,1]."""
    w = np.maximum(width, np.float32(1e-4))
    return np.clip((np.minimum(x + 0.5 * w, hi) - np.maximum(x - 0.5 * w, lo)) / w, 0.0, 1.0)


@dataclass(frozen=True)
class _Texel:
    """The pixels of one material: face coords u (along, m), v (m), footprint fp (m), face axis and sign
    (local box frame), noise octaves, and a per-pixel parameter lookup `p(name)`."""

    u: np.ndarray
    v: np.ndarray
    fp: np.ndarray
    axis: np.ndarray
    sign: np.ndarray
    octaves: list
    p: Callable[[str], np.ndarray]


def _compose(layers: list[tuple[np.ndarray | None, np.ndarray | float, tuple | np.ndarray]], n: int
             ) -> np.ndarray:
    """Stack colour layers bottom-up into planar BGR [3,n]; a layer is (coverage alpha [n] (None: the base),
    gain [n] or scalar, colour: a BGR triple or planar [3,n]); layer k weighs alpha_k prod_{j>k} (1 - alpha_j).

    Planar arrays: NumPy is several times faster on [3,n] than on [n,3].
    """
    rest = np.ones(n, np.float32)
    out = np.zeros((3, n), np.float32)
    for alpha, gain, colour in reversed(layers):
        if alpha is None:
            w = rest
        else:
            if not alpha.any():
                continue
            w = rest * alpha
            rest = rest - w
        wg = w * gain
        if isinstance(colour, np.ndarray):
            out += wg * colour
        else:
            for ch in range(3):
                out[ch] += wg * np.float32(colour[ch])
    return out


def _ground_colour(s: _Texel) -> np.ndarray:
    """Road, lane markings, curbs, sidewalk and verge (BGR [N,3]); u = world X, v = world Z (m)."""
    ax, z, fp = np.abs(s.u), s.v, s.fp
    grain = _fbm(s.octaves, (0.3, 0.5, 0.7, 0.9, 1.0))
    walk = _band(ax, ROAD_HALF + CURB, SIDEWALK_OUTER, fp)
    seams = 0.0
    if walk.any():
        seams = np.maximum(_pulse(s.u * np.float32(1 / 1.2), 0.04, fp / 1.2),
                           _pulse(z * np.float32(1 / 1.2), 0.04, fp / 1.2))
    dashes = _band(ax, 0.5 * LANE_WIDTH - 0.075, 0.5 * LANE_WIDTH + 0.075, fp)
    if dashes.any():
        dashes *= _pulse(z * np.float32(1 / 9.0), 1 / 3, fp / 9.0)
    marks = np.maximum(_band(ax, ROAD_HALF - 0.35, ROAD_HALF - 0.2, fp), dashes)
    grass = _band(ax, SIDEWALK_OUTER, 1e9, fp)
    grass_gain = 1.0 + 0.35 * _fbm(s.octaves, (0.9, 1.0, 1.0, 1.0, 0.8)) if grass.any() else 1.0
    return _compose([(None, 1.0 + 0.22 * grain, (0.33, 0.33, 0.34)),
                     (walk, (1.0 + 0.14 * grain) * (1.0 - 0.35 * seams), (0.62, 0.66, 0.68)),
                     (_band(ax, ROAD_HALF, ROAD_HALF + CURB, fp), 1.0, (0.75, 0.75, 0.75)),
                     (grass, grass_gain, (0.18, 0.45, 0.32)),
                     (marks, 1.0, (0.88, 0.88, 0.88))], ax.size)


def _backdrop_colour(s: _Texel) -> np.ndarray:
    """Distant hills (BGR [N,3]) hazier towards the top; u = world X, v = height above the ground (m)."""
    gain = 1.0 + 0.3 * _fbm(s.octaves, (1.0, 1.0, 0.8, 0.5, 0.3))
    haze = 0.3 + 0.4 * np.clip(s.v / s.p("height"), 0.0, 1.0)
    return _compose([(None, gain, (0.35, 0.50, 0.40)), (haze, 1.0, (0.80, 0.75, 0.70))], gain.size)


def _facade_colour(s: _Texel) -> np.ndarray:
    """Building walls: plaster, bricks or panels with a window grid (BGR [N,3]); v = height above ground (m)."""
    u, v, fp = s.u, s.v, s.fp
    variant = s.p("variant")
    pattern = np.zeros_like(u)
    bricks, panels = variant == 1, variant == 2
    if bricks.any():
        rows = v * np.float32(1 / 0.3)
        half_rows = rows * np.float32(0.5)
        odd = (half_rows - np.floor(half_rows) >= 0.5) * np.float32(0.5)      # alternate rows shift half a brick
        mortar = np.maximum(_pulse(rows, 0.12, fp / 0.3), _pulse(u * np.float32(1 / 0.6) + odd, 0.06, fp / 0.6))
        pattern += mortar * bricks
    if panels.any():
        seams = np.maximum(_pulse(u * np.float32(1 / 1.5), 0.03, fp / 1.5),
                           _pulse(v * np.float32(1 / 3.0), 0.02, fp / 3.0))
        pattern += seams * panels
    grain = _fbm(s.octaves, (0.25, 0.4, 0.5, 0.6, 0.5))
    period = s.p("period")
    win = _pulse(u / period, 0.45, fp / period) * _pulse((v - 0.9) * np.float32(1 / 3.0), 0.55, fp / 3.0)
    win *= _band(v, 0.9, s.p("height") - 0.8, fp)
    glass_gain = 1.0 + 0.35 * _fbm(s.octaves, (0.0, 0.8, 1.0, 0.6, 0.0))
    return _compose([(None, (1.0 + 0.15 * grain) * (1.0 - 0.3 * pattern), s.p("colour")),
                     (win, glass_gain, s.p("colour2"))], u.size)


def _vehicle_colour(s: _Texel) -> np.ndarray:
    """Car body, windows, wheels, lamps and bumpers (BGR [N,3]); v = height above the ground (m)."""
    u, v, fp, axis = s.u, s.v, s.fp, s.axis
    grain = _fbm(s.octaves, (0.0, 0.3, 0.4, 0.5, 0.5))
    vertical = axis != 1
    h, length, width = s.p("height"), s.p("length"), s.p("width")
    wheels = (_band(u, 0.35, 1.05, fp) + _band(u, length - 1.05, length - 0.35, fp)) * _band(v, 0.0, 0.6, fp)
    lights = (_band(u, 0.1, 0.4, fp) + _band(u, width - 0.4, width - 0.1, fp)) * _band(v, 0.55, 0.75, fp)
    lights *= axis == 2
    front = s.sign > 0                   # the front face (local +Z, the heading): white lamps; the back: red
    return _compose([(None, 1.0 + 0.12 * grain, s.p("colour")),
                     (_band(v, 0.6 * h, 0.9 * h, fp) * vertical, 1.0 + 0.25 * grain, (0.12, 0.10, 0.10)),
                     (wheels * (axis == 0), 1.0, (0.06, 0.06, 0.06)),
                     (lights * front, 1.0, (0.85, 0.9, 0.95)),
                     (lights * ~front, 1.0, (0.1, 0.1, 0.8)),
                     (0.8 * _band(v, 0.0, 0.25, fp) * vertical, 1.0, (0.1, 0.1, 0.1))], u.size)


def _pedestrian_colour(s: _Texel) -> np.ndarray:
    """Head, shirt (plain or striped) and trousers by height v above the ground (BGR [N,3])."""
    v, fp = s.v, s.fp
    grain = 1.0 + 0.15 * _fbm(s.octaves, (0.0, 0.0, 0.5, 0.8, 1.0))
    h, period = s.p("height"), s.p("period")
    stripes = _pulse(v / period, 0.3, fp / period) * (s.p("variant") == 1)
    return _compose([(None, grain * (1.0 - 0.3 * stripes), s.p("colour")),
                     (_band(v, -1.0, 0.47 * h, fp), grain, s.p("colour2")),
                     (_band(v, 0.87 * h, 10.0, fp), grain, (0.45, 0.6, 0.8))], v.size)


def _animal_colour(s: _Texel) -> np.ndarray:
    """Fur with patches or stripes (BGR [N,3])."""
    grain = 1.0 + 0.2 * _fbm(s.octaves, (0.0, 0.3, 0.8, 1.0, 1.0))
    variant, period = s.p("variant"), s.p("period")
    spots = np.clip(_fbm(s.octaves, (0.0, 0.0, 1.0, 0.4, 0.0)) * 3.0 - 1.0, 0.0, 1.0) * (variant != 2)
    stripes = _pulse(s.u / period, 0.35, s.fp / period) * (variant == 2)
    return _compose([(None, grain * (1.0 - 0.6 * np.maximum(spots, stripes)), s.p("colour"))], grain.size)


def _pole_colour(s: _Texel) -> np.ndarray:
    """Painted metal pole with a dark base (BGR [N,3])."""
    gain = 1.0 + 0.15 * _fbm(s.octaves, (0.0, 0.0, 0.3, 0.5, 0.5))
    return _compose([(None, gain, s.p("colour")), (_band(s.v, 0.0, 0.4, s.fp), 1.0, (0.12, 0.12, 0.12))],
                    gain.size)


_KIND_GROUND, _KIND_BACKDROP, _KIND_SKY = 10, 11, -1
# material code (1-based; 0 = sky) -> colour function; surfaces map their kind to a code
_MATERIALS = (_ground_colour, _backdrop_colour, _facade_colour, _vehicle_colour, _pedestrian_colour,
              _animal_colour, _pole_colour)
_MATERIAL_CODE = {_KIND_SKY: 0, _KIND_GROUND: 1, _KIND_BACKDROP: 2, _KIND_BUILDING: 3, _KIND_VEHICLE: 4,
                  _KIND_PEDESTRIAN: 5, _KIND_ANIMAL: 6, _KIND_POLE: 7}


# ------------------------------------------------------------------------------------- rendering


def _surface_tables(scene: _Scene) -> dict[str, np.ndarray]:
    """Per-surface parameters indexed by surface id (0 sky, 1 ground, 2 backdrop, 3+ boxes)."""
    boxes = scene.boxes
    n = len(boxes) + _FIRST_BOX
    f32 = np.float32
    kinds = [_KIND_SKY, _KIND_GROUND, _KIND_BACKDROP] + [b.kind for b in boxes]
    tab = {"material": np.array([_MATERIAL_CODE[k] for k in kinds], np.int8),
           "dyn": np.array([0, 0, 0] + [b.dyn_id for b in boxes], np.uint8),
           "half_x": np.array([1, 1, 1] + [b.half[0] for b in boxes], f32),
           "half_y": np.array([1, 1, 1] + [b.half[1] for b in boxes], f32),
           "half_z": np.array([1, 1, 1] + [b.half[2] for b in boxes], f32),
           "cos": np.array([1, 1, 1] + [math.cos(b.yaw) for b in boxes], f32),
           "sin": np.array([0, 0, 0] + [math.sin(b.yaw) for b in boxes], f32),
           "colour": np.array([(0, 0, 0)] * 3 + [b.colour for b in boxes], f32).reshape(n, 3).T.copy(),
           "colour2": np.array([(0, 0, 0)] * 3 + [b.colour2 for b in boxes], f32).reshape(n, 3).T.copy(),
           "variant": np.array([0, 0, 0] + [b.variant for b in boxes], np.int32),
           "period": np.array([1, 1, 1] + [b.period for b in boxes], f32),
           "height": np.array([1, 1, scene.skyline_base + 6.0] + [2 * b.half[1] for b in boxes], f32),
           "length": np.array([1, 1, 1] + [2 * b.half[2] for b in boxes], f32),
           "width": np.array([1, 1, 1] + [2 * b.half[0] for b in boxes], f32)}
    salts = np.array([1, scene.ground_salt, scene.ground_salt ^ 0x2545F491] + [b.salt for b in boxes], np.int64)
    # a random texture offset per surface (m), so that no two surfaces share a pattern
    tab["off_u"] = ((salts & 0xFFFF) / 65536.0 * _NOISE_PERIOD).astype(f32)
    tab["off_v"] = (((salts >> 16) & 0x7FFF) / 32768.0 * _NOISE_PERIOD).astype(f32)
    return tab


_CORNER_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)
# the 12 edges of a box as pairs of corner indices (corners differing in one sign)
_EDGES = np.array([(i, j) for i in range(8) for j in range(i + 1, 8)
                   if np.sum(_CORNER_SIGNS[i] != _CORNER_SIGNS[j]) == 1])
_NEAR = 0.05                                   # metres: the near plane used for screen-rectangle culling


def _corner_offsets(boxes: tuple[_Box, ...]) -> np.ndarray:
    """Corners relative to the centre (m, float64 [B,8,3]) of every box (yaw rotation applied)."""
    out = np.zeros((len(boxes), 8, 3))
    for b, box in enumerate(boxes):
        c, s = math.cos(box.yaw), math.sin(box.yaw)
        rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        out[b] = (_CORNER_SIGNS * np.array(box.half)) @ rot.T
    return out


def _box_rects(cam: np.ndarray, K: np.ndarray, size: tuple[int, int]) -> list[tuple[int, int, int, int] | None]:
    """Image rectangles (y0, y1, x0, x1) holding each box's projection, from camera-frame corners
    cam [B,8,3] (m); None where a box is behind the camera or off the image. Boxes crossing the near plane
    are clipped to it (edge intersections), so a building beside the camera covers only its side."""
    h, w = size
    z = cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * cam[..., 0] / z + K[0, 2]
        v = K[1, 1] * cam[..., 1] / z + K[1, 2]
    front = z > _NEAR
    rects: list[tuple[int, int, int, int] | None] = []
    for b in range(cam.shape[0]):
        if not front[b].any():
            rects.append(None)
            continue
        ub, vb = u[b][front[b]], v[b][front[b]]
        if not front[b].all():
            p, q = cam[b, _EDGES[:, 0]], cam[b, _EDGES[:, 1]]
            cross = (p[:, 2] > _NEAR) != (q[:, 2] > _NEAR)
            p, q = p[cross], q[cross]
            a = ((_NEAR - p[:, 2]) / (q[:, 2] - p[:, 2]))[:, None]
            x = p + a * (q - p)                                # edge points on the near plane
            ub = np.concatenate([ub, K[0, 0] * x[:, 0] / _NEAR + K[0, 2]])
            vb = np.concatenate([vb, K[1, 1] * x[:, 1] / _NEAR + K[1, 2]])
        x0, x1 = max(math.floor(max(ub.min(), -1e6)) - 1, 0), min(math.ceil(min(ub.max(), 1e6)) + 2, w)
        y0, y1 = max(math.floor(max(vb.min(), -1e6)) - 1, 0), min(math.ceil(min(vb.max(), 1e6)) + 2, h)
        rects.append((y0, y1, x0, x1) if x0 < x1 and y0 < y1 else None)
    return rects


class _Renderer:
    """Casts one ray per pixel into a scene; holds the per-scene constants (camera rays, tables, noise)."""

    def __init__(self, scene: _Scene) -> None:
        """Precompute camera-frame ray directions (z = 1), surface tables and the noise table."""
        self.scene = scene
        h, w = scene.height, scene.width
        K = scene.K
        self.rx = ((np.arange(w, dtype=np.float64) - K[0, 2]) / K[0, 0]).astype(np.float32)[None, :]
        self.ry = ((np.arange(h, dtype=np.float64) - K[1, 2]) / K[1, 1]).astype(np.float32)[:, None]
        self.ray_norm = np.sqrt(self.rx ** 2 + self.ry ** 2 + 1.0).astype(np.float32).ravel()   # [H*W]
        self.tables = _surface_tables(scene)
        self.centre0 = np.array([b.centre0 for b in scene.boxes], np.float64).reshape(-1, 3)
        self.velocity = np.array([b.velocity for b in scene.boxes], np.float64).reshape(-1, 3)
        self.corners = _corner_offsets(scene.boxes)
        self.noise = _noise_table(scene.noise_seed)
        self.focal = float(0.5 * (K[0, 0] + K[1, 1]))

    def render(self, t: int, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Frame t: (BGR uint8 [H,W,3], depth float32 [H,W] m, dynamic uint8 [H,W])."""
        sc = self.scene
        R = pose[:3, :3].astype(np.float32)
        C = pose[:3, 3]
        d = [R[i, 0] * self.rx + R[i, 1] * self.ry + R[i, 2] for i in range(3)]     # world rays [H,W]
        for di in d:
            di[di == 0] = 1e-12
        with np.errstate(over="ignore"):
            inv = [np.float32(1.0) / di for di in d]
        tbest, sid = self._intersect(t, pose, C, d, inv)
        # depth = z in camera coordinates = the ray parameter, since camera rays have z = 1
        depth = np.minimum(tbest, np.float32(1e9)) * ((sid != _SKY) & (tbest <= sc.max_depth))
        dyn = np.take(self.tables["dyn"], sid)
        image = self._shade(t, C, d, tbest, sid)
        return image, depth, dyn

    def _intersect(self, t: int, pose: np.ndarray, C: np.ndarray, d: list, inv: list
                   ) -> tuple[np.ndarray, np.ndarray]:
        """Nearest hit per pixel: (ray parameter float32 [H,W] (inf = sky), surface id intp [H,W])."""
        sc = self.scene
        tbest = np.full((sc.height, sc.width), np.inf, np.float32)
        sid = np.zeros((sc.height, sc.width), np.intp)
        # ground plane Y = 0 (camera above it at C_y < 0): t = -C_y / d_y for rays going down
        self._keep_nearest(tbest, sid, np.float32(-C[1]) * inv[1], d[1] > 0, _GROUND)
        if sc.backdrop_z is not None:
            self._backdrop(C, d, inv, tbest, sid)
        if sc.boxes:
            centres = self.centre0 + t * self.velocity                                  # [B,3] m
            corners = centres[:, None, :] + self.corners                                # [B,8,3] m
            rects = _box_rects((corners - C) @ pose[:3, :3], sc.K, (sc.height, sc.width))
            for b, box in enumerate(sc.boxes):
                if rects[b] is not None:
                    self._box(b, box, centres[b], rects[b], C, d, inv, tbest, sid)
        return tbest, sid

    def _backdrop(self, C: np.ndarray, d: list, inv: list, tbest: np.ndarray, sid: np.ndarray) -> None:
        """Hills: the vertical plane Z = backdrop_z below a smooth skyline (m)."""
        sc = self.scene
        tb = np.float32(sc.backdrop_z - C[2]) * inv[2]
        x = np.float32(C[0]) + tb * d[0]
        y = np.float32(C[1]) + tb * d[1]
        top = np.full(x.shape, -sc.skyline_base, np.float32)
        for a, f, ph in sc.skyline:
            top -= np.float32(a) * np.sin(np.float32(f) * x + np.float32(ph))
        self._keep_nearest(tbest, sid, tb, (d[2] > 0) & (y >= top), _BACKDROP)

    def _box(self, b: int, box: _Box, centre: np.ndarray, rect: tuple[int, int, int, int], C: np.ndarray,
             d: list, inv: list, tbest: np.ndarray, sid: np.ndarray) -> None:
        """Slab test of one box (centre [3] m) against the rays of its image rectangle; keeps the nearest hits."""
        y0, y1, x0, x1 = rect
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
            with np.errstate(over="ignore"):
                il = [np.float32(1.0) / lx, inv[1][y0:y1, x0:x1], np.float32(1.0) / lz]
        # slab test: entry = max over axes of the near plane, exit = min of the far plane
        tnear = tfar = None
        for k in range(3):
            t1 = np.float32(-box.half[k] - ol[k]) * il[k]
            t2 = np.float32(box.half[k] - ol[k]) * il[k]
            lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
            tnear = lo if tnear is None else np.maximum(tnear, lo, out=tnear)
            tfar = hi if tfar is None else np.minimum(tfar, hi, out=tfar)
        valid = (tnear <= tfar) & (tnear > 1e-3)              # the ray enters the box in front of the camera
        self._keep_nearest(tbest[y0:y1, x0:x1], sid[y0:y1, x0:x1], tnear, valid, _FIRST_BOX + b)

    @staticmethod
    def _keep_nearest(tbest: np.ndarray, sid: np.ndarray, tcand: np.ndarray, valid: np.ndarray, surface: int
                      ) -> None:
        """Where valid and nearer, write ray parameter tcand and surface id into tbest, sid (views, in place)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            tc = np.maximum(tcand, np.float32(1e-3)) / valid      # inf where not valid (arithmetic, no branches)
        hit = tc < tbest
        np.fmin(tbest, tc, out=tbest)                           # fmin: a NaN candidate never wins
        sid += (surface - sid) * hit

    def _shade(self, t: int, C: np.ndarray, d: list, tbest: np.ndarray, sid: np.ndarray) -> np.ndarray:
        """Colour every pixel: sky gradient, textured surfaces, Lambertian sun light (BGR uint8 [H,W,3]).

        Pixels are sorted by material once (a radix sort of small ints), so that each material works on a
        contiguous slice and sky pixels skip the surface geometry.
        """
        sc, tab = self.scene, self.tables
        f32 = np.float32
        codes = np.take(tab["material"], sid.ravel())
        order = np.argsort(codes, kind="stable")
        bounds = np.concatenate([[0], np.cumsum(np.bincount(codes, minlength=len(_MATERIALS) + 1))])
        n_sky = int(bounds[1])
        out = np.empty((3, order.size), f32)
        if n_sky:
            # sky: horizon haze to zenith blue by ray elevation (depends on the direction only)
            sky = order[:n_sky]
            elev = np.sqrt(np.clip(-np.take(d[1].ravel(), sky) / np.take(self.ray_norm, sky), 0.0, 1.0))
            out[:, :n_sky] = _compose([(None, 1.0, (0.92, 0.86, 0.80)), (elev, 1.0, (0.85, 0.55, 0.30))], n_sky)
        pix = order[n_sky:]
        if pix.size:
            out[:, n_sky:] = self._surfaces(t, C, d, tbest, sid, pix, bounds - n_sky)
        planes = []
        for ch in range(3):
            plane = np.empty(order.size, f32)
            plane[order] = out[ch]
            planes.append(np.clip(plane * f32(255.0) + f32(0.5), 0, 255).astype(np.uint8).reshape(sc.height, sc.width))
        return cv2.merge(planes)

    def _surfaces(self, t: int, C: np.ndarray, d: list, tbest: np.ndarray, sid: np.ndarray, pix: np.ndarray,
                  bounds: np.ndarray) -> np.ndarray:
        """Texture and light surface pixels pix [N] (flat indices sorted by material; material m occupies
        bounds[m]..bounds[m+1]; ground and backdrop first) -> planar BGR float [3,N]."""
        tab = self.tables
        f32 = np.float32
        n = pix.size
        ids = np.take(sid.ravel(), pix)
        geo = _Geometry(u=np.empty(n, f32), v=np.empty(n, f32), fp=np.empty(n, f32), shade=np.empty(n, f32),
                        sign=np.empty(n, f32), axis=np.empty(n, np.int8))
        rays = (d[0].ravel(), d[1].ravel(), d[2].ravel(), self.ray_norm, tbest.ravel())
        ground, back = _MATERIAL_CODE[_KIND_GROUND], _MATERIAL_CODE[_KIND_BACKDROP]
        self._plane_geometry(C, rays, pix, int(bounds[ground]), int(bounds[ground + 1]), 1, geo)
        self._plane_geometry(C, rays, pix, int(bounds[back]), int(bounds[back + 1]), 2, geo)
        self._box_geometry(t, C, rays, pix, ids, int(bounds[back + 1]), n, geo)
        octaves = _octaves(self.noise, geo.u + np.take(tab["off_u"], ids), geo.v + np.take(tab["off_v"], ids),
                           geo.fp)
        out = np.empty((3, n), f32)
        for m, material in enumerate(_MATERIALS, start=1):
            a, b = int(bounds[m]), int(bounds[m + 1])
            if a == b:
                continue
            ids_m = ids[a:b]
            texel = _Texel(u=geo.u[a:b], v=geo.v[a:b], fp=geo.fp[a:b], axis=geo.axis[a:b], sign=geo.sign[a:b],
                           octaves=[o[a:b] for o in octaves],
                           p=lambda name, ids_m=ids_m: np.take(tab[name], ids_m, axis=-1))
            out[:, a:b] = material(texel)
        out *= geo.shade
        return out

    def _light(self, nx: np.ndarray | float, ny: np.ndarray | float, nz: np.ndarray | float) -> np.ndarray | float:
        """Lambertian sun plus ambient light, times the scene gain, for world normals (unitless)."""
        sc = self.scene
        sun = sc.sun
        return (sc.ambient + (1.0 - sc.ambient) * np.maximum(nx * sun[0] + ny * sun[1] + nz * sun[2], 0.0)) \
            * np.float32(sc.gain)

    def _footprint(self, dist: np.ndarray, cos_inc: np.ndarray) -> np.ndarray:
        """Pixel footprint on a surface (m): distance / focal, stretched at grazing incidence (cos_inc)."""
        f32 = np.float32
        return (dist * f32(1.0 / self.focal)) / np.sqrt(np.maximum(cos_inc, f32(0.03)))

    def _plane_geometry(self, C: np.ndarray, rays: tuple, pix: np.ndarray, a: int, b: int, axis: int,
                        geo: "_Geometry") -> None:
        """Face coords of the ground (axis 1: u = X, v = Z) or backdrop (axis 2: u = X, v = height) for
        pix[a:b]; both planes face the camera (normal -Y resp. -Z)."""
        if a == b:
            return
        f32 = np.float32
        p = pix[a:b]
        dx, dy, dz, norm, tb = (np.take(r, p) for r in rays)
        geo.u[a:b] = f32(C[0]) + tb * dx
        if axis == 1:
            geo.v[a:b] = f32(C[2]) + tb * dz
            cos_inc = np.abs(dy) / norm
            geo.shade[a:b] = self._light(0.0, -1.0, 0.0)
        else:
            geo.v[a:b] = -(f32(C[1]) + tb * dy)
            cos_inc = np.abs(dz) / norm
            geo.shade[a:b] = self._light(0.0, 0.0, -1.0)
        geo.fp[a:b] = self._footprint(tb * norm, cos_inc)
        geo.sign[a:b] = -1.0
        geo.axis[a:b] = axis

    def _box_geometry(self, t: int, C: np.ndarray, rays: tuple, pix: np.ndarray, ids: np.ndarray, a: int,
                      b: int, geo: "_Geometry") -> None:
        """Entry face, face coords (u along the face from an edge, v height above the bottom; top face: depth),
        footprint and light of the box pixels pix[a:b] (m)."""
        if a == b:
            return
        sc, tab = self.scene, self.tables
        f32 = np.float32
        p, ib = pix[a:b], ids[a:b]
        take = lambda name: np.take(tab[name], ib)  # noqa: E731  (per-pixel lookup of a surface table)
        dx, dy, dz, norm, tt = (np.take(r, p) for r in rays)
        # hit point relative to the box centre (float32 is enough because it is local), then into the
        # box frame (R_y^T)
        origin = np.zeros((len(sc.boxes) + _FIRST_BOX, 3), np.float64)
        origin[_FIRST_BOX:] = self.centre0 + t * self.velocity
        oc = (C[None] - origin).astype(f32)
        rx, ry, rz = (np.take(oc[:, k], ib) + tt * dk for k, dk in enumerate((dx, dy, dz)))
        c, s = take("cos"), take("sin")
        lx, ly, lz = c * rx - s * rz, ry, s * rx + c * rz
        hx, hy, hz = take("half_x"), take("half_y"), take("half_z")
        # entry face: the local coordinate closest to its half extent; one-hot masks, no branches
        qx, qy, qz = np.abs(lx) / hx, np.abs(ly) / hy, np.abs(lz) / hz
        ex = (qx >= qy) & (qx >= qz)
        ey = (qy >= qz) & ~ex
        ez = ~(ex | ey)
        sign = np.sign(ex * lx + ey * ly + ez * lz)
        geo.sign[a:b] = sign
        geo.u[a:b] = lx + hx + ex * (lz + hz - lx - hx)
        geo.v[a:b] = hy - ly + ey * (lz + hz - hy + ly)
        geo.axis[a:b] = ey + f32(2) * ez
        nlx, nly, nlz = sign * ex, sign * ey, sign * ez
        nx, ny, nz = c * nlx + s * nlz, nly, c * nlz - s * nlx
        geo.fp[a:b] = self._footprint(tt * norm, np.abs(nx * dx + ny * dy + nz * dz) / norm)
        geo.shade[a:b] = self._light(nx, ny, nz)


@dataclass(frozen=True)
class _Geometry:
    """Per-pixel surface geometry, float32 [N] unless noted: face coords u, v (m), footprint fp (m), light
    shade, face sign (+-1 along the face axis) and face axis (int8, 0/1/2 = local X/Y/Z)."""

    u: np.ndarray
    v: np.ndarray
    fp: np.ndarray
    shade: np.ndarray
    sign: np.ndarray
    axis: np.ndarray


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
    scene = _build_scene(cfg)
    renderer = _Renderer(scene)
    for t in range(cfg.frames):
        pose = _camera_pose(scene.camera, t)
        image, depth, dyn = renderer.render(t, pose)
        yield SynthFrame(image, depth, dyn, pose)


def sequence_meta(cfg: SynthConfig) -> dict:
    """The meta.json content of the sequence a config describes (without rendering it)."""
    return _meta(cfg, _build_scene(cfg))


def generate(cfg: SynthConfig) -> Sequence:
    """Render a whole sequence in memory (frames, exact depth, dynamic ids, K, poses, meta)."""
    scene = _build_scene(cfg)
    renderer = _Renderer(scene)
    f, h, w = cfg.frames, cfg.height, cfg.width
    frames = np.empty((f, h, w, 3), np.uint8)
    depth = np.empty((f, h, w), np.float32)
    dyn = np.empty((f, h, w), np.uint8)
    poses = np.empty((f, 4, 4), np.float64)
    for t in range(f):
        poses[t] = _camera_pose(scene.camera, t)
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
    h, w = ((seq_or_cfg.height, seq_or_cfg.width) if isinstance(seq_or_cfg, SynthConfig)
            else seq_or_cfg.depth.shape[1:])
    if h % 2 or w % 2:
        raise DimdeError(f"video.mp4 (mp4v) needs an even width and height, got {w}x{h}")
    _prepare_dir(out_dir, overwrite)
    if isinstance(seq_or_cfg, SynthConfig):
        cfg = seq_or_cfg
        scene = _build_scene(cfg)
        renderer = _Renderer(scene)
        f, h, w, fps = cfg.frames, cfg.height, cfg.width, cfg.fps
        K, meta = scene.K, _meta(cfg, scene)

        def frames() -> Iterator[SynthFrame]:
            for t in range(f):
                pose = _camera_pose(scene.camera, t)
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
