"""Scene description: scenarios, SynthConfig, camera path (randomised training cameras), buildings and moving objects."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from dimde_infer.errors import DimdeError

from .road import MAX_CURVATURE, MAX_GRADE, Road


FORMAT = "dimde-synth/1"


CLASSES = ("vehicle", "pedestrian", "animal")


SPEEDS = ("low", "medium", "high")
LAYOUTS = ("street", "varied")          # SynthConfig.layout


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
    # "street": buildings in a near-continuous row on both sides (the scenario tables use it); "varied":
    # each side is a row, a row set far back or open ground, rows break for cross streets and open lots,
    # and the backdrop stands 40-200 m away, so far structure (25-80 m) is seen, as on real roads (a
    # backdrop beyond max_depth gets depth 0, i.e. trains as sky, like a real horizon's)
    layout: str = "street"
    # boxes (buildings, poles, moving objects) cast sun shadows on the ground: the shadowed road keeps only
    # the ambient light (a shadow lies on the road: its depth is the road's, its pixels are not an object)
    shadows: bool = False
    # real-photo detail textures (synth/photos.py): image files, videos or folders of images whose tiles
    # modulate the surfaces' procedural colour; () = procedural only
    photos: tuple[str, ...] = ()
    # cars parked along both curbs (static vehicles, dynamic id 0): each side fills a share of its 6 m curb
    # slots drawn uniformly in 0..parked_cars; 0 = none
    parked_cars: float = 0.0
    # the road bends: each scene's curvature (1/m, synth/road.py) is drawn uniformly in -curve..curve by its
    # seed (its own random stream: the rest of the scene is the seed's straight one, bent); 0 = straight
    curve: float = 0.0
    # the road's grade changes ahead: each scene's grade (rise per metre, up or down) is drawn uniformly in
    # -grade..grade by its seed, reached over a vertical curve that starts -10..60 m from the first camera
    # (synth/road.py); buildings stand vertical on it, the camera pitches with it; 0 = flat
    grade: float = 0.0

    def __post_init__(self) -> None:
        """Reject values that cannot make a sequence, with a one-line message."""
        if isinstance(self.grade, bool) or not isinstance(self.grade, (int, float)) \
                or not 0.0 <= self.grade <= MAX_GRADE:
            raise DimdeError(f"grade must be a rise per metre in 0..{MAX_GRADE}, got {self.grade!r}")
        if isinstance(self.curve, bool) or not isinstance(self.curve, (int, float)) \
                or not 0.0 <= self.curve <= MAX_CURVATURE:
            raise DimdeError(f"curve must be a curvature in 0..{MAX_CURVATURE:g} 1/m (a radius of at least "
                             f"{1 / MAX_CURVATURE:.0f} m), got {self.curve!r}")
        if isinstance(self.parked_cars, bool) or not isinstance(self.parked_cars, (int, float)) \
                or not 0.0 <= self.parked_cars <= 1.0:
            raise DimdeError(f"parked_cars must be a share in 0..1, got {self.parked_cars!r}")
        if not isinstance(self.photos, (tuple, list)) or not all(isinstance(p, str) and p for p in self.photos):
            raise DimdeError(f"photos must be a list of file or folder paths, got {self.photos!r}")
        object.__setattr__(self, "photos", tuple(self.photos))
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
        if self.layout not in LAYOUTS:
            raise DimdeError(f"unknown layout {self.layout!r}; choose one of: {', '.join(LAYOUTS)}")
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
    velocity (m/frame, world; a riding mover's height follows the road instead), kind, dynamic id (0 static),
    colours and texture salt."""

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
    ride: bool = False                    # a mover whose height follows the road's profile (render.centres)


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
    road: Road = Road()                   # the path follows the road's centreline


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
    shadows: bool = False
    photos: tuple[str, ...] = ()
    road: Road = Road()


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


# the scenarios a training set cycles through, in order (scripts/render_training_set.sh, the streamed data)
TRAINING_SCENARIOS = ("mixed", "static", "targets3", "targets5", "speed-low", "speed-medium", "speed-high",
                      "vehicle", "pedestrian", "animal", "targets10", "same-speed")


