"""DepthEngine: fields of FrameResult, the IEBins rule, DSA compositing, NaN handling, temporal fusion, no torch."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from dimde_infer import DepthEngine, DimdeError, EngineConfig
from dimde_infer.camera import DEFAULT_FOV_DEG
from dimde_infer.dsa import DSAConfig, align_objects
from dimde_infer.iebins import elastic_update, initial_bins
from dimde_infer.motion import GroundBoundConfig, MotionConfig, MotionResult, estimate_motion, motion_channels
from dimde_infer.motion.colour_trim import ColourTrimConfig
from dimde_infer.motion.config import DepthGateConfig
from dimde_infer.motion.persist import PersistConfig
from dimde_infer.motion.screen import ScreenConfig
from dimde_infer.motion.segment import objects_from_labels
from dimde_infer.source_mask import SourceMaskConfig
from dimde_infer.temporal import TemporalConfig
from dimde_synth import read_sequence

STAGES = {"preprocess", "flow", "mask", "static", "upsample", "total"}


# the flow-only test without the road's bound: its mask is computed in `prepare`, before the static net
UNBOUNDED = MotionConfig(ground_bound=GroundBoundConfig(enabled=False))


def _engine(bundle: Path, **kw: Any) -> DepthEngine:
    """An engine whose outputs the tests recompute by hand: the post-filter (deblock), the temporal
    fusion and the colour trim of the written mask (tests/test_colour_trim.py) off, and the mask from
    the last pair of frames (mask_gap 1; the gap-2 default is tested on its own) and DSA's composite on
    every aligned object (the paper's rule; the default's hole rule is tested in test_dsa), unless asked."""
    kw.setdefault("deblock", False)
    kw.setdefault("dsa_hole_tol", None)
    kw.setdefault("mask_gap", 1)
    kw.setdefault("temporal", TemporalConfig(enabled=False))
    kw.setdefault("source_mask", SourceMaskConfig(trim=ColourTrimConfig(enabled=False)))
    return DepthEngine(bundle, EngineConfig(threads=1, **kw))


def _static(engine: DepthEngine, small_bgr: np.ndarray) -> list[np.ndarray]:
    """Static net outputs for a net-size frame, run directly on the engine's session."""
    return engine.sessions["static_net"].run(None, {"image": engine.preprocess(small_bgr)})


def test_run_returns_every_field_at_source_size(tiny_bundle: Path, synth_seq: Path) -> None:
    seq = read_sequence(synth_seq)
    eng = _engine(tiny_bundle)
    h, w = seq.frames.shape[1:3]
    results = [eng.run(seq.frames[0], prev_bgr=seq.frames[1], K=seq.K)]
    results += [eng.run(seq.frames[i], K=seq.K) for i in (1, 2)]
    for r in results:
        assert r.depth.shape == (h, w) and r.depth.dtype == np.float32
        assert np.isfinite(r.depth).all() and (r.depth > 0).all()
        assert r.depth.min() >= 0.1 * 0.99 and r.depth.max() <= 100 * 1.01
        assert r.sigma is not None and r.sigma.shape == (h, w) and r.sigma.dtype == np.float32
        assert (r.sigma >= 0).all() and r.mean_sigma() is not None
        assert r.mask.shape == (h, w) and r.mask.dtype == np.uint8 and set(np.unique(r.mask)) <= {0, 1}
        assert r.labels.shape == (h, w) and r.labels.dtype == np.int32
        assert np.array_equal(r.mask, (r.labels > 0).astype(np.uint8))
        assert np.array_equal(r.K, seq.K) and r.iterations == 5 and r.flags == ()
        assert STAGES | {f"iebins_{t}" for t in range(1, 6)} <= set(r.timings_ms)
        assert r.timings_ms["total"] >= r.timings_ms["static"] > 0
        assert {"flow", "mask"} <= set(r.timings_ms)


def test_first_frame_without_previous_has_no_motion(tiny_bundle: Path, synth_seq: Path) -> None:
    seq = read_sequence(synth_seq)
    r = _engine(tiny_bundle).run(seq.frames[0])
    assert "no_previous_frame" in r.flags and r.mask.sum() == 0 and r.objects == ()
    assert "flow" not in r.timings_ms
    # default intrinsics: square pixels at the stated horizontal FOV, principal point at the centre
    h, w = seq.frames.shape[1:3]
    f = 0.5 * w / np.tan(np.radians(DEFAULT_FOV_DEG / 2))
    assert r.K[0, 0] == pytest.approx(f) and r.K[1, 1] == pytest.approx(f)
    assert r.K[0, 2] == pytest.approx((w - 1) / 2) and r.K[1, 2] == pytest.approx((h - 1) / 2)


def test_iterations_zero_is_the_static_depth(tiny_bundle: Path, synth_seq: Path) -> None:
    seq = read_sequence(synth_seq)
    eng = _engine(tiny_bundle, iterations=0, deblock=True)
    r = eng.run(seq.frames[2])
    g = eng.geometry
    small = cv2.resize(seq.frames[2], (g.width, g.height), interpolation=cv2.INTER_LINEAR)
    from dimde_infer.imaging import deblock
    depth = deblock(_static(eng, small)[1][0, 0])      # the net's depth, its 2-pixel grid filtered
    h, w = seq.frames.shape[1:3]
    expected = cv2.resize(depth, (w, h), interpolation=cv2.INTER_LINEAR)
    assert r.sigma is None and r.iterations == 0 and r.mean_sigma() is None
    assert not any(k.startswith("iebins") for k in r.timings_ms)
    np.testing.assert_allclose(r.depth, expected, rtol=1e-5)


class _ScaledStep:
    """IEBins step stand-in: the real step with its depth multiplied by a fixed map (a head that moves D)."""

    def __init__(self, session: Any, factor: np.ndarray) -> None:
        self.session, self.factor = session, factor

    def run(self, names: Any, feeds: dict) -> list[np.ndarray]:
        out = self.session.run(names, feeds)
        out[1] = (out[1] * self.factor).astype(np.float32)
        return out


def test_iebins_rule_final_depth(tiny_bundle: Path, moving_frames: list) -> None:
    """D_final = depth * up(D_T / depth_lr), bins per dimde_infer.iebins (no objects: no previous frame)."""
    eng = _engine(tiny_bundle, iterations=3)
    h, w = eng.geometry.low
    yy, xx = np.mgrid[0:h, 0:w]
    factor = (1.0 + 0.3 * np.sin(xx / 3.0) * np.cos(yy / 2.0)).astype(np.float32)[None, None]
    step = _ScaledStep(eng.sessions["iebins_step"], factor)
    eng.sessions["iebins_step"] = step
    frame = moving_frames[0]
    r = eng.run(frame)
    _disp, depth, depth_lr, context, hidden = _static(eng, frame)
    centres, width = initial_bins(depth_lr, eng.ieb_cfg)
    for _ in range(3):
        _p, d_t, s_t, hidden = step.run(None, {"context": context, "hidden": hidden, "centres": centres})
        centres, width = elastic_update(d_t, s_t, width, eng.ieb_cfg)
    size = (frame.shape[1], frame.shape[0])
    ratio = cv2.resize(d_t[0, 0] / depth_lr[0, 0], size, interpolation=cv2.INTER_LINEAR)
    assert np.abs(ratio - 1.0).max() > 0.1
    np.testing.assert_allclose(r.depth, depth[0, 0] * ratio, rtol=1e-4)
    up_sigma = cv2.resize(s_t[0, 0], size, interpolation=cv2.INTER_LINEAR)
    np.testing.assert_allclose(r.sigma, up_sigma, rtol=1e-4, atol=1e-6)
    # the full-resolution static depth keeps its detail: not simply D_T upsampled
    assert not np.allclose(r.depth, cv2.resize(d_t[0, 0], size, interpolation=cv2.INTER_LINEAR), rtol=1e-2)
    assert {"iebins_1", "iebins_2", "iebins_3"} <= set(r.timings_ms) and "iebins_4" not in r.timings_ms


