"""Synthetic ground-truth generator: determinism, exact geometry, file round trip, CLI."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from click.testing import CliRunner

from dimde_cli.synth import main as synth_main
from dimde_infer.errors import DimdeError, InputError
from dimde_synth import (SCENARIOS, Sequence, SynthConfig, generate, iter_frames, read_sequence,
                               write_sequence)

H, W = 64, 192


def small(**kw) -> SynthConfig:
    """A tiny config for fast tests."""
    base = dict(height=H, width=W, frames=6, seed=3)
    base.update(kw)
    return SynthConfig(**base)


def world_rays(K: np.ndarray, pose: np.ndarray, h: int = H, w: int = W) -> np.ndarray:
    """World ray directions [h,w,3] with camera z = 1 for every pixel centre."""
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs)], -1)
    return rays @ pose[:3, :3].T


def reproject(seq: Sequence, t: int, velocities: dict[int, np.ndarray] | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Move frame t's valid pixels to frame t+1 (static, or with each object's velocity, m/frame).

    Returns (mask of source pixels that land inside [H,W], u1, v1 float pixel coords, z1 predicted depth).
    """
    K, pose0, pose1 = seq.K, seq.poses[t], seq.poses[t + 1]
    h, w = seq.depth.shape[1:]
    pts = world_rays(K, pose0, h, w) * seq.depth[t][..., None] + pose0[:3, 3]
    if velocities:
        for k, vel in velocities.items():
            pts[seq.dynamic[t] == k] += vel
    cam = (pts - pose1[:3, 3]) @ pose1[:3, :3]
    z1 = cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u1 = K[0, 0] * cam[..., 0] / z1 + K[0, 2]
        v1 = K[1, 1] * cam[..., 1] / z1 + K[1, 2]
    inside = (seq.depth[t] > 0) & (z1 > 0) & (u1 >= 0) & (u1 <= w - 1) & (v1 >= 0) & (v1 <= h - 1)
    return inside, u1, v1, z1


def bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples of img [h,w] (or [h,w,C]) at float pixel coords u, v (clipped inside)."""
    h, w = img.shape[:2]
    u = np.clip(np.nan_to_num(u), 0, w - 1)
    v = np.clip(np.nan_to_num(v), 0, h - 1)
    x0 = np.minimum(np.floor(u).astype(int), w - 2)
    y0 = np.minimum(np.floor(v).astype(int), h - 2)
    a, b = u - x0, v - y0
    if img.ndim == 3:
        a, b = a[..., None], b[..., None]
    img = img.astype(np.float64)
    top = img[y0, x0] * (1 - a) + img[y0, x0 + 1] * a
    bot = img[y0 + 1, x0] * (1 - a) + img[y0 + 1, x0 + 1] * a
    return top * (1 - b) + bot * b


def depth_agrees(seq: Sequence, t: int, inside: np.ndarray, u1: np.ndarray, v1: np.ndarray,
                 z1: np.ndarray, tol: float = 1e-3) -> np.ndarray:
    """Per pixel: frame t+1's depth at the landing point equals the predicted z within tol (relative).

    Inverse depth is interpolated: on a plane it is affine in pixel coordinates, so bilinear sampling is
    exact wherever the four neighbours lie on the same face.
    """
    inv = np.where(seq.depth[t + 1] > 0, 1.0 / np.maximum(seq.depth[t + 1], 1e-9), 0.0)
    with np.errstate(invalid="ignore"):
        return inside & (np.abs(bilinear(inv, u1, v1) * z1 - 1.0) <= tol)


@pytest.fixture(scope="module")
def mixed() -> Sequence:
    """Five moving objects at 96 x 320 (objects need some pixels away from their edges)."""
    return generate(small(scenario="targets5", frames=4, seed=11, height=96, width=320))


def test_deterministic_for_a_seed() -> None:
    a, b = generate(small(frames=3)), generate(small(frames=3))
    for name in ("frames", "depth", "dynamic", "poses", "K"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.meta == b.meta
    c = generate(small(frames=3, seed=4))
    assert not np.array_equal(a.frames, c.frames)


def test_iter_frames_matches_generate() -> None:
    cfg = small(scenario="targets3", frames=3)
    seq = generate(cfg)
    for t, fr in enumerate(iter_frames(cfg)):
        np.testing.assert_array_equal(fr.frame, seq.frames[t])
        np.testing.assert_array_equal(fr.depth, seq.depth[t])
        np.testing.assert_array_equal(fr.dynamic, seq.dynamic[t])
        np.testing.assert_array_equal(fr.pose, seq.poses[t])
    assert t == 2


def test_shapes_and_dtypes(mixed: Sequence) -> None:
    assert mixed.frames.shape == (4, 96, 320, 3) and mixed.frames.dtype == np.uint8
    assert mixed.depth.shape == (4, 96, 320) and mixed.depth.dtype == np.float32
    assert mixed.dynamic.shape == (4, 96, 320) and mixed.dynamic.dtype == np.uint8
    assert mixed.K.shape == (3, 3) and mixed.poses.shape == (4, 4, 4)
    assert mixed.meta["n_objects"] == 5 == len(mixed.meta["objects"])
    assert set(np.unique(mixed.dynamic)) <= set(range(6))
    assert len(set(np.unique(mixed.dynamic)) - {0}) >= 3           # most objects are in view
    # the camera moves forward by camera_speed per frame
    np.testing.assert_allclose(np.diff(mixed.poses[:, 2, 3]), 0.8, atol=1e-9)


def test_depth_valid_except_sky() -> None:
    seq = generate(small(scenario="static", frames=2, seed=5))
    for t in range(2):
        rays = world_rays(seq.K, seq.poses[t])
        cam_y = seq.poses[t][1, 3]
        ground_t = -cam_y / rays[..., 1]                  # ray parameter (= camera z) of the ground hit
        hits_ground_near = (rays[..., 1] > 0) & (ground_t < 100.0)
        zero = seq.depth[t] == 0
        assert zero.any()                                 # some sky
        assert not np.any(zero & hits_ground_near)        # rays that hit the ground within 100 m have depth
        assert np.all(rays[..., 1][zero] < 0.05)          # invalid only for rays at or above the horizon
        assert np.all(seq.depth[t][~zero] > 0.5)
        # the bottom row sees the road: depth is exactly the ray-plane intersection
        np.testing.assert_allclose(seq.depth[t][-1], ground_t[-1], rtol=1e-4)


def test_static_pixels_reproject_exactly() -> None:
    seq = generate(small(scenario="static", frames=3, seed=2))
    for t in range(2):
        inside, u1, v1, z1 = reproject(seq, t)
        ok = depth_agrees(seq, t, inside, u1, v1, z1)
        assert inside.sum() > 0.5 * H * W
        assert ok.sum() / inside.sum() > 0.9               # all but pixels next to depth edges
        inv = np.where(seq.depth[t + 1] > 0, 1.0 / np.maximum(seq.depth[t + 1], 1e-9), 0.0)
        assert np.median(np.abs(bilinear(inv, u1, v1) * z1 - 1.0)[inside]) < 1e-5
        # photometric consistency: textures are fixed to the world
        warped = bilinear(seq.frames[t + 1], u1, v1)
        err = np.abs(warped - seq.frames[t]).mean(-1)[ok]
        identity = np.abs(seq.frames[t + 1].astype(float) - seq.frames[t]).mean(-1)[ok]
        assert np.median(err) < 4.0
        assert np.median(err) < 0.5 * np.median(identity)


def test_moving_pixels_follow_their_objects(mixed: Sequence) -> None:
    vel = {o["id"]: np.array(o["velocity_m_per_frame"]) for o in mixed.meta["objects"]}
    t = 1
    dyn0, dyn1 = mixed.dynamic[t], mixed.dynamic[t + 1]
    moving = dyn0 > 0
    assert moving.sum() > 20
    inside_s, u_s, v_s, z_s = reproject(mixed, t)
    inside_m, u_m, v_m, z_m = reproject(mixed, t, vel)
    static_ok = depth_agrees(mixed, t, inside_s, u_s, v_s, z_s)
    moved_ok = depth_agrees(mixed, t, inside_m, u_m, v_m, z_m)
    # static pixels agree under the static assumption
    st = inside_s & ~moving
    assert static_ok[st].mean() > 0.85                  # the rest: pixels next to depth edges
    # object pixels land on the same object id (all four bilinear neighbours) when its motion is applied ...
    lands_on_same = np.zeros_like(moving)
    for k in vel:
        lands_on_same |= (dyn0 == k) & (bilinear((dyn1 == k).astype(float), u_m, v_m) > 0.999)
    mv = inside_m & moving
    assert lands_on_same[mv].mean() > 0.4              # small objects: many pixels are border pixels
    # ... and there the depth agrees exactly (ids are consistent over frames, geometry is exact)
    assert moved_ok[mv & lands_on_same].mean() > 0.9
    # under the static assumption, pixels of objects that move noticeably do not agree
    fast = np.isin(dyn0, [k for k, v in vel.items() if np.linalg.norm(v) > 0.25]) & inside_s
    assert fast.sum() > 20
    assert static_ok[fast].mean() < 0.3


def ray_box_depth(seq: Sequence, t: int, obj: dict) -> np.ndarray:
    """Independent float64 ray cast of one object's (yawed) box at frame t: camera z of the entry point
    per pixel [H,W], inf where the ray misses it."""
    h, w = seq.depth.shape[1:]
    pose = seq.poses[t]
    rays = world_rays(seq.K, pose, h, w)
    centre = np.array(obj["position0_m"]) + t * np.array(obj["velocity_m_per_frame"])
    half = np.array(obj["size_m"]) / 2
    c, s = np.cos(obj["yaw_rad"]), np.sin(obj["yaw_rad"])
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])           # box frame -> world
    o = rot.T @ (pose[:3, 3] - centre)
    dl = rays @ rot                                                # world rays in the box frame
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - o) / dl, (half - o) / dl
    near = np.minimum(t1, t2).max(-1)
    far = np.maximum(t1, t2).min(-1)
    return np.where((near <= far) & (near > 0), near, np.inf)


def test_object_depth_matches_independent_ray_cast() -> None:
    seq = generate(small(scenario="targets10", frames=3, seed=0))
    objects = seq.meta["objects"]
    assert any(abs(np.sin(2 * o["yaw_rad"])) > 0.1 for o in objects)     # some boxes are yawed
    for t in (0, 2):
        for o in objects:
            ref = ray_box_depth(seq, t, o)
            mine = seq.dynamic[t] == o["id"]
            # labelled pixels: the depth is this box's entry point
            np.testing.assert_allclose(seq.depth[t][mine], ref[mine], rtol=1e-4)
            # pixels where this box is nearer than what is shown (sky: infinitely far) must be labelled with it
            shown = np.where(seq.depth[t] > 0, seq.depth[t], np.inf)
            assert not np.any((ref < shown * (1 - 1e-4)) & (ref < 140.0) & ~mine)


def test_same_speed_object_stays_put() -> None:
    seq = generate(small(scenario="same-speed", frames=8, seed=1))
    obj = seq.meta["objects"]
    assert len(obj) == 1 and obj[0]["motion"] == "same-speed" and obj[0]["class"] == "vehicle"
    np.testing.assert_allclose(obj[0]["velocity_m_per_frame"], [0, 0, 0.8])
    cents, depths = [], []
    for t in range(8):
        ys, xs = np.nonzero(seq.dynamic[t] == 1)
        assert xs.size > 30
        cents.append((xs.mean(), ys.mean()))
        depths.append(np.median(seq.depth[t][seq.dynamic[t] == 1]))
    cents = np.array(cents)
    assert np.ptp(cents[:, 0]) < 0.05 * W and np.ptp(cents[:, 1]) < 0.05 * H
    assert np.ptp(depths) < 0.03 * np.mean(depths)
    # while the static scene around it flows (the camera moves 0.8 m per frame)
    inside, u1, v1, _ = reproject(seq, 0)
    ys, xs = np.mgrid[0:H, 0:W]
    flow = np.hypot(u1 - xs, v1 - ys)[inside & (seq.dynamic[0] == 0) & (ys > 0.75 * H)]
    assert np.median(flow) > 1.0


@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_every_scenario_renders(scenario: str) -> None:
    seq = generate(small(scenario=scenario, frames=2, height=32, width=96))
    n = seq.meta["n_objects"]
    if scenario == "static":
        assert n == 0 and not seq.dynamic.any()
    if scenario.startswith("targets"):
        assert n == int(scenario[len("targets"):])
    if scenario.startswith("speed-"):
        assert n > 0 and set(seq.meta["speeds"]) == {scenario[len("speed-"):]}
    if scenario in ("vehicle", "pedestrian", "animal"):
        assert n > 0 and seq.meta["classes"] == [scenario]
    assert seq.meta["scenario"] == scenario
    assert seq.dynamic.max() <= n


def test_overrides() -> None:
    seq = generate(small(scenario="mixed", frames=2, n_objects=4, speed="high", object_class="pedestrian"))
    assert seq.meta["n_objects"] == 4
    assert seq.meta["classes"] == ["pedestrian"] and set(seq.meta["speeds"]) == {"high"}
    for o in seq.meta["objects"]:
        assert 2.5 <= o["speed_mps"] <= 3.5


def test_bad_config_raises_user_error() -> None:
    with pytest.raises(DimdeError, match="unknown scenario"):
        SynthConfig(scenario="nope")
    with pytest.raises(DimdeError, match="speed"):
        SynthConfig(speed="warp")
    with pytest.raises(DimdeError):
        SynthConfig(frames=0)
    with pytest.raises(DimdeError, match="seed"):
        SynthConfig(seed=-1)


def test_write_read_round_trip(tmp_path) -> None:
    seq = generate(small(scenario="targets3", frames=3))
    out = write_sequence(seq, tmp_path / "seq")
    assert sorted(p.name for p in (out / "frames").iterdir()) == ["000000.png", "000001.png", "000002.png"]
    assert (out / "video.mp4").stat().st_size > 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["scenario"] == "targets3" and meta["seed"] == 3 and meta["height"] == H
    back = read_sequence(out)
    for name in ("frames", "depth", "dynamic", "K", "poses"):
        np.testing.assert_array_equal(getattr(back, name), getattr(seq, name))
    assert back.meta == seq.meta
    with np.load(out / "gt.npz") as gt:                # the contract of docs/ARCHITECTURE.md
        assert {k: gt[k].dtype for k in gt.files} == {"depth": np.float32, "dynamic": np.uint8,
                                                       "K": np.float64, "poses": np.float64}
    # without frames/, the video is read (lossy, same shape)
    for p in (out / "frames").iterdir():
        p.unlink()
    (out / "frames").rmdir()
    vid = read_sequence(out)
    assert vid.frames.shape == seq.frames.shape
    assert np.abs(vid.frames.astype(float) - seq.frames).mean() < 12.0
    # a config is streamed to the same files
    streamed = read_sequence(write_sequence(small(scenario="targets3", frames=3), tmp_path / "cfg"))
    np.testing.assert_array_equal(streamed.frames, seq.frames)
    np.testing.assert_array_equal(streamed.depth, seq.depth)


def test_write_refuses_non_empty_folder(tmp_path) -> None:
    (tmp_path / "x.txt").write_text("x")
    seq = generate(small(frames=1))
    with pytest.raises(DimdeError, match="not empty"):
        write_sequence(seq, tmp_path)
    write_sequence(seq, tmp_path, overwrite=True)
    assert read_sequence(tmp_path).depth.shape == (1, H, W)
    with pytest.raises(DimdeError, match="even"):
        write_sequence(small(frames=1, width=W + 1), tmp_path / "odd")


def test_read_rejects_bad_folders(tmp_path) -> None:
    with pytest.raises(InputError, match="does not exist"):
        read_sequence(tmp_path / "missing")
    with pytest.raises(InputError, match="gt.npz"):
        read_sequence(tmp_path)
    (tmp_path / "gt.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="cannot read"):
        read_sequence(tmp_path)
    np.savez(tmp_path / "gt.npz", depth=np.zeros((2, 4, 4), np.float32))
    with pytest.raises(InputError, match="lacks"):
        read_sequence(tmp_path)
    np.savez(tmp_path / "gt.npz", depth=np.zeros((2, 4, 4), np.float32), dynamic=np.zeros((2, 4, 4), np.uint8),
             K=np.eye(3), poses=np.tile(np.eye(4), (2, 1, 1)))
    with pytest.raises(InputError, match="neither"):
        read_sequence(tmp_path)


def test_cli_writes_and_rejects(tmp_path) -> None:
    runner = CliRunner()
    out = tmp_path / "cli"
    res = runner.invoke(synth_main, ["--out", str(out), "--scenario", "static", "--frames", "2",
                                     "--size", "96x32", "--no-progress"])
    assert res.exit_code == 0, res.output
    seq = read_sequence(out)
    assert seq.depth.shape == (2, 32, 96) and seq.meta["scenario"] == "static"
    for args, msg in ((["--out", str(out), "--frames", "1", "--size", "96x32"], "not empty"),
                      (["--out", str(tmp_path / "a"), "--scenario", "nope"], "unknown scenario"),
                      (["--out", str(tmp_path / "b"), "--size", "96by32"], "bad --size"),
                      (["--out", str(tmp_path / "c"), "--speed", "warp"], "unknown speed"),
                      ([], "--out")):
        res = runner.invoke(synth_main, args)
        assert res.exit_code == 2, (args, res.output)
        lines = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
        assert len(lines) == 1 and msg in lines[0], res.stderr
        assert "Traceback" not in res.output
    res = runner.invoke(synth_main, ["--out", str(out), "--frames", "1", "--size", "96x32", "--force",
                                     "--no-progress"])
    assert res.exit_code == 0 and read_sequence(out).depth.shape[0] == 1
    res = runner.invoke(synth_main, ["--list-scenarios"])
    assert res.exit_code == 0 and all(name in res.output for name in SCENARIOS)
    assert "same-speed" in runner.invoke(synth_main, ["--help"]).output


def test_varied_layout_opens_the_street() -> None:
    """The varied layout shows far structure the street layout rarely has (open sides, buildings set
    back, a backdrop up to 200 m away), deterministically by seed; street stays the default."""
    assert SynthConfig().layout == "street"

    def far_share(layout: str) -> float:
        shares = []
        for seed in range(6):
            d = generate(SynthConfig(height=48, width=160, frames=1, seed=seed, scenario="static",
                                     layout=layout)).depth[0]
            shares.append(float((d[d > 0] > 40.0).mean()))
        return float(np.mean(shares))

    assert far_share("varied") > 1.25 * far_share("street")      # 0.26 against 0.18
    a, b = (generate(SynthConfig(height=48, width=160, frames=1, seed=3, layout="varied")) for _ in range(2))
    assert np.array_equal(a.frames, b.frames)
    with pytest.raises(DimdeError, match="unknown layout"):
        SynthConfig(layout="city")


def test_cli_layout_option(tmp_path) -> None:
    res = CliRunner().invoke(synth_main, ["--out", str(tmp_path / "v"), "--frames", "1", "--size", "96x32",
                                          "--layout", "varied", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert read_sequence(tmp_path / "v").meta["config"]["layout"] == "varied"
    res = CliRunner().invoke(synth_main, ["--out", str(tmp_path / "w"), "--layout", "city"])
    assert res.exit_code == 2 and "Traceback" not in res.output


def test_shadows_darken_only_the_ground_by_the_sun_term() -> None:
    """SynthConfig.shadows: the boxes' sun shadows on the ground keep the ambient light only; depth, object
    ids and every other pixel are those of the unshadowed frame."""
    from dimde_synth.render import _Renderer
    from dimde_synth.scene import _GROUND, _build_scene, _camera_pose

    cfg = SynthConfig(height=96, width=320, frames=3, seed=20003, scenario="targets5")
    plain, shadowed = generate(cfg), generate(dataclasses.replace(cfg, shadows=True))
    assert np.array_equal(plain.depth, shadowed.depth) and np.array_equal(plain.dynamic, shadowed.dynamic)
    scene = _build_scene(cfg)
    renderer = _Renderer(scene)
    pose = _camera_pose(scene.camera, 1)
    C, R = pose[:3, 3], pose[:3, :3].astype(np.float32)
    d = [R[i, 0] * renderer.rx + R[i, 1] * renderer.ry + R[i, 2] for i in range(3)]
    inv = [np.float32(1.0) / np.where(di == 0, 1e-12, di) for di in d]
    _, sid = renderer._intersect(1, pose, C, d, inv)
    changed = (plain.frames[1] != shadowed.frames[1]).any(-1)
    assert 0.01 < changed.mean() < 0.6                                    # some road is in shadow
    assert (sid[changed] == _GROUND).all()                                 # and only the ground changes
    # an independent test of what a shadow is: march from the ground point towards the sun (5 cm steps, 80 m)
    # and look for a point inside a box; shadowed samples find one, lit ground samples none
    rng = np.random.default_rng(0)
    tbest = renderer._intersect(1, pose, C, d, inv)[0]
    world = np.stack([C[k] + tbest * d[k] for k in range(3)], -1)            # [H, W, 3] m
    centres = renderer.centre0 + renderer.velocity
    sun = np.asarray(scene.sun)
    steps = np.arange(1, 1600)[:, None] * 0.05 * sun                         # [S, 3]

    def in_shadow(p: np.ndarray) -> bool:
        pts = p + steps
        for box, centre in zip(scene.boxes, centres):
            c, s = np.cos(box.yaw), np.sin(box.yaw)
            q = pts - centre
            local = np.stack([c * q[:, 0] - s * q[:, 2], q[:, 1], s * q[:, 0] + c * q[:, 2]], 1)
            if (np.abs(local) <= np.asarray(box.half)).all(1).any():
                return True
        return False

    for mask, expected in ((changed, True), ((sid == _GROUND) & ~changed, False)):
        ys, xs = np.nonzero(mask)
        pick = rng.choice(len(ys), 60, replace=False)
        agree = [in_shadow(world[ys[i], xs[i]]) == expected for i in pick]
        assert np.mean(agree) >= 0.95, (expected, np.mean(agree))
    lit = scene.ambient + (1 - scene.ambient) * -scene.sun[1]
    ratio = shadowed.frames[1][changed].astype(float) / np.maximum(plain.frames[1][changed], 1)
    bright = plain.frames[1][changed] >= 40                                # away from uint8 rounding
    np.testing.assert_allclose(np.median(ratio[bright]), scene.ambient / lit, atol=0.02)


def test_cli_shadows_option(tmp_path) -> None:
    res = CliRunner().invoke(synth_main, ["--out", str(tmp_path / "s"), "--frames", "1", "--size", "96x32",
                                          "--shadows", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert read_sequence(tmp_path / "s").meta["config"]["shadows"] is True
