"""Growing declared objects over their own depth (dimde_infer.motion.grow) and its place in the engine."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dimde_infer.motion.colour_trim import ColourTrimConfig
from dimde_infer.source_mask import SourceMaskConfig
from dimde_infer.engine import DepthEngine, EngineConfig
from dimde_infer.ground import GroundFit
from dimde_infer.motion import MotionResult
from dimde_infer.motion.grow import GrowConfig, grow_objects
from dimde_infer.motion.persist import PersistConfig
from dimde_infer.motion.screen import ScreenConfig, grow_motion, grows, plane_depth
from dimde_infer.motion.segment import objects_from_labels
from dimde_infer.temporal import TemporalConfig
from dimde_synth import read_sequence

H, W = 96, 320
K = np.array([[250.0, 0.0, 159.5], [0.0, 250.0, 47.5], [0.0, 0.0, 1.0]])
LEVEL = GroundFit(normal=(0.0, 1.0, 0.0), height=1.5, inlier_share=1.0, candidates=1000)
FOOT = int(np.ceil(K[1, 2] + K[1, 1] * 1.5 / 12.0))          # road row 12 m ahead: the box's foot
TOP = int(np.floor(K[1, 2] + K[1, 1] * (1.5 - 1.6) / 12.0))  # its top, 1.6 m above the road
BOX = (slice(TOP, FOOT), slice(140, 181))


def _street() -> np.ndarray:
    """Depth float32 [H, W] (metres): a level camera 1.5 m above a flat road, 60 m beyond, a 1.6 m tall
    box standing on the road 12 m ahead in columns 140-180 and a wall 30 m ahead in columns 200-260."""
    z = plane_depth(LEVEL, K, (H, W))
    z[z <= 0] = 60.0
    z = np.minimum(z, 60.0)
    z[TOP - 6:int(np.ceil(K[1, 2] + K[1, 1] * 1.5 / 30.0)), 200:261] = 30.0
    z[BOX] = 12.0
    return z.astype(np.float32)


def _detection() -> np.ndarray:
    """Labels int32 [H, W]: the box's lower middle (its foot included), as a motion test finds it."""
    labels = np.zeros((H, W), np.int32)
    labels[FOOT - 20:FOOT, 150:171] = 1
    return labels


def test_a_detected_part_grows_over_its_box_and_nowhere_else() -> None:
    """Capped at max_ratio x its area and inside its box; uncapped it fills the box, and never takes
    the road under it (same depth at the foot), the wall beside it or the backdrop."""
    depth, labels = _street(), _detection()
    area = int((labels > 0).sum())
    box = np.zeros((H, W), bool)
    box[BOX] = True
    capped, objs = grow_objects(labels, objects_from_labels(labels), depth, K, LEVEL, GrowConfig())
    grown = capped > 0
    assert area < grown.sum() <= GrowConfig().max_ratio * area
    assert not (grown & ~box).any()
    assert objs[0].area == int(grown.sum())
    ys, xs = np.nonzero(grown)
    assert objs[0].bbox == (xs.min(), ys.min(), xs.max(), ys.max())
    near, _ = grow_objects(labels, objects_from_labels(labels), depth, K, LEVEL, GrowConfig(max_ratio=100.0))
    assert np.nonzero(near)[0].min() == FOOT - 20 - 10          # the box's margin: half the detection's height
    full, _ = grow_objects(labels, objects_from_labels(labels), depth, K, LEVEL,
                           GrowConfig(max_ratio=100.0, margin=1.0))
    # all of it but its two lowest rows, which lie within road_tol (0.08 camera heights) of the road
    assert (full[TOP:FOOT - 2, 140:181] > 0).all() and not ((full > 0) & ~box).any()
    # the road at the foot row lies within the inverse-depth tolerance: only its height keeps it out
    leaky, _ = grow_objects(labels, objects_from_labels(labels), depth, K, LEVEL,
                            GrowConfig(max_ratio=100.0, road_tol=-1.0, below_px=6))
    assert (leaky[FOOT:FOOT + 4, 140:181] > 0).any()


