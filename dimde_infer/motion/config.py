"""Motion-mask settings and results (lengths in pixels of the image the masks are computed on)."""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from dimde_infer.errors import InputError
from dimde_infer.ground import GroundConfig


_DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


@dataclass(frozen=True)
class GroundBoundConfig:
    """The road's bound on static parallax (`motion.ground_bound`): margins relative, rows as shares of the
    image height, angles in degrees."""

    enabled: bool = True
    margin: float = 0.3           # a static point may lie up to 1 / (1 - margin) x the fitted road's depth
    min_parallax_px: float = 1.0  # the road's parallax below this (near the horizon) gives no bound
    top: float = 0.55             # the plane is fitted to blocks below this share of the height ...
    inlier_tol: float = 0.1       # ... within this share of its height (flow depth is noisier than a net's)
    min_inliers: float = 0.3      # ... explaining at least this share of them
    max_tilt: float = 25.0        # ... with its normal within this of the camera's down axis ...
    max_roll: float = 3.0         # ... and leaning sideways by at most this (camera roll and camber; a
                                  # street's walls pulled a free fit to 23 degrees of roll)
    # with a RoadHint (a depth map's road plane): its offset from at least this many textured road blocks
    min_road_blocks: int = 20
    min_ray: float = 0.02         # ... at least this far below the horizon (n . K^-1 x)
    road_tol: float = 0.08        # ... the depth's pixels within this many camera heights of its plane
    # the hint's plane fit in the static depth: up to 25 degrees of tilt, as the screening's, but with the
    # metric scale's looser retry when no strict plane passes (GroundConfig's default fallback: a net's road
    # is noisier than 4% of the height; Udacity clip: a plane on 131 -> 210 of 220 frames, cars found 2 -> 4
    # of 30, outside them 0.22% -> 0.31%; the generator's planar road always passes strict)
    hint_fit: GroundConfig = field(default_factory=lambda: GroundConfig(max_tilt=25.0, max_roll=None))
    # the hint's normal made perpendicular to the pose's translation: the car drives on the road, so its
    # plane contains the direction of travel and its horizon passes through the epipole. A net's depth of a
    # squashed frame pitches its road plane (Udacity 16:9: 17 degrees), which raised the horizon over the
    # trees beside the cars and masked them (with --motion-fit aspect: 2.12% -> 0.55% outside the cars)
    along_travel: bool = True
    # what stands on the road (the hint's inverse depth within contact_tol, relative, of its foot pixel's,
    # `contact.foot_rows`) is bounded by the road's parallax at its foot, from below and (contact_ceiling)
    # from above: no nearer than (1 + margin) x its foot (a car closing in: oncoming, or slower ahead).
    # Generator tune seeds 20003-20005 (--no-contact -> 0.05 / 0.1): mixed IoU 0.387 -> 0.409 / 0.426,
    # vehicles 0.010 -> 0.049 / 0.077, same speed 0 -> 0.038 / 0.040 at precision 0.97-1.0; the Udacity
    # clip one more car (8 of 30) at 0.55% -> 0.75% / 1.10% outside the cars (the squashed net's roadside
    # depth stands where it is road)
    contact: bool = True
    contact_tol: float = 0.05
    contact_ceiling: bool = True


@dataclass(frozen=True)
class NearerConfig:
    """The depth path's nearer-static-surface test (`nearer.drop_nearer_static`): inverse-depth factors
    (> 1: nearer) a flagged object's rigid warp is tried at, and what the road below must show."""

    enabled: bool = True
    factors: tuple[float, ...] = (1.25, 1.6, 2.0, 2.5, 3.2, 4.0)   # up to max_nearer's 4
    min_columns: int = 3          # columns with road below the object needed for the road's verdict
    smooth_px: int = 5            # box filter (px) on the per-pixel warp error before the object's mean