def training_config(seed: int, index: int, base: SynthConfig = SynthConfig(frames=12),
                    ranges: CameraRanges = CameraRanges()) -> SynthConfig:
    """The training sequence of a seed, as `dimde-synth --random-camera` renders it: `base` (size, length,
    layout) with the seed, the index-th scenario of TRAINING_SCENARIOS (cyclic) and a randomised camera."""
    scenario = TRAINING_SCENARIOS[index % len(TRAINING_SCENARIOS)]
    return dataclasses.replace(base, seed=seed, scenario=scenario, **random_camera(seed, ranges))


def intrinsics(cfg: SynthConfig) -> np.ndarray:
    """Pinhole K (pixels, float64 [3,3]) with the principal point at the image centre."""
    fx = cfg.fx_ratio * cfg.width
    fy = fx if cfg.fy_ratio is None else cfg.fy_ratio * cfg.height
    return np.array([[fx, 0.0, 0.5 * cfg.width], [0.0, fy, 0.5 * cfg.height], [0.0, 0.0, 1.0]])


def _make_camera(cfg: SynthConfig, rng: np.random.Generator, road: Road = Road()) -> _Camera:
    """Random wobble of the driving camera along the road (amplitudes in metres and radians, periods in frames)."""
    periods = tuple(float(p) for p in rng.uniform([25, 17, 30, 40], [60, 35, 70, 90]) * cfg.fps / 10.0)
    phases = tuple(float(p) for p in rng.uniform(0, 2 * math.pi, 4))
    return _Camera(speed=cfg.camera_speed, height=cfg.camera_height, sway=float(rng.uniform(0.03, 0.15)),
                   bounce=float(rng.uniform(0.005, 0.02)), yaw_amp=math.radians(rng.uniform(0.3, 1.0)),
                   pitch_amp=math.radians(rng.uniform(0.1, 0.4)),
                   pitch0=-math.radians(cfg.camera_pitch), periods=periods, phases=phases, road=road)


def _camera_pose(cam: _Camera, t: float) -> np.ndarray:
    """Camera-to-world pose (float64 [4,4], metres) at frame t: forward motion along the road plus wobble."""
    w = [math.sin(2 * math.pi * t / p + ph) for p, ph in zip(cam.periods, cam.phases)]
    along = cam.speed * t
    x, z = cam.road.to_world(cam.sway * w[0], along)
    yaw, pitch = cam.road.heading(along) + cam.yaw_amp * w[2], cam.pitch0 + cam.pitch_amp * w[1]
    if cam.road.grade:
        pitch += math.atan(cam.road.rise_rate(z))                     # +: up, with the road
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    r_yaw = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    r_pitch = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    pose = np.eye(4)
    pose[:3, :3] = r_yaw @ r_pitch
    pose[:3, 3] = [x, -cam.height + cam.bounce * w[3] - cam.road.rise(z), z]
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


def _side_style(rng: np.random.Generator, layout: str) -> tuple[bool, tuple[float, float], float]:
    """One side of a street: (has buildings, setback range beyond the sidewalk in metres, chance of a
    long break before each building)."""
    if layout == "street":
        return True, (0.3, 9.0), 0.0
    style = rng.choice(3, p=(0.5, 0.25, 0.25))            # a row / a row set far back / open ground
    return bool(style != 2), ((0.3, 9.0) if style == 0 else (8.0, 40.0)), 0.15


def _along(road: Road, lateral: float, y: float, z: float) -> tuple[tuple[float, float, float], float]:
    """World centre (m) and yaw (rad) of a box `lateral` m right of the road's centreline at distance z (m),
    facing along the road."""
    x, zw = road.to_world(lateral, z)
    return (x, y, zw), road.heading(z)


