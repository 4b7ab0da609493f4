"""Real-footage helpers: one camera convention, aspect-keeping net sizes, the road plane, flicker,
--start/--end, the DGP LiDAR reader and the ground-plane baseline."""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from dimde_infer import camera
from dimde_infer.net_size import fit_net_size
from dimde_infer.errors import InputError
from dimde_measure.evaluate import ground_plane_prior
from dimde_measure.flicker import flicker
from dimde_infer.ground import GroundConfig, GroundScale, fit_ground
from dimde_infer.sources import SourceOptions, open_source

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def test_from_fov_square_pixels_centred() -> None:
    K = camera.from_fov(720, 1280, 90.0)
    assert K[0, 0] == pytest.approx(640.0) and K[1, 1] == K[0, 0]
    assert K[0, 2] == pytest.approx(639.5) and K[1, 2] == pytest.approx(359.5)
    with pytest.raises(InputError):
        camera.from_fov(10, 10, 0.0)


def test_scale_keeps_pixel_centres() -> None:
    K = camera.from_params(100.0, 100.0, 49.5, 24.5)        # exact centre of a 100 x 50 image
    K2 = camera.scale(K, (50, 100), (25, 50))
    assert K2[0, 0] == pytest.approx(50.0) and K2[0, 2] == pytest.approx(24.5) and K2[1, 2] == pytest.approx(12.0)
    # a scale and its inverse give K back
    np.testing.assert_allclose(camera.scale(K2, (25, 50), (50, 100)), K)


def test_aspect_crop_is_centred_and_keeps_the_target_aspect() -> None:
    assert camera.aspect_crop((720, 1280), (96, 320)) == (168, 0, 384, 1280)
    assert camera.aspect_crop((100, 1000), (96, 320)) == (0, 333, 100, 333)


@pytest.mark.parametrize("src, expect", [((375, 1242), (96, 320)), ((720, 1280), (128, 224)),
                                         ((1216, 1936), (128, 192))])
def test_fit_net_size_aspect_keeps_budget(src: tuple[int, int], expect: tuple[int, int]) -> None:
    h, w = fit_net_size(src, (96, 320), "aspect")
    assert (h, w) == expect and h % 32 == 0 and w % 32 == 0
    assert abs(math.log((w / h) / (src[1] / src[0]))) < 0.2           # within 20 % of the source aspect
    assert fit_net_size(src, (96, 320), "squash") == (96, 320)


