"""Losses: SSIM, photometric error, minimum reprojection + auto-masking, smoothness, L_scale, total."""
from __future__ import annotations

import math
from dataclasses import replace

import pytest

torch = pytest.importorskip("torch")

from dimde_infer.dsa import DSAConfig  # noqa: E402
from dimde_models.layers import pose_to_matrix  # noqa: E402
from dimde_models.losses import (LossConfig, Views, box3, identity_errors, luma, min_reprojection,  # noqa: E402
                                 object_scales,
                                 photometric_error, reprojection_errors, scale_alignment_loss, smoothness,
                                 ssim, ssim_target, static_photometric, total_loss)

pytestmark = pytest.mark.torch


def _texture(h: int, w: int, seed: int = 0) -> torch.Tensor:
    """Smooth-ish random RGB texture [1, 3, h, w] in [0, 1]."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, 3, h // 2, w // 2, generator=g)
    return torch.nn.functional.interpolate(coarse, size=(h, w), mode="bilinear", align_corners=False)


def _shift_views(patch: tuple[slice, slice] | None = None) -> tuple[Views, torch.Tensor]:
    """Target and one source seen 2 px to the right (camera translation), with an optional patch that
    does not change between the frames (moves with the camera); returns views and the true depth."""
    h, w = 24, 48
    k = torch.tensor([[[100.0, 0.0, 24.0], [0.0, 100.0, 12.0], [0.0, 0.0, 1.0]]])
    tgt = _texture(h, w)
    src = torch.zeros_like(tgt)
    src[..., 2:] = tgt[..., :-2]
    if patch is not None:
        src[..., patch[0], patch[1]] = tgt[..., patch[0], patch[1]]
    pose = pose_to_matrix(torch.zeros(1, 3), torch.tensor([[0.2, 0.0, 0.0]]))  # 100 * 0.2 / 10 = 2 px
    views = Views(target=tgt, sources=[src], poses=[pose], k=k, k_inv=torch.inverse(k),
                  mask=torch.zeros(1, 1, h, w), labels=torch.zeros(1, h, w, dtype=torch.long))
    return views, torch.full((1, 1, h, w), 10.0)


def test_ssim_of_identical_images_is_one_and_photometric_error_zero():
    x = torch.rand(2, 3, 16, 20)
    assert torch.allclose(ssim(x, x), torch.ones_like(x), atol=1e-5)
    assert float(photometric_error(x, x).abs().max()) < 1e-6
    y = (x + 0.2 * torch.rand_like(x)).clamp(0, 1)
    pe = photometric_error(y, x)
    assert pe.shape == (2, 1, 16, 20) and float(pe.mean()) > 0.01


def test_box3_is_a_3x3_average_pool():
    x = torch.rand(2, 5, 9, 11)
    assert torch.allclose(box3(x), torch.nn.functional.avg_pool2d(x, 3, 1), atol=1e-6)


def _ssim_reference(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """SSIM written out from its definition: 3x3 means by avg_pool2d over the reflection-padded images."""
    pad = lambda t: torch.nn.functional.pad(t, (1, 1, 1, 1), mode="reflect")  # noqa: E731
    mean = lambda t: torch.nn.functional.avg_pool2d(pad(t), 3, 1)  # noqa: E731
    mx, my = mean(x), mean(y)
    vx, vy, cxy = mean(x * x) - mx ** 2, mean(y * y) - my ** 2, mean(x * y) - mx * my
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    return (2 * mx * my + c1) * (2 * cxy + c2) / ((mx ** 2 + my ** 2 + c1) * (vx + vy + c2))


def test_ssim_against_a_precomputed_target_matches_the_definition_with_its_gradient():
    x = torch.rand(2, 3, 10, 14, dtype=torch.float64, requires_grad=True)  # float64: SSIM's ratio is
    y = torch.rand(2, 3, 10, 14, dtype=torch.float64)                      # sensitive to rounding
    want = _ssim_reference(x, y)
    (g_want,) = torch.autograd.grad(want.sum(), x)
    for target in (y, ssim_target(y)):
        got = ssim(x, target)
        (g_got,) = torch.autograd.grad(got.sum(), x)
        assert torch.allclose(got, want, atol=1e-10) and torch.allclose(g_got, g_want, atol=1e-8)
    assert torch.allclose(photometric_error(x, ssim_target(y)), photometric_error(x, y), atol=1e-12)


def test_grey_ssim_is_the_ssim_of_the_lumas_and_keeps_the_colour_l1():
    x = torch.rand(2, 3, 10, 14, dtype=torch.float64, requires_grad=True)
    y = torch.rand(2, 3, 10, 14, dtype=torch.float64)
    gx, gy = luma(x), luma(y)
    assert torch.allclose(gx[:, 0], 0.299 * x[:, 0] + 0.587 * x[:, 1] + 0.114 * x[:, 2])
    want = _ssim_reference(gx, gy)
    (g_want,) = torch.autograd.grad(want.sum(), x)
    got = ssim(x, ssim_target(y, grey=True))
    (g_got,) = torch.autograd.grad(got.sum(), x)
    assert got.shape == (2, 1, 10, 14)
    assert torch.allclose(got, want, atol=1e-10) and torch.allclose(g_got, g_want, atol=1e-8)
    l1 = (x - y).abs().mean(1, keepdim=True)                      # the L1 term stays in colour
    dssim = ((1 - want) / 2).clamp(0, 1)
    assert torch.allclose(photometric_error(x, ssim_target(y, grey=True)), 0.85 * dssim + 0.15 * l1, atol=1e-12)


def test_total_loss_scores_ssim_on_the_channels_its_config_asks_for():
    views, depth = _shift_views()
    losses = {}
    for grey in (False, True):
        for cached in (None, ssim_target(views.target, not grey)):      # a cache of the other kind is redone
            torch.manual_seed(0)
            v = Views(**{**views.__dict__, "target_ssim": cached})
            losses[grey, cached is None] = float(total_loss(v, [2 * depth], [0.5 / depth], None, None, [],
                                                            LossConfig(ssim_grey=grey))["photo"])
    assert losses[False, True] == pytest.approx(losses[False, False], abs=1e-7)
    assert losses[True, True] == pytest.approx(losses[True, False], abs=1e-7)
    assert abs(losses[True, True] - losses[False, True]) > 1e-4      # the two losses do differ


def test_total_loss_recomputes_a_stale_target_cache():
    """A Views copied with a new target (dataclasses.replace keeps target_ssim) must not score against
    the old target's moments: total_loss and Views.reference notice the cache is another image's."""
    from dataclasses import replace

    views, depth = _shift_views()
    torch.manual_seed(0)                        # the auto-mask's tie-breaking noise
    fresh = total_loss(views, [depth], [1.0 / depth], None, None, [], LossConfig())["photo"]
    stale = replace(views, target_ssim=ssim_target(torch.rand_like(views.target)))
    assert stale.reference() is stale.target
    torch.manual_seed(0)
    again = total_loss(stale, [depth], [1.0 / depth], None, None, [], LossConfig())["photo"]
    assert float(again) == pytest.approx(float(fresh), abs=1e-7)


def test_photometric_error_mixes_ssim_and_l1_with_alpha():
    x = torch.rand(1, 3, 12, 12)
    y = torch.rand(1, 3, 12, 12)
    l1 = (x - y).abs().mean(1, keepdim=True)
    dssim = ((1 - ssim(x, y)) / 2).clamp(0, 1).mean(1, keepdim=True)
    assert torch.allclose(photometric_error(x, y, 0.85), 0.85 * dssim + 0.15 * l1, atol=1e-6)
    assert torch.allclose(photometric_error(x, y, 0.0), l1, atol=1e-6)


def test_min_reprojection_takes_the_best_source_and_skips_invalid_ones():
    errors = torch.tensor([[[[0.5]], [[0.2]]]])
    valid = torch.tensor([[[[1.0]], [[1.0]]]])
    best, keep, usable = min_reprojection(errors, valid, None)
    assert float(best) == pytest.approx(0.2) and float(keep) == 1.0
    best, _, usable = min_reprojection(errors, torch.tensor([[[[1.0]], [[0.0]]]]), None)
    assert float(best) == pytest.approx(0.5) and float(usable) == 1.0
    _, _, usable = min_reprojection(errors, torch.zeros_like(valid), None)
    assert float(usable) == 0.0


def test_correct_depth_and_pose_give_low_loss_and_wrong_depth_higher():
    views, depth = _shift_views()
    errs, valid = reprojection_errors(views, depth, 0.85)
    inner = (slice(None), slice(None), slice(2, -2), slice(4, -4))
    assert float(errs[inner].mean()) < 1e-3
    wrong, _ = reprojection_errors(views, depth * 0.5, 0.85)
    assert float(wrong[inner].mean()) > 10 * float(errs[inner].mean())


def test_automask_keeps_out_a_pixel_that_does_not_change():
    patch = (slice(8, 16), slice(20, 30))
    views, depth = _shift_views(patch)
    loss, keep = static_photometric(views, depth, LossConfig(), identity_errors(views, 0.85))
    core = keep[0, 0, 10:14, 22:28]
    outside = keep[0, 0, 2:-2, 4:16]
    assert float(core.max()) == 0.0            # unchanged pixels: identity wins, auto-mask drops them
    assert float(outside.mean()) > 0.95        # moving texture explained by the warp: kept
    no_mask, _ = static_photometric(views, depth, LossConfig(automask=False), None)
    assert float(loss) < float(no_mask)        # the unchanged patch no longer contributes its warp error


def test_static_loss_excludes_dynamic_pixels():
    views, depth = _shift_views()
    depth_bad = depth.clone()
    depth_bad[..., 8:16, 20:30] = 2.0          # wrong depth inside a region
    base, _ = static_photometric(views, depth_bad, LossConfig(automask=False), None)
    views.mask[..., 6:18, 18:32] = 1.0         # ...which is marked dynamic
    masked, _ = static_photometric(views, depth_bad, LossConfig(automask=False), None)
    assert float(masked) < 0.3 * float(base)


def test_smoothness_is_zero_for_constant_disparity_and_edge_aware():
    img = torch.zeros(1, 3, 16, 16)
    assert float(smoothness(torch.full((1, 1, 16, 16), 0.3), img)) == pytest.approx(0.0, abs=1e-7)
    step = torch.full((1, 1, 16, 16), 0.2)
    step[..., 8:] = 0.6
    flat_cost = float(smoothness(step, img))
    edge_img = img.clone()
    edge_img[..., 8:] = 1.0                    # an image edge where the disparity steps
    assert flat_cost > 0 and float(smoothness(step, edge_img)) < 0.5 * flat_cost
    # mean normalisation: scaling the disparity does not change the cost
    assert float(smoothness(step * 3, img)) == pytest.approx(flat_cost, rel=1e-5)
    # restricted to a mask that does not cover the step: zero
    mask = torch.zeros(1, 1, 16, 16)
    mask[..., :6] = 1.0
    assert float(smoothness(step, img, mask)) == pytest.approx(0.0, abs=1e-7)


def _object_scene(core_factor: float, scale: float = 1.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Static depth 10 m everywhere, one object; dynamic depth scale * 10 m on the object's border and
    scale * 10 * core_factor m in its core."""
    h, w = 48, 64
    labels = torch.zeros(1, h, w, dtype=torch.long)
    labels[0, 16:36, 20:44] = 1
    d_static = torch.full((1, 1, h, w), 10.0)
    d_dyn = torch.full((1, 1, h, w), 10.0 * scale)
    d_dyn[..., 22:30, 26:38] = 10.0 * scale * core_factor
    return d_static, d_dyn.requires_grad_(True), labels


