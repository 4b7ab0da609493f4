"""Motion masks: flow convention, ego-motion, the forward-translation cue, the depth path (scale fit,
occlusions, rigid-warp photometric test, depth refinement), generator scenes, helpers."""
from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from dimde_infer.errors import DimdeError, InputError
from dimde_infer.motion import (FlowEstimator, GroundBoundConfig, MotionConfig, MotionObject, compute_flow, estimate_motion,
                                fit_translation, half_line_distance, motion_channels, motion_front, occluded_in_previous,
                                photometric_residual, reference_index, refine_with_depth, segment_objects)
from dimde_synth import SynthConfig, generate

H, W = 128, 416
FORWARD_CUE_ONLY = MotionConfig(ground_bound=GroundBoundConfig(enabled=False))   # the half-line test from q


# ------------------------------------------------------------------ a tiny street, ray cast in NumPy


def _texture(seed: int, n: int = 512) -> np.ndarray:
    """Smooth multi-scale noise, float32 [n, n] in 0..255."""
    rng = np.random.default_rng(seed)
    t = sum(a * cv2.GaussianBlur(rng.random((n, n)).astype(np.float32), (0, 0), s)
            for s, a in ((1.5, 0.5), (4.0, 1.0), (10.0, 1.0)))
    return (255 * (t - t.min()) / (t.max() - t.min())).astype(np.float32)


def _render(cam_z: float, box: tuple[float, float] | None, textures: list[np.ndarray]
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Camera at (0, 0, cam_z) looking down +Z (metres): ground y = 1.5, walls x = +-5, far wall z = 60,
    optional 2 x 1.6 m textured box facing the camera at (x, z). Returns (BGR, box mask, K, depth)."""
    f = 0.6 * W
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    dx, dy = (xs - K[0, 2]) / f, (ys - K[1, 2]) / f
    z = np.full((H, W), 60.0 - cam_z)
    u, v, tex = dx * z * 8, dy * z * 8, np.zeros((H, W), int)
    with np.errstate(divide="ignore", invalid="ignore"):
        zg = np.where(dy > 1e-6, 1.5 / dy, np.inf)
        zs = np.where(np.abs(dx) > 1e-6, 5.0 / np.abs(dx), np.inf)
        sel = zg < z
        z[sel], u[sel], v[sel], tex[sel] = zg[sel], (dx * zg)[sel] * 8, (zg[sel] + cam_z) * 8, 1
        sel = zs < z
        z[sel], u[sel], v[sel], tex[sel] = zs[sel], (zs[sel] + cam_z) * 8, (dy * zs)[sel] * 8, 0
    mask = np.zeros((H, W), bool)
    if box is not None:
        zb = box[1] - cam_z
        X, Y = dx * zb, dy * zb
        mask = (np.abs(X - box[0]) < 1.0) & (Y > -0.1) & (Y < 1.5) & (zb < z)
        z[mask], u[mask], v[mask], tex[mask] = zb, (X[mask] - box[0]) * 40, Y[mask] * 40, 2
    img = np.zeros((H, W), np.float32)
    for k in range(3):
        sel = tex == k
        img[sel] = cv2.remap(textures[k], (np.mod(u, 480) + 10).astype(np.float32),
                             (np.mod(v, 480) + 10).astype(np.float32), cv2.INTER_LINEAR)[sel]
    grey = np.clip(img, 0, 255).astype(np.uint8)
    return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR), mask.astype(np.uint8), K, z.astype(np.float32)


def street_pair(cam_step: float, box0: tuple[float, float] | None, box_step: tuple[float, float]):
    """Frames 1 and 2 of the street: camera moves cam_step m/frame along Z, the box box_step (dx, dz)."""
    textures = [_texture(i) for i in range(3)]
    out = []
    for i in (1, 2):
        box = None if box0 is None else (box0[0] + box_step[0] * i, box0[1] + box_step[1] * i)
        out.append(_render(cam_step * i, box, textures))
    (prev, _, K, _), (cur, mask, _, depth) = out
    return prev, cur, mask, K, depth


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks."""
    return float((a & b).sum() / max(1, (a | b).sum()))


def background_fp(mask: np.ndarray, truth: np.ndarray, margin: int = 8) -> float:
    """Share of static pixels farther than `margin` px from any moving object that are flagged."""
    near = cv2.dilate(truth.astype(np.uint8), np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)) > 0
    return float(mask[~near].mean())


# ------------------------------------------------------------------ flow and geometry


def test_flow_convention_points_into_previous_frame() -> None:
    prev = _texture(7)[:H, :W].astype(np.uint8)
    shift = (3.0, -2.0)                   # cur(x) = prev(x + shift)
    M = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    cur = cv2.warpAffine(prev, M, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                         borderMode=cv2.BORDER_REFLECT)
    flow = compute_flow(prev, cur, MotionConfig())
    assert flow.shape == (H, W, 2) and flow.dtype == np.float32
    inner = flow[16:-16, 16:-16].reshape(-1, 2)
    np.testing.assert_allclose(np.median(inner, axis=0), shift, atol=0.2)