def test_fit_net_size_focal_puts_the_training_focal_length_on_the_net() -> None:
    """The focal fit resizes so the source's focal lengths become the training camera's (net pixels),
    square pixels whatever the source's, one scale for both sides, a pixel cap for a wide lens and a side
    floor for a long one."""
    def sides_ok(hw: tuple[int, int], src_aspect: float, tol: float) -> bool:
        return hw[0] % 32 == 0 and hw[1] % 32 == 0 and abs(math.log((hw[1] / hw[0]) / src_aspect)) < tol

    kitti = camera.from_params(721.5, 721.5, 609.6, 172.9)
    assert fit_net_size((375, 1242), (96, 320), "focal", 32, kitti, 185.7) == (96, 320)   # the training camera
    wide = camera.from_fov(720, 1280, 70.0)                                             # fy 914 px
    assert fit_net_size((720, 1280), (96, 320), "focal", 32, wide, 185.7) == (160, 288)  # 146 x 260 exactly
    # a narrower lens on the same sensor: fewer net pixels, the same scale per radian
    narrow = fit_net_size((720, 1280), (96, 320), "focal", 32, camera.from_fov(720, 1280, 50.0), 185.7)
    assert narrow == (96, 160) and sides_ok(narrow, 16 / 9, 0.1)
    # a long lens: the shorter side at the floor, both sides scaled alike (not a 64 x 64 squash)
    tele = fit_net_size((720, 1280), (96, 320), "focal", 32, camera.from_fov(720, 1280, 15.0), 185.7)
    assert tele[0] == 64 and sides_ok(tele, 16 / 9, 0.15)
    # non-square source pixels (fx = 2 fy) come out square: the width follows fx, the height fy
    anamorphic = camera.from_params(1000.0, 500.0, 640.0, 360.0)
    assert fit_net_size((720, 1280), (96, 320), "focal", 32, anamorphic, 185.7) == (256, 224)
    # a fish-eye-wide lens would need far more pixels than the bundle's: capped near FOCAL_MAX_SHARE x
    from dimde_infer.net_size import FOCAL_MAX_SHARE
    fisheye = fit_net_size((720, 1280), (96, 320), "focal", 32, camera.from_fov(720, 1280, 150.0), 185.7)
    assert fisheye[0] * fisheye[1] <= FOCAL_MAX_SHARE * 96 * 320 and sides_ok(fisheye, 16 / 9, 0.1)
    # the row cap: a taller net than 4/3 of the training rows gets its near road wrong, so both sides
    # shrink alike until the rows fit (16:9 at 70 degrees: 146 x 260 -> 128 x 224; 4:3 at 60 degrees)
    assert fit_net_size((720, 1280), (96, 320), "focal", 32, wide, 185.7, 128.0) == (128, 224)
    four_three = fit_net_size((480, 640), (96, 320), "focal", 32, camera.from_fov(480, 640, 60.0), 185.7, 128.0)
    assert four_three[0] == 128 and sides_ok(four_three, 4 / 3, 0.15)
    # a camera of the training shape gets the bundle's size whatever its lens (the net trained there over
    # 40-95 degrees): not a 64-row net for a long lens nor a capped one for a wide lens
    for fov in (40.0, 95.0):
        assert fit_net_size((375, 1242), (96, 320), "focal", 32, camera.from_fov(375, 1242, fov), 185.7, 128.0) \
            == (96, 320)
    assert fit_net_size((200, 640), (96, 320), "focal", 32, camera.from_fov(200, 640, 50.0), 185.7, 128.0) \
        == (96, 320)                                                   # 3.2:1, within 15% of 3.33:1
    # a camera of another shape that the training rows already hold is not touched by the cap (2:1, 50 deg)
    long_2x1 = camera.from_fov(360, 720, 50.0)
    assert fit_net_size((360, 720), (96, 320), "focal", 32, long_2x1, 185.7, 128.0) \
        == fit_net_size((360, 720), (96, 320), "focal", 32, long_2x1, 185.7) == (96, 192)
    with pytest.raises(Exception, match="intrinsics"):
        fit_net_size((720, 1280), (96, 320), "focal")


def test_focal_limit_names_the_rule_that_set_the_size() -> None:
    """Which rule sized the net: the fit notes name it (a KITTI-shaped long lens is the same-shape rule, not
    the side floor; a 4:1 fish-eye the pixel cap, not the row cap)."""
    from dimde_infer.net_size import focal_limit
    cases = [((375, 1242), 20.0, "same shape"), ((720, 1280), 70.0, "row cap"), ((360, 720), 50.0, None),
             ((720, 1280), 10.0, "side floor"), ((240, 960), 120.0, "pixel cap")]
    for src, fov, rule in cases:
        assert focal_limit(src, (96, 320), camera.from_fov(src[0], src[1], fov), 185.7, 128.0) == rule, (src, fov)


def test_the_engine_prepares_the_focal_fits_net_size_from_the_frames_camera() -> None:
    """What `prepare` feeds the nets follows the K it is given (not only the run record's size)."""
    from dataclasses import replace as dc_replace
    from dimde_infer.engine import DepthEngine, EngineConfig
    eng = DepthEngine(None, dc_replace(EngineConfig(), fit="focal"))
    frame = np.full((180, 320, 3), 128, np.uint8)
    for fov, hw in ((50.0, (96, 160)), (90.0, (128, 224))):   # 90 degrees: the row cap (4/3 x 96)
        eng.reset()
        assert eng.prepare(frame, K=camera.from_fov(180, 320, fov)).x.shape[2:] == hw


def test_the_training_focal_is_the_training_cameras() -> None:
    """The default bundle's training focal: KITTI's fy / H (about 1.93) x the 96-row training images."""
    from dimde_infer.engine import DepthEngine
    assert DepthEngine(None).training_focal == pytest.approx(185.7, abs=0.5)
    assert DepthEngine(None).training_rows == 96