def _motion_and_dyn(eng: DepthEngine, prev: np.ndarray, cur: np.ndarray) -> tuple[Any, np.ndarray]:
    """Motion result and dynamic net depth [H, W] for a net-size pair, computed outside the engine."""
    K = eng.default_intrinsics(*cur.shape[:2])
    motion = estimate_motion(prev, cur, K, MotionConfig())
    x = eng.preprocess(cur)
    dyn = eng.sessions["dynamic_net"].run(None, {
        "image": x * motion.mask.astype(np.float32)[None, None],
        "motion": motion_channels(motion, eng.flow_scale)[None]})[1][0, 0]
    return motion, dyn


def test_dsa_composites_aligned_object_depth(tiny_bundle: Path, moving_frames: list) -> None:
    eng = _engine(tiny_bundle, iterations=0, motion_depth=False)     # masks as _motion_and_dyn computes them
    prev, cur = moving_frames[1], moving_frames[2]
    r = eng.run(cur, prev_bgr=prev)
    motion, dyn = _motion_and_dyn(eng, prev, cur)
    assert len(motion.objects) == 1 and len(r.objects) == 1
    static = _static(eng, cur)[1][0, 0]
    # DSA widths are pixels of a 640-wide image, scaled to the net width (as the training loss does)
    expected, scales = align_objects(static, dyn, motion.labels, DSAConfig().scaled(static.shape[1] / 640))
    np.testing.assert_allclose(r.depth, expected, rtol=1e-5)
    obj = r.objects[0]
    assert obj.beta == pytest.approx(scales[0].beta) and obj.beta is not None and obj.fallback is None
    assert obj.cue == scales[0].cue and obj.cue in ("contact", "ring") and obj.to_dict()["cue"] == obj.cue
    inside = motion.labels == obj.label
    np.testing.assert_allclose(r.depth[inside], obj.beta * dyn[inside], rtol=1e-5)
    assert {"dynamic", "dsa"} <= set(r.timings_ms)
    assert np.array_equal(r.labels, motion.labels)
    x0, y0, x1, y1 = obj.bbox
    ys, xs = np.nonzero(inside)
    assert (x0, y0, x1, y1) == (xs.min(), ys.min(), xs.max(), ys.max())


