"""Moving-object masks from optical flow with ego-motion compensation (NumPy + OpenCV, no torch).

Pipeline per frame pair (previous frame t-1, current frame t; the runtime and the trainer both call
`estimate_motion`):

1. Dense flow with OpenCV DIS on frame t's grid, pointing into frame t-1:
   ``cur(x) ~ prev(x + flow(x))`` (pixels).
2. Ego-motion: the flow sampled on a grid gives correspondences ``x_cur -> x_prev``; an essential
   matrix by RANSAC with the intrinsics K and its decomposition (cheirality vote) give the relative
   pose ``X_prev = R X_cur + t`` (|t| = 1, scale unknown).
3. Residual without depth (pixels, in the previous image): remove the rotation, ``q = K R K^-1 x`` is
   where a point at infinity lands; a static point of any positive depth lands on the half-line from
   ``q`` towards the epipole ``e = K t`` (for forward motion, on the segment ``[q, e]``). The residual
   is the distance of ``x + flow(x)`` to that half-line: its component across the epipolar line (the
   one-sided epipolar distance in the previous image: only the flow end point is noisy) and its
   component along the line pointing the wrong way (the cue for a car ahead pulling away). It is
   measured through the local structure tensor (only the component across image edges counts: the
   aperture problem); untextured pixels and static parallax too large for DIS are not judged. It is
   computed on ``residual_step`` blocks (DIS "fast" works at 1/4 size anyway).
   Below the horizon the road bounds the half-line (`ground_bound`, plane + parallax): nothing static
   lies beyond the road along its ray, so flow short of the road's parallax there (less a 30% margin)
   is a mover: a car at the camera's speed or one ahead pulling away slowly. The road plane comes from
   a `RoadHint` (the runtime: the static depth's plane and road pixels; the offset from the road's own
   flow), else from the flow's own inverse depth; no plane, no bound. The hint's plane is held to
   contain the pose's translation (the car drives on the road: its horizon passes through the epipole).
   With the hint's feet (`contact`: what the static depth shows standing on the road, and on which road
   row) a standing pixel is bounded by the road at its foot, not along its own ray: from below (a car
   at the camera's speed over its whole height) and from above (no nearer than its foot: a car closing
   in), the depth used only to say what stands where.
   Fallbacks: camera barely moving (median flow < ``min_parallax``): raw flow magnitude (paper
   Sec. 3.1.1); camera only rotating: rotation-compensated magnitude; RANSAC failing: raw magnitude.
4. With a depth map of the current frame (any global scale, e.g. the static net's depth):
   a. scale: the translation K t in the depth's units is fitted robustly (median scale along the
      essential-matrix translation, then Gauss-Newton with Cauchy weights) so that the rigid flow of
      the depth matches the observed flow on the static majority; this absorbs the depth's global
      scale exactly (depth x 1.7 gives the same mask);
   b. the depth's own error is measured on the static scene (`depth_error_ratio`: ~0.05 with exact
      depth, the flow's own error; more with a net's depth) and sets the tolerance of c.;
   c. photometric test (the cue that decides, with the half-line test's detections joined): the previous
      frame, sampled where the *rigid* flow sends
      each pixel, must match the current frame (colour, sampling-insensitive, tolerant to the measured
      depth error along the epipolar line; disocclusions beside poles and corners masked by a z-buffer;
      every 2nd pixel first, then full size around candidates). What the DIS-flow warp cannot explain
      either (compression banding in a blank sky, a light change) is taken off, up to 4 grey levels
      (`photo_flow_gain`, `photo_flow_cap`; Udacity clip: masked area outside the cars 5.2% -> 1.9%),
      and a block whose flow puts it over 4x nearer than its depth is not judged
      (`max_nearer`: no mover closes that fast; a net's too-far roadside does; 1.9% -> 1.0%).
      DIS cannot replace the rigid warp: it follows the
      background over small moving objects (their DIS flow error is ~7 px median on the generator), so
      their flow looks static although their pixels do not move as their depth predicts. The DIS flow
      against the rigid flow is still the `residual` output (and decides with photometric=False), but
      it fires at depth edges, where DIS smooths, and added nothing on the generator. The depth-free
      test of step 3 (road bound included) joins in (`depth_union`): it finds crossing and fast objects
      where the depth is wrong (tune seeds with the net's depth: IoU 0.25 -> 0.29, mixed 0.36 -> 0.48);
   d. after segmentation each object snaps to the depth-consistent pixels connected to its detection
      (`refine_with_depth`): fills untextured insides, trims the background the block grid added;
   e. an object that a static surface nearer than its depth explains, where the road below it is that
      near, is dropped (`nearer`: thin posts the net put at the wall's depth; oncoming traffic, whose
      road is at its depth, stays; tune seeds 20003-20009, eleven mover scenarios: mask IoU and
      precision up in each, mean IoU 0.280 -> 0.306, recall within 0.007).
5. Paper Sec. 3.1.1: M_dyn = |F| > T_motion; ours thresholds the ego-compensated residual (or the
   photometric error) instead, then a morphological open/close and connected components with a
   minimum area give the objects.

Measured at 192 x 640 on the generator (`estimate_motion` alone: no screening or persistence; DIS flow,
seeds 0-5, frames 1-7, mask IoU pooled over frames, against all true moving objects): without depth
0.11 (mixed), 0.13 (targets5), 0.21 (speed-high), 0.04 (same-speed); with the generator's depth
(identical with depth x 1.7) 0.46, 0.45, 0.60, 0.49; with that depth blurred, 10 % wrong (smooth field)
and x 1.7, 0.30, 0.22, 0.34, 0.19. Static scenario: 0.16 % of static pixels flagged with depth (objects
on 26 % of frames: the joined half-line test's), 0.67 % without (81 %: the road plane fitted to the
flow; the runtime takes it from the static depth and screens the objects). About 40 % of the object
frames move less than 1 px against their rigid flow (slow or far objects), which two frames cannot
show; on the others the IoU is 0.52 / 0.61 / 0.63 / 0.48.

Limitations (the hard case; docs/ARCHITECTURE.md, "Motion"): without depth, an object moving along its own
epipolar line in the static direction (oncoming traffic, traffic ahead slower than the camera) looks
like a static point at another depth and is not found unless the static depth shows it standing on the
road (the foot's bound); only crossing objects, objects pulling away and (with the road's bound) objects
that would have to lie beyond the road are. Without a foot the bound sees the lower part of an object
(near the horizon the road's parallax is under a pixel), and DIS smears it onto the road just below. With depth, an object's image motion must differ from its
rigid motion by more than about a pixel and it must be textured enough for the photometric test;
where the depth itself is wrong (a net's "hole" at a same-speed car) the test sees what the depth says.
DIS also loses large displacements near the image bottom.


Modules (one idea each): config (settings, results), flow (DIS), ego (essential matrix, pose),
residual (ego-compensated residual on blocks), ground_bound (the road's bound on static parallax), contact
(where what stands on the road stands), rigid (depth path: scale fit, depth error, z-buffer),
photometric (rigid-warp test), segment (objects, resizing, net channels); `estimate_motion` runs them
(`motion_front` alone gives steps 1-2, for a caller whose depth comes later).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
from dimde_infer.errors import InputError

from .config import EgoMotion, GroundBoundConfig, MotionConfig, MotionObject, MotionResult, _DIS_PRESETS  # noqa: F401
from .flow import FlowEstimator, _check_pair, compute_flow, to_gray  # noqa: F401
from .ego import _apply_homography, _cross, _depth_signs, _grid_correspondences, _pose_from_essential, corner_strength, estimate_ego  # noqa: F401
from .residual import _Blocks, _Residual, _aperture_norm, _blocks, _half_line_offset, _residual_blocks, _rigid_residual, _structure_tensor, _upsample, ego_residual, half_line_distance  # noqa: F401
from .rigid import _block_coords, _fit_mask, _rigid_points, _rotated_rays, depth_error_ratio, fit_translation, inverse_depth, occluded_in_previous  # noqa: F401
from .nearer import drop_nearer_static  # noqa: F401
from .photometric import _brightness_offset, _channel_max, _half_sample_error, _half_sample_range, _rigid_warps, _screened_boxes, _window_error, photo_threshold, photometric_residual  # noqa: F401
from .ground_bound import RoadHint, road_hint  # noqa: F401
from .segment import _kernel, motion_channels, resize_labels, resize_motion, motion_threshold, objects_from_labels, reference_index, refine_with_depth, segment_objects  # noqa: F401


@dataclass(frozen=True)
class MotionFront:
    """The depth-free first half of `estimate_motion` (steps 1-2): flow float32 [H, W, 2] (pixels) and
    the ego-motion of a frame pair, with their milliseconds. The runtime computes it in its prepare
    thread while the static net's depth, which the second half needs, is still to come."""

    flow: np.ndarray
    ego: EgoMotion
    flow_ms: float
    ego_ms: float
    corners: np.ndarray | None = None   # the current frame's corner_strength, float32 [H, W] (None: unused)


