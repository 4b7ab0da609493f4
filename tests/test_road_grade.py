"""Roads whose grade changes ahead: exact ground, a camera and movers that follow it, buildings that stand on it."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from click.testing import CliRunner

from dimde_cli.synth import main as synth_main
from dimde_infer.errors import DimdeError
from dimde_synth import SynthConfig, generate, read_sequence
from dimde_synth.render import _Renderer
from dimde_synth.road import MAX_GRADE, Road
from dimde_synth.scene import _GROUND, _KIND_BUILDING, _build_scene, _camera_pose

H, W = 96, 320


def graded(sign: float, scenario: str = "static", frames: int = 3, start: tuple[float, float] = (10.0, 30.0),
           **kw) -> SynthConfig:
    """The first seed whose grade is steep (>= 70% of the maximum, sign +1 climbing, -1 descending) with its
    vertical curve starting in `start` (m ahead of the first camera)."""
    for seed in range(400):
        cfg = SynthConfig(height=H, width=W, frames=frames, seed=seed, scenario=scenario, grade=MAX_GRADE, **kw)
        road = _build_scene(cfg).road
        if sign * road.grade > 0.7 * MAX_GRADE and start[0] < road.grade_start < start[1]:
            return cfg
    raise AssertionError("no such grade in 400 seeds")


def world_points(seq, t: int) -> np.ndarray:
    """World points [H, W, 3] (m) of frame t's pixels at their ground-truth depth (z)."""
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(xs - seq.K[0, 2]) / seq.K[0, 0], (ys - seq.K[1, 2]) / seq.K[1, 1], np.ones_like(xs)], -1)
    return (rays @ seq.poses[t][:3, :3].T) * seq.depth[t][..., None] + seq.poses[t][:3, 3]


def test_rise_is_flat_then_a_smooth_bend_then_the_grade() -> None:
    road = Road(grade=0.1, grade_start=20.0, grade_length=30.0)
    assert road.rise(10.0) == 0.0 and road.rise_rate(10.0) == 0.0
    assert road.rise(35.0) == pytest.approx(0.1 * 15 ** 2 / 60) and road.rise_rate(35.0) == pytest.approx(0.05)
    assert road.rise(80.0) == pytest.approx(0.1 * (15 + 30)) and road.rise_rate(80.0) == pytest.approx(0.1)
    with pytest.raises(DimdeError, match="grade"):
        SynthConfig(grade=0.5)
    assert _build_scene(SynthConfig(seed=2)).road.grade == 0.0


@pytest.mark.parametrize("grade", [0.1, -0.1])
@pytest.mark.parametrize("at", [5.0, 20.0, 60.0])
def test_ground_hits_are_the_first_crossing(grade: float, at: float) -> None:
    """Against a dense march along each ray: the first t where the ray passes below the profile, from a
    camera on the flat piece, on the vertical curve and on the constant grade, rays pitched and turned."""
    road = Road(grade=grade, grade_start=15.0, grade_length=25.0)
    rng = np.random.default_rng(int(at))
    origin = np.array([0.0, -1.6 - road.rise(at), at])
    d = [rng.uniform(-0.5, 0.5, (8, 8)), rng.uniform(-0.12, 0.2, (8, 8)), rng.uniform(0.7, 1.0, (8, 8))]
    hits = road.ground_hits(origin, [x.astype(np.float32) for x in d])
    ts = np.linspace(1e-3, 1000.0, 250_001)
    for i, j in np.ndindex(8, 8):
        dy, dz = np.float32(d[1][i, j]), np.float32(d[2][i, j])
        below = origin[1] + ts * dy + road.rise(origin[2] + ts * dz) > 0
        first = ts[np.argmax(below)] if below.any() else np.inf
        if np.isfinite(first):
            assert hits[i, j] == pytest.approx(first, abs=8e-3, rel=1e-4), (i, j)
        else:                                      # no crossing within the march's 1 km
            assert hits[i, j] > 999.0


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_ground_pixels_lie_on_the_profile(sign: float) -> None:
    cfg = graded(sign, frames=1)
    seq, flat = generate(cfg), generate(dataclasses.replace(cfg, grade=0.0))
    road = _build_scene(cfg).road
    assert seq.meta["road_grade"]["grade"] == road.grade
    scene = _build_scene(cfg)
    # the renderer's surface ids, to pick the ground pixels
    tbest, sid = _Renderer(scene)._intersect(0, seq.poses[0], seq.poses[0][:3, 3],
                                             *_rays(_Renderer(scene), seq.poses[0]))
    ground = (sid == _GROUND) & (seq.depth[0] > 0)
    pts = world_points(seq, 0)[ground]
    assert ground.sum() > 0.2 * H * W
    off = np.abs(pts[:, 1] + road.rise(pts[:, 2]))
    assert np.all(off < 2e-3 + 2e-4 * pts[:, 2]), off.max()
    # the graded road is seen (a descent only up to its crest), and it is not the flat one
    far = pts[:, 2] > road.grade_start + (road.grade_length if sign > 0 else 2.0)
    assert far.sum() > 50
    assert (np.abs(seq.depth[0] - flat.depth[0])[ground] > 0.5).sum() > 50


