"""Object screening against the road plane (dimde_infer.motion.screen) and its place in the engine."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from dimde_infer.ground import GroundFit
from dimde_infer.motion.screen import (ScreenConfig, height_above_road, horizon_rows, plane_depth,
                                       screen_objects, snap_to_road)
from dimde_infer.motion.config import EgoMotion
from dimde_infer.motion.segment import objects_from_labels

H, W = 96, 320
K = np.array([[250.0, 0.0, 159.5], [0.0, 250.0, 47.5], [0.0, 0.0, 1.0]])
LEVEL = GroundFit(normal=(0.0, 1.0, 0.0), height=1.5, inlier_share=1.0, candidates=1000)


def _street() -> np.ndarray:
    """Depth float32 [H, W] (metres) of a level camera 1.5 m above a flat road, 60 m above the horizon,
    with a 1.6 m tall box standing on the road 12 m ahead in columns 140-180."""
    z = plane_depth(LEVEL, K, (H, W))
    z[z <= 0] = 60.0
    z = np.minimum(z, 60.0)
    foot = int(np.ceil(K[1, 2] + K[1, 1] * 1.5 / 12.0))           # road row 12 m ahead
    top = int(np.floor(K[1, 2] + K[1, 1] * (1.5 - 1.6) / 12.0))   # box top 1.6 m above the road
    z[top:foot, 140:181] = 12.0
    return z.astype(np.float32)


def test_plane_depth_and_horizon_of_a_level_camera() -> None:
    z = plane_depth(LEVEL, K, (H, W))
    v = 80
    assert np.isclose(z[v, 10], 1.5 * K[1, 1] / (v - K[1, 2]), rtol=1e-5)    # z = h fy / (v - cy)
    assert np.all(z[: int(K[1, 2]) + 1] == 0)                              # at and above the horizon
    assert np.allclose(horizon_rows(LEVEL, K, np.array([0, 160, 319])), K[1, 2])
    rows, cols = np.nonzero(z > 0)
    assert np.allclose(height_above_road(z, K, LEVEL, rows, cols), 0.0, atol=1e-5)
    # a camera pitched down by 5 degrees sees the horizon higher up in the image
    a = np.radians(5.0)
    pitched = replace(LEVEL, normal=(0.0, float(np.cos(a)), float(np.sin(a))))
    assert horizon_rows(pitched, K, np.array([160]))[0] < K[1, 2] - 20


def test_sky_blob_dropped_and_standing_object_kept() -> None:
    depth = _street()
    labels = np.zeros((H, W), np.int32)
    labels[2:20, 40:70] = 1          # in the sky: its lowest row far above the horizon
    labels[40:70, 145:175] = 2       # the box standing on the road
    res = screen_objects(labels, objects_from_labels(labels), depth, K, ScreenConfig(), plane=LEVEL)
    assert res.dropped == {"sky": 1, "flat": 0}
    assert [o.label for o in res.objects] == [1]
    assert res.labels[50, 160] == 1 and not res.labels[10, 50]
    # without a plane the level horizon (cy) decides the same
    res = screen_objects(labels, objects_from_labels(labels), depth, K, ScreenConfig(), plane=None)
    assert res.dropped["sky"] == 1 and len(res.objects) == 1


def test_sky_test_holds_the_horizon_through_the_direction_of_travel() -> None:
    # a net's leaning depth of a real frame: its plane pitched and rolled until its horizon leaves the
    # top of the image, so a blob on an overpass above the road passes as standing below the horizon
    depth = _street()
    labels = np.zeros((H, W), np.int32)
    labels[2:20, 120:150] = 1        # the overpass: far above the true horizon (row 47.5)
    labels[40:70, 145:175] = 2       # the box standing on the road
    lean = np.array([0.15, 0.97, 0.19])
    leaning = replace(LEVEL, normal=tuple(float(v) for v in lean / np.linalg.norm(lean)))
    assert horizon_rows(leaning, K, np.array([135]))[0] < 20 - 0.03 * H
    forward = EgoMotion(mode="essential", used=True, R=np.eye(3), t=np.array([0.0, 0.0, 1.0]))
    objects = objects_from_labels(labels)
    held = screen_objects(labels, objects, depth, K, ScreenConfig(trim_road=0.0), plane=leaning, ego=forward)
    assert held.dropped["sky"] == 1 and [o.bbox for o in held.objects] == [objects[1].bbox]
    free = screen_objects(labels, objects, depth, K, ScreenConfig(trim_road=0.0, hold_travel=False),
                          plane=leaning, ego=forward)
    assert free.dropped["sky"] == 0
    # a pose no road can have (sideways: a noisy pose at a crawl) is not followed
    sideways = replace(forward, t=np.array([1.0, 0.0, 0.05]))
    assert screen_objects(labels, objects, depth, K, ScreenConfig(trim_road=0.0), plane=leaning,
                          ego=sideways).dropped["sky"] == 0


def test_flat_rule_drops_a_marking() -> None:
    depth = _street()
    labels = np.zeros((H, W), np.int32)
    labels[80:86, 20:60] = 1         # a patch of road: a marking or a shadow
    labels[40:70, 145:175] = 2       # the box
    objects = objects_from_labels(labels)
    off = screen_objects(labels, objects, depth, K, ScreenConfig(flat_height=0.0, trim_road=0.0), plane=LEVEL)
    assert len(off.objects) == 2     # flat_height 0: the rule is off (and the road trim, which would take it)
    on = screen_objects(labels, objects, depth, K, ScreenConfig(), plane=LEVEL)
    assert on.dropped["flat"] == 1 and len(on.objects) == 1 and on.labels[82, 30] == 0
    assert on.labels[55, 160] > 0    # the box rises above the road and stays


def test_snap_to_road_replaces_only_road_pixels() -> None:
    depth = _street()
    noisy = depth.copy()
    z = plane_depth(LEVEL, K, (H, W))
    road = (z > 0) & (z < 60.0)      # the road nearer than the far cap
    road[:, 140:181] = False
    rng = np.random.default_rng(0)
    noisy[road] *= (1 + rng.uniform(-0.03, 0.03, road.sum())).astype(np.float32)
    out = snap_to_road(noisy, K, LEVEL, tol=0.08)
    assert np.allclose(out[road], depth[road], rtol=1e-4)       # the road back on the exact plane
    assert np.array_equal(out[40:60, 150:170], noisy[40:60, 150:170])  # the box is left alone
    assert np.array_equal(out[:40], noisy[:40])                   # sky and above the horizon untouched


def test_kept_objects_lose_their_road_pixels() -> None:
    """DIS smears a mover's flow onto the road below it: the kept object keeps its body, loses the road
    (and an object that is all road after the flat rule's percentile is gone, the rest relabelled)."""
    depth = _street()
    labels = np.zeros((H, W), np.int32)
    foot = int(np.ceil(K[1, 2] + K[1, 1] * 1.5 / 12.0))
    labels[40:foot + 12, 145:175] = 1     # the box and the road below it
    labels[40:foot + 12, 200:230] = 2     # a blob of road whose upper part is the far backdrop (60 m)
    labels[40:70, 60:90] = 3              # nothing but the backdrop above the horizon and road below
    objects = objects_from_labels(labels)
    on = screen_objects(labels, objects, depth, K, ScreenConfig(flat_height=0.0), plane=LEVEL)
    assert on.labels[50, 160] > 0 and (on.labels[foot + 2:foot + 12, 145:175] == 0).all()
    assert sorted(np.unique(on.labels).tolist()) == list(range(len(on.objects) + 1))   # dense 1..k
    for o in on.objects:                                                              # boxes recounted
        ys, xs = np.nonzero(on.labels == o.label)
        assert o.area == ys.size and o.bbox == (xs.min(), ys.min(), xs.max(), ys.max())
    off = screen_objects(labels, objects, depth, K, ScreenConfig(flat_height=0.0, trim_road=0.0), plane=LEVEL)
    assert (off.labels[foot + 2:foot + 12, 145:175] > 0).all()                        # 0 = off
    road_only = np.zeros((H, W), np.int32)
    road_only[foot + 2:foot + 12, 20:60] = 1
    gone = screen_objects(road_only, objects_from_labels(road_only), depth, K,
                          ScreenConfig(flat_height=0.0), plane=LEVEL)
    assert gone.objects == [] and not gone.labels.any()
    road_only[40:70, 145:175] = 2        # beside it, the box: object 1 goes, the box becomes 1
    both = screen_objects(road_only, objects_from_labels(road_only), depth, K,
                          ScreenConfig(flat_height=0.0), plane=LEVEL)
    assert [o.label for o in both.objects] == [1] and both.labels[50, 160] == 1
    assert not both.labels[foot + 2:foot + 12, 20:60].any()
    assert both.objects[0].area == int((both.labels == 1).sum())