def test_growth_keeps_labels_and_never_takes_another_objects_pixels() -> None:
    depth, labels = _street(), _detection()
    labels[20:40, 220:240] = 2                       # the wall, a second object (on no road)
    labels[FOOT - 3:FOOT, 172:180] = 3               # a third one inside the box, beside the first
    out, objs = grow_objects(labels, objects_from_labels(labels), depth, K, LEVEL,
                             GrowConfig(max_ratio=100.0, margin=1.0))
    assert [o.label for o in objs] == [1, 2, 3]
    assert (out[FOOT - 3:FOOT, 172:180] == 3).all()   # 1 grew around 3, not over it
    assert (out[labels == 2] == 2).all() and (out == 2).sum() > (labels == 2).sum()   # the wall grew too
    assert not (out[BOX] == 2).any()


def test_growth_never_passes_through_another_object() -> None:
    """A detection below a bar-shaped second object at its own depth does not reach the box's part above
    the bar (connected only through the bar), and the bar does not leak into the first object."""
    depth, labels = _street(), _detection()
    labels[FOOT - 24:FOOT - 21, 140:181] = 2        # a bar across the box, right above the detection
    out, _ = grow_objects(labels, objects_from_labels(labels), depth, K, LEVEL,
                          GrowConfig(max_ratio=100.0, margin=1.0))
    assert not (out[TOP:FOOT - 24, 140:181] == 1).any()
    assert (out[FOOT - 20:FOOT - 2, 140:181] == 1).all()          # its own side, beside the detection


def test_a_too_far_hole_grows_and_the_limits_hold() -> None:
    """A mover the net put too far (a hole: its pixels below the road's plane) grows sideways over its own
    depth (up to the rows where that surface crosses the plane, which look like road); nothing grows
    more than below_px rows under the box nor above max_height."""
    depth, labels = _street(), _detection()
    depth[BOX] = 40.0                                  # the box's pixels 40 m away: under the road plane
    out, _ = grow_objects(labels, objects_from_labels(labels), depth, K, LEVEL,
                          GrowConfig(max_ratio=100.0, margin=1.0))
    assert (out[FOOT - 20:FOOT, 140:181] == 1).all()
    tall = _street()
    tall[:FOOT, 140:181] = 12.0                        # a 12 m wide wall 12 m ahead up to the image top
    up = GrowConfig(max_ratio=100.0, margin=5.0, max_height=1.5)
    out, _ = grow_objects(labels, objects_from_labels(labels), tall, K, LEVEL, up)
    rows = np.nonzero((out == 1).any(axis=1))[0]
    top_row = int(np.floor(K[1, 2] + K[1, 1] * (1.5 - up.max_height * 1.5) / 12.0))   # 1.5 heights up
    assert rows.min() in (top_row, top_row + 1) and rows.max() == FOOT - 1
    low = _street()
    low[FOOT - 20:FOOT + 10, 150:171] = 12.0          # the detection's depth carried 10 rows below it
    out, _ = grow_objects(labels, objects_from_labels(labels), low, K, LEVEL,
                          GrowConfig(max_ratio=100.0, road_tol=-1.0, below_px=3))
    assert np.nonzero((out == 1).any(axis=1))[0].max() == FOOT - 1 + 3


def test_grow_motion_fits_a_plane_or_leaves_the_motion() -> None:
    depth, labels = _street(), _detection()
    motion = MotionResult(flow=np.zeros((H, W, 2), np.float32), residual=np.zeros((H, W), np.float32),
                          mask=(labels > 0).astype(np.uint8), labels=labels, objects=objects_from_labels(labels))
    grown = grow_motion(motion, depth, K, ScreenConfig())                     # plane fitted here
    assert grown.mask.sum() > motion.mask.sum() and (grown.mask == (grown.labels > 0)).all()
    assert grown.objects[0].area == int(grown.mask.sum())
    given = grow_motion(motion, depth, K, ScreenConfig(), plane=LEVEL)
    assert (given.labels == grown.labels).all()
    sky = np.full((H, W), 60.0, np.float32)                                    # no road: no plane
    assert grow_motion(motion, sky, K, ScreenConfig()) is motion