def test_the_default_fit_is_the_capped_focal_fit() -> None:
    """Without --fit a 16:9 clip at the assumed 70 degrees goes into a 224 x 128 net (square pixels, the
    training focal length capped at 4/3 of the training rows), not the squash's 320 x 96."""
    from dimde_infer.engine import DepthEngine, EngineConfig
    assert EngineConfig().fit == "focal"
    assert DepthEngine(None).geometry_for((720, 1280)).height == 128
    assert DepthEngine(None).geometry_for((720, 1280)).width == 224
    kitti = DepthEngine(None).geometry_for((375, 1242), camera.from_params(721.5, 721.5, 609.6, 172.9))
    assert (kitti.height, kitti.width) == (96, 320)       # the training camera: the squash's size exactly


def _road_depth(h: int, w: int, K: np.ndarray, height: float) -> np.ndarray:
    """Depth of a flat road `height` below a level camera, 80 m above the horizon."""
    return ground_plane_prior(K, h, w, camera_height=height, far=80.0).copy()


def test_fit_ground_recovers_the_camera_height_at_any_scale() -> None:
    K = camera.from_fov(96, 320, 80.0)
    depth = _road_depth(96, 320, K, 1.65)
    rng = np.random.default_rng(0)
    depth *= np.float32(0.37) * (1 + rng.normal(0, 0.005, depth.shape)).astype(np.float32)
    fit = fit_ground(depth, K, None, GroundConfig())
    assert fit is not None and fit.height == pytest.approx(1.65 * 0.37, rel=0.03)
    assert fit.normal[1] > 0.99 and fit.inlier_share > 0.8
    scaler = GroundScale(GroundConfig(camera_height=1.65, momentum=0.0))
    scale, used = scaler.update(fit)
    assert used and scale == pytest.approx(1 / 0.37, rel=0.03)


def test_fit_ground_falls_back_to_a_looser_fit_on_a_noisy_road() -> None:
    """Traffic fills most of the lower image and a net's road is noisier than the strict 4% tolerance:
    the fallback fit finds the road, says so, and still recovers the height; without it, no plane."""
    K = camera.from_fov(96, 320, 80.0)
    depth = _road_depth(96, 320, K, 1.65)
    rng = np.random.default_rng(1)
    depth *= (1 + rng.normal(0, 0.06, depth.shape)).astype(np.float32)
    depth[:, :190] = rng.uniform(3, 30, (96, 190)).astype(np.float32)     # clutter: cars, barriers
    assert fit_ground(depth, K, None, GroundConfig(fallback_tol=None)) is None
    fit = fit_ground(depth, K, None, GroundConfig())
    assert fit is not None and fit.fallback and fit.to_dict()["fallback"] is True
    assert fit.height == pytest.approx(1.65, rel=0.05)
    clean = fit_ground(_road_depth(96, 320, K, 1.65), K, None, GroundConfig())
    assert clean is not None and not clean.fallback           # the strict fit decides when it can


def test_fit_ground_refuses_a_plane_leaning_more_than_a_road_can() -> None:
    """A level camera sees no road rolled by 17 degrees: such a plane in a net's depth is the depth
    leaning (its height is wrong), so the default 10-degree bound refuses it; 25 degrees takes it."""
    K = camera.from_fov(96, 320, 80.0)
    v, u = np.mgrid[0:96, 0:320].astype(np.float64)
    roll = np.radians(17.0)
    n_dot_ray = np.sin(roll) * (u - K[0, 2]) / K[0, 0] + np.cos(roll) * (v - K[1, 2]) / K[1, 1]
    depth = np.where(n_dot_ray > 1e-3, 1.65 / np.maximum(n_dot_ray, 1e-3), 80.0).astype(np.float32)
    depth = np.minimum(depth, 80.0)
    assert GroundConfig().max_tilt == 10.0
    assert fit_ground(depth, K, None, GroundConfig(fallback_tol=None)) is None
    loose = fit_ground(depth, K, None, GroundConfig())   # the fallback may find a strip of it, level enough
    assert loose is None or (loose.fallback and loose.normal[1] >= np.cos(np.radians(10.0)))
    leaning = fit_ground(depth, K, None, GroundConfig(max_tilt=25.0, max_roll=None))
    assert leaning is not None and leaning.normal[0] == pytest.approx(np.sin(roll), abs=0.02)


