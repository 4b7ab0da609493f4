"""Dynamic scale alignment: recovery of a known scale error, fallbacks, bounds, shapes, NaN safety."""
from __future__ import annotations

import numpy as np
import pytest

from dimde_infer.dsa import (DSAConfig, ObjectScale, align_objects, keep_unless_hole, border_band, contact_log_ratios, fit_beta,
                             support_ring)
from dimde_infer.motion import resize_labels

H, W = 96, 320
# DSA's ground-contact samples lie 2-4 rows below an object's lowest row; for the box 31 rows below
# the horizon in these scenes that ground is ~9 % nearer than the contact point (see contact_log_ratios)
CONTACT_TOL = 0.12
FOCAL, CY, CAM_HEIGHT = 230.0, 30.0, 1.5


def ground_scene(box: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray, float]:
    """Static depth of a ground plane (metres) with a hole of wrong depth where an upright box stands.

    box = (x0, y0, x1, y1) inclusive pixels; returns (static depth float32 [H, W], labels int32 [H, W],
    true box depth = ground depth at the box's bottom row).
    """
    ys = np.arange(H, dtype=np.float32)[:, None] + 0.5
    ground = np.where(ys > CY + 2, FOCAL * CAM_HEIGHT / np.maximum(ys - CY, 1e-3), 80.0)
    static = np.broadcast_to(np.minimum(ground, 80.0), (H, W)).astype(np.float32).copy()
    labels = np.zeros((H, W), np.int32)
    x0, y0, x1, y1 = box
    labels[y0:y1 + 1, x0:x1 + 1] = 1
    z_true = float(FOCAL * CAM_HEIGHT / (y1 + 0.5 - CY))
    static[labels == 1] = 70.0            # the static net's "hole": a moving object predicted far away
    return static, labels, z_true


@pytest.mark.parametrize("factor", [2.5, 0.4])
def test_known_scale_error_is_removed(factor: float) -> None:
    static, labels, z_true = ground_scene((140, 40, 179, 61))
    rng = np.random.default_rng(0)
    dyn = (z_true * factor * (1 + 0.01 * rng.standard_normal((H, W)))).astype(np.float32)
    out, scales = align_objects(static, dyn, labels, DSAConfig())
    assert len(scales) == 1 and scales[0].fallback is None and scales[0].label == 1
    assert scales[0].beta == pytest.approx(1.0 / factor, rel=CONTACT_TOL) and scales[0].cue == "contact"
    assert scales[0].beta < 1.0 / factor          # the ground below is nearer: never the other way
    obj_depth = float(np.median(out[labels == 1]))
    assert obj_depth == pytest.approx(z_true, rel=CONTACT_TOL)
    # close to the static depth around it: the ground beside its contact row
    assert obj_depth == pytest.approx(float(np.median(static[61, 125:140])), rel=CONTACT_TOL)
    # outside the object nothing changes
    np.testing.assert_array_equal(out[labels == 0], static[labels == 0])
    assert out.dtype == np.float32 and np.isfinite(out).all()


def test_bottom_weighting_beats_background_above() -> None:
    """The ring above the object sees a far wall; the ground contact must still win."""
    static, labels, z_true = ground_scene((140, 40, 179, 61))
    static[:40, :] = 60.0                 # far wall right above the object
    dyn = np.full((H, W), 3.0 * z_true, np.float32)
    ring_only = 10 ** 6                   # no contact fit: this tests the ring's weighting
    _, uniform = align_objects(static, dyn, labels, DSAConfig(bottom_weighting=1.0, max_support_spread=9,
                                                              min_contact=ring_only))
    _, weighted = align_objects(static, dyn, labels, DSAConfig(min_contact=ring_only))
    assert weighted[0].cue == "ring"
    err_w = abs(weighted[0].beta * 3.0 - 1.0)
    err_u = abs(uniform[0].beta * 3.0 - 1.0)
    assert err_w < 0.05 and err_w < err_u