def test_scale_loss_zero_when_dynamic_depth_matches_ring_and_grows_with_mismatch():
    cfg = DSAConfig().scaled(0.1)
    d_static, d_dyn, labels = _object_scene(1.0)
    assert scale_alignment_loss(d_static, d_dyn, labels, cfg).item() == pytest.approx(0.0, abs=1e-6)
    # a uniform scale error is absorbed by beta_o (closed form): still zero
    d_static, d_dyn, labels = _object_scene(1.0, scale=2.5)
    assert scale_alignment_loss(d_static, d_dyn, labels, cfg).item() == pytest.approx(0.0, abs=1e-5)
    losses = []
    for factor in (1.2, 1.5, 2.0):
        d_static, d_dyn, labels = _object_scene(factor)
        loss = scale_alignment_loss(d_static, d_dyn, labels, cfg)
        loss.backward()
        assert d_dyn.grad is not None and float(d_dyn.grad[..., 22:30, 26:38].abs().sum()) > 0
        assert float(d_dyn.grad[..., :10, :].abs().sum()) == 0.0  # no gradient off the object
        losses.append(loss.item())
    assert 0 < losses[0] < losses[1] < losses[2]
    # a scale beyond beta's bounds cannot be absorbed: |0.2 * 100 - 10| / 10 = 1
    d_static, d_dyn, labels = _object_scene(1.0, scale=10.0)
    assert scale_alignment_loss(d_static, d_dyn, labels, cfg).item() == pytest.approx(1.0, rel=1e-4)