def test_fit_ground_bounds_the_roll_apart_from_the_pitch() -> None:
    """A plane rolled by 6 degrees is within the 10-degree tilt bound but not the 3-degree roll bound (a
    car's camera and the road's camber lean a degree or two); a plane pitched by 6 degrees passes both."""
    K = camera.from_fov(96, 320, 80.0)
    v, u = np.mgrid[0:96, 0:320].astype(np.float64)
    x, y = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    a = np.radians(6.0)

    def plane(n_dot_ray: np.ndarray) -> np.ndarray:
        return np.minimum(np.where(n_dot_ray > 1e-3, 1.65 / np.maximum(n_dot_ray, 1e-3), 80.0), 80.0).astype(np.float32)

    rolled, pitched = plane(np.sin(a) * x + np.cos(a) * y), plane(np.cos(a) * y + np.sin(a) * 1.0)
    strict = GroundConfig(fallback_tol=None)
    assert GroundConfig().max_roll == 3.0
    assert fit_ground(rolled, K, None, strict) is None
    free = fit_ground(rolled, K, None, GroundConfig(fallback_tol=None, max_roll=None))
    assert free is not None and free.normal[0] == pytest.approx(np.sin(a), abs=0.01)
    fit = fit_ground(pitched, K, None, strict)
    assert fit is not None and fit.normal[2] == pytest.approx(np.sin(a), abs=0.01)
    assert fit.height == pytest.approx(1.65, rel=0.01)