def _check_intrinsics(K: np.ndarray) -> np.ndarray:
    """K as float64 3x3, or a one-line InputError."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError("intrinsics K must be a finite 3x3 matrix with positive focal lengths")
    return K


def motion_front(prev_bgr: np.ndarray, cur_bgr: np.ndarray, K: np.ndarray, cfg: MotionConfig,
                 estimator: FlowEstimator | None = None, flow: np.ndarray | None = None,
                 corners: np.ndarray | None = None) -> MotionFront:
    """DIS flow and essential-matrix ego-motion of (previous, current) uint8 BGR [H, W, 3] (or grey
    [H, W]), K 3x3 (pixels); with `flow` (float32 [H, W, 2], current -> previous, e.g. composed from
    pair flows) that flow's ego-motion, no DIS pass; with `corners` (another front's `corners` for the
    same current frame) no second corner strength."""
    t0 = time.perf_counter()
    cur_gray = to_gray(cur_bgr)
    flow = compute_flow(to_gray(prev_bgr), cur_gray, cfg, estimator) if flow is None else flow
    t1 = time.perf_counter()
    if corners is None and cfg.corner_texture > 0:
        corners = corner_strength(cur_gray)
    ego = estimate_ego(flow, _check_intrinsics(K), cfg, cur_gray, corners)
    return MotionFront(flow=flow, ego=ego, flow_ms=1e3 * (t1 - t0), ego_ms=1e3 * (time.perf_counter() - t1),
                       corners=corners)


def estimate_motion(prev_bgr: np.ndarray, cur_bgr: np.ndarray, K: np.ndarray, cfg: MotionConfig,
                    estimator: FlowEstimator | None = None, depth: np.ndarray | None = None,
                    front: MotionFront | None = None, road: RoadHint | None = None) -> MotionResult:
    """Moving objects of the current frame from (previous, current) uint8 BGR [H, W, 3] and K 3x3 (pixels).

    Frame 0 of a video has no previous frame: pass frame 1 as `prev_bgr` (see `reference_index`); the
    mask is then that of frame 0 against frame 1 and the flow points into frame 1. Pass a
    `FlowEstimator` built once per video to avoid re-creating the DIS object.

    `depth` (optional, float [H, W] of the current frame in any global scale, e.g. the static net's
    depth; <= 0 or NaN = unknown) turns on the rigid test: the translation scale is fitted to the flow,
    and the previous frame sampled where the rigid flow of that depth sends each pixel must match the
    current frame (`photometric_residual`). This finds objects moving along their epipolar line
    (oncoming, slower than or as fast as the camera) as long as the depth there is not corrupted by the
    motion, and small objects that DIS does not follow; the depth-free test's detections are joined
    (`depth_union`); objects are then snapped to their
    depth-consistent pixels (`refine_with_depth`). ego gains depth_scale (|t| in depth units), t_depth,
    depth_rel_err, depth_tol and photo_threshold; `residual` is then the DIS flow's offset from the
    rigid flow (px).

    `front`: this pair's `motion_front`, computed earlier (same result; its ego is copied, not changed).
    `road`: the road plane of a depth map of this frame (`ground_bound.road_hint`, any size) for the
    half-line test's road bound on static parallax (without `depth`, and joined to the photometric test
    with it); else, without `depth` only, the bound's plane comes from the flow.
    """
    t0 = time.perf_counter()
    prev_g, cur_g = to_gray(prev_bgr), to_gray(cur_bgr)
    K = _check_intrinsics(K)
    h, w = cur_g.shape
    if depth is not None and np.shape(depth) != cur_g.shape:
        raise InputError(f"depth shape {np.shape(depth)} differs from the frame's {cur_g.shape}")
    earlier = 0.0                       # ms of a front computed before this call
    if front is None:
        front = motion_front(prev_g, cur_g, K, cfg, estimator)     # the greys, not converted again
    elif front.flow.shape[:2] != cur_g.shape:
        raise InputError(f"motion front flow shape {front.flow.shape[:2]} differs from the frame's {cur_g.shape}")
    else:
        earlier = front.flow_ms + front.ego_ms
    flow, ego = front.flow, replace(front.ego)
    t2 = time.perf_counter()
    step = max(1, cfg.residual_step)
    r = _residual_blocks(flow, K, ego, cfg, cur_g if cfg.aperture else None, depth, (prev_bgr, cur_bgr), road)
    ego.photo_threshold = None
    if r.photo is not None:
        # with depth the photometric test decides (not the flow's offset from the rigid flow: it added
        # false alarms at depth edges, where DIS smooths, and no detections on the generator) ...
        ego.photo_threshold = photo_threshold(r.photo, r.judged, cfg, r.skip)
        score = r.photo / ego.photo_threshold
        if cfg.depth_union and r.half_line is not None:
            # ... joined by the depth-free test's detections (crossing and fast objects: flow off the
            # static half-line, or short of the road's parallax)
            flow_only = replace(ego, depth_scale=None)
            score = np.maximum(score, r.half_line / motion_threshold(r.half_parallax, flow_only, cfg, w, r.texture))
    else:
        score = r.residual / motion_threshold(r.parallax, ego, cfg, w, r.texture)
    t3 = time.perf_counter()
    mask, labels, objects = segment_objects(score, 1.0, cfg, step, (h, w))
    if depth is not None and cfg.depth_refine and ego.depth_scale is not None and objects:
        labels, objects = refine_with_depth(labels, objects, depth, cfg)
        mask = (labels > 0).astype(np.uint8)
    if r.photo is not None and ego.t_depth is not None and objects:
        labels, objects = drop_nearer_static(prev_bgr, cur_bgr, inverse_depth(depth), K, ego.R, ego.t_depth,
                                             labels, objects, ego.photo_threshold, ego.depth_tol or 0.0,
                                             road, cfg.nearer)
        mask = (labels > 0).astype(np.uint8)
    residual = _upsample(r.residual, h, w)
    t4 = time.perf_counter()
    timings = {"flow": front.flow_ms, "ego": front.ego_ms, "residual": 1e3 * (t3 - t2),
               "segment": 1e3 * (t4 - t3), "total": earlier + 1e3 * (t4 - t0)}
    return MotionResult(flow=flow, residual=residual, mask=mask, labels=labels, objects=objects,
                        ego=ego, timings=timings)