def test_with_grow_keeps_the_config_unless_told() -> None:
    from dimde_infer.motion.screen import with_grow
    cfg = ScreenConfig(grow=GrowConfig(enabled=None))
    assert with_grow(cfg, None) is cfg
    assert with_grow(cfg, False).grow.enabled is False and with_grow(cfg, True).grow.enabled is True
    assert with_grow(cfg, False).grow.tol == cfg.grow.tol


def test_every_mask_grows_by_default_and_none_means_the_depth_aware_ones() -> None:
    assert grows(ScreenConfig(), motion_depth=True) and grows(ScreenConfig(), motion_depth=False)
    none = ScreenConfig(grow=GrowConfig(enabled=None))
    assert grows(none, motion_depth=True) and not grows(none, motion_depth=False)
    assert not grows(ScreenConfig(grow=GrowConfig(enabled=False)), motion_depth=True)
    assert not grows(ScreenConfig(enabled=False), motion_depth=True)           # no screening, no plane


def _engine(bundle: Path, **kw: Any) -> DepthEngine:
    """A one-thread engine without the post-filter, the temporal fusion and the colour trim of the written
    mask (the grown objects are what is checked)."""
    return DepthEngine(bundle, EngineConfig(threads=1, deblock=False, temporal=TemporalConfig(enabled=False),
                                            source_mask=SourceMaskConfig(trim=ColourTrimConfig(enabled=False)), **kw))