@dataclass(frozen=True)
class MotionConfig:
    """Motion-mask settings; all lengths in pixels of the image passed in (the net size at run time)."""

    dis_preset: str = "fast"          # OpenCV DIS preset: "ultrafast" | "fast" | "medium"
    dis_finest_scale: int | None = None  # override the preset's finest pyramid level (0 = full size)
    t_motion: float = 1.0             # threshold on the ego-compensated residual (px) ...
    t_rel: float = 0.15               # ... plus this fraction of the static parallax |d| (flow error grows with |d|)
    max_parallax_frac: float = 0.04   # static parallax above this fraction of the width is not judged
                                      # (DIS loses such large motions, e.g. the road at the image bottom)
    open_px: int = 3                  # morphological opening kernel (px), removes speckles; 0 = off
    close_px: int = 7                 # morphological closing kernel (px), fills holes; 0 = off
    min_area_px: int = 48             # smallest object kept (px) ...
    min_area_frac: float = 0.001      # ... or this fraction of the image, whichever is larger
    ransac_px: float = 1.0            # RANSAC inlier threshold (px, point to epipolar line)
    ransac_prob: float = 0.999        # RANSAC confidence
    ransac_max_iters: int = 500       # RANSAC iteration cap
    ransac_method: str = "usac"       # "usac" (OpenCV USAC: RANSAC with local optimisation) or "ransac"
    max_vote_points: int = 64         # inliers used for the cheirality vote among E's four poses
    grid_step: int = 8                # spacing of the flow correspondences used for the pose (px) ...
    corner_texture: float = 1.0       # ... of which only those at corners (the square root of the smaller
                                      # eigenvalue of the grey image's structure tensor, grey levels / px):
                                      # flow is fixed in both directions only there, and sky or blank road
                                      # flow made the pose slide sideways (Udacity clip: |t_x| > 0.5 in 132
                                      # of 220 pairs with every point of a 16-px grid, 44 with these two);
                                      # 0 = every point
    border_px: int = 8                # margin left out of the correspondence grid (px)
    min_points: int = 24              # fewest correspondences for an essential matrix
    min_inlier_ratio: float = 0.35    # below this the pose is rejected (fallback: raw magnitude)
    min_parallax: float = 0.5         # median flow / parallax (px) below which the camera is "not moving"
    residual_step: int = 4            # residual and mask are computed on step x step blocks (DIS "fast"
                                      # estimates flow at 1/4 size anyway), then upsampled
    aperture: bool = True             # count only the residual across image edges (structure tensor)
    min_texture: float = 1.0          # gradient strength (grey levels / px) below which flow is not
                                      # trusted (sky, blank walls); 0 = off (needs aperture)
    connectivity: int = 8             # connected-component connectivity (4 or 8)
    # below the horizon nothing static lies beyond the road: flow short of the road's parallax is a mover
    # (cars at the camera's speed, cars ahead pulling away); the plane from the flow (motion.ground_bound)
    ground_bound: GroundBoundConfig = field(default_factory=GroundBoundConfig)
    # --- with a depth map (estimate_motion(..., depth=...)) ---
    t_motion_depth: float = 2.0       # photometric=False only: threshold on the DIS-vs-rigid flow residual
    t_rel_depth: float = 0.15         # (px) plus this fraction of the rigid parallax (or the depth's error)
    fit_max_points: int = 1000        # blocks used for the translation-scale fit
    fit_iters: int = 4                # its Gauss-Newton iterations (0 = scale along the E translation only)
    fit_cauchy_px: float = 1.0        # Cauchy scale (px) of its robust weights
    depth_tol_min: float = 0.03       # relative depth error tolerated at least (photometric test) ...
    depth_tol_gain: float = 1.5       # ... or this multiple of the error measured on the static scene
    depth_tol_max: float = 0.3        # ... at most
    photometric: bool = True          # the rigid-warp photometric test (needs depth)
    depth_union: bool = True          # ... joined by the depth-free half-line test's detections (with
                                      # the photometric test only)
    t_photo: float = 1.0              # its threshold: block-mean error (grey levels) ...
    photo_noise_gain: float = 3.0     # ... or this multiple of the median block error (image noise; with
                                      # the flow reference, of what is left above it)
    photo_scale: int = 2              # first pass: every photo_scale-th pixel (tolerates photo_scale / 2 px)
    photo_screen: float = 0.7         # second pass at full size where the first exceeds this x the threshold
    photo_screen_blocks: int = 6      # ... in at least this many blocks close together
    # the error the rigid warp adds over the DIS-flow warp's (less this multiple of it) is what counts:
    # image noise, compression and what no warp explains cost both alike; 0 = off
    photo_flow_gain: float = 1.0
    photo_flow_cap: float = 4.0       # ... by at most this many grey levels (a mover the flow did not follow
                                      # costs more)
    # the depth is not trusted where the flow puts a block this many times nearer than it (along the
    # epipolar line: an object closing at more than max_nearer - 1 times the camera's speed, or a static
    # surface the net put far; Udacity clip: the masked roadside's flow is 3-13x its depth's, outside
    # the cars 1.9% -> 1.0%; oncoming traffic at the camera's speed is 2x): the photometric test does not
    # judge it; 0 = off
    max_nearer: float = 4.0
    # depth path: drop the objects that a static surface nearer than the depth, standing on the road
    # below, explains (thin near posts the net puts at the wall's depth behind them; `nearer`)
    nearer: NearerConfig = field(default_factory=NearerConfig)
    occlusion_margin: float = 0.1     # relative inverse-depth margin of the occlusion (z-buffer) test
    depth_refine: bool = True         # snap each object to its depth-consistent pixels ...
    refine_grow_px: int = 8           # ... within this margin (px) of its box
    refine_tol: float = 0.05          # ... and this relative inverse-depth tolerance

    def __post_init__(self) -> None:
        """Reject settings the block and grid arithmetic cannot use, with a one-line message."""
        if self.residual_step < 1 or self.photo_scale < 1 or self.residual_step % self.photo_scale:
            raise InputError(f"photo_scale ({self.photo_scale}) must be >= 1 and divide residual_step "
                             f"({self.residual_step})")
        if self.corner_texture < 0:
            raise InputError(f"corner_texture must be >= 0, got {self.corner_texture}")

    def min_area(self, height: int, width: int) -> int:
        """Smallest kept object area (pixels) for an image of height x width pixels."""
        return int(max(self.min_area_px, round(self.min_area_frac * height * width)))


