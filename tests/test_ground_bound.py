"""The road's bound on static parallax (dimde_infer.motion.ground_bound): flow short of the road's is a mover."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from dimde_infer.motion import EgoMotion, GroundBoundConfig, MotionConfig, ego_residual
from dimde_infer.motion.segment import motion_threshold

H, W, F = 128, 416, 300.0
K = np.array([[F, 0.0, W / 2], [0.0, F, H / 2], [0.0, 0.0, 1.0]])
CAR = (slice(78, 104), slice(250, 300))        # rows, cols of a car holding the camera's speed
CAMERA_HEIGHT = 1.5                            # metres above a level road; the camera moves 1 m forward


def _scene(road: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Exact flow float32 [H, W, 2] (px, into the previous frame) of a forward step over a level road
    (or, road=False, a wall facing the camera 30 m ahead) under a far backdrop, with CAR's pixels still
    (moving with the camera); a textured grey image uint8 [H, W]."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    ry = (v - K[1, 2]) / F
    z = np.full((H, W), 30.0 if not road else 200.0)
    if road:
        with np.errstate(divide="ignore"):
            z = np.where(ry > 1e-3, np.minimum(CAMERA_HEIGHT / np.maximum(ry, 1e-9), 200.0), 200.0)
    x = (u - K[0, 2]) / F * z
    y = ry * z
    zp = z + 1.0                                # X_prev = X_cur + t, t = (0, 0, 1): farther before the step
    flow = np.stack([F * x / zp + K[0, 2] - u, F * y / zp + K[1, 2] - v], axis=-1).astype(np.float32)
    flow[CAR] = 0.0
    rng = np.random.default_rng(3)
    grey = cv2.GaussianBlur(rng.random((H, W)).astype(np.float32), (0, 0), 1.5)
    grey = (255 * (grey - grey.min()) / (grey.max() - grey.min())).astype(np.uint8)
    return flow, grey


def _score(flow: np.ndarray, grey: np.ndarray, cfg: MotionConfig) -> tuple[np.ndarray, EgoMotion]:
    """Residual over its threshold (float32 [H, W]; > 1 = moving) with the true pose."""
    ego = EgoMotion(mode="essential", used=True, R=np.eye(3), t=np.array([0.0, 0.0, 1.0]))
    res, par, tex = ego_residual(flow, K, ego, cfg, grey)
    return res / motion_threshold(par, ego, cfg, W, tex), ego


def test_a_car_at_the_camera_speed_is_found_below_the_horizon() -> None:
    """Zero flow looks like a static point at infinity to the half-line test; below the horizon the road
    rules it out. The road itself and the backdrop stay static."""
    flow, grey = _scene()
    on, ego_on = _score(flow, grey, MotionConfig())
    off, ego_off = _score(flow, grey, MotionConfig(ground_bound=GroundBoundConfig(enabled=False)))
    inner = (slice(CAR[0].start + 4, CAR[0].stop - 4), slice(CAR[1].start + 4, CAR[1].stop - 4))
    assert ego_on.ground_bound and not ego_off.ground_bound
    assert (off[inner] > 1).mean() < 0.05                      # invisible to the half-line test alone
    assert (on[inner] > 1).mean() > 0.8                        # found with the road's bound
    static = np.ones((H, W), bool)
    static[CAR[0].start - 8:CAR[0].stop + 8, CAR[1].start - 8:CAR[1].stop + 8] = False
    assert (on[static] > 1).mean() < 0.005                     # the road and the backdrop are static


def test_no_road_no_bound() -> None:
    """A wall facing the camera fills the view: no road plane passes the fit, the half-line test is as before."""
    flow, grey = _scene(road=False)
    on, ego = _score(flow, grey, MotionConfig())
    off, _ = _score(flow, grey, MotionConfig(ground_bound=GroundBoundConfig(enabled=False)))
    assert not ego.ground_bound
    np.testing.assert_array_equal(on, off)


@pytest.mark.parametrize("margin", [0.3, 0.6])
def test_a_static_point_nearer_than_the_road_is_never_flagged(margin: float) -> None:
    """Poles, walls and cars parked on the road are nearer than the road along their rays: their larger
    parallax is static whatever the margin."""
    flow, grey = _scene()
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    pole = (slice(70, 120), slice(60, 90))      # a post 6 m ahead, its parallax that of its own depth
    z = 6.0
    x, y = (u[pole] - K[0, 2]) / F * z, (v[pole] - K[1, 2]) / F * z
    flow[pole] = np.stack([F * x / (z + 1) + K[0, 2] - u[pole], F * y / (z + 1) + K[1, 2] - v[pole]], -1)
    on, _ = _score(flow, grey, MotionConfig(ground_bound=GroundBoundConfig(margin=margin)))
    assert (on[pole[0].start + 4:pole[0].stop - 4, pole[1].start + 4:pole[1].stop - 4] > 1).mean() < 0.01


def _floor(flow: np.ndarray, grey: np.ndarray, hint, cfg: GroundBoundConfig,
           image_hw: tuple[int, int] | None = None) -> np.ndarray | None:
    """The floor of `ground_bounds` on 4-px blocks of an exact scene with the true pose."""
    from dimde_infer.motion.ground_bound import ground_bounds
    from dimde_infer.motion.residual import _blocks
    from dimde_infer.motion.rigid import _rotated_rays
    ego = EgoMotion(mode="essential", used=True, R=np.eye(3), t=np.array([0.0, 0.0, 1.0]))
    b = _blocks(flow, grey, 4)
    m = _rotated_rays(np.eye(3), b.x, b.y)    # K R K^-1 = I with R = I: m = (x, y, 1)
    bounds = ground_bounds(b.x2 - m[0], b.y2 - m[1], m, (m[0], m[1]), b.x, b.y, K, ego, 4, 0.04 * W, cfg, hint,
                           b.texture, 1.0, image_hw)
    return None if bounds is None else bounds[0]


def test_a_depth_maps_road_sets_the_bound_at_any_scale(monkeypatch: pytest.MonkeyPatch) -> None:
    """With a RoadHint (a depth map's plane and road pixels) the bound is the road's own parallax x (1 -
    margin), whatever the depth's scale: only the normal and which pixels are road are taken from it,
    the offset from the flow (the flow's own plane fit is not used)."""
    from dimde_infer.ground import GroundFit
    from dimde_infer.motion import RoadHint, ground_bound, road_hint
    flow, grey = _scene()
    free = _floor(flow, grey, None, GroundBoundConfig(margin=0.25))      # the plane from the flow alone

    def no_flow_plane(*_a: object, **_k: object) -> None:
        raise AssertionError("the flow's own plane was fitted although the hint has a road")

    monkeypatch.setattr(ground_bound, "road_plane", no_flow_plane)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    ry = (v - K[1, 2]) / F
    depth = np.where(ry > 1e-3, np.minimum(CAMERA_HEIGHT / np.maximum(ry, 1e-9), 200.0), 200.0).astype(np.float32)
    cfg = GroundBoundConfig(margin=0.25)
    floors = []
    for scale in (1.0, 3.0):
        fit = GroundFit(normal=(0.0, 1.0, 0.0), height=CAMERA_HEIGHT * scale, inlier_share=1.0, candidates=1000)
        hint = road_hint(depth * np.float32(scale), K, fit, 0.08)
        assert hint is not None and hint.road[100, 50] == 1.0 and hint.road[10, 50] == 0.0
        floors.append(_floor(flow, grey, hint, cfg))
    np.testing.assert_allclose(floors[0], floors[1], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(floors[0], free, atol=0.02)                # the same road either way
    a = np.radians(4.0)                  # a hint whose plane is pitched: its normal is the one used ...
    pitched = GroundFit(normal=(0.0, float(np.cos(a)), float(np.sin(a))), height=1.0, inlier_share=1.0, candidates=9)
    free_cfg = GroundBoundConfig(margin=0.25, along_travel=False)
    tilted = _floor(flow, grey, RoadHint(pitched.normal, hint.road), free_cfg)
    assert tilted is not None and np.abs(tilted - floors[0]).max() > 0.2
    np.testing.assert_allclose(_floor(flow, grey, hint, free_cfg), floors[0], atol=1e-5)
    # the road's own parallax along the half-line from the FOE, at a block on the road
    i, j = 24, 20                                   # block centre (x, y) = (81.5, 97.5) px
    x, y = 4 * j + 1.5, 4 * i + 1.5
    z = CAMERA_HEIGHT * F / (y - K[1, 2])
    road_px = np.hypot(x - K[0, 2], y - K[1, 2]) * (1.0 / (z + 1.0))   # |x - x_prev| of a road point
    rho = 0.75 / z                                  # (1 - margin) x the road's inverse depth
    expected = np.hypot(x - K[0, 2], y - K[1, 2]) * rho / (1.0 + rho)
    assert floors[0][i, j] == pytest.approx(expected, rel=0.03)
    assert floors[0][i, j] < road_px                # the road itself stays on the feasible side
    assert road_hint(depth, K, None, 0.08) is None


def test_the_hint_takes_a_noisy_road_plane_the_strict_fit_refuses() -> None:
    """A net's road is noisier than the strict fit's 4% of the camera height: the hint's fit tries once
    more at 8% (`GroundBoundConfig.hint_fit`), so a road with +-20% depth noise still bounds the flow, with
    the level normal, where the screening's strict fit finds no plane."""
    from dimde_infer.motion.ground_bound import depth_road_hint
    from dimde_infer.motion.screen import ScreenConfig

    K = np.array([[200.0, 0, 160], [0, 200, 48], [0, 0, 1]])
    v = np.mgrid[0:96, 0:320][0].astype(np.float64)
    ray = (v - 48) / 200
    z = np.where(ray > 0.01, 1.5 / np.maximum(ray, 1e-6), 80.0)
    depth = (z * (1 + np.random.default_rng(0).uniform(-0.2, 0.2, z.shape))).astype(np.float32)
    assert depth_road_hint(depth, K, ScreenConfig().ground, 0.08) is None
    hint = depth_road_hint(depth, K, GroundBoundConfig().hint_fit, 0.08)
    assert hint is not None and abs(hint.normal[1]) > 0.999
    assert hint.road[60:].mean() > 0.3 and hint.road[:40].mean() == 0.0


def test_the_hints_plane_is_held_to_the_direction_of_travel() -> None:
    """The car drives on the road, so the road plane contains the camera's translation: a hint pitched
    by the net's depth (its horizon raised over far trees, whose small parallax then falls short of a
    'road') is turned back to contain t, and the trees above the true horizon get no bound; a hint
    leaning sideways keeps its roll (a turn about t does not move the epipole)."""
    from dimde_infer.ground import GroundFit
    from dimde_infer.motion import RoadHint, road_hint
    from dimde_infer.ground import along_travel
    flow, grey = _scene()
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    ry = (v - K[1, 2]) / F
    depth = np.where(ry > 1e-3, np.minimum(CAMERA_HEIGHT / np.maximum(ry, 1e-9), 200.0), 200.0).astype(np.float32)
    level = road_hint(depth, K, GroundFit(normal=(0.0, 1.0, 0.0), height=CAMERA_HEIGHT, inlier_share=1.0,
                                          candidates=1000), 0.08)
    assert level is not None
    cfg = GroundBoundConfig(margin=0.25)
    a = np.radians(12.0)
    pitched = RoadHint((0.0, float(np.cos(a)), float(np.sin(a))), level.road)
    held = _floor(flow, grey, pitched, cfg)
    raw = _floor(flow, grey, pitched, GroundBoundConfig(margin=0.25, along_travel=False))
    assert held is not None and raw is not None
    above = slice(0, int(K[1, 2]) // 4 - 1)        # block rows above the true horizon (the backdrop)
    assert raw[above].max() > 1.0                  # the pitched plane bounds the backdrop ...
    assert held[above].max() == 0.0                # ... held to the travel, it does not
    np.testing.assert_allclose(held, _floor(flow, grey, level, cfg), atol=1e-4)
    b = np.radians(5.0)                            # roll: a turn about t = (0, 0, 1) is kept
    rolled = (float(np.sin(b)), float(np.cos(b)), 0.0)
    np.testing.assert_allclose(along_travel(rolled, np.array([0.0, 0.0, 2.0])), rolled, atol=1e-12)
    n = np.array(along_travel((0.0, float(np.cos(a)), float(np.sin(a))), np.array([0.1, 0.0, 1.0])))
    assert abs(float(n @ np.array([0.1, 0.0, 1.0]))) < 1e-9 and abs(np.linalg.norm(n) - 1.0) < 1e-9


def test_the_feet_of_what_stands_on_the_road() -> None:
    """contact.foot_rows: a pole standing on a level road gets the row of the road pixel below it; the
    road itself, a farther wall seen above the pole and the sky stand on nothing."""
    from dimde_infer.ground import GroundFit
    from dimde_infer.motion import road_hint
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    ry = (v - K[1, 2]) / F
    depth = np.where(ry > 1e-3, np.minimum(CAMERA_HEIGHT / np.maximum(ry, 1e-9), 200.0), 200.0).astype(np.float32)
    foot_v = 100                                      # the pole's foot row; the road there is 1.5 * F / 36 m away
    z = CAMERA_HEIGHT * F / (foot_v - K[1, 2])
    depth[60:foot_v, 200:220] = z                     # the pole's face, at its foot's depth
    depth[40:60, 200:220] = 3 * z                     # a wall behind, seen over the pole
    fit = GroundFit(normal=(0.0, 1.0, 0.0), height=CAMERA_HEIGHT, inlier_share=1.0, candidates=1000)
    hint = road_hint(depth, K, fit, 0.08, contact_tol=0.1)
    assert hint is not None and hint.foot is not None
    foot = hint.foot
    # the pole stands on the road just below it (its lowest rows are within the road's tolerance)
    assert np.all(np.abs(foot[60:foot_v - 4, 200:220] - foot_v) <= 3)
    assert np.isnan(foot[40:60, 200:220]).all()               # the wall behind does not
    assert np.isnan(foot[foot_v:, :]).all()                   # the road stands on nothing
    assert np.isnan(foot[:40, :]).all()                       # nor the sky
    assert road_hint(depth, K, fit, 0.08).foot is None        # not asked for
    # the pole's lowest rows pass the road's tolerance, so its foot sits on the pole itself: judged against
    # that pixel's own depth, the pole stands at a tolerance far below the road's 8%
    tight = road_hint(depth, K, fit, 0.08, contact_tol=0.02).foot
    assert np.isfinite(tight[60:foot_v - 4, 200:220]).all()


def test_the_foot_bounds_a_car_at_the_camera_speed_over_its_whole_height() -> None:
    """A car holding the camera's speed (zero flow) whose face the depth puts at its foot: the road
    bound at its own rows sees only its lower part (near the horizon the road's parallax is under a
    pixel); bounded at its foot, the whole face is a mover. A static pole standing on the road stays
    static either way."""
    from dimde_infer.ground import GroundFit
    from dimde_infer.motion import road_hint
    flow, grey = _scene()
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    ry = (v - K[1, 2]) / F
    depth = np.where(ry > 1e-3, np.minimum(CAMERA_HEIGHT / np.maximum(ry, 1e-9), 200.0), 200.0).astype(np.float32)
    rows, cols = CAR
    depth[rows, cols] = CAMERA_HEIGHT * F / (rows.stop - K[1, 2])     # its face at its foot's depth
    pole = (slice(70, 110), slice(60, 80))
    zp = CAMERA_HEIGHT * F / (pole[0].stop - K[1, 2])
    depth[pole] = zp
    x, y = (u[pole] - K[0, 2]) / F * zp, (v[pole] - K[1, 2]) / F * zp
    flow[pole] = np.stack([F * x / (zp + 1) + K[0, 2] - u[pole], F * y / (zp + 1) + K[1, 2] - v[pole]], -1)
    fit = GroundFit(normal=(0.0, 1.0, 0.0), height=CAMERA_HEIGHT, inlier_share=1.0, candidates=1000)
    cfg = GroundBoundConfig(margin=0.3)
    own = _floor(flow, grey, road_hint(depth, K, fit, 0.08), cfg)
    feet = _floor(flow, grey, road_hint(depth, K, fit, 0.08, contact_tol=0.1), cfg, image_hw=(H, W))
    assert own is not None and feet is not None
    top = slice(rows.start // 4, (rows.start + 8) // 4)              # the car's upper block rows
    car_cols = slice(cols.start // 4 + 1, cols.stop // 4 - 1)
    # bounded at its foot, the car's upper rows need well over their own rows' road parallax
    assert np.all(feet[top, car_cols] > 1.5 * own[top, car_cols])
    assert np.all(feet >= own - 1e-6)                                # the foot only raises the floor
    # the pole's own parallax stays above the floor at its foot (static: it is at that depth)
    pr, pc = slice(pole[0].start // 4 + 1, pole[0].stop // 4 - 1), slice(pole[1].start // 4 + 1, pole[1].stop // 4 - 1)
    b_par = np.hypot(*[cv2.resize(np.ascontiguousarray(flow[..., i]), (W // 4, H // 4), interpolation=cv2.INTER_AREA)
                       for i in (0, 1)])
    assert np.all(feet[pr, pc] < b_par[pr, pc])


def test_the_foot_caps_the_parallax_of_a_car_closing_in() -> None:
    """A car driving towards the camera flows as if twice as near as it is (closing at twice the
    camera's speed): nearer than the road at its own rows allows, so the floor alone takes it for a
    static point; no nearer than its foot (the ceiling) rules it out. The road stays static with it."""
    from dimde_infer.ground import GroundFit
    from dimde_infer.motion import road_hint
    from dimde_infer.motion.ground_bound import ground_bounds
    from dimde_infer.motion.residual import _blocks, _half_line_offset
    from dimde_infer.motion.rigid import _rotated_rays
    flow, grey = _scene()
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    ry = (v - K[1, 2]) / F
    depth = np.where(ry > 1e-3, np.minimum(CAMERA_HEIGHT / np.maximum(ry, 1e-9), 200.0), 200.0).astype(np.float32)
    rows, cols = CAR
    z = CAMERA_HEIGHT * F / (rows.stop - K[1, 2])
    depth[rows, cols] = z
    x, y = (u[CAR] - K[0, 2]) / F * z, (v[CAR] - K[1, 2]) / F * z
    flow[CAR] = np.stack([F * x / (z + 2) + K[0, 2] - u[CAR], F * y / (z + 2) + K[1, 2] - v[CAR]], -1)  # 2 m a frame
    fit = GroundFit(normal=(0.0, 1.0, 0.0), height=CAMERA_HEIGHT, inlier_share=1.0, candidates=1000)
    ego = EgoMotion(mode="essential", used=True, R=np.eye(3), t=np.array([0.0, 0.0, 1.0]))
    b = _blocks(flow, grey, 4)
    m = _rotated_rays(np.eye(3), b.x, b.y)
    dx, dy = b.x2 - m[0], b.y2 - m[1]
    inner = (slice(rows.start // 4 + 1, rows.stop // 4 - 2), slice(cols.start // 4 + 1, cols.stop // 4 - 1))

    def offset(cfg: GroundBoundConfig, contact: bool) -> np.ndarray:
        hint = road_hint(depth, K, fit, 0.08, contact_tol=0.1 if contact else None)
        floor, ceil = ground_bounds(dx, dy, m, (m[0], m[1]), b.x, b.y, K, ego, 4, 0.04 * W, cfg, hint, b.texture,
                                    1.0, (H, W))
        rx, ry_ = _half_line_offset(dx, dy, m[0], m[1], K, ego.t, floor, ceil)
        return np.hypot(rx, ry_)

    cfg = GroundBoundConfig(margin=0.3)
    assert np.median(offset(cfg, False)[inner]) < 0.2                                   # static to the floor
    assert np.median(offset(GroundBoundConfig(margin=0.3, contact_ceiling=False), True)[inner]) < 0.2
    with_ceiling = offset(cfg, True)
    assert np.median(with_ceiling[inner]) > 1.0                                         # over the ceiling
    road = (slice(rows.stop // 4 + 2, H // 4 - 2), slice(8, W // 4 - 8))
    assert np.percentile(with_ceiling[road], 95) < 0.3                                  # the road is static


def _standing_scene() -> tuple[np.ndarray, np.ndarray, np.ndarray, "GroundFit"]:
    """_scene's flow and grey with a depth map whose CAR face stands at its foot's depth, and the level plane."""
    from dimde_infer.ground import GroundFit
    flow, grey = _scene()
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    ry = (v - K[1, 2]) / F
    depth = np.where(ry > 1e-3, np.minimum(CAMERA_HEIGHT / np.maximum(ry, 1e-9), 200.0), 200.0).astype(np.float32)
    depth[CAR] = CAMERA_HEIGHT * F / (CAR[0].stop - K[1, 2])
    return flow, grey, depth, GroundFit(normal=(0.0, 1.0, 0.0), height=CAMERA_HEIGHT, inlier_share=1.0,
                                        candidates=1000)


def test_the_travel_is_taken_in_the_current_frame() -> None:
    """X_prev = R X_cur + t: the camera moves along R^T t in the current frame, where the hint's plane is;
    a direction no road can have (45 degrees up) is not followed."""
    from dimde_infer.motion.ground_bound import _held_normal
    a, p = np.radians(8.0), np.radians(6.0)
    R = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    travel = np.array([0.0, 0.0, 1.0])                       # straight ahead in the current frame
    ego = EgoMotion(mode="essential", used=True, R=R, t=R @ travel)
    pitched = (0.0, float(np.cos(p)), float(np.sin(p)))
    n = np.array(_held_normal(pitched, ego, GroundBoundConfig()))
    assert abs(float(n @ travel)) < 1e-9 and n[1] > 0.99     # held to R^T t, not to t
    up = EgoMotion(mode="essential", used=True, R=np.eye(3), t=np.array([0.0, -0.7, 0.7]))
    assert _held_normal(pitched, up, GroundBoundConfig()) == pitched
    assert _held_normal(pitched, ego, GroundBoundConfig(along_travel=False)) == pitched


def test_feet_from_a_smaller_squashed_depth_map_land_on_the_same_rows() -> None:
    """The runtime's hint is at the net's size (here half the height, a quarter of the width: squashed)
    while the blocks are in the motion image's pixels: the feet map to the same floor within a block."""
    from dimde_infer.motion import road_hint
    flow, grey, depth, fit = _standing_scene()
    small = cv2.resize(depth, (W // 4, H // 2), interpolation=cv2.INTER_NEAREST)
    Ks = K.copy()
    Ks[0] /= 4.0
    Ks[1] /= 2.0
    Ks[0, 2], Ks[1, 2] = (K[0, 2] + 0.5) / 4.0 - 0.5, (K[1, 2] + 0.5) / 2.0 - 0.5
    cfg = GroundBoundConfig(margin=0.3)
    full = _floor(flow, grey, road_hint(depth, K, fit, 0.08, contact_tol=0.1), cfg, image_hw=(H, W))
    squashed = _floor(flow, grey, road_hint(small, Ks, fit, 0.08, contact_tol=0.1), cfg, image_hw=(H, W))
    assert full is not None and squashed is not None
    top = (slice(CAR[0].start // 4 + 1, (CAR[0].start + 12) // 4), slice(CAR[1].start // 4 + 2, CAR[1].stop // 4 - 2))
    np.testing.assert_allclose(squashed[top], full[top], rtol=0.15)


def test_a_foot_beyond_what_dis_follows_keeps_the_blocks_own_floor() -> None:
    """Where the foot's floor is too large for DIS (max_px), a standing block keeps the floor of its own
    ray: the feet only ever raise the bound."""
    from dimde_infer.motion import road_hint
    from dimde_infer.motion.ground_bound import ground_bounds
    from dimde_infer.motion.residual import _blocks
    from dimde_infer.motion.rigid import _rotated_rays
    flow, grey, depth, fit = _standing_scene()
    ego = EgoMotion(mode="essential", used=True, R=np.eye(3), t=np.array([0.0, 0.0, 1.0]))
    b = _blocks(flow, grey, 4)
    m = _rotated_rays(np.eye(3), b.x, b.y)
    cfg = GroundBoundConfig(margin=0.3)
    own, feet = (ground_bounds(b.x2 - m[0], b.y2 - m[1], m, (m[0], m[1]), b.x, b.y, K, ego, 4, 2.5, cfg,
                               road_hint(depth, K, fit, 0.08, contact_tol=tol), b.texture, 1.0, (H, W))[0]
                 for tol in (None, 0.1))
    assert (own > 0).any() and np.all(feet >= own)


def test_the_road_bound_with_feet_reaches_the_residual() -> None:
    """The residual's blocks pass the motion image's size to the bound: with the hint's feet the car's
    upper rows are movers, without them they are not."""
    from dimde_infer.motion import road_hint
    from dimde_infer.motion.residual import _residual_blocks
    flow, grey, depth, fit = _standing_scene()
    ego = EgoMotion(mode="essential", used=True, R=np.eye(3), t=np.array([0.0, 0.0, 1.0]))
    top = (slice(CAR[0].start // 4 + 1, (CAR[0].start + 8) // 4), slice(CAR[1].start // 4 + 2, CAR[1].stop // 4 - 2))
    res = [_residual_blocks(flow, K, ego, MotionConfig(), grey, road=road_hint(depth, K, fit, 0.08, contact_tol=tol))
           for tol in (None, 0.1)]
    assert np.median(res[1].residual[top]) > 1.5 * np.median(res[0].residual[top]) + 0.5