def test_tiny_support_falls_back_to_static() -> None:
    static, labels, _ = ground_scene((140, 40, 179, 61))
    dyn = np.full((H, W), 5.0, np.float32)
    others = np.zeros((H, W), np.int32)
    others[30:75, 125:195] = 2            # a second object surrounds the first: almost no static ring
    others[labels == 1] = 1
    others[62, 150:152] = 0               # two static pixels left next to object 1
    out, scales = align_objects(static, dyn, others, DSAConfig())
    s1 = next(s for s in scales if s.label == 1)
    assert s1.beta is None and s1.fallback is not None and "support" in s1.fallback
    assert s1.support < DSAConfig().min_support
    np.testing.assert_array_equal(out[others == 1], static[others == 1])


def test_inconsistent_support_falls_back() -> None:
    static, labels, _ = ground_scene((140, 40, 179, 61))
    rng = np.random.default_rng(1)
    static = np.exp(rng.uniform(np.log(2), np.log(60), (H, W))).astype(np.float32)
    static[labels == 1] = 70.0
    dyn = np.full((H, W), 5.0, np.float32)
    out, scales = align_objects(static, dyn, labels, DSAConfig())
    assert scales[0].beta is None and "inconsistent" in scales[0].fallback
    assert scales[0].spread > DSAConfig().max_support_spread
    np.testing.assert_array_equal(out, static)


@pytest.mark.parametrize("factor,bound", [(20.0, 0.2), (0.05, 5.0)])
def test_beta_is_bounded(factor: float, bound: float) -> None:
    static, labels, z_true = ground_scene((140, 40, 179, 61))
    dyn = np.full((H, W), z_true * factor, np.float32)
    cfg = DSAConfig()
    fit = fit_beta(static, dyn, labels == 1, np.zeros((H, W), bool), cfg)
    assert fit.beta == pytest.approx(bound) and fit.clamped        # training's L_scale uses the bound
    out, scales = align_objects(static, dyn, labels, cfg)
    # at run time a scale that hits the bound is no alignment: the object keeps the static depth
    assert scales[0].beta is None and scales[0].clamped and "outside" in scales[0].fallback
    np.testing.assert_array_equal(out, static)


def test_nan_and_invalid_depth_never_leak() -> None:
    static, labels, z_true = ground_scene((140, 40, 179, 61))
    dyn = np.full((H, W), 2.0 * z_true, np.float32)
    dyn[45:50, 150:160] = np.nan          # inside the object
    dyn[40, 140:150] = np.inf             # on its border band
    dyn[61, 160:170] = 0.0
    static[62:64, 100:200] = np.nan       # part of the ring
    out, scales = align_objects(static, dyn, labels, DSAConfig())
    assert scales[0].beta == pytest.approx(0.5, rel=CONTACT_TOL)
    inside = labels == 1
    assert np.isfinite(out[inside]).all()
    # where the dynamic depth is invalid the static depth is kept
    np.testing.assert_array_equal(out[45:50, 150:160], static[45:50, 150:160])
    # static NaNs outside objects are passed through untouched, none are created
    assert np.isnan(out).sum() == np.isnan(static).sum()


def test_all_invalid_dynamic_depth_falls_back() -> None:
    static, labels, _ = ground_scene((140, 40, 179, 61))
    dyn = np.full((H, W), np.nan, np.float32)
    out, scales = align_objects(static, dyn, labels, DSAConfig())
    assert scales[0].beta is None and scales[0].fallback
    np.testing.assert_array_equal(out, static)


