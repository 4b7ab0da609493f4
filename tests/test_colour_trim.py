"""The colour trim of object masks (dimde_infer.motion.colour_trim): the static halo around an object is cut,
the object kept; in the engine the cut halo is static depth and unwritten mask."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from dimde_infer import DepthEngine, EngineConfig
from dimde_infer.motion import MotionConfig
from dimde_infer.motion.colour_trim import ColourTrimConfig, trim_labels
from dimde_infer.source_mask import SourceMaskConfig

ON = ColourTrimConfig(enabled=True, core_frac=0.02, ring_frac=0.04)   # 4 and 8 px of a 200-px frame


def _scene() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A red car (40 x 30 px) on grey road below green trees, 200 x 120 BGR uint8 with a little noise; its
    true region and a mask that overreaches it by 7 px on every side (bool [120, 200])."""
    rng = np.random.default_rng(0)
    frame = np.full((120, 200, 3), (110, 110, 110), np.uint8)
    frame[:55] = (40, 140, 50)
    car = np.zeros((120, 200), bool)
    car[45:75, 80:120] = True
    frame[car] = (30, 30, 200)
    frame = np.clip(frame + rng.normal(0, 4, frame.shape), 0, 255).astype(np.uint8)
    halo = cv2.dilate(car.astype(np.uint8), np.ones((15, 15), np.uint8)) > 0
    return frame, car, halo


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def test_the_halo_over_road_and_trees_is_cut_and_the_car_kept() -> None:
    frame, car, halo = _scene()
    labels = halo.astype(np.int32) * 3
    out = trim_labels(labels, frame, ON)
    assert _iou(halo, car) < 0.55
    assert _iou(out > 0, car) > 0.8
    assert set(np.unique(out)) == {0, 3}                       # the object keeps its id
    assert not (out[~halo] > 0).any()                          # nothing is added


def test_off_small_or_empty_leaves_the_labels_alone() -> None:
    frame, car, halo = _scene()
    labels = halo.astype(np.int32)
    assert trim_labels(labels, frame, ColourTrimConfig(enabled=False)) is labels
    tiny = np.zeros_like(labels)
    tiny[60:66, 100:106] = 1                                   # no core after a 4-px erosion
    np.testing.assert_array_equal(trim_labels(tiny, frame, ON), tiny)
    empty = np.zeros_like(labels)
    assert trim_labels(empty, frame, ON) is empty


def test_each_object_is_judged_by_its_own_colours() -> None:
    """Two cars of different colours, each with a halo: each is cut to its own region, ids kept."""
    frame, car, halo = _scene()
    frame[80:105, 20:50] = (200, 60, 20)                       # a blue car on the road
    blue = np.zeros_like(car)
    blue[80:105, 20:50] = True
    labels = halo.astype(np.int32) + 2 * (cv2.dilate(blue.astype(np.uint8), np.ones((13, 13), np.uint8)) > 0)
    out = trim_labels(labels, frame, ON)
    assert _iou(out == 1, car) > 0.8 and _iou(out == 2, blue) > 0.8


def test_engine_writes_the_trimmed_mask_and_gives_the_halo_static_depth(tiny_bundle: Path,
                                                                        moving_frames: list) -> None:
    """With --trim the written mask is the trimmed one, its pixels a subset of the untrimmed mask's, and
    every pixel the trim cut has exactly the depth the frame has without any object there."""
    up = [cv2.resize(f, (f.shape[1] * 3, f.shape[0] * 3), interpolation=cv2.INTER_CUBIC) for f in moving_frames]
    base = dict(iterations=0, motion=MotionConfig(), deblock=True)
    off = ColourTrimConfig(enabled=False)
    plain = DepthEngine(tiny_bundle, EngineConfig(**base, source_mask=SourceMaskConfig(trim=off))).run(up[2], prev_bgr=up[1])
    trim = ColourTrimConfig(core_frac=0.01, ring_frac=0.02, min_core_px=10)
    cut = DepthEngine(tiny_bundle, EngineConfig(**base, source_mask=SourceMaskConfig(trim=trim))).run(up[2], prev_bgr=up[1])
    static = DepthEngine(tiny_bundle, EngineConfig(**base, source_mask=SourceMaskConfig(trim=off), use_dynamic=False)).run(up[2], prev_bgr=up[1])
    assert plain.mask.sum() > 0
    assert not ((cut.mask > 0) & (plain.mask == 0)).any()
    removed = (plain.mask > 0) & (cut.mask == 0)
    assert removed.any(), "the trim cut nothing: the test would not see a leak"
    np.testing.assert_array_equal(cut.depth[removed], static.depth[removed])
    kept = cut.mask > 0
    np.testing.assert_array_equal(cut.depth[kept], plain.depth[kept])
    for obj in cut.objects:
        ys, xs = np.nonzero(cut.labels == obj.label)
        assert obj.bbox == (xs.min(), ys.min(), xs.max(), ys.max())


@pytest.mark.parametrize("flag,enabled", [("--trim", True), ("--no-trim", False), (None, EngineConfig().source_mask.trim.enabled)])
def test_cli_trim_flag_reaches_the_engine(flag: str | None, enabled: bool) -> None:
    import click
    from dimde_cli.infer import main, settings_from
    ctx = click.Context(main)
    args = ["in.mp4", "--out", "o"] + ([flag] if flag else [])
    params = main.make_context("dimde-infer", args, parent=ctx).params
    kw = {k: v for k, v in params.items() if k not in ("input_path", "out_dir", "debug")}
    cfg, _ = settings_from(kw)
    assert cfg.source_mask.trim.enabled is enabled