def test_half_line_distance_forward_cue() -> None:
    """Forward motion, FOE at the image centre: static flow goes towards it, the wrong way is motion."""
    K = np.array([[200.0, 0, 200], [0, 200, 60], [0, 0, 1]])
    t = np.array([0.0, 0.0, 1.0])
    qx, qy = np.float32([[300.0]]), np.float32([[60.0]])     # 100 px right of the epipole (200, 60)
    d = lambda a, b: half_line_distance(np.float32([[a]]), np.float32([[b]]), qx, qy, K, t)[0, 0]
    assert d(-4.0, 0.0) == pytest.approx(0.0, abs=1e-5)        # towards the FOE: a static point
    assert d(+4.0, 0.0) == pytest.approx(4.0, abs=1e-5)        # away from it: impossible if static
    assert d(-4.0, 1.5) == pytest.approx(1.5, abs=1e-5)        # off the epipolar line
    assert d(-130.0, 0.0) == pytest.approx(30.0, abs=1e-4)     # past the epipole


def test_crossing_object_with_moving_camera() -> None:
    prev, cur, truth, K, _ = street_pair(0.5, (2.0, 8.0), (-0.25, 0.0))
    res = estimate_motion(prev, cur, K, MotionConfig())
    assert res.ego.mode == "essential" and res.ego.inlier_ratio > 0.7
    assert np.degrees(np.arccos(abs(res.ego.t[2]))) < 10.0   # the camera drives along +Z
    assert iou(res.mask > 0, truth > 0) >= 0.5
    assert background_fp(res.mask > 0, truth > 0) < 0.01
    assert res.mask.dtype == np.uint8 and set(np.unique(res.mask)) <= {0, 1}
    assert res.labels.dtype == np.int32 and res.residual.dtype == np.float32
    assert len(res.objects) >= 1
    for obj in res.objects:
        assert isinstance(obj, MotionObject)
        x0, y0, x1, y1 = obj.bbox
        lab = res.labels == obj.label
        assert obj.area == int(lab.sum())
        ys, xs = np.nonzero(lab)
        assert (xs.min(), ys.min(), xs.max(), ys.max()) == (x0, y0, x1, y1)
    assert set(res.timings) >= {"flow", "ego", "residual", "segment", "total"}


def test_receding_object_found_by_the_forward_cue() -> None:
    """A box ahead pulling away faster than the camera moves along its epipolar line (no epipolar
    distance); only the wrong-sign test finds it."""
    prev, cur, truth, K, _ = street_pair(0.5, (1.5, 10.0), (0.0, 1.5))
    res = estimate_motion(prev, cur, K, MotionConfig())
    assert res.ego.mode == "essential"
    assert iou(res.mask > 0, truth > 0) >= 0.4
    assert background_fp(res.mask > 0, truth > 0) < 0.01


def test_same_speed_object_needs_depth() -> None:
    """The hard case: zero image motion. Invisible to flow alone; the depth-based rigid test finds it."""
    prev, cur, truth, K, depth = street_pair(0.5, (2.0, 8.0), (0.0, 0.5))
    alone = estimate_motion(prev, cur, K, MotionConfig())
    assert (alone.mask[truth > 0] > 0).mean() < 0.1
    with_depth = estimate_motion(prev, cur, K, MotionConfig(), depth=depth * 0.3)  # depth of any scale
    assert with_depth.ego.depth_scale is not None
    assert (with_depth.mask[truth > 0] > 0).mean() > 0.6
    assert iou(with_depth.mask > 0, truth > 0) >= 0.5
    assert background_fp(with_depth.mask > 0, truth > 0) < 0.01


def test_static_street_has_no_objects() -> None:
    prev, cur, truth, K, depth = street_pair(0.5, None, (0.0, 0.0))
    assert not truth.any()
    for dep in (None, depth):
        res = estimate_motion(prev, cur, K, MotionConfig(), depth=dep)
        assert res.objects == [] and res.mask.sum() == 0


def test_still_camera_falls_back_to_magnitude() -> None:
    prev, cur, truth, K, _ = street_pair(0.0, (2.0, 8.0), (-0.2, 0.0))
    res = estimate_motion(prev, cur, K, MotionConfig())
    assert res.ego.mode == "magnitude" and not res.ego.used
    assert iou(res.mask > 0, truth > 0) >= 0.5


# ------------------------------------------------------------------ generator scenes