def test_two_objects_get_their_own_scale() -> None:
    static, labels, z1 = ground_scene((40, 40, 79, 61))
    _, lab2, z2 = ground_scene((220, 50, 259, 75))
    labels[lab2 == 1] = 2
    static[lab2 == 1] = 70.0
    dyn = np.where(labels == 1, 2.5 * z1, 0.4 * z2).astype(np.float32)
    out, scales = align_objects(static, dyn, labels, DSAConfig())
    by = {s.label: s for s in scales}
    assert by[1].beta == pytest.approx(0.4, rel=CONTACT_TOL) and by[2].beta == pytest.approx(2.5, rel=CONTACT_TOL)
    assert np.median(out[labels == 1]) == pytest.approx(z1, rel=CONTACT_TOL)
    assert np.median(out[labels == 2]) == pytest.approx(z2, rel=CONTACT_TOL)


def test_low_resolution_with_scaled_config() -> None:
    """At 1/8 of the size (the IEBins grid) the scaled config still recovers the scale; NCHW shapes pass."""
    h, w = 24, 80
    static = np.full((1, 1, h, w), 12.0, np.float32)   # a fronto-parallel wall with the object on it
    labels = np.zeros((h, w), np.int32)
    labels[8:14, 30:40] = 1
    static[0, 0][labels == 1] = 40.0
    dyn = np.full((1, 1, h, w), 30.0, np.float32)
    cfg = DSAConfig().scaled(1 / 8)
    assert cfg.ring_px >= 1 and cfg.band_px >= 1 and cfg.min_support <= DSAConfig().min_support
    out, scales = align_objects(static, dyn, labels, cfg)
    assert out.shape == (1, 1, h, w)
    assert scales[0].beta == pytest.approx(0.4, rel=1e-3)
    np.testing.assert_allclose(out[0, 0][labels == 1], 12.0, rtol=1e-3)
    # the minimum support scales with the area: 40 px at 1/8 is more than this 1 px ring holds
    strict = DSAConfig(min_support=64 * 40).scaled(1 / 8)
    assert strict.min_support == 40
    _, few = align_objects(static, dyn, labels, strict)
    assert few[0].beta is None and 0 < few[0].support < 40