@dataclass(frozen=True)
class DepthGateConfig:
    """When the flow-only path hands a frame to the depth-aware test (`residual.depth_gate`): the static
    depth must explain the flow within the depth test's tolerance cap and with at most `skill` times the
    error a constant depth leaves (so a depth that knows nothing, e.g. an untrained net's, never passes)."""

    enabled: bool = True        # --no-depth-gate: off
    skill: float = 0.5          # error ratio against a constant depth's (unitless)
    # a gated frame also keeps the flow-only test's objects from the gap pair (twice the parallax of the
    # depth-aware test's pair: cars at the camera's speed); False: the depth-aware test's alone
    join_flow: bool = True


@dataclass(frozen=True)
class MotionObject:
    """One moving object: its label in `labels`, area (pixels) and bbox (x0, y0, x1, y1) inclusive (pixels)."""

    label: int
    area: int
    bbox: tuple[int, int, int, int]


@dataclass
class EgoMotion:
    """Relative camera motion between the two frames and what the depth path measured (pixels of the
    motion image unless said). X_prev = R X_cur + t with |t| = 1 (scale unknown)."""

    mode: str = "magnitude"            # "essential" (pose used), "rotation" (only rotating), "magnitude"
    used: bool = False                 # a pose was estimated
    inlier_ratio: float = 0.0          # RANSAC inliers among the grid correspondences
    n_points: int = 0                  # grid correspondences inside both images
    median_flow_px: float = 0.0        # median flow length (px)
    parallax_px: float = 0.0           # median flow length after removing the rotation (px)
    R: np.ndarray | None = None        # float64 3x3
    t: np.ndarray | None = None        # float64 [3], unit
    reason: str | None = None          # why the pose was not used
    ground_bound: bool = False         # a road plane (a depth map's or the flow's) bounded the static parallax
    # --- filled by the depth path (estimate_motion with depth) ---
    depth_scale: float | None = None   # |t| in the depth's units
    t_depth: np.ndarray | None = None  # float64 [3], t in the depth's units
    depth_rel_err: float = 0.0         # the depth's relative error measured on the static scene
    depth_tol: float | None = None     # relative depth error the photometric test tolerates
    photo_threshold: float | None = None  # its threshold (grey levels)


@dataclass
class MotionResult:
    """Output of `estimate_motion` (all arrays on the current frame's H x W grid)."""

    flow: np.ndarray          # float32 [H, W, 2], pixels, cur(x) ~ prev(x + flow(x))
    residual: np.ndarray      # float32 [H, W], pixels, ego-motion compensated (flow test)
    mask: np.ndarray          # uint8 [H, W], 0/1, after morphology and the area filter
    labels: np.ndarray        # int32 [H, W], 0 = static, 1..k = objects
    objects: list[MotionObject]
    ego: EgoMotion = field(default_factory=EgoMotion)
    timings: dict = field(default_factory=dict)  # milliseconds per stage and "total"