def test_the_shape_keeping_scale_loss_pulls_the_dynamic_scale_to_the_scenes_and_keeps_the_shape():
    """keep_shape: the value is |log beta| (0 when the dynamic depth has the static scene's scale, whatever
    the object's shape), the gradient in log depth is the same on every pixel of the object (a pull on its
    scale only), and a step along it lowers the loss refitted afterwards (beta is refitted from D_dyn every
    step, so a pull on beta D_dyn would move nothing); the paper's per-pixel loss pulls the core and the
    border apart (it flattens the object)."""
    cfg = DSAConfig().scaled(0.1)
    d_static, d_dyn, labels = _object_scene(1.5)
    assert scale_alignment_loss(d_static, d_dyn, labels, cfg, keep_shape=True).item() == pytest.approx(0.0, abs=1e-5)
    for keep in (True, False):
        d_static, d_dyn, labels = _object_scene(1.5, scale=2.5)
        loss = scale_alignment_loss(d_static, d_dyn, labels, cfg, keep_shape=keep)
        loss.backward()
        obj = labels[0] == 1
        g_log = (d_dyn.grad * d_dyn.detach())[0, 0][obj]      # dL / d log D on the object's pixels
        assert float(d_dyn.grad[0, 0][~obj].abs().sum()) == 0.0 and float(g_log.abs().max()) > 0
        spread = float(g_log.max() - g_log.min()) / float(g_log.abs().max())
        if keep:
            assert spread < 1e-5 and loss.item() == pytest.approx(math.log(2.5), rel=1e-3)
            unit = d_dyn.grad * d_dyn.detach() / g_log.abs().max()             # 1 on the object, 0 off it
            stepped = (d_dyn.detach() * torch.exp(-0.5 * unit)).requires_grad_(True)   # 0.5 down the pull
            after = scale_alignment_loss(d_static, stepped, labels, cfg, keep_shape=True).item()
            assert after < loss.item() - 0.4
            core = stepped.detach()[0, 0, 22:30, 26:38] / stepped.detach()[0, 0, 16, 20]
            assert torch.allclose(core, torch.tensor(1.5), rtol=1e-4)         # the shape is kept
        else:
            assert spread > 0.5
    assert LossConfig().scale_keeps_shape is True