def _ego_angle(res_t: np.ndarray, poses: np.ndarray, t: int) -> float:
    """Angle (degrees) between the estimated and true translation direction X_prev = R X_cur + t."""
    rel = np.linalg.inv(poses[t - 1]) @ poses[t]
    true_t = rel[:3, 3] / np.linalg.norm(rel[:3, 3])
    return float(np.degrees(np.arccos(np.clip(res_t @ true_t, -1, 1))))


def test_generator_static_scenario() -> None:
    """Moving camera, nothing moves: almost no pixel flagged, no object on most frames."""
    frames_with_objects, n = 0, 0
    for seed in (0, 1):
        seq = generate(SynthConfig(height=H, width=W, frames=4, seed=seed, scenario="static"))
        assert not seq.dynamic.any()
        est = FlowEstimator("fast")
        for t in range(1, 4):
            res = estimate_motion(seq.frames[t - 1], seq.frames[t], seq.K, MotionConfig(), est)
            assert res.mask.mean() < 0.02
            assert _ego_angle(res.ego.t, seq.poses, t) < 5.0
            frames_with_objects += bool(res.objects)
            n += 1
    assert frames_with_objects <= n // 3


def test_generator_vehicle_pulling_away() -> None:
    """A generator vehicle ahead, faster than the camera: found on every frame with IoU >= 0.5 on average
    by the wrong-sign cue alone (the road bound, which also catches it, bleeds onto the road beside it:
    tests/test_ground_bound.py bounds that)."""
    for seed in range(6):
        seq = generate(SynthConfig(height=H, width=W, frames=4, seed=seed, scenario="speed-high"))
        cam = seq.meta["camera_speed_m_per_frame"]
        ahead = [o for o in seq.meta["objects"] if o["class"] == "vehicle" and o["motion"] == "along"
                 and o["velocity_m_per_frame"][2] > 1.5 * cam and abs(o["position0_m"][0]) < 2.0
                 and (seq.dynamic[1:] == o["id"]).sum(axis=(1, 2)).min() > 400]
        if ahead:
            break
    else:
        pytest.fail("no speed-high sequence with a vehicle pulling away ahead in seeds 0..5")
    oid = ahead[0]["id"]
    ious = []
    est = FlowEstimator("fast")
    for t in range(1, 4):
        res = estimate_motion(seq.frames[t - 1], seq.frames[t], seq.K, FORWARD_CUE_ONLY, est)
        truth = seq.dynamic[t] == oid
        hit = [k for k in np.unique(res.labels[truth]) if k > 0]
        assert hit, f"frame {t}: the vehicle ahead was not found"
        ious.append(iou(np.isin(res.labels, hit), truth))
        assert background_fp(res.mask > 0, seq.dynamic[t] > 0) < 0.02
    assert np.mean(ious) >= 0.5


# ------------------------------------------------------------------ the depth path, piece by piece


def _rays(K: np.ndarray, R: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, ...]:
    """K R K^-1 (x, y, 1) as three float64 arrays."""
    H = K @ R @ np.linalg.inv(K)
    return tuple(H[i, 0] * x + H[i, 1] * y + H[i, 2] for i in range(3))


def test_fit_translation_recovers_scale_despite_movers() -> None:
    """Exact rigid end points of a depth map 1.7 x too large, 20 % of blocks moving, a 2 degree wrong
    epipole: the fit returns K t in the depth's units (1.7 x the true one) to within 1 %."""
    rng = np.random.default_rng(3)
    K = np.array([[370.0, 0, 320], [0, 370, 96], [0, 0, 1]])
    a = np.radians(0.4)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t = np.array([0.05, -0.01, 0.8])
    ys, xs = np.mgrid[2:192:4, 2:640:4].astype(np.float64)
    depth = rng.uniform(4.0, 60.0, xs.shape)
    m = _rays(K, R, xs, ys)
    kt = K @ t
    den = m[2] + kt[2] / depth
    x2, y2 = (m[0] + kt[0] / depth) / den, (m[1] + kt[1] / depth) / den
    movers = rng.random(xs.shape) < 0.2
    x2[movers] += rng.uniform(-6, 6, movers.sum())
    y2[movers] += rng.uniform(-3, 3, movers.sum())
    b = np.radians(2.0)
    t_dir = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]]) @ (t / np.linalg.norm(t))
    fit = fit_translation(x2, y2, m, 1.0 / (1.7 * depth), K @ t_dir, np.ones(xs.shape, bool), None, MotionConfig())
    assert fit is not None
    np.testing.assert_allclose(fit, 1.7 * kt, rtol=0.01, atol=0.01 * np.linalg.norm(kt))
    assert fit_translation(x2, y2, m, 1.0 / depth, K @ t_dir, np.zeros(xs.shape, bool), None,
                           MotionConfig()) is None        # no usable block: no fit