def test_engine_grows_after_persistence(tiny_bundle: Path, synth_seq: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Persistence judges the detections, then the declared objects grow: a small blob seen in every frame
    stays declared although it grows into another region each frame (grown first, each frame's object
    would overlap the last frame's by far under 20%); the flow-only path grows too, unless told not to
    (or told to grow the depth-aware masks' objects only)."""
    import dimde_infer.engine as engine_mod

    seq = read_sequence(synth_seq)
    h, w = seq.frames.shape[1:3]
    real = engine_mod.estimate_motion

    def blob(*args: Any, **kw: Any) -> MotionResult:
        r = real(*args, **kw)
        labels = np.zeros(r.mask.shape, np.int32)
        lh, lw = labels.shape
        labels[int(0.8 * lh):int(0.85 * lh), 8:12] = 1
        return MotionResult(flow=np.zeros_like(r.flow), residual=r.residual, mask=(labels > 0).astype(np.uint8),
                            labels=labels, objects=objects_from_labels(labels), ego=r.ego, timings=r.timings)

    calls: list[int] = []

    def big(motion: MotionResult, depth: np.ndarray, K: np.ndarray, cfg: ScreenConfig,
            plane: GroundFit | None = None) -> MotionResult:
        calls.append(motion.objects[0].area)
        labels = motion.labels.copy()
        lh, lw = labels.shape
        side = slice(0, lw // 2) if len(calls) % 2 else slice(lw // 2, lw)     # left, right, left
        labels[int(0.5 * lh):, side] = 1
        return replace(motion, labels=labels, mask=(labels > 0).astype(np.uint8), objects=objects_from_labels(labels))

    monkeypatch.setattr(engine_mod, "estimate_motion", blob)
    monkeypatch.setattr(engine_mod, "grow_motion", big)
    frames = [(seq.frames[i], seq.frames[i - 1]) for i in (1, 2, 3)]
    persist = PersistConfig(coast_frames=0)
    eng = _engine(tiny_bundle, iterations=0, motion_depth=True, persist=persist)
    masks = [eng.run(*f, K=seq.K).mask for f in frames]
    assert len(calls) == 3 and all(a < 0.01 * h * w for a in calls)    # grown from the detections
    assert [bool(m[int(0.6 * h), w // 4]) for m in masks] == [True, False, True]   # declared and grown
    assert [bool(m[int(0.6 * h), 3 * w // 4]) for m in masks] == [False, True, False]
    calls.clear()
    for enabled in (False, None):
        told = ScreenConfig(grow=GrowConfig(enabled=enabled))
        flow_only = [_engine(tiny_bundle, iterations=0, persist=persist, screen=told).run(*f, K=seq.K)
                     for f in frames]
        assert not calls and not flow_only[-1].mask[int(0.6 * h), w // 4]
    default = _engine(tiny_bundle, iterations=0, persist=persist).run(*frames[0], K=seq.K)
    assert calls and default.mask[int(0.6 * h), w // 4]


def test_engine_keeps_the_bonnet_out_of_grown_objects(tiny_bundle: Path, synth_seq: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """An object grown over the ego vehicle's bonnet loses it again (the cut comes before growth too)."""
    import dimde_infer.engine as engine_mod
    from dimde_infer.motion.bonnet import EgoVehicle

    seq = read_sequence(synth_seq)

    def bonnet(self: Any, flow: np.ndarray, *images: Any) -> np.ndarray:
        v = np.zeros(flow.shape[:2], bool)
        v[int(0.9 * v.shape[0]):] = True
        return v

    def big(motion: MotionResult, depth: np.ndarray, K: np.ndarray, cfg: ScreenConfig,
            plane: GroundFit | None = None) -> MotionResult:
        labels = np.zeros_like(motion.labels)
        labels[labels.shape[0] // 2:] = 1                 # the whole lower half, bonnet included
        return replace(motion, labels=labels, mask=(labels > 0).astype(np.uint8), objects=objects_from_labels(labels))

    monkeypatch.setattr(EgoVehicle, "update", bonnet)
    monkeypatch.setattr(engine_mod, "grow_motion", big)
    real = engine_mod.estimate_motion

    def blob(*args: Any, **kw: Any) -> MotionResult:
        r = real(*args, **kw)
        labels = np.zeros(r.mask.shape, np.int32)
        labels[int(0.6 * labels.shape[0]):int(0.7 * labels.shape[0]), 8:40] = 1
        return replace(r, labels=labels, mask=(labels > 0).astype(np.uint8), objects=objects_from_labels(labels))

    monkeypatch.setattr(engine_mod, "estimate_motion", blob)
    h = seq.frames.shape[1]
    res = _engine(tiny_bundle, iterations=0, motion_depth=True).run(seq.frames[1], prev_bgr=seq.frames[0], K=seq.K)
    assert res.mask[int(0.7 * h)].all() and not res.mask[int(0.95 * h)].any()


@pytest.mark.parametrize("flag, motion_depth, recorded, flow_only, depth_aware",
                         [([], [], True, True, True), ([], ["--motion-depth"], True, True, True),
                          (["--no-grow"], [], False, False, False), (["--no-grow"], ["--motion-depth"], False, False, False)])
def test_infer_cli_grow_flag(flag: list[str], motion_depth: list[str], recorded: bool, flow_only: bool,
                             depth_aware: bool) -> None:
    """Without --grow / --no-grow the engine grows every declared object, the flow-only masks' too;
    --no-grow grows none (the engine config the command builds, which run.json records)."""
    from dimde_cli.infer import main, settings_from
    from dimde_infer.motion.screen import grows

    ctx = main.make_context("dimde-infer", ["clip.mp4", "--out", "out", *flag, *motion_depth])
    kw = {k: v for k, v in ctx.params.items()
          if k not in ("input_path", "out_dir", "debug", "bundle", "quiet")}
    cfg, _ = settings_from(kw)
    assert cfg.screen.grow.enabled is recorded
    assert grows(cfg.screen, False) is flow_only and grows(cfg.screen, True) is depth_aware