def test_fit_ground_holds_the_normal_perpendicular_to_the_travel() -> None:
    """Given the direction of travel, the plane contains it: a road pitched by 4 degrees is found with
    its normal exactly perpendicular to a travel along it; travelling along the optical axis instead,
    the normal is held level (perpendicular to that axis) whatever the depth's lean."""
    from dimde_infer.ground import travel_direction
    from dimde_infer.motion.config import EgoMotion
    K = camera.from_fov(96, 320, 80.0)
    v, u = np.mgrid[0:96, 0:320].astype(np.float64)
    a = np.radians(4.0)
    n_dot_ray = np.cos(a) * (v - K[1, 2]) / K[1, 1] + np.sin(a)
    depth = np.minimum(np.where(n_dot_ray > 1e-3, 1.65 / np.maximum(n_dot_ray, 1e-3), 80.0), 80.0).astype(np.float32)
    along = np.array([0.0, -np.sin(a), np.cos(a)])
    cfg = GroundConfig(fallback_tol=None)
    fit = fit_ground(depth, K, None, cfg, along)
    assert fit is not None and fit.travel and fit.to_dict()["travel"] is True
    assert abs(np.dot(fit.normal, along)) < 1e-9 and fit.height == pytest.approx(1.65, rel=0.01)
    axis = np.array([0.0, 0.0, 1.0])
    held = fit_ground(depth, K, None, GroundConfig(inlier_tol=0.2, fallback_tol=None), axis)
    assert held is not None and abs(held.normal[2]) < 1e-9
    free = fit_ground(depth, K, None, cfg)
    assert free is not None and not free.travel and free.normal[2] == pytest.approx(np.sin(a), abs=0.01)
    assert fit_ground(depth, K, None, GroundConfig(fallback_tol=None, use_travel=False), axis).travel is False
    ego = EgoMotion(mode="essential", used=True, R=np.eye(3), t=np.array([0.0, 0.0, -1.0]))
    np.testing.assert_allclose(np.abs(travel_direction(ego)), axis)
    # the camera turned 30 degrees about Y while driving: the travel is R^T t in the current frame
    c, s = np.cos(np.radians(30.0)), np.sin(np.radians(30.0))
    R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    turned = EgoMotion(mode="essential", used=True, R=R, t=np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(travel_direction(turned), R.T @ [0.0, 0.0, 1.0], atol=1e-12)
    assert travel_direction(EgoMotion(mode="magnitude")) is None


def test_fit_ground_refuses_a_scene_without_a_road() -> None:
    K = camera.from_fov(96, 320, 80.0)
    wall = np.full((96, 320), 5.0, np.float32)               # a fronto-parallel wall fills the view
    assert fit_ground(wall, K, None, GroundConfig()) is None
    scaler = GroundScale(GroundConfig(camera_height=1.65))
    assert scaler.update(None) == (1.0, False)               # no plane: flagged by the engine, not guessed


def test_ground_scale_steadies_a_wobbling_scale() -> None:
    K = camera.from_fov(96, 320, 80.0)
    base = _road_depth(96, 320, K, 1.5)
    scaler = GroundScale(GroundConfig(momentum=0.0))
    outs = []
    for s in (1.0, 1.1, 0.9, 1.05):
        d = base * np.float32(s)
        scale, _ = scaler.update(fit_ground(d, K, None, GroundConfig()))
        outs.append(d * scale)
    assert flicker(outs)["road_flicker"] < 0.01 < flicker([base * s for s in (1.0, 1.1, 0.9, 1.05)])["road_flicker"]


def test_flicker_measures_relative_change_on_the_road() -> None:
    d = np.full((100, 200), 10.0, np.float32)
    res = flicker([d, d * 1.05, d * 1.05])
    assert res["pairs"] == 2 and res["road_flicker"] == pytest.approx(0.025, abs=1e-6)


def test_start_end_select_video_frames(tmp_path: Path) -> None:
    path = tmp_path / "v.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (32, 16))
    for i in range(20):
        writer.write(np.full((16, 32, 3), 10 * i, np.uint8))
    writer.release()
    src = open_source(path, SourceOptions(start_s=0.5, end_s=1.2))
    assert [f.index for f in src] == list(range(5, 12)) and src.frame_count() == 7
    with pytest.raises(InputError):
        open_source(path, SourceOptions(start_s=1.0, end_s=0.5))
    frames = tmp_path / "frames"
    frames.mkdir()
    cv2.imwrite(str(frames / "a.png"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(InputError, match="need a video"):
        open_source(frames, SourceOptions(start_s=1.0))
    with pytest.raises(InputError, match="past the end of the video"):   # the clip is 2.0 s
        open_source(path, SourceOptions(start_s=2.5, end_s=4.0))


def test_resume_refuses_another_start_and_the_cli_refuses_zero_threads(tmp_path: Path) -> None:
    """A resumed folder made from --start 0.5 must not be continued from --start 1.0 (its frame
    indices would mean other frames): one line, exit 2; no --start and --start 0 are one start; --threads 0
    is refused by the option itself."""
    from click.testing import CliRunner

    from dimde_cli.infer import main

    path = tmp_path / "v.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (320, 96))
    rng = np.random.default_rng(0)
    for _ in range(20):
        writer.write(rng.integers(0, 255, (96, 320, 3), dtype=np.uint8))
    writer.release()
    out = tmp_path / "o"
    base = [str(path), "--out", str(out), "--threads", "1", "--iterations", "0", "--quiet"]
    assert CliRunner().invoke(main, base + ["--start", "0.5", "--end", "0.8"]).exit_code == 0
    again = CliRunner().invoke(main, base + ["--start", "0.5", "--end", "1.0", "--resume"])
    assert again.exit_code == 0, again.output
    moved = CliRunner().invoke(main, base + ["--start", "1.0", "--end", "1.5", "--resume"])
    assert moved.exit_code == 2 and "first_frame" in moved.output and "Traceback" not in moved.output
    same = CliRunner().invoke(main, [*base[:2], str(tmp_path / "n"), *base[3:], "--end", "0.5"])
    assert same.exit_code == 0          # no --start and --start 0 are the same first frame
    zero_start = CliRunner().invoke(main, [*base[:2], str(tmp_path / "n"), *base[3:], "--start", "0", "--end", "0.8", "--resume"])
    assert zero_start.exit_code == 0, zero_start.output
    zero = CliRunner().invoke(main, base[:2] + [str(tmp_path / "z"), "--threads", "0"])
    assert zero.exit_code == 2 and not (tmp_path / "z").exists()


def test_ground_plane_prior_is_the_flat_road() -> None:
    K = camera.from_params(100.0, 100.0, 50.0, 20.0)
    d = ground_plane_prior(K, 40, 100, camera_height=2.0, far=80.0)
    assert d[30, 7] == pytest.approx(2.0 * 100 / 10) and d[10, 3] == 80.0 and d[20, 0] == 80.0


@pytest.mark.skipif(not (SHARED / "tri_dgp").is_dir(), reason="needs ../shared/data/tri_dgp")
def test_dgp_lidar_projects_into_the_front_camera() -> None:
    from dimde_measure.gt_formats import find_frames, load

    srcs = find_frames(SHARED / "tri_dgp", "dgp")
    assert len(srcs) == 3
    f = load(srcs[0])
    valid = f.depth > 0
    assert f.depth.shape == f.image_bgr.shape[:2] == (1216, 1936)
    assert 3000 < valid.sum() < 6000                         # README: about 4.8k points in view
    assert 4.0 < f.depth[valid].min() and np.median(f.depth[valid]) < 40
    # the car ahead at about 8 m (README) covers the image centre
    centre = f.depth[500:800, 800:1150]
    assert 6.0 < np.median(centre[centre > 0]) < 11.0


def test_deblock_removes_the_sub_pixel_grid_and_keeps_the_scene() -> None:
    from dimde_infer.imaging import deblock

    h, w = 48, 160
    ramp = np.linspace(5.0, 40.0, h, dtype=np.float32)[:, None] * np.ones((1, w), np.float32)
    grid = np.where((np.arange(h)[:, None] % 2) ^ (np.arange(w)[None, :] % 2), 1.08, 1 / 1.08).astype(np.float32)
    out = deblock(ramp * grid)
    inner = (slice(2, -2), slice(2, -2))
    assert np.abs(np.log(out[inner] / ramp[inner])).max() < 0.01          # the grid is gone
    assert np.abs(np.log(deblock(ramp)[inner] / ramp[inner])).max() < 0.005   # a smooth scene is kept
    holes = ramp.copy()
    holes[3, 3] = 0.0
    assert deblock(holes) is holes                                          # invalid pixels: left alone


def test_box_scores_count_found_cars_and_false_area(tmp_path: Path) -> None:
    from dimde_measure.boxes import score_mask

    mask = np.zeros((100, 200), np.uint8)
    mask[10:30, 10:50] = 255          # covers the first box fully
    mask[60:62, 100:110] = 255        # 20 px outside every box
    res = score_mask(mask, [{"box": [10, 10, 50, 30], "main": True}, {"box": [120, 50, 160, 90]}])
    assert [b["found"] for b in res["boxes"]] == [True, False]
    assert res["outside_share"] == pytest.approx(20 / 20000)
    # dimde-eval --boxes reports counts, not only rates
    from click.testing import CliRunner
    from dimde_cli.eval import main
    (tmp_path / "run" / "mask").mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "run" / "mask" / "000000.png"), mask)
    labels = tmp_path / "labels.json"
    labels.write_text('{"frames": {"0": [{"box": [10, 10, 50, 30], "main": true}, {"box": [120, 50, 160, 90]}]}}')
    out = CliRunner().invoke(main, ["--boxes", str(labels), "--run", str(tmp_path / "run")], catch_exceptions=False)
    assert out.exit_code == 0
    assert "1 of 2 labelled cars found (0.50; >= 30% of the box masked), main (near) cars 1 of 1 (1.00)" in out.output


def _flat_road_depth(h: int, w: int, horizon: int, fy: float = 200.0, cam_h: float = 1.5) -> np.ndarray:
    """A flat road's depth (metres, float32 [h, w]) below the horizon row, 80 m above it."""
    rows = np.arange(h, dtype=np.float32)[:, None] - horizon
    depth = np.where(rows > 0.5, fy * cam_h / np.maximum(rows, 0.5), 80.0).astype(np.float32)
    return np.minimum(depth, 80.0) * np.ones((1, w), np.float32)


def test_box_depth_profile_tells_a_standing_car_from_road_and_blob(tmp_path: Path) -> None:
    """A car drawn at its foot's depth stands out; the same box painted as road (rises to the horizon) or a
    blob of one depth (no contrast with what is behind it) does not; dimde-eval --boxes prints the count."""
    from dimde_measure.boxes import score_mask, _rise_scores
    road = _flat_road_depth(120, 200, horizon=40)
    box = [80, 36, 120, 70]                         # foot at row 70: 10 m ahead, top just above the horizon
    car = road.copy()
    car[36:70, 80:120] = road[69, 100]
    blob = np.full_like(road, 12.0)
    verdict = {}
    for name, depth in (("car", car), ("road", road), ("blob", blob)):
        per = score_mask(np.zeros((120, 200), np.uint8), [{"box": box}])["boxes"]
        _rise_scores(depth, per)
        verdict[name] = per[0]
    assert verdict["car"]["stands_out"] and verdict["car"]["depth_rise"] == pytest.approx(1.0, abs=0.01)
    assert not verdict["road"]["stands_out"] and verdict["road"]["depth_rise"] > 2.0
    assert not verdict["blob"]["stands_out"] and verdict["blob"]["depth_contrast"] == pytest.approx(1.0)
    from dimde_measure.boxes import depth_profile
    assert depth_profile(car, [80, 0, 120, 70]) is None           # at the top edge: nothing above to compare
    # through the CLI, from the run's 16-bit depth PNGs
    from click.testing import CliRunner
    from dimde_cli.eval import main
    from dimde_infer.writers import write_depth_png
    for sub in ("mask", "depth"):
        (tmp_path / "run" / sub).mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "run" / "mask" / "000000.png"), np.zeros((120, 200), np.uint8))
    write_depth_png(tmp_path / "run" / "depth" / "000000.png", car)
    labels = tmp_path / "labels.json"
    labels.write_text('{"frames": {"0": [{"box": [80, 36, 120, 70], "main": true}, {"box": [10, 80, 30, 84]}]}}')
    out = CliRunner().invoke(main, ["--boxes", str(labels), "--run", str(tmp_path / "run")], catch_exceptions=False)
    assert out.exit_code == 0
    assert "in the depth, 1 of 1 labelled cars stand out" in out.output      # the 4-row box has no profile
    assert "main (near) cars 1 of 1" in out.output
    # an 8-bit or another-size depth PNG is refused, not scored
    from dimde_measure.boxes import score_run
    for bad in (np.zeros((120, 200), np.uint8), np.zeros((10, 10), np.uint16)):
        cv2.imwrite(str(tmp_path / "run" / "depth" / "000000.png"), bad)
        with pytest.raises(InputError, match="not a 200x120 16-bit single-channel depth PNG"):
            score_run(tmp_path / "run", labels)