def _rays(renderer, pose: np.ndarray) -> tuple[list, list]:
    """World rays and their inverses (as the renderer builds them) for pose."""
    R = pose[:3, :3].astype(np.float32)
    d = [R[i, 0] * renderer.rx + R[i, 1] * renderer.ry + R[i, 2] for i in range(3)]
    with np.errstate(divide="ignore", over="ignore"):
        return d, [np.float32(1.0) / di for di in d]


def test_static_pixels_reproject_exactly_on_a_grade() -> None:
    """The camera climbs onto the bend: frame t's static points seen from frame t+1 land at its depth."""
    cfg = graded(1.0, frames=3, start=(-6.0, -1.0), camera_speed=1.5)
    seq = generate(cfg)
    road = _build_scene(cfg).road
    for t in range(2):
        pts = world_points(seq, t)[seq.depth[t] > 0]
        cam = (pts - seq.poses[t + 1][:3, 3]) @ seq.poses[t + 1][:3, :3]
        u = seq.K[0, 0] * cam[:, 0] / cam[:, 2] + seq.K[0, 2]
        v = seq.K[1, 1] * cam[:, 1] / cam[:, 2] + seq.K[1, 2]
        inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1) & (cam[:, 2] > 0)
        x0, y0 = np.minimum(u[inside].astype(int), W - 2), np.minimum(v[inside].astype(int), H - 2)
        a, b = u[inside] - x0, v[inside] - y0
        nxt = seq.depth[t + 1]
        inv = np.where(nxt > 0, 1.0 / np.maximum(nxt, 1e-9), 0.0)    # inverse depth: affine on a plane
        sample = (inv[y0, x0] * (1 - a) + inv[y0, x0 + 1] * a) * (1 - b) + (inv[y0 + 1, x0] * (1 - a)
                                                                          + inv[y0 + 1, x0 + 1] * a) * b
        # on the road (the lower image, no mover), 95% of the points land at their depth to 0.5%
        road_px = (seq.dynamic[t + 1][y0, x0] == 0) & (y0 > 0.6 * H)
        rel = np.abs(sample * cam[inside, 2] - 1.0)[road_px]
        assert road_px.sum() > 0.2 * H * W and np.percentile(rel, 95) < 0.005
    # the camera rides at its height over the profile and pitches with it
    scene = _build_scene(cfg)
    for t in (0, 10, 30):
        pose = _camera_pose(scene.camera, t)
        z = pose[2, 3]
        assert -pose[1, 3] - road.rise(z) == pytest.approx(cfg.camera_height, abs=0.03)
        fwd = pose[:3, 2]
        assert np.arctan2(-fwd[1], fwd[2]) == pytest.approx(np.arctan(road.rise_rate(z)), abs=np.radians(0.6))