def test_training_fits_beta_with_the_road_horizon_as_the_runtime_does():
    """With K (and the screening's ground settings) the training's closed-form beta moves the contact samples
    to the object's foot along the road plane fitted in the static depth, as the runtime's DSA does: the
    same beta as align_objects given road_horizon, and the object's foot at the ground's depth there;
    without K the samples are used as they are and beta comes out low (the object too near)."""
    import numpy as np
    from dimde_infer.dsa import align_objects
    from dimde_infer.motion.screen import road_horizon
    h, w, f, cy, cam = 96, 320, 230.0, 30.0, 1.5
    rows = np.arange(h, dtype=np.float64)[:, None] - cy       # the horizon at row cy (pixel centres)
    static = np.broadcast_to(np.where(rows > 2, f * cam / np.maximum(rows, 1e-3), 80.0).clip(max=80.0),
                             (h, w)).astype(np.float32).copy()
    lab = np.zeros((h, w), np.int64)
    lab[40:62, 140:180] = 1
    z_foot = f * cam / (61.5 - cy)                             # the ground at the box's lower edge
    dyn = np.full((h, w), 2.0 * z_foot, np.float32)
    static[lab == 1] = 70.0
    K = np.array([[f, 0.0, w / 2], [0.0, f, cy], [0.0, 0.0, 1.0]])
    cfg, ground = replace(LossConfig().scale_align, foot_horizon=True), LossConfig().scale_ground
    t = [torch.from_numpy(a) for a in (static, dyn, lab)]
    (_, beta, _), = object_scales(*t, cfg, torch.from_numpy(K), ground)
    (_, plain, _), = object_scales(*t, cfg)
    assert beta * 2.0 == pytest.approx(1.0, abs=1e-3) and plain * 2.0 < 0.95
    _, scales = align_objects(static, dyn, lab, cfg, road_horizon(static, K, lab > 0, ground))
    assert scales[0].beta == pytest.approx(beta, rel=1e-9)
    off = replace(cfg, foot_horizon=False)
    assert object_scales(*t, off, torch.from_numpy(K), ground)[0][1] == pytest.approx(plain, rel=1e-9)