def test_box_scoring_names_a_missing_or_odd_mask_frame(tmp_path: Path) -> None:
    """A mask frame missing inside the run's span, or of another size than the run's others, is named as
    such (not blamed on the labels)."""
    from dimde_measure.boxes import score_run
    (tmp_path / "run" / "mask").mkdir(parents=True)
    for i in (0, 2):
        cv2.imwrite(str(tmp_path / "run" / "mask" / f"{i:06d}.png"), np.zeros((8, 8), np.uint8))
    labels = tmp_path / "labels.json"
    labels.write_text('{"frames": {"0": [{"box": [0, 0, 4, 4]}], "1": [{"box": [0, 0, 4, 4]}]}}')
    with pytest.raises(InputError, match=r"000001.png: missing"):
        score_run(tmp_path / "run", labels)
    cv2.imwrite(str(tmp_path / "run" / "mask" / "000001.png"), np.zeros((10, 10), np.uint8))
    with pytest.raises(InputError, match=r"000001.png: 10x10, the run's other masks are 8x8"):
        score_run(tmp_path / "run", labels)


@pytest.mark.parametrize("text,needle", [
    ("null", "with at least one frame"), ("[]", "with at least one frame"), ('{"frames": {}}', "at least one frame"),
    ('{"format": "x", "frames": "nope"}', "with at least one frame"), ('[{"frame": "x"}]', "at least one frame"),
    ('{"frames": {"0": [[1, 2]]}}', "a box must be"), ('{"frames": {"x": []}}', "expected a frame index"),
    ('{"frames": {"0": [{"box": [5, 0, 1, 4]}]}}', "x0 < x1"), ("{oops", "cannot read box labels"),
    ('{"frames": {"\u00b2": []}}', "expected a frame index"), ('{"frames": {"0": [{"box": [-2, 0, 1, 4]}]}}', "0 <= x0"),
    ('{"frames": {"0": [{"box": [0, 0, 1e999, 4]}]}}', "a box must be"),
    ('{"frames": {"0": [{"box": [0, 0, 99, 4]}]}}', "beyond the run's 8x8 masks"),
])
def test_malformed_box_labels_are_one_line_errors(tmp_path: Path, text: str, needle: str) -> None:
    from dimde_measure.boxes import score_run
    labels = tmp_path / "labels.json"
    labels.write_text(text)
    (tmp_path / "run" / "mask").mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "run" / "mask" / "000000.png"), np.zeros((8, 8), np.uint8))
    with pytest.raises(InputError, match=needle) as err:
        score_run(tmp_path / "run", labels)
    assert "\n" not in str(err.value)