@pytest.mark.parametrize("sign,scenario", [(1.0, "vehicle"), (-1.0, "vehicle"), (1.0, "same-speed"),
                                           (-1.0, "same-speed")])
def test_boxes_stand_on_the_profile(sign: float, scenario: str) -> None:
    cfg = graded(sign, scenario=scenario, frames=30, start=(0.0, 20.0), parked_cars=0.5)
    scene = _build_scene(cfg)
    road = scene.road
    movers = sum(b.dyn_id > 0 for b in scene.boxes)
    assert movers == 1 if scenario == "same-speed" else movers >= 2      # parked cars take some room
    for b in scene.boxes:
        bottom = b.centre0[1] + b.half[1]
        if b.dyn_id:                                   # a mover's bottom on the road through the sequence
            continue
        reach = abs(np.cos(b.yaw)) * b.half[2] + abs(np.sin(b.yaw)) * b.half[0]
        lowest = max(-road.rise(b.centre0[2] - reach), -road.rise(b.centre0[2] + reach))
        assert bottom >= lowest - 1e-9                 # never floats over the ground
        if b.kind == _KIND_BUILDING:
            assert b.half[1] >= 2.0                    # and keeps its height
    renderer = _Renderer(scene)
    for t in range(30):
        centres = renderer.centres(t)
        for k, b in enumerate(scene.boxes):
            if b.dyn_id:
                assert centres[k, 1] + b.half[1] == pytest.approx(-road.rise(centres[k, 2]), abs=1e-9)
                np.testing.assert_allclose(centres[k, [0, 2]], (np.array(b.centre0) + t * np.array(b.velocity))[[0, 2]])


def test_cli_grade_option(tmp_path) -> None:
    res = CliRunner().invoke(synth_main, ["--out", str(tmp_path / "g"), "--frames", "1", "--size", "96x32",
                                          "--grade", "0.08", "--seed", "2", "--no-progress"])
    assert res.exit_code == 0, res.output
    meta = read_sequence(tmp_path / "g").meta
    assert meta["config"]["grade"] == 0.08 and 0 < abs(meta["road_grade"]["grade"]) <= 0.08
    res = CliRunner().invoke(synth_main, ["--out", str(tmp_path / "h"), "--grade", "0.3"])
    assert res.exit_code == 2 and "--grade" in res.stderr and "Traceback" not in res.output


def test_shadows_on_a_grade_keep_the_ambient_light_of_its_slope() -> None:
    """A shadow on the climbing road keeps its ambient light: the lit/shadowed ratio is that of the
    profile's normal where the shadow falls, not the flat ground's."""
    for seed in range(400):
        cfg = SynthConfig(height=96, width=320, frames=1, seed=seed, scenario="targets5", grade=MAX_GRADE,
                          shadows=True)
        scene = _build_scene(cfg)
        road, sun, amb = scene.road, np.asarray(scene.sun), scene.ambient
        if road.grade < 0.08 or not 0.0 < road.grade_start < 30.0:
            continue
        ny = -1.0 / np.hypot(1.0, road.grade)
        slope_lit = amb + (1 - amb) * max(ny * sun[1] + ny * road.grade * sun[2], 0.0)
        flat_lit = amb + (1 - amb) * -sun[1]
        if abs(amb / slope_lit - amb / flat_lit) < 0.025:       # the two would be told apart
            continue
        shadowed, plain = generate(cfg), generate(dataclasses.replace(cfg, shadows=False))
        pts = world_points(shadowed, 0)
        on_grade = (pts[..., 2] > road.grade_start + road.grade_length) & (shadowed.depth[0] > 0)
        changed = (plain.frames[0] != shadowed.frames[0]).any(-1) & on_grade & (plain.frames[0].min(-1) >= 40)
        if changed.sum() > 10:                          # a shadow on the graded road
            break
    else:
        raise AssertionError("no shadow on a steep grade in 400 seeds")
    ratio = shadowed.frames[0][changed].astype(float) / plain.frames[0][changed]
    assert np.median(ratio) == pytest.approx(amb / slope_lit, abs=0.01)