def test_object_scales_on_crops_equal_the_full_frame_fit():
    """object_scales fits each object on its box plus the fit's margin: the same betas and ring depths as
    fit_beta and ring_depth on the whole frame (objects near each other, at the border, in noise)."""
    import numpy as np
    from dimde_infer.dsa import fit_beta
    from dimde_models.losses import object_scales, ring_depth
    rng = np.random.default_rng(3)
    h, w = 96, 160
    cfg = DSAConfig().scaled(w / 640)
    ds = (10.0 + rng.normal(0, 1.5, (h, w))).astype(np.float32)
    dd = (4.0 + rng.normal(0, 0.8, (h, w))).astype(np.float32)
    lab = np.zeros((h, w), np.int64)
    lab[40:70, 10:40] = 1          # beside object 2 (each is the other's "others")
    lab[45:75, 43:60] = 2
    lab[80:96, 100:150] = 3        # on the bottom edge: no ground below
    lab[5:20, 150:160] = 4         # on the right edge
    got = object_scales(torch.from_numpy(ds), torch.from_numpy(dd), torch.from_numpy(lab), cfg)
    want = []
    for k in (1, 2, 3, 4):
        obj, others = lab == k, (lab > 0) & (lab != k)
        fit = fit_beta(ds, dd, obj, others, cfg, label=k)
        if fit.beta is not None:
            want.append((k, fit.beta, ring_depth(ds, obj, others, cfg)))
    assert len(want) >= 3
    assert [g[0] for g in got] == [k for k, _, _ in want]
    for (_, b1, r1), (_, b2, r2) in zip(got, want):
        assert b1 == pytest.approx(b2, rel=1e-9) and r1 == pytest.approx(r2, rel=1e-9)


def test_scale_loss_without_objects_is_zero():
    d_static, d_dyn, labels = _object_scene(2.0)
    assert scale_alignment_loss(d_static, d_dyn, torch.zeros_like(labels), DSAConfig()).item() == 0.0