def test_box_labels_for_frames_the_run_lacks_say_so(tmp_path: Path) -> None:
    """No run folder, a run without mask/ and a run whose masks stop before a labelled frame get errors
    that say which."""
    from dimde_measure.boxes import score_run
    labels = tmp_path / "labels.json"
    labels.write_text('{"frames": {"0": [{"box": [0, 0, 4, 4]}], "080": [{"box": [0, 0, 4, 4], "main": true}]}}')
    with pytest.raises(InputError, match="no such run folder"):
        score_run(tmp_path / "run", labels)
    (tmp_path / "run").mkdir()
    with pytest.raises(InputError, match="no mask/ folder"):
        score_run(tmp_path / "run", labels)
    (tmp_path / "run" / "mask").mkdir()
    for i in range(3):
        cv2.imwrite(str(tmp_path / "run" / "mask" / f"{i:06d}.png"), np.zeros((8, 8), np.uint8))
    with pytest.raises(InputError, match=r"3 mask frames \(000000..000002\), the labels .* need frame 80"):
        score_run(tmp_path / "run", labels)
    mask = np.zeros((8, 8), np.uint8)
    mask[0:4, 0:4] = 7
    cv2.imwrite(str(tmp_path / "run" / "mask" / "000080.png"), mask)
    res = score_run(tmp_path / "run", labels)
    assert res["frames"] == 2 and res["boxes"] == 2 and res["main_found_rate"] == 1.0 and res["found_rate"] == 0.5
    assert list(res["per_frame"]) == ["0", "080"]            # the label file's own keys, in frame order