def _stand(road: Road, centre: tuple[float, float, float], half: tuple[float, float, float], yaw: float
           ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Centre and half extents (m) of a box given standing on the plane Y = 0, stretched down to stand on
    the road's profile: its bottom at the lowest ground under its footprint, its top its height above the
    highest (a wall on a slope reaches into the ground, which hides it; it never floats)."""
    if road.grade == 0.0:
        return centre, half
    fz = _footprint_half(half, yaw)[1]
    r = (road.rise(centre[2] - fz), road.rise(centre[2] + fz))
    bottom, top = -min(r), -max(r) - 2.0 * half[1]
    return (centre[0], 0.5 * (bottom + top), centre[2]), (half[0], 0.5 * (bottom - top), half[2])


def _make_buildings(rng: np.random.Generator, z_min: float, z_max: float, layout: str = "street",
                    road: Road = Road()) -> list[_Box]:
    """Static buildings along both sides of the road between z_min and z_max (metres along it)."""
    boxes: list[_Box] = []
    for side in (-1.0, 1.0):
        built, setback, long_break = _side_style(rng, layout)
        z = z_min if built else z_max
        while z < z_max:
            if rng.random() < 0.2:
                z += float(rng.uniform(2.0, 8.0))            # a gap between buildings
            if long_break > 0 and rng.random() < long_break:
                z += float(rng.uniform(12.0, 60.0))          # a cross street or an open lot
            length = float(rng.uniform(6.0, 22.0))
            inner = SIDEWALK_OUTER + float(rng.uniform(*setback))
            thick = float(rng.uniform(8.0, 14.0))
            height = float(rng.uniform(4.0, 22.0))
            centre, yaw = _along(road, side * (inner + 0.5 * thick), -0.5 * height, z + 0.5 * length)
            centre, half = _stand(road, centre, (0.5 * thick, 0.5 * height, 0.5 * length), yaw)
            boxes.append(_Box(centre0=centre, half=half, yaw=yaw,
                              velocity=(0.0, 0.0, 0.0), kind=_KIND_BUILDING, dyn_id=0,
                              colour=_jitter_colour(rng, _BUILDING_COLOURS),
                              colour2=_jitter_colour(rng, _BUILDING_COLOURS * 0.35),
                              variant=int(rng.integers(3)), period=float(rng.uniform(2.4, 4.0)),
                              salt=int(rng.integers(1, 2**31))))
            z += length
        # lamp posts on the sidewalk every ~25 m (thin static structures)
        z = z_min + float(rng.uniform(0, 25))
        while z < z_max:
            centre, yaw = _along(road, side * 7.55, -2.5, z)
            centre, half = _stand(road, centre, (0.09, 2.5, 0.09), yaw)
            boxes.append(_Box(centre0=centre, half=half, yaw=yaw,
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


PARKED_SLOT = 6.0                     # metres of curb per parked car


def _make_parked(cfg: SynthConfig, z_min: float, z_max: float, road: Road = Road()) -> list[_Box]:
    """Static cars parked along both curbs from z_min to z_max (m along the road), nose along the road, wheels
    on the road by the curb; their own random stream (the seed's other content is unchanged)."""
    if cfg.parked_cars <= 0:
        return []
    rng = np.random.default_rng([cfg.seed, 0xCA25])
    boxes: list[_Box] = []
    w, h, length = CLASS_SIZE["vehicle"]
    for side in (-1.0, 1.0):
        share = float(rng.uniform(0.0, cfg.parked_cars))
        for z in np.arange(z_min, z_max, PARKED_SLOT):
            if rng.random() >= share:
                continue
            half = (0.5 * w * float(rng.uniform(0.9, 1.1)), 0.5 * h * float(rng.uniform(0.9, 1.15)),
                    0.5 * length * float(rng.uniform(0.9, 1.15)))
            yaw = math.radians(float(rng.uniform(-3.0, 3.0))) + (math.pi if rng.random() < 0.5 else 0.0)
            fx, fz = _footprint_half(half, yaw)
            x = side * (ROAD_HALF - 0.25 - fx - float(rng.uniform(0.0, 0.3)))
            # inside its own slot with 0.2 m to spare at either end: neighbours never touch
            centre, heading = _along(road, x, -half[1], float(z + rng.uniform(fz + 0.2, PARKED_SLOT - fz - 0.2)))
            centre, half = _stand(road, centre, half, yaw + heading)
            boxes.append(_Box(centre0=centre, half=half, yaw=yaw + heading, velocity=(0.0, 0.0, 0.0),
                              kind=_KIND_VEHICLE,
                              dyn_id=0, colour=_jitter_colour(rng, _CAR_COLOURS),
                              colour2=_jitter_colour(rng, _CLOTH_COLOURS), variant=int(rng.integers(3)),
                              period=float(rng.uniform(0.15, 0.4)), salt=int(rng.integers(1, 2**31)),
                              info={"class": "vehicle", "parked": True}))
    return boxes


def _track(road: Road, pos: tuple[float, float, float], road_yaw: float, v: float, motion: str,
           half: tuple[float, float, float], t_mid: float) -> tuple[np.ndarray, float, np.ndarray]:
    """A mover's straight track from its proposal in road coordinates (lateral, -, along; m) at frame t_mid:
    (world centre at frame 0 [3] m, world yaw rad, velocity [3] m/frame along the road's tangent there;
    its height rides the grade's profile, `_Box.ride`)."""
    (x_mid, _, z_mid), heading = _along(road, pos[0], -half[1], pos[2])
    yaw = road_yaw + heading
    if motion == "same-speed":
        v *= math.hypot(1.0, road.curvature * pos[2])      # keeps pace with the camera's advance along Z
    vel = np.array([math.sin(yaw), 0.0, math.cos(yaw)]) * v
    p0 = np.array([x_mid, -half[1], z_mid]) - vel * t_mid
    p0[1] -= road.rise(p0[2])                               # on the ground at frame 0 (and riding it after)
    return p0, yaw, vel


LANE_DRIFT = 0.75      # m: how far a mover along the road may drift across it (a car's room in its lane)


def _keeps_to_road(road: Road, track: np.ndarray, half: tuple[float, float, float], road_yaw: float,
                   motion: str) -> bool:
    """Whether a straight track (centres [F, 3], m) stays on the road: clear of the lamp posts and, for
    movers along or against the road, in its lane on a bend."""
    lateral = road.lateral(track[:, 0], track[:, 2])
    if np.any(np.abs(lateral) + _footprint_half(half, road_yaw)[0] > SIDEWALK_OUTER - 0.3):
        return False                                          # would walk into a lamp post or a building
    # on a bend, the tangent must not leave its lane
    return motion == "across" or not road.curvature or float(np.ptp(lateral)) <= LANE_DRIFT


def _make_objects(cfg: SynthConfig, rng: np.random.Generator, poses: np.ndarray, K: np.ndarray,
                  obstacles: tuple[_Box, ...] = (), road: Road = Road()) -> list[_Box]:
    """Moving objects placed by rejection sampling: no collisions with the camera car, each other, buildings
    or the static obstacles (parked cars). On a curved road an object is placed and headed in road
    coordinates at its middle frame and moves straight along that heading (the tangent)."""
    n, classes, speeds, same = _resolve_objects(cfg, rng)
    frames = np.arange(cfg.frames, dtype=np.float64)
    cam_track = (poses[:, :3, 3], (0.9 + 0.3, 2.0 + 0.8))      # the camera's car, with a margin
    need = max(1, min(int(math.ceil(0.4 * cfg.frames)), 20))
    placed: list[tuple[np.ndarray, tuple[float, float]]] = [
        (np.repeat(np.array(b.centre0)[None], cfg.frames, 0), _footprint_half(b.half, b.yaw)) for b in obstacles]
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
            pos, road_yaw, v, motion = _propose(cls, spd, same and i == 0, cfg, rng, cam_z_mid, t_mid)
            p0, yaw, vel = _track(road, pos, road_yaw, v, motion, half, t_mid)
            if motion == "same-speed" and road.curvature == 0.0 and road.grade == 0.0:
                p0 = np.array([pos[0], -half[1], poses[0, 2, 3] + (pos[2] - cam_z_mid)])
                vel = np.array([0.0, 0.0, v])
            track = p0[None] + frames[:, None] * vel[None]
            fp = _footprint_half(half, yaw)
            if not _keeps_to_road(road, track, half, road_yaw, motion):
                continue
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
                "rides_profile": bool(road.grade),
                "size_m": [2 * half[0], 2 * half[1], 2 * half[2]], "yaw_rad": yaw,
                "position0_m": [float(x) for x in p0], "velocity_m_per_frame": [float(x) for x in vel],
                "visible_frames": vis}
        boxes.append(_Box(centre0=tuple(float(x) for x in p0), half=half, yaw=yaw,
                          velocity=tuple(float(x) for x in vel), kind=_CLASS_KIND[cls], dyn_id=k,
                          colour=_jitter_colour(rng, palette), colour2=_jitter_colour(rng, _CLOTH_COLOURS),
                          variant=int(rng.integers(3)), period=float(rng.uniform(0.15, 0.4)),
                          salt=int(rng.integers(1, 2**31)), info=info, ride=True))
    return boxes


def _build_scene(cfg: SynthConfig) -> _Scene:
    """The static street, camera path, lighting and moving objects for a config (deterministic by seed)."""
    seeds = np.random.SeedSequence(cfg.seed).spawn(4)
    rng_cam, rng_bld, rng_light, rng_obj = (np.random.default_rng(s) for s in seeds)
    curvature = float(np.random.default_rng([cfg.seed, 0xC0E5]).uniform(-cfg.curve, cfg.curve)) if cfg.curve else 0.0
    rng_grade = np.random.default_rng([cfg.seed, 0x6AADE])
    grade = float(rng_grade.uniform(-cfg.grade, cfg.grade)) if cfg.grade else 0.0
    road = Road(curvature, grade, float(rng_grade.uniform(-10.0, 60.0)), float(rng_grade.uniform(15.0, 60.0)))
    cam = _make_camera(cfg, rng_cam, road)
    K = intrinsics(cfg)
    poses = np.stack([_camera_pose(cam, t) for t in range(cfg.frames)])
    z_last = float(poses[-1, 2, 3])
    distance = cfg.backdrop_distance
    if cfg.layout == "varied" and distance > 0:
        distance = float(rng_bld.uniform(40.0, 200.0))
    backdrop_z = z_last + distance if distance > 0 else None
    z_far = backdrop_z if backdrop_z is not None else z_last + cfg.max_depth
    buildings = _make_buildings(rng_bld, -40.0, z_far, cfg.layout, road)
    skyline = tuple((float(a), float(f), float(p)) for a, f, p in zip(
        rng_light.uniform(0.5, 4.0, 3), rng_light.uniform(0.01, 0.08, 3), rng_light.uniform(0, 2 * math.pi, 3)))
    skyline_base = float(rng_light.uniform(4.0, 14.0))
    elev, azim = math.radians(rng_light.uniform(25, 65)), rng_light.uniform(0, 2 * math.pi)
    sun = (math.cos(elev) * math.sin(azim), -math.sin(elev), math.cos(elev) * math.cos(azim))
    ambient = float(rng_light.uniform(0.45, 0.62))
    gain = cfg.lighting * float(rng_light.uniform(0.85, 1.15))
    ground_salt = int(rng_light.integers(1, 2**31))
    noise_seed = int(rng_light.integers(0, 2**31))
    parked = _make_parked(cfg, -20.0, min(z_far, z_last + cfg.max_depth), road)
    objects = _make_objects(cfg, rng_obj, poses, K, tuple(parked), road)
    return _Scene(height=cfg.height, width=cfg.width, K=K, camera=cam, boxes=tuple(buildings + parked + objects),
                  backdrop_z=backdrop_z, skyline=skyline, skyline_base=skyline_base, sun=sun, ambient=ambient,
                  gain=gain, ground_salt=ground_salt, noise_seed=noise_seed,
                  max_depth=cfg.max_depth, shadows=cfg.shadows, photos=cfg.photos, road=road)
