"""Curved roads in the generator: the street, the camera's path and the movers follow the centreline."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from click.testing import CliRunner

from dimde_cli.synth import main as synth_main
from dimde_infer.errors import DimdeError
from dimde_synth import ROAD_HALF, SIDEWALK_OUTER, SynthConfig, generate, read_sequence
from dimde_synth.road import MAX_CURVATURE, Road
from dimde_synth.scene import _KIND_BUILDING, _build_scene, _camera_pose

H, W = 96, 320


def curved(scenario: str = "static", frames: int = 3, nth: int = 0, **kw) -> SynthConfig:
    """The nth seed whose drawn curvature is at least 80% of the maximum (a tight bend)."""
    for seed in range(200):
        cfg = SynthConfig(height=H, width=W, frames=frames, seed=seed, scenario=scenario, curve=MAX_CURVATURE, **kw)
        if abs(_build_scene(cfg).road.curvature) > 0.8 * MAX_CURVATURE:
            if nth == 0:
                return cfg
            nth -= 1
    raise AssertionError("too few tight bends in 200 seeds")


def project(K: np.ndarray, pose: np.ndarray, world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (u, v) [N] and camera z [N] of world points [N, 3] (m) seen from pose (camera-to-world)."""
    cam = (world - pose[:3, 3]) @ pose[:3, :3]
    uv = np.stack([K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2], K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]], 1)
    return uv, cam[:, 2]


def test_road_maps_its_coordinates_both_ways() -> None:
    road = Road(1 / 200)
    for lateral, z in ((0.0, 0.0), (3.5, 40.0), (-12.0, 90.0)):
        x, zw = road.to_world(lateral, z)
        assert road.lateral(np.array([x]), np.array([zw]))[0] == pytest.approx(lateral, abs=0.05 + 0.002 * abs(lateral))
    assert Road().to_world(2.0, 10.0) == (2.0, 10.0) and Road().heading(50.0) == 0.0


def test_a_straight_config_is_unbent() -> None:
    assert SynthConfig().curve == 0.0
    assert _build_scene(SynthConfig(seed=4, curve=0.0)).road.curvature == 0.0
    with pytest.raises(DimdeError, match="curve"):
        SynthConfig(curve=0.05)


def test_curved_street_follows_the_centreline() -> None:
    cfg = curved()
    scene = _build_scene(cfg)
    road = scene.road
    seq = generate(cfg)
    assert seq.meta["road_curvature_per_m"] == road.curvature
    # the camera drives along the centreline, heading with it (within its sway and yaw wobble)
    for t in (0, 25, 50):
        pose = _camera_pose(scene.camera, t)
        assert abs(road.lateral(pose[:1, 3], pose[2:3, 3])[0]) < 0.2
        yaw = np.arctan2(pose[0, 2], pose[2, 2])
        assert yaw == pytest.approx(road.heading(pose[2, 3]), abs=np.radians(1.2))
    # buildings stand beyond the sidewalks at every distance
    for b in scene.boxes:
        if b.kind == _KIND_BUILDING:
            inner = abs(road.lateral(np.array([b.centre0[0]]), np.array([b.centre0[2]]))[0]) - b.half[0]
            assert inner > SIDEWALK_OUTER - 0.3
    # the road ahead is seen where it bends: a centreline point 60 m on (15 m to the side of the first
    # frame's axis) shows the ground, at the ground's depth
    x, z = road.to_world(0.0, 60.0)
    (u, v), _ = (a[0] for a in project(seq.K, seq.poses[0], np.array([[x, 0.0, z]])))
    iu, iv = int(round(u)), int(round(v))
    assert abs(x) > 10.0 and 0 <= iu < W and 0 <= iv < H
    ray = seq.poses[0][:3, :3] @ np.linalg.solve(seq.K, [iu, iv, 1.0])      # camera z = 1
    ground_z = -seq.poses[0][1, 3] / ray[1]                                  # that pixel's ray meets Y = 0
    np.testing.assert_allclose(seq.depth[0][iv, iu], ground_z, rtol=1e-3)
    # the lane edge lines are painted along the bend: brighter than the asphalt beside them
    for side in (-1.0, 1.0):
        for dist in (8.0, 11.0, 14.0):
            pts = [(*road.to_world(side * lat, dist),) for lat in (ROAD_HALF - 0.275, ROAD_HALF - 1.2)]
            uv, _ = project(seq.K, seq.poses[0], np.array([[px, 0.0, pz] for px, pz in pts]))
            grey = [seq.frames[0][int(round(vv)), int(round(uu))].mean() for uu, vv in uv]
            assert grey[0] > grey[1] + 40, (side, dist, grey)