def test_the_engine_hands_dsa_the_road_horizon(tiny_bundle: Path, moving_frames: list,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """Each frame's road horizon (engine.road_horizon, given the net-size K and the objects) reaches
    align_objects through _net_depth and _composite; with dsa.foot_horizon off none is computed or passed."""
    import dimde_infer.engine as engine_mod
    seen: list = []
    given: list = []

    def fake_horizon(depth: np.ndarray, K: np.ndarray, objects: np.ndarray, cfg: Any, plane: Any = None) -> np.ndarray:
        assert depth.shape == objects.shape and objects.any() and K.shape == (3, 3)
        given.append(np.full(depth.shape[1], 7.25))
        return given[-1]

    def spy(*args: Any, **kw: Any) -> Any:
        seen.append(args[4] if len(args) > 4 else kw.get("horizon"))
        return align_objects(*args, **kw)

    monkeypatch.setattr(engine_mod, "road_horizon", fake_horizon)
    monkeypatch.setattr(engine_mod, "align_objects", spy)
    prev, cur = moving_frames[1], moving_frames[2]
    r = _engine(tiny_bundle, iterations=0, motion_depth=False, dsa=DSAConfig(foot_horizon=True)).run(cur, prev_bgr=prev)
    assert len(r.objects) == 1 and len(seen) == 1 and len(given) == 1 and seen[0] is given[0]
    seen.clear()
    _engine(tiny_bundle, iterations=0, motion_depth=False, dsa=DSAConfig(foot_horizon=False)).run(cur, prev_bgr=prev)
    assert seen == [None]


def test_object_bbox_encloses_the_written_mask_at_the_source_size(tiny_bundle: Path, moving_frames: list) -> None:
    """At a source size above the net's, the written labels follow the frame's edges (up to 2 net px off
    the net-size mask): each object's bbox is the exact extent of its written label."""
    eng = _engine(tiny_bundle, iterations=0, motion_depth=False)
    up = [cv2.resize(f, (f.shape[1] * 3, f.shape[0] * 3), interpolation=cv2.INTER_CUBIC) for f in moving_frames]
    r = eng.run(up[2], prev_bgr=up[1])
    assert r.objects and r.labels.shape == up[2].shape[:2]
    for obj in r.objects:
        ys, xs = np.nonzero(r.labels == obj.label)
        assert obj.bbox == (xs.min(), ys.min(), xs.max(), ys.max())


def test_no_dsa_pastes_raw_dynamic_depth_and_no_dynamic_keeps_static(tiny_bundle: Path, moving_frames: list) -> None:
    prev, cur = moving_frames[2], moving_frames[3]
    eng = _engine(tiny_bundle, iterations=0, use_dsa=False, motion_depth=False)
    r = eng.run(cur, prev_bgr=prev)
    motion, dyn = _motion_and_dyn(eng, prev, cur)
    static = _static(eng, cur)[1][0, 0]
    inside = motion.labels > 0
    np.testing.assert_allclose(r.depth[inside], dyn[inside], rtol=1e-5)
    np.testing.assert_allclose(r.depth[~inside], static[~inside], rtol=1e-5)
    assert r.objects[0].beta is None and r.objects[0].fallback == "dsa off"

    eng = _engine(tiny_bundle, iterations=2, use_dynamic=False, motion_depth=False)
    r = eng.run(cur, prev_bgr=prev)
    assert "dynamic" not in r.timings_ms and r.mask.sum() > 0
    assert r.objects[0].beta is None and r.objects[0].fallback == "dynamic net not run"
    ref = _engine(tiny_bundle, iterations=2).run(cur)           # same static + IEBins, no objects
    np.testing.assert_allclose(r.depth, ref.depth, rtol=1e-5)


def test_dsa_leaves_static_pixels_exactly_as_without_it(tiny_bundle: Path, moving_frames: list) -> None:
    prev, cur = moving_frames[0], moving_frames[1]
    with_dsa = _engine(tiny_bundle, iterations=3, deblock=True).run(cur, prev_bgr=prev)
    without = _engine(tiny_bundle, iterations=3, deblock=True, use_dsa=False).run(cur, prev_bgr=prev)
    assert with_dsa.objects and with_dsa.objects[0].beta is not None
    assert with_dsa.timings_ms["dsa"] > 0 and with_dsa.flags == ()
    static = with_dsa.labels == 0
    assert np.array_equal(static, without.labels == 0) and static.any() and (~static).any()
    np.testing.assert_array_equal(with_dsa.depth[static], without.depth[static])   # no leak, bitwise
    assert not np.allclose(with_dsa.depth[~static], without.depth[~static])      # the objects did move


def test_dsa_between_iebins_steps_is_what_the_option_says(tiny_bundle: Path, moving_frames: list) -> None:
    """The paper's placement (EngineConfig.dsa_between_steps): the aligned cells feed the next step, so
    the static pixels move too; with it off they do not (test above)."""
    prev, cur = moving_frames[0], moving_frames[1]
    between = _engine(tiny_bundle, iterations=3, dsa_between_steps=True).run(cur, prev_bgr=prev)
    end_only = _engine(tiny_bundle, iterations=3).run(cur, prev_bgr=prev)
    static = (between.labels == 0) & (end_only.labels == 0)
    assert not np.array_equal(between.depth[static], end_only.depth[static])


class _Poisoned:
    """Session stand-in: the real session's outputs with NaN written into output `which`."""

    def __init__(self, session: Any, which: int) -> None:
        self.session, self.which = session, which

    def run(self, names: Any, feeds: dict) -> list[np.ndarray]:
        out = self.session.run(names, feeds)
        out[self.which] = np.full_like(out[self.which], np.nan)
        return out


def test_nonfinite_static_output_flags_frame_and_run_goes_on(tiny_bundle: Path, moving_frames: list) -> None:
    eng = _engine(tiny_bundle)
    real = eng.sessions["static_net"]
    eng.sessions["static_net"] = _Poisoned(real, 1)
    bad = eng.run(moving_frames[1], prev_bgr=moving_frames[0])
    assert "nonfinite:static_net" in bad.flags and (bad.depth == 0).all() and bad.sigma is None
    eng.sessions["static_net"] = real
    good = eng.run(moving_frames[2])
    assert good.flags == () and (good.depth > 0).all()


def test_nonfinite_iebins_falls_back_to_static(tiny_bundle: Path, moving_frames: list) -> None:
    eng = _engine(tiny_bundle, iterations=4)
    eng.sessions["iebins_step"] = _Poisoned(eng.sessions["iebins_step"], 1)
    r = eng.run(moving_frames[0])
    static = _static(eng, moving_frames[0])[1][0, 0]
    assert "nonfinite:iebins_step:1" in r.flags and r.sigma is None
    np.testing.assert_allclose(r.depth, static, rtol=1e-5)


def test_nonfinite_dynamic_output_drops_objects_depth(tiny_bundle: Path, moving_frames: list) -> None:
    eng = _engine(tiny_bundle, iterations=0)
    eng.sessions["dynamic_net"] = _Poisoned(eng.sessions["dynamic_net"], 1)
    r = eng.run(moving_frames[2], prev_bgr=moving_frames[1])
    static = _static(eng, moving_frames[2])[1][0, 0]
    assert "nonfinite:dynamic_net" in r.flags and np.isfinite(r.depth).all()
    np.testing.assert_allclose(r.depth, static, rtol=1e-5)


def test_temporal_fusion_moves_static_pixels_never_moving_ones(tiny_bundle: Path, moving_frames: list) -> None:
    eng_t = _engine(tiny_bundle, iterations=1, temporal=TemporalConfig())
    eng_n = _engine(tiny_bundle, iterations=1)
    changed = []
    for k, f in enumerate(moving_frames):
        rt, rn = eng_t.run(f), eng_n.run(f)
        np.testing.assert_array_equal(rt.mask, rn.mask)
        inside = rn.mask > 0
        np.testing.assert_array_equal(rt.depth[inside], rn.depth[inside])
        changed.append(float(np.mean(rt.depth[~inside] != rn.depth[~inside])))
        assert rt.temporal is not None and rt.temporal["frames"] == min(k, 3)
    assert changed[0] == 0.0 and min(changed[2:]) > 0.5, changed


@pytest.mark.parametrize("iterations", [-1, 9])
def test_iterations_out_of_range(tiny_bundle: Path, iterations: int) -> None:
    with pytest.raises(DimdeError, match=r"iterations must be in 0\.\.8"):
        _engine(tiny_bundle, iterations=iterations)


def test_bad_frame_and_intrinsics_are_user_errors(tiny_bundle: Path) -> None:
    eng = _engine(tiny_bundle)
    with pytest.raises(DimdeError, match="image array"):
        eng.run(np.zeros((0, 0, 3), np.uint8))
    with pytest.raises(DimdeError, match="intrinsics"):
        eng.run(np.zeros((64, 192, 3), np.uint8), K=np.zeros((3, 3)))


def test_runtime_never_imports_torch(tiny_bundle: Path, tmp_path: Path) -> None:
    code = (
        "import sys, numpy as np\n"
        "import dimde_infer, dimde_infer.pipeline, dimde_infer.writers, dimde_cli.infer\n"
        "from dimde_infer import DepthEngine, EngineConfig, InferOptions, run_video\n"
        "rng = np.random.default_rng(0)\n"
        "frames = [rng.integers(0, 255, (40, 100, 3), dtype=np.uint8) for _ in range(2)]\n"
        "eng = DepthEngine(sys.argv[1], EngineConfig(threads=1))\n"
        "r = eng.run(frames[1], prev_bgr=frames[0])\n"
        "import cv2; cv2.imwrite(sys.argv[2] + '/img.png', frames[0])\n"
        "run_video(sys.argv[2] + '/img.png', sys.argv[2] + '/out', eng, InferOptions(save=('npy', 'ply')))\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
        "print('ok', r.depth.shape)\n")
    proc = subprocess.run([sys.executable, "-c", code, str(tiny_bundle), str(tmp_path)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "ok (40, 100)"


def test_preprocess_normalises_rgb_per_manifest(tiny_bundle: Path) -> None:
    eng = _engine(tiny_bundle)
    bgr = np.zeros((64, 192, 3), np.uint8)
    bgr[..., 0], bgr[..., 1], bgr[..., 2] = 10, 120, 250          # B, G, R
    x = eng.preprocess(bgr)
    norm = eng.bundle.manifest.normalize
    assert x.shape == (1, 3, 64, 192) and x.dtype == np.float32 and x.flags["C_CONTIGUOUS"]
    for c, value in enumerate((250, 120, 10)):                       # R, G, B planes
        assert x[0, c, 5, 7] == pytest.approx((value / 255 - norm.mean[c]) / norm.std[c], abs=1e-5)


# ---------------------------------------------------------------- depth-aware motion (motion_depth)

class _Counted:
    """Session stand-in: the real session, counting its runs and logging its name into a shared list."""

    def __init__(self, session: Any, name: str, log: list) -> None:
        self.session, self.name, self.log, self.calls = session, name, log, 0

    def run(self, names: Any, feeds: dict) -> list[np.ndarray]:
        self.calls += 1
        self.log.append(self.name)
        return self.session.run(names, feeds)


def _spy_motion(monkeypatch: pytest.MonkeyPatch, log: list, depths: list, roads: list | None = None) -> None:
    """Wrap the engine's estimate_motion: log "motion" and keep the depth (and road hint) it was given."""
    import dimde_infer.engine as engine_mod

    real = engine_mod.estimate_motion

    def spy(*args: Any, **kw: Any) -> Any:
        log.append("motion")
        depths.append(kw.get("depth"))
        if roads is not None:
            roads.append(kw.get("road"))
        return real(*args, **kw)

    monkeypatch.setattr(engine_mod, "estimate_motion", spy)


def _net_pair(eng: DepthEngine, seq: Any, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frames i - 1, i resized to the net size as the engine does, and K at the net size."""
    from dimde_infer.engine import scale_intrinsics

    g = eng.geometry
    prev, cur = (cv2.resize(seq.frames[k], (g.width, g.height), interpolation=cv2.INTER_LINEAR)
                 for k in (i - 1, i))
    return prev, cur, scale_intrinsics(seq.K, seq.frames.shape[1:3], (g.height, g.width))


def test_motion_depth_runs_static_once_and_feeds_its_depth_to_motion(
        tiny_bundle: Path, synth_seq: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from dimde_infer.motion import resize_labels

    seq = read_sequence(synth_seq)
    # the plumbing alone: no road-plane screening or persistence between estimate_motion and the output
    # (motion at the net's size and aspect, as _net_pair resizes the frames)
    eng = _engine(tiny_bundle, iterations=2, motion_depth=True, screen=ScreenConfig(enabled=False),
                  persist=PersistConfig(enabled=False), motion_fit="squash")
    log: list = []
    depths: list = []
    static = eng.sessions["static_net"] = _Counted(eng.sessions["static_net"], "static", log)
    dynamic = eng.sessions["dynamic_net"] = _Counted(eng.sessions["dynamic_net"], "dynamic", log)
    _spy_motion(monkeypatch, log, depths)
    h, w = seq.frames.shape[1:3]
    results = [eng.run(seq.frames[i], K=seq.K) for i in range(4)]
    prepared = eng.prepare(seq.frames[2], prev_bgr=seq.frames[1], K=seq.K)
    assert prepared.motion is None and prepared.front is not None     # flow + ego in the prepare half
    assert prepared.clock.ms["flow"] > 0
    assert static.calls == 4                                    # once per frame, not twice
    assert log[:3] == ["static", "static", "motion"]            # frame 0 has no motion; then static first
    assert len(depths) == 3 and dynamic.calls == sum(bool(r.objects) for r in results)
    assert "no_previous_frame" in results[0].flags
    changed = False
    for i in (1, 2, 3):
        r = results[i]
        assert r.flags == () and r.mask.shape == (h, w) and r.labels.shape == (h, w)
        assert r.labels.dtype == np.int32 and np.array_equal(r.mask, (r.labels > 0).astype(np.uint8))
        assert {"flow", "mask", "static", "total"} <= set(r.timings_ms)
        assert r.timings_ms["total"] >= r.timings_ms["static"] + r.timings_ms["flow"] > 0
        prev, cur, K = _net_pair(eng, seq, i)
        depth = _static(eng, cur)[1][0, 0]
        # the net-size static depth reached estimate_motion
        assert depths[i - 1].shape == (eng.geometry.height, eng.geometry.width)
        np.testing.assert_array_equal(depths[i - 1], depth)
        with_depth = estimate_motion(prev, cur, K, MotionConfig(), depth=depth)
        flow_only = estimate_motion(prev, cur, K, MotionConfig())
        assert with_depth.ego.depth_scale is not None
        full = resize_labels(with_depth.labels, h, w)
        if r.objects and any(o.beta is not None or o.fallback for o in r.objects):
            # composited at the source size along the frame's edges (guided filter): the same objects,
            # within two net pixels of the net-size mask
            step = -(-h // eng.geometry.height)                     # source px per net px
            near = cv2.dilate((full > 0).astype(np.uint8), np.ones((3, 3), np.uint8), iterations=3 * step)
            assert not (r.labels[near == 0] > 0).any()
            assert set(np.unique(r.labels)) <= set(np.unique(with_depth.labels))
            assert ((r.labels > 0) & (full > 0)).sum() >= 0.6 * (full > 0).sum()     # most of them kept
        else:
            np.testing.assert_array_equal(r.labels, full)
        assert len(r.objects) == len(with_depth.objects)
        changed |= not np.array_equal(with_depth.labels, flow_only.labels)
    assert changed, "the depth-aware path should change the masks on this sequence"
    assert any(r.objects for r in results[1:])


def test_flow_only_path_runs_motion_first_without_depth(
        tiny_bundle: Path, moving_frames: list, monkeypatch: pytest.MonkeyPatch) -> None:
    """Without the road's bound the flow-only mask is computed before the static net and is exactly
    estimate_motion's without depth."""
    log: list = []
    depths: list = []
    _spy_motion(monkeypatch, log, depths)
    assert EngineConfig().motion_depth is False    # the default is the flow-only path
    flow_only = _engine(tiny_bundle, iterations=2, motion_depth=False, motion=UNBOUNDED)
    static = flow_only.sessions["static_net"] = _Counted(flow_only.sessions["static_net"], "static", log)
    for k in (1, 2, 3):
        a = flow_only.run(moving_frames[k], prev_bgr=moving_frames[k - 1])
        assert a.flags == ()
        # the flow-only mask, exactly as estimate_motion gives it
        K = flow_only.default_intrinsics(*moving_frames[k].shape[:2])
        ref = estimate_motion(moving_frames[k - 1], moving_frames[k], K, UNBOUNDED)
        np.testing.assert_array_equal(a.labels, ref.labels)
    assert static.calls == 3 and log[:2] == ["motion", "static"]
    assert depths and all(d is None for d in depths)


def test_flow_only_path_bounds_by_the_static_depths_road(
        tiny_bundle: Path, moving_frames: list, monkeypatch: pytest.MonkeyPatch) -> None:
    """With the road's bound (the default) the flow-only test waits for the static net: it gets that
    depth's road plane (`road_hint`), never the depth itself, and its mask is estimate_motion's with it."""
    from dimde_infer.engine import scale_intrinsics
    from dimde_infer.motion import road_hint
    log: list = []
    depths: list = []
    roads: list = []
    _spy_motion(monkeypatch, log, depths, roads)
    import dimde_infer.engine as engine_mod
    from dimde_infer.ground import GroundFit
    plane = GroundFit(normal=(0.0, 0.999, 0.0447), height=1.0, inlier_share=1.0, candidates=100)
    fits: list = []       # the tiny net's depth has no road: every fit gives this plane, on the depth passed
    import dimde_infer.motion.ground_bound as bound_mod
    configs: list = []
    monkeypatch.setattr(bound_mod, "fit_ground",
                        lambda d, K, mask, cfg, *a, **kw: (fits.append(d.copy()), configs.append(cfg), plane)[-1])
    eng = _engine(tiny_bundle, iterations=2)
    assert eng.cfg.motion.ground_bound.enabled and not eng.cfg.motion_depth
    static = eng.sessions["static_net"] = _Counted(eng.sessions["static_net"], "static", log)
    for k in (1, 2, 3):
        before = static.calls
        a = eng.run(moving_frames[k], prev_bgr=moving_frames[k - 1])
        assert static.calls == before + 1 and log[-2:] == ["static", "motion"]
        g = eng.geometry
        small = cv2.resize(moving_frames[k], (g.width, g.height), interpolation=cv2.INTER_LINEAR)
        depth = _static(eng, small)[1][0, 0]
        K = eng.default_intrinsics(*moving_frames[k].shape[:2])
        K_net = scale_intrinsics(K, moving_frames[k].shape[:2], (g.height, g.width))
        np.testing.assert_array_equal(fits[-1], depth)               # the plane is fitted to the static depth
        assert configs[-1] is eng.cfg.motion.ground_bound.hint_fit   # ... with the hint's fit (a looser retry)
        hint = road_hint(depth, K_net, plane, eng.cfg.motion.ground_bound.road_tol)
        got = roads[-1]
        assert got is not None and got.normal == plane.normal
        np.testing.assert_array_equal(got.road, hint.road)
        ref = estimate_motion(moving_frames[k - 1], moving_frames[k], K, MotionConfig(), road=hint)
        np.testing.assert_array_equal(a.labels, ref.labels)
    assert depths and all(d is None for d in depths)


def test_motion_depth_path_also_gets_the_static_depths_road(
        tiny_bundle: Path, moving_frames: list, monkeypatch: pytest.MonkeyPatch) -> None:
    """The depth-aware test joins the depth-free test's detections, road bound included: it gets the
    depth and that depth's road plane."""
    log: list = []
    depths: list = []
    roads: list = []
    _spy_motion(monkeypatch, log, depths, roads)
    from dimde_infer.ground import GroundFit
    import dimde_infer.motion.ground_bound as bound_mod
    plane = GroundFit(normal=(0.0, 0.999, 0.0447), height=1.0, inlier_share=1.0, candidates=100)
    monkeypatch.setattr(bound_mod, "fit_ground", lambda d, *a, **kw: plane)
    eng = _engine(tiny_bundle, iterations=2, motion_depth=True)
    for k in (1, 2):
        eng.run(moving_frames[k], prev_bgr=moving_frames[k - 1])
        assert depths[-1] is not None and roads[-1] is not None and roads[-1].normal == plane.normal


def test_motion_depth_with_nonfinite_static_uses_flow_only_mask(tiny_bundle: Path, moving_frames: list) -> None:
    eng = _engine(tiny_bundle, motion_depth=True)
    eng.sessions["static_net"] = _Poisoned(eng.sessions["static_net"], 1)
    r = eng.run(moving_frames[2], prev_bgr=moving_frames[1])
    K = eng.default_intrinsics(*moving_frames[2].shape[:2])
    ref = estimate_motion(moving_frames[1], moving_frames[2], K, MotionConfig())
    assert r.flags == ("nonfinite:static_net",) and (r.depth == 0).all() and r.sigma is None
    assert ref.objects and np.array_equal(r.labels, ref.labels)
    first = _engine(tiny_bundle, motion_depth=True).run(moving_frames[0])
    assert first.flags == ("no_previous_frame",) and first.mask.sum() == 0 and (first.depth > 0).all()


@pytest.mark.parametrize("flag,expected", [("--motion-depth", True), ("--no-motion-depth", False), (None, False)])
def test_cli_motion_depth_flag_reaches_engine_and_run_record(
        tiny_bundle: Path, synth_seq: Path, tmp_path: Path, flag: str | None, expected: bool) -> None:
    import json

    from click.testing import CliRunner

    from dimde_cli.infer import main

    out = tmp_path / "o"
    args = [str(synth_seq / "frames"), "--out", str(out), "--bundle", str(tiny_bundle), "--threads", "1",
            "--iterations", "0", "--max-frames", "2", "--quiet"] + ([flag] if flag else [])
    res = CliRunner().invoke(main, args, catch_exceptions=False)
    assert res.exit_code == 0, res.stderr
    assert json.loads((out / "run.json").read_text())["engine"]["motion_depth"] is expected
    assert json.loads((out / "summary.json").read_text())["engine"]["motion_depth"] is expected
    assert len(list((out / "depth").glob("*.png"))) == 2


def test_crop_box_grows_to_multiples_of_32_inside_the_image() -> None:
    from dimde_infer.engine import crop_box

    mask = np.zeros((96, 320), np.uint8)
    assert crop_box(mask, 32) is None
    mask[40:50, 100:130] = 1
    y0, y1, x0, x1 = crop_box(mask, 8)
    assert (y1 - y0) % 32 == 0 and (x1 - x0) % 32 == 0
    assert 0 <= y0 <= 40 - 8 and y1 >= 50 + 8 and 0 <= x0 <= 100 - 8 and x1 >= 130 + 8 and x1 <= 320
    mask[:] = 0
    mask[0:5, 310:320] = 1                      # at the corner: the box is shifted inside, not cut
    y0, y1, x0, x1 = crop_box(mask, 32)
    assert y0 == 0 and x1 == 320 and (y1 - y0) % 32 == 0 and (x1 - x0) % 32 == 0
    mask[:] = 1
    assert crop_box(mask, 32) is None           # the whole frame: no crop


class _Recorder:
    """Wraps an onnxruntime session and records the feeds and outputs it was run with."""

    def __init__(self, sess: Any) -> None:
        self.sess, self.feeds, self.outputs = sess, [], []

    def run(self, names: Any, feeds: dict) -> Any:
        self.feeds.append({k: v.copy() for k, v in feeds.items()})
        out = self.sess.run(names, feeds)
        self.outputs.append(out)
        return out


def test_dynamic_net_runs_on_the_objects_box_with_a_dynamic_size_bundle(moving_frames: list) -> None:
    from dimde_infer.bundle import load_bundle
    from dimde_infer.engine import crop_box
    from dimde_infer.motion import motion_channels

    bundle = load_bundle(None)                  # the shipped default: exported with --dynamic-size
    assert bundle.manifest.dynamic_size
    prev, cur = moving_frames[1], moving_frames[2]
    eng = DepthEngine(bundle, EngineConfig(threads=1, iterations=0, use_dsa=False, motion_depth=False,
                                           motion=UNBOUNDED))
    p = eng.prepare(cur, prev_bgr=prev)       # without the road's bound the mask comes with prepare
    H, W = eng.geometry.height, eng.geometry.width        # the net size for this source's aspect
    (obj,) = p.motion.objects
    rec = _Recorder(eng.sessions["dynamic_net"])
    eng.sessions["dynamic_net"] = rec
    static = eng.sessions["static_net"].run(None, {"image": p.x})[1][0, 0]
    dyn = eng._dynamic(p.x, p.motion, static)
    (feeds,) = rec.feeds
    y0, y1, x0, x1 = crop_box(p.motion.mask, eng.cfg.dynamic_margin)
    assert (y1 - y0) % 32 == 0 and (x1 - x0) % 32 == 0 and (y1 - y0) * (x1 - x0) < H * W
    ox0, oy0, ox1, oy1 = obj.bbox
    assert y0 <= oy0 and oy1 < y1 and x0 <= ox0 and ox1 < x1          # the box holds the object
    # the crop is exactly the full-frame input's window: M * I and the motion channels
    mask = p.motion.mask.astype(np.float32)[None, None]
    np.testing.assert_array_equal(feeds["image"], (p.x * mask)[..., y0:y1, x0:x1])
    np.testing.assert_array_equal(feeds["motion"], motion_channels(p.motion, eng.flow_scale)[None][..., y0:y1, x0:x1])
    # its depth is pasted back at the box; the static depth fills the rest
    np.testing.assert_array_equal(dyn[y0:y1, x0:x1], rec.outputs[0][1][0, 0])
    outside = np.ones((H, W), bool)
    outside[y0:y1, x0:x1] = False
    np.testing.assert_array_equal(dyn[outside], static[outside])
    # without the crop the whole frame goes in
    full = DepthEngine(bundle, EngineConfig(threads=1, iterations=0, use_dsa=False, dynamic_crop=False))
    rec_full = _Recorder(full.sessions["dynamic_net"])
    full.sessions["dynamic_net"] = rec_full
    full._dynamic(p.x, p.motion, static)
    assert rec_full.feeds[0]["image"].shape == (1, 3, H, W)


def test_prepare_then_infer_equals_run(tiny_bundle: Path, moving_frames: list) -> None:
    a, b = _engine(tiny_bundle), _engine(tiny_bundle)
    for i in range(3):
        r1 = a.run(moving_frames[i])
        r2 = b.infer(b.prepare(moving_frames[i]))
        np.testing.assert_array_equal(r1.depth, r2.depth)
        np.testing.assert_array_equal(r1.labels, r2.labels)
        assert r2.timings_ms["total"] >= r2.timings_ms["static"]


def test_resize_motion_rescales_flow_labels_and_objects() -> None:
    from dimde_infer.motion import resize_motion
    from dimde_infer.motion import MotionObject, MotionResult

    labels = np.zeros((40, 80), np.int32)
    labels[10:20, 20:40] = 3
    flow = np.zeros((40, 80, 2), np.float32)
    flow[..., 0], flow[..., 1] = 4.0, -2.0
    res = MotionResult(flow=flow, residual=np.full((40, 80), 2.0, np.float32), mask=(labels > 0).astype(np.uint8),
                       labels=labels, objects=[MotionObject(label=3, area=200, bbox=(20, 10, 39, 19))])
    small = resize_motion(res, (20, 40))
    assert small.flow.shape == (20, 40, 2) and np.allclose(small.flow[..., 0], 2.0) and np.allclose(small.flow[..., 1], -1.0)
    assert np.allclose(small.residual, 1.0)                 # pixels of the smaller grid
    assert small.labels.shape == (20, 40) and set(np.unique(small.labels)) == {0, 3}
    (obj,) = small.objects
    assert obj.label == 3 and obj.area == 50 and obj.bbox == (10, 5, 19, 9)
    assert np.array_equal(small.mask, (small.labels > 0).astype(np.uint8))
    assert resize_motion(res, (40, 80)) is res


def test_motion_runs_at_twice_the_net_size_for_large_sources(tiny_bundle: Path, moving_frames: list) -> None:
    big = [cv2.resize(f, None, fx=2, fy=2, interpolation=cv2.INTER_LINEAR) for f in moving_frames]
    eng = _engine(tiny_bundle, iterations=0, motion_depth=False, motion=UNBOUNDED)   # the mask comes with prepare
    g = eng.geometry
    assert eng.motion_size(big[0].shape[:2]) == (2 * g.height, 2 * g.width)
    assert eng.motion_size(moving_frames[0].shape[:2]) == (g.height, g.width)
    p = eng.prepare(big[2], prev_bgr=big[1])
    assert p.motion_image.shape[:2] == (2 * g.height, 2 * g.width)
    assert p.motion.mask.shape == (g.height, g.width) and len(p.motion.objects) == 1
    # the block moves 3 px per frame at the tiny size, 6 px in the doubled frames: the flow comes back
    # in net pixels
    inside = p.motion.labels > 0
    assert abs(float(np.median(p.motion.flow[..., 0][inside]))) == pytest.approx(3.0, abs=1.0)
    one = _engine(tiny_bundle, iterations=0, motion_scale=1)
    assert one.motion_size(big[0].shape[:2]) == (g.height, g.width)
    r = eng.infer(p)
    assert r.mask.shape == big[0].shape[:2] and r.mask.sum() > 0


def test_motion_size_keeps_the_sources_aspect() -> None:
    """Motion masks at motion_scale x the net's width: at the source's aspect (square pixels, the height
    a multiple of the residual block) or squashed to the net's; 1x when the source is smaller."""
    from dimde_infer.errors import DimdeError
    from dimde_infer.imaging import motion_size
    assert motion_size((540, 960), (96, 320), 2, "aspect", 4) == (360, 640)
    assert motion_size((720, 1280), (96, 320), 2, "aspect", 4) == (360, 640)
    assert motion_size((375, 1242), (96, 320), 2, "aspect", 4) == (192, 640)
    assert motion_size((540, 960), (96, 320), 2, "squash", 4) == (192, 640)
    assert motion_size((240, 320), (96, 320), 2, "aspect", 4) == (240, 320)      # too small for 2x
    assert motion_size((240, 320), (96, 320), 2, "squash", 4) == (96, 320)
    h, w = motion_size((1920, 1080), (96, 320), 2, "aspect", 4)            # portrait: capped in pixels
    assert h * w <= 3 * 192 * 640 and abs(h / w - 1920 / 1080) < 0.02
    with pytest.raises(DimdeError):
        motion_size((540, 960), (96, 320), 2, "crop", 4)
    with pytest.raises(DimdeError):
        DepthEngine(None, EngineConfig(motion_fit="crop"))                      # refused when built


def _engine_option_in_run_record(tiny_bundle: Path, synth_seq: Path, tmp_path: Path, flag: str, key: str,
                                 cases: tuple[tuple[str | None, Any], ...], bad: str) -> list:
    """Run dimde-infer with each (value, expected) of `flag` (None: left out) and check run.json's
    engine[key]; a bad value exits 2 and writes nothing. Returns the base command line."""
    import json

    from click.testing import CliRunner

    from dimde_cli.infer import main

    base = [str(synth_seq / "frames"), "--bundle", str(tiny_bundle), "--threads", "1", "--iterations", "0",
            "--max-frames", "2", "--quiet"]
    for value, expected in cases:
        out = tmp_path / f"{key}-{value}"
        res = CliRunner().invoke(main, base + ["--out", str(out)] + ([flag, value] if value else []),
                                 catch_exceptions=False)
        assert res.exit_code == 0, res.stderr
        assert json.loads((out / "run.json").read_text())["engine"][key] == expected
    res = CliRunner().invoke(main, base + ["--out", str(tmp_path / "bad"), flag, bad])
    assert res.exit_code == 2 and not (tmp_path / "bad").exists()
    return base


def test_cli_motion_fit_reaches_engine_and_run_record(tiny_bundle: Path, synth_seq: Path, tmp_path: Path) -> None:
    import json

    from click.testing import CliRunner

    from dimde_cli.infer import main

    base = _engine_option_in_run_record(tiny_bundle, synth_seq, tmp_path, "--motion-fit", "motion_fit",
                                        ((None, "aspect"), ("squash", "squash")), "crop")
    out = tmp_path / "no-contact"
    res = CliRunner().invoke(main, base + ["--out", str(out), "--no-contact"], catch_exceptions=False)
    assert res.exit_code == 0, res.stderr
    gb = json.loads((out / "run.json").read_text())["engine"]["motion"]["ground_bound"]
    assert gb["contact"] is False and gb["enabled"] is True
    assert json.loads((tmp_path / "motion_fit-None" / "run.json").read_text())["engine"]["motion"]["ground_bound"]["contact"] is True
    out = tmp_path / "foot-horizon"
    res = CliRunner().invoke(main, base + ["--out", str(out), "--foot-horizon"], catch_exceptions=False)
    assert res.exit_code == 0, res.stderr
    assert json.loads((out / "run.json").read_text())["engine"]["dsa"]["foot_horizon"] is True
    assert json.loads((tmp_path / "motion_fit-None" / "run.json").read_text())["engine"]["dsa"]["foot_horizon"] is False
    out = tmp_path / "no-nearer"
    res = CliRunner().invoke(main, base + ["--out", str(out), "--no-nearer"], catch_exceptions=False)
    assert res.exit_code == 0, res.stderr
    assert json.loads((out / "run.json").read_text())["engine"]["motion"]["nearer"]["enabled"] is False
    assert json.loads((tmp_path / "motion_fit-None" / "run.json").read_text())["engine"]["motion"]["nearer"]["enabled"] is True
    out = tmp_path / "no-join-flow"
    res = CliRunner().invoke(main, base + ["--out", str(out), "--no-join-flow"], catch_exceptions=False)
    assert res.exit_code == 0, res.stderr
    gate = json.loads((out / "run.json").read_text())["engine"]["depth_gate"]
    assert gate == {"enabled": True, "skill": 0.5, "join_flow": False}
    assert json.loads((tmp_path / "motion_fit-None" / "run.json").read_text())["engine"]["depth_gate"]["join_flow"] is True


def test_the_engine_asks_the_hint_for_feet_only_with_contact(tiny_bundle: Path, moving_frames: list,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """--contact reaches the road hint: the feet are asked for (at contact_tol) only when it is on."""
    import dimde_infer.motion.ground_bound as gb_mod
    asked: list = []
    real = gb_mod.depth_road_hint

    def spy(depth: np.ndarray, K: np.ndarray, fit_cfg: Any, tol: float, contact_tol: float | None = None,
            min_ray: float = 0.02) -> Any:
        asked.append(contact_tol)
        return real(depth, K, fit_cfg, tol, contact_tol, min_ray)

    monkeypatch.setattr(gb_mod, "depth_road_hint", spy)
    for contact in (False, True):
        asked.clear()
        gb = GroundBoundConfig(contact=contact, contact_tol=0.12)
        eng = _engine(tiny_bundle, iterations=0, motion=MotionConfig(ground_bound=gb))
        for i in range(1, 3):
            eng.run(moving_frames[i], prev_bgr=moving_frames[i - 1])
        assert asked and all(t == (0.12 if contact else None) for t in asked)


def test_cli_motion_scale_reaches_engine_and_run_record(tiny_bundle: Path, synth_seq: Path, tmp_path: Path) -> None:
    _engine_option_in_run_record(tiny_bundle, synth_seq, tmp_path, "--motion-scale", "motion_scale",
                                 ((None, 2), ("1", 1)), "9")


def _blob_motion(monkeypatch: pytest.MonkeyPatch, blobs: list[tuple[slice, slice]]) -> None:
    """Make the engine's estimate_motion report one object per call, in (rows, cols) of the motion
    image taken from `blobs` in turn (the last one repeats), with zero flow."""
    import dimde_infer.engine as engine_mod

    real = engine_mod.estimate_motion
    calls = [0]

    def fake(*args: Any, **kw: Any) -> Any:
        r = real(*args, **kw)
        rows, cols = blobs[min(calls[0], len(blobs) - 1)]
        calls[0] += 1
        labels = np.zeros(r.mask.shape, np.int32)
        labels[rows, cols] = 1
        return MotionResult(flow=np.zeros_like(r.flow), residual=r.residual, mask=(labels > 0).astype(np.uint8),
                            labels=labels, objects=objects_from_labels(labels), ego=r.ego, timings=r.timings)

    monkeypatch.setattr(engine_mod, "estimate_motion", fake)


def test_engine_screens_sky_blobs_and_needs_two_frames(tiny_bundle: Path, synth_seq: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    import dimde_infer.motion.screen as screen_mod
    from dimde_infer.ground import GroundFit

    # a level road plane whatever the random-weight net's depth says (the wiring is under test here)
    level = GroundFit(normal=(0.0, 1.0, 0.0), height=1.5, inlier_share=1.0, candidates=100)
    monkeypatch.setattr(screen_mod, "fit_ground", lambda *a, **k: level)
    seq = read_sequence(synth_seq)
    h, w = seq.frames.shape[1:3]
    frames = [(seq.frames[i], seq.frames[i - 1]) for i in (1, 2, 3)]
    # a blob in the top twentieth of the image: far above any horizon
    _blob_motion(monkeypatch, [(slice(0, max(2, h // 20)), slice(8, 40))])
    assert len(_engine(tiny_bundle, iterations=0, screen=ScreenConfig(enabled=False)).run(
        *frames[0], K=seq.K).objects) == 1
    dropped = _engine(tiny_bundle, iterations=0).run(*frames[0], K=seq.K)
    assert not dropped.objects and not dropped.mask.any()
    # below the horizon: kept on the first motion frame; a blob elsewhere the next frame is not declared
    # (it was not there a frame ago), and is once it has been seen twice
    low = slice(int(0.7 * h), int(0.9 * h))
    _blob_motion(monkeypatch, [(low, slice(8, 40)), (low, slice(w - 40, w - 8))])
    eng = _engine(tiny_bundle, iterations=0, persist=PersistConfig(coast_frames=0))
    assert [len(eng.run(*f, K=seq.K).objects) for f in frames] == [1, 0, 1]
    eng = _engine(tiny_bundle, iterations=0, persist=PersistConfig(enabled=False))
    assert [len(eng.run(*f, K=seq.K).objects) for f in frames] == [1, 1, 1]


def test_guided_upsampling_puts_the_mask_edge_on_the_image_edge() -> None:
    """A net-size mask (1/4 of the frame, its edges on the coarse grid, 3 source px off the object's)
    upsampled with the frame as the guide follows the object's own sharp edge; bilinear keeps the grid."""
    from dimde_infer.imaging import guided_upsample
    h, w = 192, 640
    frame = np.full((h, w, 3), 40, np.uint8)
    frame[61:131, 203:357] = 200                          # the object, edges off the 4-px grid
    truth = np.zeros((h, w), bool)
    truth[61:131, 203:357] = True
    soft = np.zeros((h // 4, w // 4), np.float32)
    soft[16:32, 51:89] = 1.0                               # rows 64-128, columns 204-356 at the source size

    def iou(m: np.ndarray) -> float:
        return float((m & truth).sum() / (m | truth).sum())

    guided = guided_upsample(soft, frame, radius=8) >= 0.5
    bilinear = cv2.resize(soft, (w, h), interpolation=cv2.INTER_LINEAR) >= 0.5
    assert iou(guided) > 0.97 and iou(guided) > iou(bilinear) + 0.03
    assert not guided[: 40].any() and not guided[:, : 180].any()           # nothing far from the object
    assert not guided_upsample(np.zeros_like(soft), frame, radius=8).any()


def test_written_labels_take_the_nearest_object_and_thin_objects_stay() -> None:
    """Inside the composited region each pixel takes its nearest object's id (not the largest id around);
    a thin low-contrast object that the guided filter cannot hold keeps its bilinear region; the region
    stays within two net pixels of the net-size mask."""
    from dimde_infer.imaging import nearest_labels, object_region
    lab = np.zeros((40, 80), np.int32)
    lab[10:20, 10:20], lab[10:20, 30:40] = 1, 7
    region = np.zeros((40, 80), bool)
    region[8:22, 8:42] = True
    out = nearest_labels(lab, region)
    assert (out[15, 8:25] == 1).all() and (out[15, 26:42] == 7).all()        # split at the midpoint
    assert (out[region] > 0).all() and not out[~region].any()
    assert not nearest_labels(np.zeros_like(lab), region).any()
    frame = np.full((192, 640, 3), 90, np.uint8)                             # no edge anywhere
    objects = np.zeros((48, 160), bool)
    objects[10:40, 50:52] = True                                             # 2 x 30 net pixels
    kept = object_region(objects, frame)
    bilinear = cv2.resize(objects.astype(np.float32), (640, 192), interpolation=cv2.INTER_LINEAR) >= 0.5
    assert kept.sum() >= 0.5 * bilinear.sum() > 0
    near = cv2.dilate(objects.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=2)
    assert not (kept & ~(cv2.resize(near, (640, 192), interpolation=cv2.INTER_NEAREST) > 0)).any()


def test_object_region_on_the_objects_box_is_the_whole_frames() -> None:
    """object_region works on the objects' box only (the 720p composite's cost); it keeps exactly the
    pixels the whole-frame computation keeps (guided filter of the bilinear upsampling, within two net
    pixels, thin objects' bilinear region), at a non-integer scale, for a car whose edges lie a net pixel
    outside its detection, a thin object and objects at the borders."""
    from dimde_infer.imaging import guided_upsample, object_region
    rng = np.random.default_rng(3)
    frame = cv2.GaussianBlur(rng.integers(0, 255, (720, 1280, 3), dtype=np.uint8), (0, 0), 3)
    frame[285:420, 392:528] = 230                 # a bright car a net pixel wider than its detection below
    radius = 2 * round(max(1280 / 320, 720 / 96))
    beyond = thin_kept = 0
    for boxes in ([(40, 55, 100, 130)], [(60, 80, 200, 201)], [(0, 4, 0, 6), (90, 96, 300, 320)]):
        objects = np.zeros((96, 320), bool)
        for r0, r1, c0, c1 in boxes:
            objects[r0:r1, c0:c1] = True
        guided = guided_upsample(objects.astype(np.float32), frame, radius) >= 0.5
        near = cv2.dilate(objects.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=2)
        region = guided & (cv2.resize(near, (1280, 720), interpolation=cv2.INTER_NEAREST) > 0)
        bilinear = cv2.resize(objects.astype(np.float32), (1280, 720), interpolation=cv2.INTER_LINEAR) >= 0.5
        n, comp = cv2.connectedComponents(objects.astype(np.uint8), connectivity=8)
        comp = cv2.resize(comp.astype(np.int32), (1280, 720), interpolation=cv2.INTER_NEAREST)
        lost = np.bincount(comp[bilinear & region], minlength=n) < 0.5 * np.bincount(comp[bilinear], minlength=n)
        lost[0] = False
        expected = region | (bilinear & lost[comp])
        np.testing.assert_array_equal(object_region(objects, frame), expected)
        beyond += int((expected & ~bilinear).sum())
        thin_kept += int(lost[1:].any())
    assert beyond > 500 and thin_kept          # the car's edges reached; the thin object kept by its bilinear region
    assert not object_region(np.zeros((96, 320), bool), frame).any()


def test_infer_uses_the_geometry_its_frame_was_prepared_for(moving_frames: list) -> None:
    """The pipeline prepares frame n + 1 while frame n is on the nets: a folder of mixed-size images under
    --fit aspect must not give frame n the next frame's net size (the flow-only mask now runs in infer)."""
    from dimde_infer.bundle import load_bundle
    eng = DepthEngine(load_bundle(None), EngineConfig(threads=1, iterations=0, fit="aspect"))
    wide = moving_frames[2]
    tall = cv2.resize(wide, (wide.shape[1], 2 * wide.shape[0]))
    alone = eng.run(wide, prev_bgr=moving_frames[1])
    eng.reset()
    p_wide = eng.prepare(wide, prev_bgr=moving_frames[1])
    g_wide = eng.geometry
    eng.prepare(tall, prev_bgr=cv2.resize(moving_frames[1], (tall.shape[1], tall.shape[0])))
    assert eng.geometry != g_wide and p_wide.geometry == g_wide       # the engine has moved on
    r = eng.infer(p_wide)
    assert r.depth.shape == wide.shape[:2] and r.labels.shape == wide.shape[:2]
    np.testing.assert_array_equal(r.labels, alone.labels)
    np.testing.assert_allclose(r.depth, alone.depth, rtol=1e-5)


def test_mask_gap_takes_the_mask_from_two_frames_back(tiny_bundle: Path, moving_frames: list,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """--mask-gap 2: once two frames were seen in order, the road-bounded flow-only mask compares frame t
    with t - 2 (twice the parallax), while the flow passed downstream stays the t - 1 pair's; a jump
    (a previous frame other than the last one seen) starts the chain again; one more history frame."""
    pairs: list = []
    import dimde_infer.engine as engine_mod
    real = engine_mod.estimate_motion

    def spy(prev, cur, *a: Any, **kw: Any) -> Any:
        pairs.append((prev.copy(), cur.copy()))
        return real(prev, cur, *a, **kw)

    monkeypatch.setattr(engine_mod, "estimate_motion", spy)
    gap1, gap2 = _engine(tiny_bundle, iterations=0), _engine(tiny_bundle, iterations=0, mask_gap=2)
    assert gap2.history_frames == gap1.history_frames + 1
    assert _engine(tiny_bundle, mask_gap=2, motion=UNBOUNDED).history_frames == \
        _engine(tiny_bundle, motion=UNBOUNDED).history_frames          # no bound, no gap
    for f in moving_frames[:4]:
        gap1.run(f)
    pairs.clear()
    for f in moving_frames[:4]:
        gap2.run(f)
    g = gap2.geometry
    small = [cv2.resize(f, (g.width, g.height), interpolation=cv2.INTER_LINEAR) for f in moving_frames[:4]]
    # frame 1 has one frame behind it; frames 2 and 3 take t - 2
    assert len(pairs) == 3
    assert [np.array_equal(p, small[k]) for (p, _), k in zip(pairs, (0, 0, 1))] == [True, True, True]
    assert [np.array_equal(c, small[k]) for (_, c), k in zip(pairs, (1, 2, 3))] == [True, True, True]
    # the flow downstream is the t - 1 pair's: the same dynamic-net input channels as with gap 1
    p1 = gap1.prepare(moving_frames[4])
    p2 = gap2.prepare(moving_frames[4])
    assert p2.gap_front is not None and p1.gap_front is None
    np.testing.assert_array_equal(p2.front.flow, p1.front.flow)
    m2 = gap2.infer(p2)
    assert m2.depth.shape == moving_frames[4].shape[:2]
    # a jump: the previous frame given is not the last one seen
    jump = gap2.prepare(moving_frames[2], prev_bgr=moving_frames[0])
    assert jump.gap_front is None
    assert gap2.prepare(moving_frames[3], prev_bgr=moving_frames[2]).gap_front is None   # chain of 2
    assert gap2.prepare(moving_frames[4], prev_bgr=moving_frames[3]).gap_front is not None


def test_object_boxes_follow_the_written_mask_to_its_reach() -> None:
    """frames.jsonl boxes are the written mask's extent: the composite and the nearest-label fill reach 3
    net pixels past the net's box, and the resizes' rounding a source pixel more (a run's box once stopped
    a pixel short of its mask)."""
    from dimde_infer.motion import MotionObject, MotionResult
    from dimde_infer.objects import object_infos
    net = np.zeros((96, 320), np.int32)
    net[40:50, 18:30] = 1
    motion = MotionResult(flow=np.zeros((96, 320, 2), np.float32), residual=np.zeros((96, 320), np.float32),
                          mask=(net > 0).astype(np.uint8), labels=net,
                          objects=[MotionObject(label=1, area=120, bbox=(18, 40, 29, 49))])
    src = np.zeros((540, 960), np.int32)                  # 3 source px per net px across, 5.625 down
    src[222:282, 18 * 3 - 3 * 3 - 1:30 * 3 + 3 * 3 + 1] = 1
    (info,) = object_infos(motion, [], (96, 320), (540, 960), True, src)
    ys, xs = np.nonzero(src == 1)
    assert info.bbox == (int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max()))


class _ExactDepth:
    """Static-net stand-in: the session's outputs with the depth replaced by `depth` (net size, metres)."""

    def __init__(self, session: Any) -> None:
        self.session, self.depth = session, None

    def run(self, names: Any, feeds: dict) -> list[np.ndarray]:
        out = self.session.run(names, feeds)
        if self.depth is not None:
            out[1] = self.depth[None, None].astype(np.float32)
        return out


@pytest.mark.parametrize("gate", [True, False])
def test_depth_gate_switches_to_the_depth_aware_test_where_the_depth_explains_the_flow(
        tiny_bundle: Path, gate: bool) -> None:
    """With the generator's exact depth as the static net's, a flow-only engine masks the frames by the
    depth-aware test (flagged "depth_aware") when the gate is on, never when it is off; with the random
    tiny net's own depth the gate stays shut."""
    from dimde_synth import SynthConfig, generate
    from conftest import TINY_H, TINY_W
    # frames at twice the net size, so the masks see them at 2x (at 64x192 DIS alone is off by 30%)
    seq = generate(SynthConfig(height=2 * TINY_H, width=2 * TINY_W, frames=5, seed=3, scenario="vehicle"))
    flagged = {}
    for exact in (True, False):
        eng = _engine(tiny_bundle, depth_gate=DepthGateConfig(enabled=gate))
        stand_in = _ExactDepth(eng.sessions["static_net"])
        eng.sessions["static_net"] = stand_in
        flags, errors = [], []
        for t in range(1, 5):
            stand_in.depth = cv2.resize(seq.depth[t], (TINY_W, TINY_H), interpolation=cv2.INTER_AREA) if exact else None
            r = eng.run(seq.frames[t], prev_bgr=seq.frames[t - 1] if t == 1 else None, K=seq.K)
            flags.append("depth_aware" in r.flags)
            errors.append(r.depth_flow)
        flagged[exact] = flags
        if gate:                   # the gate's measure is the frame's record (None with the gate off)
            assert all(e is not None for e in errors) and (max(errors) < 0.2 if exact else min(errors) > 0.2)
        else:
            assert errors == [None] * 4
    assert flagged[True] == [gate] * 4 and flagged[False] == [False] * 4


def test_the_screen_holds_its_horizon_through_the_gap_pairs_pose(tiny_bundle: Path, moving_frames: list,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """Masks from frames t and t - 2: the sky test gets that pair's pose, not the t - 1 pair's that the
    motion result carries downstream (persistence, fusion)."""
    import dimde_infer.engine as engine_mod
    seen: list = []
    real = engine_mod.screen_motion

    def spy(motion: Any, depth: np.ndarray, K: np.ndarray, cfg: Any, ego: Any = None) -> Any:
        seen.append((ego, motion.ego))
        return real(motion, depth, K, cfg, ego)

    monkeypatch.setattr(engine_mod, "screen_motion", spy)
    eng = _engine(tiny_bundle, iterations=0, mask_gap=2)
    for frame in moving_frames:
        eng.run(frame)
    gapped = seen[1:]                   # from the third frame on, the gap pair exists
    assert gapped and all(ego is not None and ego is not carried for ego, carried in gapped)


def test_cli_dsa_everywhere_reaches_the_run_record(tiny_bundle: Path, synth_seq: Path, tmp_path: Path) -> None:
    """--dsa-everywhere turns the hole rule off (the paper's composite), recorded in run.json; default on."""
    import json

    from click.testing import CliRunner

    from dimde_cli.infer import main

    base = [str(synth_seq / "frames"), "--bundle", str(tiny_bundle), "--threads", "1", "--iterations", "0",
            "--max-frames", "2", "--quiet"]
    for extra, expected in (([], EngineConfig().dsa_hole_tol), (["--dsa-everywhere"], None)):
        out = tmp_path / f"run{len(extra)}"
        res = CliRunner().invoke(main, base + ["--out", str(out), *extra], catch_exceptions=False)
        assert res.exit_code == 0, res.stderr
        assert json.loads((out / "run.json").read_text())["engine"]["dsa_hole_tol"] == expected
    assert expected is None and EngineConfig().dsa_hole_tol == 0.25


def test_a_hole_rule_that_keeps_every_object_gives_exactly_the_depth_without_the_dynamic_net(
        tiny_bundle: Path, moving_frames: list) -> None:
    """No object is a hole at a huge tolerance: the written depth is the depth without the dynamic net, to
    float rounding (the fusion rescales the pre-composite depth alike: 1e-7 relative); nothing of the
    dynamic depth leaks through the composite, deblock or temporal fusion."""
    cfg = dict(iterations=3, deblock=True, temporal=TemporalConfig())
    kept = _engine(tiny_bundle, dsa_hole_tol=1e9, **cfg)
    off = _engine(tiny_bundle, use_dynamic=False, **cfg)
    for frame in moving_frames:
        a, b = kept.run(frame), off.run(frame)
        np.testing.assert_allclose(a.depth, b.depth, rtol=1e-5)
    assert a.objects and all(o.beta is None for o in a.objects)


@pytest.mark.parametrize("join", [True, False])
def test_gated_frames_join_the_flow_only_gap_pairs_objects(tiny_bundle: Path, join: bool,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """A frame the depth gate hands to the depth-aware test also keeps the flow-only test's objects
    from the gap pair (`DepthGateConfig.join_flow`): joined once per gated frame that has a gap pair,
    never with join_flow off (fails if the engine drops the join)."""
    import dimde_infer.engine as engine_mod
    from dimde_synth import SynthConfig, generate
    from conftest import TINY_H, TINY_W
    calls: list = []
    real = engine_mod.joined_motion

    def spy(base: Any, extra: Any) -> Any:
        calls.append((base.mask.shape, extra.mask.shape))
        out = real(base, extra)
        assert np.all(out.mask >= base.mask) and np.all(out.mask >= extra.mask)
        return out

    monkeypatch.setattr(engine_mod, "joined_motion", spy)
    seq = generate(SynthConfig(height=2 * TINY_H, width=2 * TINY_W, frames=5, seed=3, scenario="vehicle"))
    eng = _engine(tiny_bundle, mask_gap=2, depth_gate=DepthGateConfig(join_flow=join))
    stand_in = _ExactDepth(eng.sessions["static_net"])
    eng.sessions["static_net"] = stand_in
    gated = 0
    for t in range(5):
        stand_in.depth = cv2.resize(seq.depth[t], (TINY_W, TINY_H), interpolation=cv2.INTER_AREA)
        r = eng.run(seq.frames[t], K=seq.K)
        gated += t >= 2 and "depth_aware" in r.flags
    assert gated >= 2
    assert len(calls) == (gated if join else 0)