def test_shipped_box_labels_are_well_formed() -> None:
    from dimde_measure.boxes import read_labels
    frames = read_labels(Path(__file__).parent / "data" / "udacity_solidWhiteRight_boxes.json")
    boxes = [b for f in frames.values() for b in f]
    assert len(frames) == 7 and sum(b.get("main", False) for b in boxes) == 14
    assert all(0 <= b["box"][0] < b["box"][2] <= 960 and 0 <= b["box"][1] < b["box"][3] <= 540 for b in boxes)


def test_shipped_yolop_box_labels_are_well_formed() -> None:
    from dimde_measure.boxes import read_labels
    frames = read_labels(Path(__file__).parent / "data" / "yolop_input1_boxes.json")
    boxes = [b for f in frames.values() for b in f]
    assert sorted(int(k) for k in frames) == [0, 12, 24, 36, 48, 60] and len(boxes) == 19
    assert all(0 <= b["box"][0] < b["box"][2] <= 320 and 0 <= b["box"][1] < b["box"][3] <= 240 for b in boxes)
    main = [b for b in boxes if b.get("main")]
    assert len(main) == 13
    assert all((b["box"][2] - b["box"][0]) * (b["box"][3] - b["box"][1]) > 900 for b in main)


def test_shipped_kitti_raw_box_labels_are_well_formed() -> None:
    from dimde_measure.boxes import read_labels
    frames = read_labels(Path(__file__).parent / "data" / "kitti_raw_sfnd_boxes.json")
    boxes = [b for f in frames.values() for b in f]
    assert sorted(int(k) for k in frames) == [0, 12, 24, 36, 48] and len(boxes) == 32
    assert all(0 <= b["box"][0] < b["box"][2] <= 1242 and 0 <= b["box"][1] < b["box"][3] <= 375 for b in boxes)
    assert sum(b.get("main", False) for b in boxes) == 17


def test_the_masks_flow_keeps_the_bundles_size_under_the_focal_fit() -> None:
    """The motion masks' image comes from the bundle's size, not the focal fit's smaller net: a 16:9 clip's
    flow stays as wide as under the squash (the 224x128 net had cut it to 448 px and the cars found)."""
    from dimde_infer.engine import DepthEngine
    from dimde_infer.imaging import motion_size
    eng = DepthEngine(None)
    eng.prepare(np.full((540, 960, 3), 128, np.uint8))
    assert (eng.geometry.height, eng.geometry.width) == (128, 224)
    assert eng.motion_size((540, 960)) == motion_size((540, 960), (96, 320), 2, "aspect", 4)
    assert eng.motion_size((540, 960))[1] == 640