@pytest.mark.parametrize("scenario,nth", [("vehicle", 0), ("pedestrian", 1), ("animal", 2), ("targets10", 3)])
def test_movers_on_a_curved_road_stay_off_the_sidewalks(scenario: str, nth: int) -> None:
    cfg = curved(scenario, frames=30, nth=nth)
    seq = generate(dataclasses.replace(cfg, height=48, width=160))
    road = _build_scene(cfg).road
    assert seq.meta["n_objects"] >= 3
    for o in seq.meta["objects"]:
        track = np.array(o["position0_m"])[None] + np.arange(30)[:, None] * np.array(o["velocity_m_per_frame"])[None]
        # its footprint across the road (its yaw relative to the road's heading) clears the lamp posts
        rel = o["yaw_rad"] - road.heading(track[6, 2])
        half_across = abs(np.cos(rel)) * o["size_m"][0] / 2 + abs(np.sin(rel)) * o["size_m"][2] / 2
        assert np.all(np.abs(road.lateral(track[:, 0], track[:, 2])) + half_across < SIDEWALK_OUTER - 0.25)
        if o["motion"] in ("along", "oncoming"):     # keeps to its lane: drifts under a metre across the road
            assert np.ptp(road.lateral(track[:, 0], track[:, 2])) < 0.8
        if o["motion"] == "along":     # heading with the road where it is mid-sequence
            mid = track[6]
            assert o["yaw_rad"] == pytest.approx(road.heading(mid[2]), abs=0.2)


def test_same_speed_car_keeps_its_place_on_a_bend() -> None:
    seq = generate(curved("same-speed", frames=20))
    assert seq.meta["n_objects"] == 1
    sizes = [int((seq.dynamic[t] == 1).sum()) for t in range(20)]
    cents = [np.nonzero(seq.dynamic[t] == 1)[1].mean() for t in range(20)]
    assert min(sizes) > 30 and np.ptp(cents) < 0.1 * W


def test_cli_curve_option(tmp_path) -> None:
    res = CliRunner().invoke(synth_main, ["--out", str(tmp_path / "c"), "--frames", "1", "--size", "96x32",
                                          "--curve", "0.005", "--seed", "2", "--no-progress"])
    assert res.exit_code == 0, res.output
    meta = read_sequence(tmp_path / "c").meta
    assert meta["config"]["curve"] == 0.005 and 0 < abs(meta["road_curvature_per_m"]) <= 0.005
    res = CliRunner().invoke(synth_main, ["--out", str(tmp_path / "d"), "--curve", "0.1"])
    assert res.exit_code == 2 and "--curve" in res.stderr and "Traceback" not in res.output


def test_cli_takes_the_documented_limit_and_names_itself() -> None:
    """The --help limit is accepted as typed, and a usage error points to dimde-synth's own help."""
    runner = CliRunner()
    assert f"{MAX_CURVATURE:g}" in runner.invoke(synth_main, ["--help"]).output
    with runner.isolated_filesystem():
        res = runner.invoke(synth_main, ["--out", "c", "--frames", "1", "--size", "64x32", "--curve",
                                         f"{MAX_CURVATURE:g}", "--no-progress"])
        assert res.exit_code == 0, res.output
    res = runner.invoke(synth_main, ["--out", "x", "--grade"])
    assert res.exit_code == 2 and "(see dimde-synth --help)" in res.stderr