def test_occlusion_beside_a_near_pole() -> None:
    """Sideways camera motion: background cells whose end point a nearer pole covers are occluded, only
    on the side the pole moves towards, and nothing else is."""
    inv = np.full((10, 40), 0.05, np.float32)
    inv[:, 20:24] = 0.5                                     # the pole, 10 x nearer
    ys, xs = np.mgrid[0:10, 0:40].astype(np.float32)
    px, py = xs + 20.0 * inv, ys                            # parallax 1 cell (background) / 10 cells (pole)
    occ = occluded_in_previous(px, py, inv, 1, 0.1)
    # the pole was at 30..33 in the previous frame: the background now at 29..32 was behind it
    assert occ[:, 29:33].all()
    assert not occ[:, :28].any() and not occ[:, 35:].any()   # (one cell of slack from the z-buffer dilation)


def _rendered_pair(box_dx: float) -> tuple[np.ndarray, ...]:
    """Camera sliding sideways 0.5 m over a textured wall at 10 m with a textured 2 m square at 5 m that
    moves box_dx metres on its own: (prev, cur, depth of cur, K, H, kt, box mask of cur)."""
    K = np.array([[200.0, 0, 80], [0, 200, 48], [0, 0, 1]])
    wall, board = _texture(11), _texture(12)
    ys, xs = np.mgrid[0:96, 0:160].astype(np.float32)

    def render(cam_x: float, box_x: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        X5, Y5 = (xs - 80) / 200 * 5 + cam_x, (ys - 48) / 200 * 5
        on_box = (np.abs(X5 - box_x) < 1.0) & (np.abs(Y5) < 1.0)
        X10, Y10 = (xs - 80) / 200 * 10 + cam_x, (ys - 48) / 200 * 10
        img = cv2.remap(wall, (X10 * 20 + 200).astype(np.float32), (Y10 * 20 + 200).astype(np.float32),
                        cv2.INTER_LINEAR)
        img_box = cv2.remap(board, ((X5 - box_x) * 40 + 200).astype(np.float32),
                            (Y5 * 40 + 200).astype(np.float32), cv2.INTER_LINEAR)
        img[on_box] = img_box[on_box]
        return img.astype(np.uint8), np.where(on_box, 5.0, 10.0).astype(np.float32), on_box

    prev, _, _ = render(0.0, 0.0)
    cur, depth, box = render(0.5, box_dx)
    kt = K @ np.array([0.5, 0.0, 0.0])                     # X_prev = X_cur + t: the camera moved 0.5 m right
    return prev, cur, depth, K, np.eye(3), kt, box


def test_photometric_residual_sees_what_the_depth_does_not_explain() -> None:
    cfg = MotionConfig()
    prev, cur, depth, K, H, kt, box = _rendered_pair(0.0)
    inv = (1.0 / depth).astype(np.float32)
    still, judged = photometric_residual(prev, cur, inv, H, kt, 4, cfg, 0.05)
    assert still.shape == judged.shape == (24, 40)
    assert np.percentile(still[judged > 0.99], 99) < 1.0    # a static scene warps onto itself
    prev, cur, depth, K, H, kt, box = _rendered_pair(0.3)    # the square moves 0.3 m on its own
    err, judged = photometric_residual(prev, cur, inv, H, kt, 4, cfg, 0.05)
    inside = cv2.erode(box.astype(np.uint8), np.ones((9, 9), np.uint8))[2::4, 2::4] > 0
    far = cv2.dilate(box.astype(np.uint8), np.ones((25, 25), np.uint8))[2::4, 2::4] == 0
    assert (err[inside] > cfg.t_photo).mean() > 0.7
    assert np.percentile(err[far & (judged > 0.99)], 99) < cfg.t_photo


def test_photometric_residual_leaves_out_what_the_flow_cannot_explain_either() -> None:
    """A blank patch brighter in the current frame (compression banding, a light change) fails the rigid
    warp and the DIS-flow warp alike: with the flow as reference it costs photo_flow_cap grey levels less,
    in both passes (4 of a 4-level step: nothing left; 4 of an 8-level one, which the full-size second
    pass re-measures), while the moving square, which the flow follows and the depth does not explain,
    is still found."""
    cfg = MotionConfig()
    assert cfg.photo_flow_cap == 4.0
    inside_box = None
    for step_gl, left in ((4, 0.0), (8, 4.0)):
        prev, cur, depth, K, H, kt, box = _rendered_pair(0.3)
        prev, cur = prev.copy(), cur.copy()
        prev[50:96, 116:160], cur[50:96, 116:160] = 120, 120 + step_gl   # the wall moves 10 px: blank onto blank
        flow = np.zeros(cur.shape[:2] + (2,), np.float32)
        flow[..., 0] = np.where(box, 8.0, 10.0)              # the true flow: the square moved 0.3 of 0.5 m
        inv = (1.0 / np.where(box, 5.0, 10.0)).astype(np.float32)  # the static depth: the square at its depth
        patch = np.zeros((24, 40), bool)
        patch[14:23, 31:37] = True
        inside_box = cv2.erode(box.astype(np.uint8), np.ones((9, 9), np.uint8))[2::4, 2::4] > 0
        alone, _ = photometric_residual(prev, cur, inv, H, kt, 4, cfg, 0.05)
        ref, _ = photometric_residual(prev, cur, inv, H, kt, 4, cfg, 0.05, flow)
        assert np.median(alone[patch]) == pytest.approx(step_gl, abs=0.5)   # alone, the patch lights up
        assert np.median(ref[patch]) == pytest.approx(left, abs=0.5)
        assert (ref[inside_box] > cfg.t_photo).mean() > 0.6
        off, _ = photometric_residual(prev, cur, inv, H, kt, 4, replace(cfg, photo_flow_gain=0.0), 0.05, flow)
        np.testing.assert_array_equal(off, alone)
    with pytest.raises(InputError):
        photometric_residual(prev, cur, inv, H, kt, 4, cfg, 0.05, flow[:-1])


def test_refine_with_depth_fills_and_trims() -> None:
    """A detection covering the left half of a constant-depth object and a background strip becomes the object."""
    depth = np.full((60, 80), 30.0, np.float32)
    depth[20:40, 30:50] = 10.0
    labels = np.zeros((60, 80), np.int32)
    labels[18:42, 24:40] = 1                                 # half the object plus background on the left
    obj = MotionObject(label=1, area=int(labels.sum()), bbox=(24, 18, 39, 41))
    out, objects = refine_with_depth(labels, [obj], depth * 1.7, MotionConfig(refine_grow_px=12))
    np.testing.assert_array_equal(out > 0, depth < 20)
    assert objects == [MotionObject(label=1, area=400, bbox=(30, 20, 49, 39))]


# ------------------------------------------------------------------ generator scenes with depth (192 x 640)

GH, GW = 192, 640


def _pooled(scenario: str, seeds: tuple[int, ...], frames: int, with_depth: bool, scale: float = 1.0
            ) -> tuple[float, float, list[np.ndarray]]:
    """Pooled IoU (all true moving objects), mean background false-positive rate, masks, over frames 1..frames-1."""
    inter = union = 0
    fps, masks = [], []
    for seed in seeds:
        seq = generate(SynthConfig(height=GH, width=GW, frames=frames, seed=seed, scenario=scenario))
        est = FlowEstimator("fast")
        for t in range(1, frames):
            res = estimate_motion(seq.frames[t - 1], seq.frames[t], seq.K, MotionConfig(), est,
                                  depth=seq.depth[t] * scale if with_depth else None)
            truth, mask = seq.dynamic[t] > 0, res.mask > 0
            inter, union = inter + (mask & truth).sum(), union + (mask | truth).sum()
            fps.append(background_fp(mask, truth))
            masks.append(res.mask)
    return float(inter / max(union, 1)), float(np.mean(fps)), masks


@pytest.mark.parametrize("scenario,seeds", [("mixed", (0, 2, 3)), ("targets5", (2, 4)), ("speed-high", (0, 1)),
                                            ("same-speed", (0, 3))])
def test_generator_moving_camera_with_depth(scenario: str, seeds: tuple[int, ...]) -> None:
    """Moving camera, the generator's depth passed in: IoU >= 0.5 with the true moving-object mask, the
    background clean, the same masks with the depth x 1.7 (the scale is fitted). Without depth the IoU on
    these seeds is 0.06 (mixed), 0.06 (targets5), 0.38 (speed-high), 0.00 (same-speed): objects moving
    along their epipolar line are invisible. The module docstring gives the numbers over seeds 0-5."""
    iou_depth, fp_depth, masks = _pooled(scenario, seeds, 5, True)
    iou_scaled, _, masks_scaled = _pooled(scenario, seeds, 5, True, 1.7)
    iou_free, _, _ = _pooled(scenario, seeds, 5, False)
    assert iou_depth >= 0.5, f"{scenario}: IoU with depth {iou_depth:.2f}"
    assert fp_depth < 0.01
    assert abs(iou_scaled - iou_depth) < 0.01
    assert np.mean([(a != b).mean() for a, b in zip(masks, masks_scaled)]) < 0.001
    assert iou_depth >= iou_free + 0.2


def test_generator_static_scenario_with_depth() -> None:
    """Nothing moves: with exact or 1.7 x scaled depth the photometric test alone puts no object on most
    frames, and < 2 % of pixels are flagged (with the depth-free test's detections joined, too); with a
    blurred, 10 % wrong depth still < 2 %. The union adds only what the depth-free test flags itself."""
    rng = np.random.default_rng(5)
    n = with_objects = joined_frames = free_frames = 0
    alone_cfg = MotionConfig(depth_union=False)
    for seed in (0, 1):
        seq = generate(SynthConfig(height=GH, width=GW, frames=4, seed=seed, scenario="static"))
        est = FlowEstimator("fast")
        for t in range(1, 4):
            depth = seq.depth[t]
            noisy = np.where(depth > 0, depth, 150.0).astype(np.float32)
            field_ = cv2.GaussianBlur(rng.normal(0, 1, depth.shape).astype(np.float32), (0, 0), 15)
            noisy = cv2.GaussianBlur(noisy, (0, 0), 1.5) * np.exp(0.1 * field_ / field_.std()) * 1.7
            free = estimate_motion(seq.frames[t - 1], seq.frames[t], seq.K, MotionConfig(), est)
            for dep in (depth, depth * 1.7, noisy):
                res = estimate_motion(seq.frames[t - 1], seq.frames[t], seq.K, alone_cfg, est, depth=dep)
                joined = estimate_motion(seq.frames[t - 1], seq.frames[t], seq.K, MotionConfig(), est, depth=dep)
                assert res.ego.depth_scale is not None
                assert res.mask.mean() < 0.02 and joined.mask.mean() < 0.02
                if dep is not noisy:
                    with_objects += bool(res.objects)
                    joined_frames += bool(joined.objects)
                    free_frames += bool(free.objects)
                    n += 1
    assert with_objects <= n // 3
    assert joined_frames <= with_objects + free_frames


def test_depth_path_does_not_judge_where_the_flow_is_far_nearer_than_the_depth() -> None:
    """A static patch whose depth is 6x too far (a net's roadside trees) lights up in the rigid test; its
    flow puts it 6x nearer than that depth, which no mover closing at under 3x the camera's speed does,
    so it is not judged (max_nearer); the movers of a mixed street are found as well as without it."""
    seq = generate(SynthConfig(height=GH, width=GW, frames=3, seed=0, scenario="static"))
    region = (slice(40, 120), slice(480, 600))
    for t in (1, 2):
        depth = seq.depth[t].copy()
        depth[region] *= 6.0
        off = estimate_motion(seq.frames[t - 1], seq.frames[t], seq.K, MotionConfig(max_nearer=0.0), depth=depth)
        on = estimate_motion(seq.frames[t - 1], seq.frames[t], seq.K, MotionConfig(), depth=depth)
        assert off.mask[region].mean() > 0.5
        assert on.mask[region].mean() == 0.0 and on.mask.mean() < 0.002
    seq = generate(SynthConfig(height=GH, width=GW, frames=3, seed=2, scenario="mixed"))
    for t in (1, 2):
        truth = seq.dynamic[t] > 0
        iou = [(lambda m: (m & truth).sum() / (m | truth).sum())(estimate_motion(
            seq.frames[t - 1], seq.frames[t], seq.K, cfg, depth=seq.depth[t]).mask > 0)
            for cfg in (MotionConfig(max_nearer=0.0), MotionConfig())]
        assert iou[1] > 0.5 and iou[1] >= iou[0] - 0.02


def test_depth_path_joins_the_depth_free_tests_detections() -> None:
    """With depth, the half-line test's detections (crossing and fast objects, and with a road hint the
    road bound's cars at the camera's speed) join the photometric ones: with the photometric test
    blinded (t_photo huge) and no depth refinement the masks are the flow-only path's less the blocks
    the previous frame did not see (z-buffer), and without the union there are none."""
    from dimde_infer.ground import GroundConfig, fit_ground
    from dimde_infer.motion import road_hint

    blind = MotionConfig(t_photo=1e9, depth_refine=False)
    found = 0
    for scenario, seed in (("speed-high", 0), ("same-speed", 3)):
        seq = generate(SynthConfig(height=GH, width=GW, frames=3, seed=seed, scenario=scenario))
        for t in (1, 2):
            plane = fit_ground(seq.depth[t], seq.K, None, GroundConfig())
            road = None if scenario == "speed-high" else road_hint(seq.depth[t], seq.K, plane, 0.08)
            pair = (seq.frames[t - 1], seq.frames[t], seq.K)
            free = estimate_motion(*pair, blind, road=road)
            joined = estimate_motion(*pair, blind, depth=seq.depth[t], road=road)
            alone = estimate_motion(*pair, replace(blind, depth_union=False), depth=seq.depth[t], road=road)
            assert joined.ego.depth_scale is not None
            assert not np.any(joined.mask > free.mask)
            assert joined.mask.sum() >= 0.8 * free.mask.sum()
            assert alone.mask.sum() == 0
            hit = int((joined.mask.astype(bool) & (seq.dynamic[t] > 0)).sum())
            if road is not None:         # the same-speed car is the road bound's, found through the hint
                assert joined.ego.ground_bound and hit > 1000
                no_hint = estimate_motion(*pair, blind, depth=seq.depth[t])
                assert (no_hint.mask.astype(bool) & (seq.dynamic[t] > 0)).sum() < 0.5 * hit
            found += hit
    assert found > 0


def test_depth_path_tolerates_noise_and_a_brightness_change() -> None:
    """Sensor noise (sigma 4 grey levels) and a +8 grey-level exposure step do not flag the static scene."""
    rng = np.random.default_rng(2)
    seq = generate(SynthConfig(height=GH, width=GW, frames=3, seed=0, scenario="static"))
    noisy = [np.clip(f.astype(np.float32) + rng.normal(0, 4, f.shape) + 8 * i, 0, 255).astype(np.uint8)
             for i, f in enumerate(seq.frames)]
    for t in (1, 2):
        res = estimate_motion(noisy[t - 1], noisy[t], seq.K, MotionConfig(), depth=seq.depth[t])
        assert res.mask.mean() < 0.01 and res.ego.photo_threshold is not None


def test_a_front_computed_earlier_gives_the_same_masks_and_stays_unchanged() -> None:
    """The runtime computes flow + ego-motion in its prepare thread and the depth test later: the split
    must give exactly the one-call result, and the depth path must not write into the shared front."""
    seq = generate(SynthConfig(height=GH, width=GW, frames=3, seed=3, scenario="vehicle"))
    prev, cur, K = seq.frames[1], seq.frames[2], seq.K
    front = motion_front(prev, cur, K, MotionConfig())
    assert front.ego.used and front.ego.depth_scale is None and front.flow_ms > 0
    whole = estimate_motion(prev, cur, K, MotionConfig(), depth=seq.depth[2])
    split = estimate_motion(prev, cur, K, MotionConfig(), depth=seq.depth[2], front=front)
    np.testing.assert_array_equal(split.labels, whole.labels)
    np.testing.assert_array_equal(split.flow, whole.flow)
    assert split.objects == whole.objects and split.ego.depth_scale == whole.ego.depth_scale
    assert front.ego.depth_scale is None and front.ego.photo_threshold is None
    assert split.timings["total"] >= split.timings["flow"] + split.timings["ego"]
    with pytest.raises(InputError, match="front"):
        estimate_motion(prev[:, :-8], cur[:, :-8], K, MotionConfig(), front=front)


# ------------------------------------------------------------------ helpers and errors


def test_motion_channels_and_reference_index() -> None:
    prev, cur, truth, K, _ = street_pair(0.5, (2.0, 8.0), (-0.25, 0.0))
    res = estimate_motion(prev, cur, K, MotionConfig())
    ch = motion_channels(res, 10.0)
    assert ch.shape == (3, H, W) and ch.dtype == np.float32
    np.testing.assert_allclose(ch[0], res.flow[..., 0] / 10.0)
    np.testing.assert_allclose(ch[1], res.flow[..., 1] / 10.0)
    np.testing.assert_array_equal(ch[2], res.mask)
    assert [reference_index(i, 4) for i in range(4)] == [1, 0, 1, 2]
    assert reference_index(0, 1) is None
    with pytest.raises(DimdeError):
        motion_channels(res, 0.0)


def test_segment_objects_blocks_and_min_area() -> None:
    residual = np.zeros((24, 80), np.float32)
    residual[4:10, 10:20] = 5.0           # 6 x 10 blocks -> 24 x 40 image pixels at step 4
    residual[20, 70] = 5.0                # a single block: below the minimum area
    cfg = MotionConfig(open_px=0, close_px=0, min_area_px=100, min_area_frac=0.0)
    mask, labels, objects = segment_objects(residual, 1.0, cfg, step=4, out_shape=(96, 320))
    assert mask.shape == (96, 320) and labels.shape == (96, 320)
    assert len(objects) == 1
    assert objects[0].bbox == (40, 16, 79, 39) and objects[0].area == 24 * 40 == int(mask.sum())


def test_bad_inputs_raise_user_errors() -> None:
    img = np.zeros((H, W, 3), np.uint8)
    K = np.eye(3)
    with pytest.raises(InputError):
        estimate_motion(img, np.zeros((H, W + 2, 3), np.uint8), K, MotionConfig())
    with pytest.raises(InputError):
        estimate_motion(img, img.astype(np.float32), K, MotionConfig())
    with pytest.raises(InputError):
        estimate_motion(img, img, np.zeros((3, 3)), MotionConfig())
    with pytest.raises(InputError):
        estimate_motion(img, img, K, MotionConfig(), depth=np.ones((4, 4), np.float32))
    with pytest.raises(InputError):
        FlowEstimator("slowest")
    with pytest.raises(InputError):
        MotionConfig(photo_scale=3)                   # must divide residual_step (4)


def test_ego_motion_keeps_the_corners_and_ignores_blank_sky_flow() -> None:
    """A road seen while driving 0.5 m forward, under a blank sky whose flow is the smooth spread a
    flow method leaves there: the pose from the grid's corners is the forward motion; the same grid
    with every point (corner_texture 0) is pulled sideways by the sky."""
    from dimde_infer.motion.ego import estimate_ego
    h, w = 192, 640
    K = np.array([[320.0, 0, 320], [0, 320, 96], [0, 0, 1]])
    rng = np.random.default_rng(0)
    gray = np.full((h, w), 128, np.uint8)
    gray[h // 2:] = cv2.GaussianBlur((rng.random((h // 2, w)) * 255).astype(np.uint8), (0, 0), 1.0)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    z = np.where(v > 100, 1.5 * 320 / np.maximum(v - 96, 1), 50.0)       # road 1.5 m below the camera
    x, y, zp = (u - 320) / 320 * z, (v - 96) / 320 * z, z + 0.5          # X_prev = X_cur + (0, 0, 0.5)
    flow = np.stack([320 * x / zp + 320 - u, 320 * y / zp + 96 - v], -1).astype(np.float32)
    flow[: h // 2] = (2.5, 0.4)
    corners = estimate_ego(flow, K, MotionConfig(), gray)
    assert corners.mode == "essential"
    np.testing.assert_allclose(np.abs(corners.t), [0.0, 0.0, 1.0], atol=1e-3)
    every = estimate_ego(flow, K, MotionConfig(corner_texture=0.0), gray)
    assert abs(every.t[0]) > 0.05
    with pytest.raises(InputError, match="corner_texture"):
        MotionConfig(corner_texture=-1.0)


def test_depth_agreement_is_the_depth_tests_error_and_tells_good_depth_from_bad() -> None:
    """`depth_agreement` (the runtime's depth gate) measures what the depth-aware test measures (its
    ego.depth_rel_err, same blocks and fit); exact depth agrees within the gate's cap, a depth whose far
    half is 3x too far does not, and a still camera gives no verdict."""
    from dimde_infer.motion.flow import to_gray
    from dimde_infer.motion.residual import depth_agreement
    cfg = MotionConfig()
    seq = generate(SynthConfig(height=GH, width=GW, frames=3, seed=1, scenario="mixed"))
    prev, cur, K = seq.frames[1], seq.frames[2], seq.K
    front = motion_front(prev, cur, K, cfg)
    exact = seq.depth[2]
    res = estimate_motion(prev, cur, K, cfg, depth=exact, front=front)
    agree = depth_agreement(front.flow, K, front.ego, cfg, to_gray(cur), exact)
    assert agree == pytest.approx(res.ego.depth_rel_err, rel=1e-9, abs=1e-12)
    assert cfg.depth_tol_gain * agree <= cfg.depth_tol_max
    wrong = exact.copy()
    wrong[: GH // 2 + 10] *= 3.0                       # the horizon's half and the road's far rows
    bad = depth_agreement(front.flow, K, front.ego, cfg, to_gray(cur), wrong)
    assert bad is not None and cfg.depth_tol_gain * bad > cfg.depth_tol_max
    still = motion_front(cur, cur, K, cfg)
    assert depth_agreement(still.flow, K, still.ego, cfg, to_gray(cur), exact) is None


def test_joined_motion_is_the_union_of_both_masks() -> None:
    """Two results' moving pixels joined: the union's components relabelled 1..k, the base's flow and
    pose kept; nothing to add returns the base; other grids are refused."""
    from dimde_infer.motion import MotionResult
    from dimde_infer.motion.segment import joined_motion, objects_from_labels

    def result(boxes: list[tuple[int, int, int, int]], flow_value: float) -> MotionResult:
        labels = np.zeros((40, 60), np.int32)
        for k, (y0, y1, x0, x1) in enumerate(boxes, start=1):
            labels[y0:y1, x0:x1] = k
        return MotionResult(flow=np.full((40, 60, 2), flow_value, np.float32), residual=np.zeros((40, 60), np.float32),
                            mask=(labels > 0).astype(np.uint8), labels=labels, objects=objects_from_labels(labels))

    base = result([(5, 15, 5, 15)], 1.0)
    extra = result([(10, 20, 12, 22), (30, 35, 40, 50)], 2.0)
    out = joined_motion(base, extra)
    assert np.array_equal(out.mask > 0, (base.mask > 0) | (extra.mask > 0))
    assert [o.label for o in out.objects] == [1, 2] and sorted(o.area for o in out.objects) == [50, 100 + 100 - 15]
    assert np.all(out.flow == 1.0)
    assert joined_motion(base, result([], 2.0)) is base
    with pytest.raises(InputError):
        joined_motion(base, replace(extra, mask=extra.mask[:-1]))