def test_fit_beta_direct_and_helpers() -> None:
    static, labels, z_true = ground_scene((140, 40, 179, 61))
    obj = labels == 1
    s = fit_beta(static, np.full((H, W), z_true / 2, np.float32), obj, np.zeros_like(obj), DSAConfig(), label=7)
    assert isinstance(s, ObjectScale) and s.label == 7 and s.beta == pytest.approx(2.0, rel=CONTACT_TOL)
    band = border_band(obj, DSAConfig(band_px=2))
    assert band.sum() == 40 * 22 - 36 * 18    # a 40 x 22 box minus its core shrunk by 2 px a side
    assert not (band & ~obj).any()
    ring = support_ring(obj, np.zeros_like(obj), DSAConfig(ring_px=3, gap_px=1))
    assert not (ring & obj).any() and ring.sum() > 0
    small = resize_labels(labels, H // 8, W // 8)
    assert small.shape == (H // 8, W // 8) and small.dtype == np.int32 and set(np.unique(small)) == {0, 1}


def test_no_objects_returns_static_copy() -> None:
    static = np.random.default_rng(2).uniform(1, 50, (H, W)).astype(np.float32)
    out, scales = align_objects(static, static * 3, np.zeros((H, W), np.int32), DSAConfig())
    assert scales == [] and out is not static
    np.testing.assert_array_equal(out, static)


def test_shape_mismatch_is_rejected() -> None:
    with pytest.raises(ValueError):
        align_objects(np.ones((10, 10), np.float32), np.ones((10, 12), np.float32),
                      np.zeros((10, 10), np.int32), DSAConfig())


def test_ground_contact_beats_a_far_background_and_ring_is_the_fallback() -> None:
    """Ground below the object decides beta even when most of the ring sees a far wall; an object on
    the image's bottom edge has no ground below it, so the ring decides."""
    static, labels, z_true = ground_scene((140, 40, 179, 61))
    static[:58, :] = 60.0                 # far wall above and beside all but the object's lowest rows
    dyn = np.full((H, W), 3.0 * z_true, np.float32)
    _, scales = align_objects(static, dyn, labels, DSAConfig())
    assert scales[0].cue == "contact" and scales[0].beta * 3.0 == pytest.approx(1.0, rel=CONTACT_TOL)
    r = contact_log_ratios(static, dyn, labels == 1, np.zeros((H, W), bool), DSAConfig())
    assert r.size == 40 * DSAConfig().contact_px  # one pair per object column and row below
    static2, labels2, z2 = ground_scene((140, 70, 179, H - 1))
    _, s2 = align_objects(static2, np.full((H, W), 2.0 * z2, np.float32), labels2, DSAConfig())
    assert s2[0].cue == "ring" and s2[0].beta is not None


def test_the_aligned_depth_goes_only_where_the_static_depth_dug_a_hole() -> None:
    """Two objects, both aligned to 10 m: the static depth shows one at 10.5 m (where it stands: kept) and
    the other at 25 m (a hole behind it: the aligned depth goes in); tol None would paste both."""
    static = np.full((40, 80), 30.0, np.float32)
    labels = np.zeros((40, 80), np.int32)
    labels[10:20, 10:30], labels[10:20, 50:70] = 1, 2
    static[labels == 1], static[labels == 2] = 10.5, 25.0
    aligned = static.copy()
    aligned[labels > 0] = 10.0
    scales = [ObjectScale(label=1, beta=1.0, support=50, fallback=None),
              ObjectScale(label=2, beta=1.0, support=50, fallback=None)]
    out, kept = keep_unless_hole(static, aligned, labels, scales, tol=0.25)
    assert np.all(out[labels == 1] == 10.5) and np.all(out[labels == 2] == 10.0)
    assert np.array_equal(out[labels == 0], static[labels == 0])
    assert kept[0].beta is None and "no hole" in kept[0].fallback and kept[1].beta == 1.0
    # an object that already fell back keeps its record
    fell = [ObjectScale(label=1, beta=None, support=3, fallback="too little support"), scales[1]]
    assert keep_unless_hole(static, aligned, labels, fell, tol=0.25)[1][0].fallback == "too little support"


def test_the_engine_pastes_the_dynamic_depth_only_on_holes_by_default() -> None:
    """The engine's composite runs the hole rule by default (dsa_hole_tol) and the paper's rule with None.
    The dynamic depth, aligned to the static ring at 20 m, puts the object at 20 m."""
    from dataclasses import replace as dc_replace
    from dimde_infer.engine import DepthEngine, EngineConfig
    labels = np.zeros((32, 64), np.int32)
    labels[8:24, 16:48] = 1
    dyn = np.full((32, 64), 20.0, np.float32)
    dyn[labels == 1] = 14.0
    eng = DepthEngine(None)
    assert eng.cfg.dsa_hole_tol is not None
    stands = np.full((32, 64), 20.0, np.float32)
    stands[labels == 1] = 21.0                     # the static net sees the object about where it stands
    out, scales = eng._composite(stands, dyn, labels)
    assert np.array_equal(out, stands) and scales[0].beta is None and "no hole" in scales[0].fallback
    hole = stands.copy()
    hole[labels == 1] = 40.0                       # the static net's hole behind it
    out, scales = eng._composite(hole, dyn, labels)
    assert scales[0].beta is not None and np.allclose(out[labels == 1], 20.0, rtol=0.02)
    paper = DepthEngine(None, dc_replace(EngineConfig(), dsa_hole_tol=None))
    out, _ = paper._composite(stands, dyn, labels)
    assert np.allclose(out[labels == 1], 20.0, rtol=0.02)   # the paper's rule pastes it anyway


def test_the_hole_rule_keeps_the_aligned_depth_where_the_static_is_invalid_and_checks_its_tolerance() -> None:
    from dimde_infer.dsa import check_hole_tol
    from dimde_infer.errors import DimdeError
    static = np.full((20, 40), 30.0, np.float32)
    labels = np.zeros((20, 40), np.int32)
    labels[5:15, 5:15], labels[5:15, 25:35] = 1, 2
    static[labels == 1] = np.nan                    # no valid static pixel: nothing to judge, aligned stays
    static[labels == 2] = 10.0
    static[5, 25] = 0.0                             # one invalid pixel in an object that is no hole
    aligned = static.copy()
    aligned[labels > 0] = 10.5
    scales = [ObjectScale(label=k, beta=1.0, support=50, fallback=None) for k in (1, 2)]
    out, kept = keep_unless_hole(static, aligned, labels, scales, tol=0.25)
    assert np.all(out[labels == 1] == 10.5) and kept[0].beta == 1.0
    assert kept[1].beta is None and out[6, 26] == 10.0 and out[5, 25] == 10.5 and np.all(np.isfinite(out))
    for bad, between in ((float("nan"), False), (-0.1, False), (float("inf"), False), (0.25, True)):
        with pytest.raises(DimdeError):
            check_hole_tol(bad, between)
    check_hole_tol(None, True)
    check_hole_tol(0.0, False)


def test_the_road_horizon_moves_the_contact_samples_to_the_foot() -> None:
    """An object standing on the plane has the depth of the ground at its foot, the lower edge of its
    lowest pixel; the ground rows DSA samples below it are nearer. With the plane's horizon the samples
    are moved back to the foot (beta within 2%); without it beta comes out low (the object too near)."""
    box = (140, 40, 179, 61)
    static, labels, _ = ground_scene(box)
    z_foot = float(FOCAL * CAM_HEIGHT / (box[3] + 1.0 - CY))          # the ground at the box's lower edge
    dyn = np.full((H, W), 2.0 * z_foot, np.float32)
    horizon = np.full(W, CY - 0.5)        # ground_scene's depth is 1 / (row - (CY - 0.5)), rows at pixel centres
    cfg = DSAConfig()
    with_h = fit_beta(static, dyn, labels == 1, np.zeros((H, W), bool), cfg, horizon=horizon)
    without = fit_beta(static, dyn, labels == 1, np.zeros((H, W), bool), cfg)
    assert with_h.cue == "contact" and with_h.beta * 2.0 == pytest.approx(1.0, abs=1e-3)
    assert without.beta * 2.0 < 0.95
    out, scales = align_objects(static, dyn, labels, cfg, horizon)
    assert scales[0].beta == pytest.approx(with_h.beta) and np.allclose(out[labels == 1], z_foot, rtol=0.02)
    # an object whose lowest pixel is not a row below the horizon does not stand on this plane: no pairs
    r = contact_log_ratios(static, dyn, labels == 1, np.zeros((H, W), bool), cfg, np.full(W, box[3] - 0.5))
    assert r.size == 0


def test_the_engine_gives_dsa_the_road_planes_horizon() -> None:
    """The engine fits the road plane in the depth without the objects when the screening found none, and
    gives DSA its horizon row per column; `dsa.foot_horizon` off gives none."""
    from dataclasses import replace as dc_replace
    from dimde_infer.engine import DepthEngine, EngineConfig
    static, labels, _ = ground_scene((140, 40, 179, 61))
    K = np.array([[FOCAL, 0.0, W / 2 - 0.5], [0.0, FOCAL, CY - 0.5], [0.0, 0.0, 1.0]])
    eng = DepthEngine(None, dc_replace(EngineConfig(), dsa=DSAConfig(foot_horizon=True)))
    horizon = eng._foot_horizon(static, labels, K, None)
    assert horizon is not None and horizon.shape == (W,)
    np.testing.assert_allclose(horizon, CY - 0.5, atol=0.5)
    off = DepthEngine(None, dc_replace(EngineConfig(), dsa=dc_replace(DSAConfig(), foot_horizon=False)))
    assert off._foot_horizon(static, labels, K, None) is None
