"""The depth path's nearer-static-surface test: a post the depth put at the wall's depth is dropped only
where the road below it says it stands there."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import dimde_infer.motion as motion
from dimde_infer.motion import MotionConfig, MotionObject, RoadHint
from dimde_infer.motion.nearer import drop_nearer_static, largest_factor, road_below_ratio
from test_motion import _rendered_pair, street_pair

T = np.array([0.5, 0.0, 0.0])          # _rendered_pair's camera step (X_prev = X_cur + t), metres


def _scene(road_depth: float | None) -> tuple:
    """The static square at 5 m before the wall at 10 m, with a depth that puts it at the wall's 10 m
    and, with road_depth, road rows below it at that depth: (prev, cur, inv, K, labels, objects, road)."""
    prev, cur, _depth, K, _H, _kt, box = _rendered_pair(0.0)
    inv = np.full(box.shape, 0.1, np.float32)                # the net missed the square: all at 10 m
    road = np.zeros(box.shape, np.float32)
    if road_depth is not None:
        road[90:, :] = 1.0
        inv[90:, :] = 1.0 / road_depth
    labels = box.astype(np.int32)
    ys, xs = np.nonzero(box)
    objects = [MotionObject(1, int(box.sum()), (int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())))]
    hint = RoadHint((0.0, 1.0, 0.0), road) if road_depth is not None else None
    return prev, cur, inv, K, labels, objects, hint


def _run(prev, cur, inv, K, labels, objects, hint, cfg=MotionConfig().nearer):
    return drop_nearer_static(prev, cur, inv, K, np.eye(3), T, labels, objects, MotionConfig().t_photo, 0.05,
                              hint, cfg)


def test_the_road_allows_factors_up_to_its_ratio_squared() -> None:
    """The log-midpoint between the surface's hypothesis (road ratio f) and the depth's (1)."""
    assert largest_factor(1.0) == pytest.approx(1.0)        # road at the object's depth: no nearer surface
    assert largest_factor(2.0) == pytest.approx(4.0)
    assert largest_factor(2 ** 0.5) == pytest.approx(2.0)


def test_a_post_standing_on_the_road_is_dropped() -> None:
    """The road below the square is at its true 5 m: the warp at 2x the inverse depth explains it."""
    prev, cur, inv, K, labels, objects, hint = _scene(5.0)
    assert road_below_ratio(labels, objects[0], inv, hint.road > 0, 3) == pytest.approx(2.0)
    out, kept = _run(prev, cur, inv, K, labels, objects, hint)
    assert kept == [] and not out.any()


def test_a_post_and_the_wall_beside_it_in_one_object_are_dropped() -> None:
    """The object also covers a strip of the wall beside the square, which its depth explains: each
    pixel is judged by the better of the two warps (the nearer surface's alone fails on the strip)."""
    prev, cur, inv, K, labels, objects, hint = _scene(5.0)
    x0, y0, x1, y1 = objects[0].bbox
    labels = labels.copy()
    labels[y0:y1 + 1, x1 + 1:x1 + 21] = 1
    obj = [MotionObject(1, int((labels == 1).sum()), (x0, y0, x1 + 20, y1))]
    out, kept = _run(prev, cur, inv, K, labels, obj, hint)
    assert kept == [] and not out.any()


def test_an_object_whose_road_is_at_its_depth_is_kept() -> None:
    """Same pixels, but the road below says the square stands at 10 m: a nearer surface would float
    over it (oncoming traffic), so it stays an object, unchanged."""
    prev, cur, inv, K, labels, objects, hint = _scene(10.0)
    out, kept = _run(prev, cur, inv, K, labels, objects, hint)
    assert kept == objects
    np.testing.assert_array_equal(out, labels)


def test_without_road_or_when_disabled_every_object_is_kept() -> None:
    prev, cur, inv, K, labels, objects, hint = _scene(None)
    assert _run(prev, cur, inv, K, labels, objects, None)[1] == objects
    prev, cur, inv, K, labels, objects, hint = _scene(5.0)
    above = RoadHint(hint.normal, np.roll(hint.road, -90, axis=0))   # road rows only above the square
    assert road_below_ratio(labels, objects[0], inv, above.road > 0, 3) is None
    assert _run(prev, cur, inv, K, labels, objects, above)[1] == objects
    off = replace(MotionConfig().nearer, enabled=False)
    assert _run(prev, cur, inv, K, labels, objects, hint, off)[1] == objects


def test_an_object_the_depth_explains_is_kept() -> None:
    """With the square at its own depth no factor beats the depth's own warp (best factor 1)."""
    prev, cur, inv, K, labels, objects, hint = _scene(5.0)
    inv = np.where(labels > 0, np.float32(0.2), inv).astype(np.float32)
    prev2, cur2, _d, _K, _H, _kt, _box = _rendered_pair(0.3)     # and it moves: its warp fails at every factor
    assert _run(prev2, cur2, inv, K, labels, objects, hint)[1] == objects


def test_kept_objects_are_renumbered() -> None:
    """Dropping object 1 of two leaves the other as object 1, its pixels unchanged."""
    prev, cur, inv, K, labels, objects, hint = _scene(5.0)
    labels = labels.copy()
    labels[2:6, 2:8] = 2                                     # a second object on the wall, at its depth
    objects = objects + [MotionObject(2, 24, (2, 2, 7, 5))]
    out, kept = _run(prev, cur, inv, K, labels, objects, hint)
    assert [o.label for o in kept] == [1] and kept[0].bbox == (2, 2, 7, 5)
    np.testing.assert_array_equal(out > 0, labels == 2)
    assert out.max() == 1


def test_estimate_motion_runs_the_test_on_the_depth_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """The depth path hands its objects, pose and road to drop_nearer_static (fails if the call is
    removed), and a car keeping pace with the camera, on a road fitted in the depth, stays found."""
    from dimde_infer.ground import GroundConfig, fit_ground

    seen = []

    def spy(*args, **kwargs):
        seen.append(args)
        return drop_nearer_static(*args, **kwargs)

    monkeypatch.setattr(motion, "drop_nearer_static", spy)
    prev, cur, truth, K, depth = street_pair(0.5, (2.0, 8.0), (0.0, 0.5))
    hint = motion.road_hint(depth, K, fit_ground(depth, K, None, GroundConfig()), 0.08)
    assert hint is not None
    res = motion.estimate_motion(prev, cur, K, MotionConfig(), depth=depth, road=hint)
    assert seen and seen[0][-1] == MotionConfig().nearer and seen[0][-2] is hint
    assert (res.mask[truth > 0] > 0).mean() > 0.6