def test_total_loss_terms_are_named_finite_and_weighted():
    views, depth = _shift_views()
    views.mask[..., 8:16, 20:30] = 1.0
    views.labels[..., 8:16, 20:30] = 1
    # a disparity with a ramp (non-zero smoothness term)
    disp = [(0.1 + 0.01 * torch.linspace(0, 1, 48 // 2 ** s).expand(1, 1, 24 // 2 ** s, 48 // 2 ** s)).clone()
            .requires_grad_(True) for s in range(4)]
    depths = [torch.full((1, 1, 24 // 2 ** s, 48 // 2 ** s), 10.0) * (1 + 0 * d) for s, d in enumerate(disp)]
    dyn = (depth * 20.0).requires_grad_(True)   # beyond what the DSA scale bounds absorb: L_scale > 0
    stage = [depth.clone(), depth * 1.1]
    cfg = LossConfig()
    terms = total_loss(views, depths, disp, dyn, disp[0], stage, cfg)
    for name in ("photo", "smooth", "multiscale", "photo_dyn", "smooth_dyn", "scale", "iebins", "total"):
        assert name in terms and torch.isfinite(terms[name])
    # each weight scales its own terms and no other: one weight on (2.5), the others off
    weights = {"photo_weight": ("photo",), "smooth_weight": ("smooth",), "multiscale_weight": ("multiscale",),
               "dyn_weight": ("photo_dyn", "smooth_dyn"), "scale_weight": ("scale",), "iebins_weight": ("iebins",)}
    for on, names in weights.items():
        one = LossConfig(**{k: (2.5 if k == on else 0.0) for k in weights})
        t = total_loss(views, depths, disp, dyn, disp[0], stage, one)
        part = sum(float(terms[n]) for n in names)
        assert part > 0, on
        assert t["total"].item() == pytest.approx(2.5 * part, rel=1e-4), on
    terms["total"].backward()
    assert dyn.grad is not None and float(dyn.grad.abs().sum()) > 0
    zeroed = total_loss(views, depths, disp, dyn, disp[0], stage,
                        LossConfig(photo_weight=0, smooth_weight=0, multiscale_weight=0, dyn_weight=0,
                                   scale_weight=0, iebins_weight=0))
    assert zeroed["total"].item() == 0.0


def test_photo_scales_limits_the_photometric_term_to_the_finest_scales():
    """photo_scales = k: the decoder scales 1..k-1 get a photometric term, the coarser ones smoothness only."""
    from dimde_models.losses import identity_errors, multiscale_terms, smoothness, static_photometric

    views, depth = _shift_views()
    disps = [torch.full((1, 1, 24 // 2 ** s, 48 // 2 ** s), 0.1) + 0.01 * torch.rand(1, 1, 24 // 2 ** s, 48 // 2 ** s)
             for s in range(4)]
    wrong = [depth * (1.0 + 0.3 * s) for s in range(4)]       # coarser scales further off: photometric > 0
    ident = identity_errors(views, 0.85)
    cfg = LossConfig(automask=False)
    smooth = [smoothness(d, torch.nn.functional.interpolate(views.target, size=d.shape[-2:], mode="area") if s
                         else views.target) * (cfg.smooth_coef / 2 ** s) for s, d in enumerate(disps)]
    photo = [static_photometric(views, d, cfg, None)[0] for d in wrong]
    for k in (1, 2, 4):
        got = multiscale_terms(views, wrong, disps, LossConfig(automask=False, photo_scales=k), ident)["multiscale"]
        want = sum(smooth[s] + (photo[s] if s < k else 0.0) for s in range(1, 4))
        assert float(got) == pytest.approx(float(want), rel=1e-5), k
    assert min(float(photo[1]), float(photo[2]), float(photo[3])) > 0   # every k above differs


def test_the_cpu_preset_scores_ssim_on_luma_and_the_paper_preset_per_channel():
    from dimde_models.checkpoint import LEGACY
    from dimde_models.trainer import TrainConfig

    assert TrainConfig.preset("cpu").loss.ssim_grey and not TrainConfig.preset("paper").loss.ssim_grey
    assert LEGACY["loss.ssim_grey"] is False          # checkpoints from before the option scored per channel
