"""Self-supervised losses: photometric (SSIM + L1), minimum reprojection with auto-masking,
edge-aware smoothness, multi-scale terms, dynamic-region terms, scale alignment and IEBins stages.

Images are float RGB in [0, 1], [B, 3, H, W]; depth in metres of the model's scale; disparity is the
nets' sigmoid output. `M_dyn` is a float mask [B, 1, H, W] (1 = moving), `labels` int [B, H, W]
(0 = static, k = object k) from `dimde_infer.motion`.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
import math

import numpy as np
import torch
import torch.nn.functional as F

from dimde_infer.errors import DimdeError
from dimde_infer.dsa import DSA_REFERENCE_WIDTH, DSAConfig, fit_beta, ground_contact, object_crop, support_ring
from dimde_infer.ground import GroundConfig
from dimde_infer.motion.screen import ScreenConfig, road_horizon
from dimde_models.geometry import warp



@dataclass(frozen=True)
class LossConfig:
    """Loss weights (Paper Sec. 3.3): L_T = l_photo L_photo + l_smooth L_smooth + l_scale L_scale
    + l_multi L_multiscale, plus the dynamic-region and IEBins stage terms."""

    alpha: float = 0.85              # Paper Sec. 3.3: photometric SSIM/L1 trade-off
    smooth_coef: float = 1e-3        # edge-aware smoothness weight at scale 0, divided by 2^s
    photo_weight: float = 1.0        # lambda_photo (scale 0, static pixels)
    smooth_weight: float = 1.0       # lambda_smooth (scale 0)
    multiscale_weight: float = 1.0   # lambda_multiscale (scales 1..3)
    scale_lambdas: tuple[float, ...] = (1.0, 1.0, 1.0)  # lambda_s for s = 1..3
    # decoder scales (from the finest) that get the photometric term; the others keep their smoothness.
    # 4: the paper's every scale (the "paper" preset); 1: full resolution only, 6 of the 14 warps +
    # SSIMs of a mixed step saved (TrainConfig.pose_scale has the A/B)
    photo_scales: int = 1
    # SSIM on the luma (BT.601) of both images instead of on each colour channel: a third of the box
    # filter's work and of SSIM's products (the L1 term stays in colour; the mixed step's loss part
    # 164-215 -> 124-150 ms). A round of the shipped recipe with it (run W, docs/figures/snapshots.md)
    # scored as well as the shipped model or a little better on every real set; False: per channel, as the
    # paper (the "paper" preset, and the rounds that made the shipped model)
    ssim_grey: bool = True
    dyn_weight: float = 1.0          # dynamic-region photometric + smoothness (Paper Sec. 3.1.2)
    scale_weight: float = 0.1        # lambda_scale (Paper Sec. 3.3/3.4)
    # L_scale as |log beta_o| pulled through each object's log-mean dynamic depth: a uniform pull in log
    # depth towards the static scene's scale (beta_o -> 1) that keeps the object's shape (the dynamic
    # net's own near and far parts); False: the paper's per-pixel |beta_o D_dyn - D_ring| / D_ring, which
    # pulls every pixel of the object to one depth and flattens it (the "paper" preset, and the rounds
    # that made the shipped model)
    scale_keeps_shape: bool = True
    iebins_weight: float = 1.0       # IEBins stage photometric losses
    iebins_gamma: float = 0.8        # stage t of T weighted gamma^(T - t)
    automask: bool = True            # Monodepth2 auto-masking on static pixels
    dyn_automask: bool = False       # auto-masking also inside M_dyn (off: moving objects are what it drops)
    identity_noise: float = 1e-5     # tiny noise added to identity errors (breaks ties)
    scale_align: DSAConfig = field(default_factory=DSAConfig)  # widths for a 640 px wide image, scaled to W
    # the road plane L_scale's contact samples read the horizon from (scale_align.foot_horizon): the
    # runtime's screening settings, so training fits beta as the runtime does
    scale_ground: GroundConfig = field(default_factory=lambda: ScreenConfig().ground)
    # supervised prior on ground-truth depth (generator sequences): scale-invariant log loss
    silog_lambda: float = 0.85       # Eigen et al. 2014 variance weight: 1 fully scale-invariant, 0 plain log-L2
    sup_min_depth: float = 0.5       # metres: GT outside [min, max] is not used
    sup_max_depth: float = 80.0
    sup_dyn_weight: float = 1.0      # supervised dynamic-net term (object pixels) relative to the static one
    sup_object_weight: float = 1.0   # weight of a moving object's pixel in the static and IEBins SILog (1: as the rest)
    sky_depth: float = 0.0           # metres given to GT-depth-0 pixels (generator: sky or beyond its range); 0: unused

    def __post_init__(self) -> None:
        """One-line errors for weights that make no loss."""
        if not self.sup_object_weight >= 0.0:
            raise DimdeError(f"loss.sup_object_weight must be >= 0, got {self.sup_object_weight}")


@dataclass
class Views:
    """One training batch's geometry: target I_t, sources (I_{t-1}, I_{t+1}) and their poses."""

    target: torch.Tensor              # [B, 3, H, W] in [0, 1], not colour-jittered
    sources: list[torch.Tensor]       # each [B, 3, H, W]
    poses: list[torch.Tensor]         # each [B, 4, 4]: target-camera points -> source-camera points
    k: torch.Tensor                   # [B, 3, 3] pixels of the training size
    k_inv: torch.Tensor               # [B, 3, 3]
    mask: torch.Tensor                # [B, 1, H, W] float M_dyn
    labels: torch.Tensor              # [B, H, W] int object labels
    target_ssim: SsimTarget | None = None  # the target's SSIM moments (total_loss computes them once)

    def reference(self) -> torch.Tensor | SsimTarget:
        """What photometric errors compare against: the target's SSIM moments when computed, else the image."""
        fresh = self.target_ssim is not None and self.target_ssim.image is self.target
        return self.target_ssim if fresh else self.target


def box3(x: torch.Tensor) -> torch.Tensor:
    """3x3 mean of [B, C, H, W], no padding -> [B, C, H-2, W-2], contiguous.

    A depthwise conv in channels_last (oneDNN's fast path: a mixed CPU step 881 -> 848 ms median against
    the same conv in NCHW; avg_pool2d 1,020 ms; three shifted sums 856 ms).
    """
    c = x.shape[1]
    kernel = torch.full((c, 1, 3, 3), 1.0 / 9.0, dtype=x.dtype, device=x.device)
    nhwc = torch.channels_last
    return F.conv2d(x.contiguous(memory_format=nhwc), kernel.contiguous(memory_format=nhwc), groups=c).contiguous()


@dataclass(frozen=True)
class SsimTarget:
    """The target's side of SSIM, computed once per batch and shared by every image compared with it."""

    image: torch.Tensor    # [B, C, H, W] in [0, 1]
    padded: torch.Tensor   # [B, C, H + 2, W + 2], reflection at the border
    mu: torch.Tensor       # [B, C, H, W] 3x3 mean
    var: torch.Tensor      # [B, C, H, W] 3x3 variance
    grey: bool = False     # the moments are of the image's luma (C = 1)


LUMA = (0.299, 0.587, 0.114)   # ITU-R BT.601 weights of R, G, B


def luma(rgb: torch.Tensor) -> torch.Tensor:
    """Luma [B, 1, H, W] of RGB [B, 3, H, W] in [0, 1] (BT.601 weights)."""
    return LUMA[0] * rgb[:, 0:1] + LUMA[1] * rgb[:, 1:2] + LUMA[2] * rgb[:, 2:3]


def ssim_target(y: torch.Tensor, grey: bool = False) -> SsimTarget:
    """The 3x3 mean and variance of y [B, C, H, W] in [0, 1] (of its luma when grey), reflection at the
    border (see ssim); `image` stays y itself."""
    yp = F.pad(luma(y) if grey else y, (1, 1, 1, 1), mode="reflect")
    mu, e_yy = box3(torch.cat([yp, yp * yp], 1)).chunk(2, 1)
    return SsimTarget(image=y, padded=yp, mu=mu, var=e_yy - mu ** 2, grey=grey)


def ssim(x: torch.Tensor, y: torch.Tensor | SsimTarget) -> torch.Tensor:
    """Per-pixel SSIM of x, y [B, C, H, W] in [0, 1] with 3x3 average pooling: [B, C', H, W] in [-1, 1].

    y may be an `ssim_target` computed once for many x (the warped sources of one target): only x's
    moments (x, x^2, xy) are pooled here, and only x's padded channels carry a gradient. A grey target
    (`ssim_target(..., grey=True)`) compares x's luma with it (C' = 1); else C' = C.
    """
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    ref = y if isinstance(y, SsimTarget) else ssim_target(y)
    if ref.grey:
        x = luma(x)
    # reflection padding commutes with pointwise products: pad(x) * pad(y) = pad(x * y)
    xp = F.pad(x, (1, 1, 1, 1), mode="reflect")
    mu_x, e_xx, e_xy = box3(torch.cat([xp, xp * xp, xp * ref.padded], 1)).chunk(3, 1)
    mu_y = ref.mu
    sig_x = e_xx - mu_x ** 2
    sig_xy = e_xy - mu_x * mu_y
    num = (2 * mu_x * mu_y + c1) * (2 * sig_xy + c2)
    den = (mu_x ** 2 + mu_y ** 2 + c1) * (sig_x + ref.var + c2)
    return num / den


def photometric_error(pred: torch.Tensor, target: torch.Tensor | SsimTarget, alpha: float = 0.85) -> torch.Tensor:
    """Paper Sec. 3.3: pe = alpha (1 - SSIM)/2 + (1 - alpha) |I - I'|, mean over channels: [B, 1, H, W].

    target: the image [B, 3, H, W] or its `ssim_target` (the same result, the target's moments reused).
    """
    image = target.image if isinstance(target, SsimTarget) else target
    l1 = (pred - image).abs().mean(1, keepdim=True)
    dssim = ((1.0 - ssim(pred, target)) / 2.0).clamp(0.0, 1.0).mean(1, keepdim=True)
    return alpha * dssim + (1.0 - alpha) * l1


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of x over pixels where mask > 0 (0 with a live graph when the mask is empty)."""
    mask = mask.expand_as(x)
    total = mask.sum()
    return (x * mask).sum() / total.clamp(min=1.0)


def reprojection_errors(views: Views, depth: torch.Tensor, alpha: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Errors of every source warped with depth [B, 1, H, W]: ([B, S, H, W], valid [B, S, H, W])."""
    errs, valids = [], []
    for src, pose in zip(views.sources, views.poses):
        warped, valid = warp(src, depth, pose, views.k, views.k_inv)
        errs.append(photometric_error(warped, views.reference(), alpha))
        valids.append(valid)
    return torch.cat(errs, 1), torch.cat(valids, 1)


def identity_errors(views: Views, alpha: float) -> torch.Tensor:
    """Errors of the unwarped sources against the target (auto-masking): [B, S, H, W]."""
    return torch.cat([photometric_error(src, views.reference(), alpha) for src in views.sources], 1)


def min_reprojection(errors: torch.Tensor, valid: torch.Tensor, identity: torch.Tensor | None,
                     noise: float = 1e-5) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-pixel minimum over sources (Monodepth2), auto-masked by the identity errors.

    errors, valid [B, S, H, W]; identity [B, S, H, W] or None. Returns (loss map [B, 1, H, W]: the minimum
    over reprojections and, if given, identity errors + noise; keep [B, 1, H, W]: 1 where a reprojection
    wins (the auto-mask); any_valid [B, 1, H, W]: 1 where some source projects inside its image).
    """
    big = torch.full_like(errors, 1e3)
    reproj = torch.where(valid > 0, errors, big)
    best, _ = reproj.min(1, keepdim=True)
    any_valid = (valid.amax(1, keepdim=True) > 0).to(errors.dtype)
    if identity is None:
        return best, any_valid, any_valid
    ident = identity.detach() + noise * torch.randn_like(identity)
    ident_best, _ = ident.min(1, keepdim=True)
    keep = (best < ident_best).to(errors.dtype)
    loss_map = torch.minimum(best, ident_best)
    return loss_map, keep, torch.ones_like(any_valid)


def smoothness(disp: torch.Tensor, image: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Edge-aware smoothness of mean-normalised disparity [B, 1, h, w] with image [B, 3, h, w] (scalar).

    Paper Sec. 3.3: L_smooth = sum_p |d D(p)| e^{-|d I(p)|}; with mask [B, 1, h, w] only gradients whose two
    pixels lie in the mask count (Paper Sec. 3.1.2, L_smooth^dyn on M_dyn).
    """
    d = disp / disp.mean((2, 3), keepdim=True).clamp(min=1e-7)
    dx = (d[..., :, :-1] - d[..., :, 1:]).abs()
    dy = (d[..., :-1, :] - d[..., 1:, :]).abs()
    ix = (image[..., :, :-1] - image[..., :, 1:]).abs().mean(1, keepdim=True)
    iy = (image[..., :-1, :] - image[..., 1:, :]).abs().mean(1, keepdim=True)
    sx, sy = dx * torch.exp(-ix), dy * torch.exp(-iy)
    if mask is None:
        return sx.mean() + sy.mean()
    mx = mask[..., :, :-1] * mask[..., :, 1:]
    my = mask[..., :-1, :] * mask[..., 1:, :]
    return masked_mean(sx, mx) + masked_mean(sy, my)


def upsample_to(x: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Bilinear resize of [B, C, h, w] to [B, C, H, W] (no-op at the same size)."""
    if x.shape[-2:] == (height, width):
        return x
    return F.interpolate(x, size=(height, width), mode="bilinear", align_corners=False)


def static_photometric(views: Views, depth: torch.Tensor, cfg: LossConfig,
                       identity: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Static-region photometric loss for full-res depth [B, 1, H, W], M_dyn excluded: (scalar, auto-mask)."""
    errs, valid = reprojection_errors(views, depth, cfg.alpha)
    loss_map, keep, usable = min_reprojection(errs, valid, identity if cfg.automask else None,
                                              cfg.identity_noise)
    static = (1.0 - views.mask) * usable
    return masked_mean(loss_map, static), keep


def dynamic_photometric(views: Views, depth_dyn: torch.Tensor, cfg: LossConfig,
                        identity: torch.Tensor | None) -> torch.Tensor:
    """Paper Sec. 3.1.2: L_photo^dyn = sum_p M_dyn(p) pe(I_r(p), I_{r<-s}^dyn(p)), mean over M_dyn (scalar)."""
    errs, valid = reprojection_errors(views, depth_dyn, cfg.alpha)
    loss_map, _, usable = min_reprojection(errs, valid, identity if cfg.dyn_automask else None,
                                           cfg.identity_noise)
    return masked_mean(loss_map, views.mask * usable)


def ring_depth(d_static: np.ndarray, obj: np.ndarray, others: np.ndarray, cfg: DSAConfig) -> float | None:
    """Static depth (metres) of the support ring around obj: ground-contact weighted median, or None if empty.

    d_static float [H, W]; obj, others bool [H, W]. Same ring and weights as dimde_infer.dsa.fit_beta.
    """
    ring = support_ring(obj, others, cfg) & np.isfinite(d_static) & (d_static > 0)
    if not ring.any():
        return None
    values = d_static[ring].astype(np.float64)
    weights = np.where(np.broadcast_to(ground_contact(obj), obj.shape)[ring], cfg.bottom_weighting, 1.0)
    order = np.argsort(values)
    cum = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cum, 0.5 * cum[-1])])


def object_scales(d_static: torch.Tensor, d_dyn: torch.Tensor, labels: torch.Tensor,
                  cfg: DSAConfig, k: torch.Tensor | None = None,
                  ground: GroundConfig | None = None) -> list[tuple[int, float, float]]:
    """Closed-form (label, beta_o, ring depth) per object of one image, detached (NumPy, dimde_infer.dsa).

    Paper Sec. 3.4: beta_o aligns D_dyn on the object's border band to D_static on the ring around it
    (dimde_infer.dsa.fit_beta: robust log-ratio fit, bounded); objects that fall back are left out.
    d_static, d_dyn [H, W] (metres), labels int [H, W]; k [3, 3] (pixels of this size) and the road
    plane's settings: with `cfg.foot_horizon` the contact samples read the road's horizon as at run time
    (`road_horizon` in the static depth without the objects); without either, as they are.
    """
    ds = d_static.detach().float().cpu().numpy()
    dd = d_dyn.detach().float().cpu().numpy()
    lab = labels.detach().cpu().numpy()
    found = []
    any_obj = lab > 0
    margin = cfg.crop_margin()
    horizon = None
    if cfg.foot_horizon and k is not None and ground is not None and any_obj.any():
        horizon = road_horizon(ds, k.detach().double().cpu().numpy(), any_obj, ground)
    for label in np.unique(lab[any_obj]):
        obj = lab == label
        # the object's box and what its fit reads around it (the runtime's align_objects crops alike)
        rs, cs = object_crop(obj, margin)
        o, others, s_crop = obj[rs, cs], any_obj[rs, cs] & ~obj[rs, cs], ds[rs, cs]
        hz = None if horizon is None else horizon[cs] - rs.start
        fit = fit_beta(s_crop, dd[rs, cs], o, others, cfg, label=int(label), horizon=hz)
        ring = ring_depth(s_crop, o, others, cfg) if fit.beta is not None else None
        if fit.beta is not None and ring is not None:
            found.append((int(label), fit.beta, ring))
    return found


def scale_alignment_loss(d_static: torch.Tensor, d_dyn: torch.Tensor, labels: torch.Tensor,
                         cfg: DSAConfig, keep_shape: bool = False, k: torch.Tensor | None = None,
                         ground: GroundConfig | None = None) -> torch.Tensor:
    """Paper Sec. 3.3/3.4: L_scale = sum_o |beta_o D_dyn(o) - D_static(ring_o)| (relative, mean over o's pixels).

    keep_shape: |log beta_o| instead, with its gradient on the mean over o of log D_dyn (the same pull in
    log depth on every pixel of o): the dynamic net learns the static scene's scale and keeps the
    object's shape (the ring depth is not used).
    d_static, d_dyn [B, 1, H, W] (metres), labels int [B, H, W]; k [B, 3, 3] and ground: the road's
    horizon for the contact samples (`object_scales`). Summed over objects, averaged over the batch;
    gradients reach D_dyn only (beta_o and the ring's static depth are detached).
    """
    total = d_dyn.sum() * 0.0
    for b in range(d_dyn.shape[0]):
        kb = None if k is None else k[b]
        for label, beta, ring in object_scales(d_static[b, 0], d_dyn[b, 0], labels[b], cfg, kb, ground):
            obj = (labels[b] == label).to(d_dyn.dtype)[None, None]
            if keep_shape:
                # beta is refitted from D_dyn every step, so beta D_dyn does not move when D_dyn is scaled:
                # the term pulls D_dyn's own log-mean by log beta_o (its value |log beta_o|), towards the
                # static scene's scale (beta_o -> 1), the same pull on every pixel of o
                log_mean = masked_mean(torch.log(d_dyn[b:b + 1].clamp(min=1e-6)), obj)
                total = total + (log_mean - (log_mean.detach() + math.log(beta))).abs()
            else:
                diff = (beta * d_dyn[b:b + 1] - ring).abs() / ring
                total = total + masked_mean(diff, obj)
    return total / d_dyn.shape[0]


def multiscale_terms(views: Views, depths: list[torch.Tensor], disps: list[torch.Tensor], cfg: LossConfig,
                     identity: torch.Tensor | None) -> dict[str, torch.Tensor]:
    """Photometric and smoothness per scale; every depth [B, 1, H, W] already upsampled to full size.

    Returns photo (scale 0), smooth (scale 0), multiscale (Paper "Multi-Scale Depth Prediction":
    sum_{s>=1} lambda_s (L_photo^s + L_smooth^s)) and automask (scale 0, float fraction kept).
    """
    out: dict[str, torch.Tensor] = {}
    multi = depths[0].sum() * 0.0
    for s, (depth, disp) in enumerate(zip(depths, disps)):
        if s and s >= cfg.photo_scales:
            photo = multi * 0.0
        else:
            photo, keep = static_photometric(views, depth, cfg, identity)
        image = F.interpolate(views.target, size=disp.shape[-2:], mode="area") if s else views.target
        smooth = smoothness(disp, image) * (cfg.smooth_coef / 2 ** s)
        if s == 0:
            out["photo"], out["smooth"] = photo, smooth
            out["automask"] = keep.mean().detach()
        else:
            lam = cfg.scale_lambdas[min(s - 1, len(cfg.scale_lambdas) - 1)]
            multi = multi + lam * (photo + smooth)
    out["multiscale"] = multi
    return out


def iebins_stage_loss(views: Views, stage_depths: list[torch.Tensor], cfg: LossConfig,
                      identity: torch.Tensor | None) -> torch.Tensor:
    """Photometric loss of each IEBins stage's full-res depth [B, 1, H, W]: sum_t gamma^(T-t) L_t / sum gamma."""
    if not stage_depths:
        return views.target.sum() * 0.0
    n = len(stage_depths)
    weights = [cfg.iebins_gamma ** (n - 1 - t) for t in range(n)]
    total = sum(w * static_photometric(views, d, cfg, identity)[0] for w, d in zip(weights, stage_depths))
    return total / sum(weights)


def total_loss(views: Views, static_depths: list[torch.Tensor], static_disps: list[torch.Tensor],
               dyn_depth: torch.Tensor | None, dyn_disp: torch.Tensor | None,
               stage_depths: list[torch.Tensor], cfg: LossConfig) -> dict[str, torch.Tensor]:
    """All training terms and their weighted sum ("total"); scalars keyed by name for logging.

    static_depths: per scale, full-res depth [B, 1, H, W] (metres); static_disps: per scale, disparity at its
    own resolution; dyn_depth / dyn_disp [B, 1, H, W] or None; stage_depths: IEBins full-res depths.
    """
    _, _, h, w = views.target.shape
    stale = views.target_ssim is None or views.target_ssim.image is not views.target or \
        views.target_ssim.grey != cfg.ssim_grey
    if stale:
        # every photometric error of the step compares against one target (recomputed if stale)
        views = replace(views, target_ssim=ssim_target(views.target, cfg.ssim_grey))
    identity = identity_errors(views, cfg.alpha)
    depths = [upsample_to(d, h, w) for d in static_depths]
    terms = multiscale_terms(views, depths, static_disps, cfg, identity)
    zero = depths[0].sum() * 0.0
    terms["photo_dyn"], terms["smooth_dyn"], terms["scale"] = zero, zero, zero
    if dyn_depth is not None and dyn_disp is not None and views.mask.sum() > 0:
        terms["photo_dyn"] = dynamic_photometric(views, dyn_depth, cfg, identity)
        terms["smooth_dyn"] = smoothness(dyn_disp, views.target, views.mask) * cfg.smooth_coef
        if cfg.scale_weight:             # its closed-form fits (and road planes) cost CPU a step
            terms["scale"] = scale_alignment_loss(depths[0], dyn_depth, views.labels,
                                                   cfg.scale_align.scaled(w / DSA_REFERENCE_WIDTH),
                                                   cfg.scale_keeps_shape, views.k, cfg.scale_ground)
    terms["iebins"] = iebins_stage_loss(views, stage_depths, cfg, identity)
    # Paper Sec. 3.3: L_T = l_photo L_photo + l_smooth L_smooth + l_scale L_scale + l_multi L_multiscale
    terms["total"] = (cfg.photo_weight * terms["photo"] + cfg.smooth_weight * terms["smooth"]
                      + cfg.multiscale_weight * terms["multiscale"]
                      + cfg.dyn_weight * (terms["photo_dyn"] + terms["smooth_dyn"])
                      + cfg.scale_weight * terms["scale"] + cfg.iebins_weight * terms["iebins"])
    return terms


def silog(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, lam: float,
          weight: torch.Tensor | None = None) -> torch.Tensor:
    """Scale-invariant log loss (Eigen et al. 2014), per image then averaged over images with GT (scalar).

    pred, gt [B, 1, H, W] in metres, valid [B, 1, H, W] bool, weight [B, 1, H, W] float per-pixel weights or
    None (all 1); loss_b = sqrt(mean g^2 - lam (mean g)^2) with g = log pred - log gt and the means weighted
    over the valid pixels of image b (0 with a live graph when no image has any).
    """
    g = (torch.log(pred.clamp(min=1e-3)) - torch.log(gt.clamp(min=1e-3))) * valid
    n = valid.flatten(1).sum(1)
    has = n > 16
    if not bool(has.any()):
        return pred.sum() * 0.0
    w = valid.to(g.dtype) if weight is None else weight * valid
    total = w.flatten(1).sum(1).clamp(min=1e-6)
    mean = (w * g).flatten(1).sum(1) / total
    mean_sq = (w * g * g).flatten(1).sum(1) / total
    per = torch.sqrt((mean_sq - lam * mean * mean).clamp(min=1e-8))
    return per[has].mean()


def supervised_terms(depths: list[torch.Tensor], stage_depths: list[torch.Tensor], dyn_depth: torch.Tensor | None,
                     gt: torch.Tensor, mask: torch.Tensor, cfg: LossConfig) -> dict[str, torch.Tensor]:
    """The learned prior: SILog of every static scale, every IEBins stage and, on object pixels, the dynamic net.

    depths, stage_depths: full-res depth [B, 1, H, W] (metres); dyn_depth [B, 1, H, W] or None; gt [B, 1, H, W]
    metres (0 = none); mask [B, 1, H, W] M_dyn. Returns sup_static (mean over scales), sup_iebins (gamma-weighted
    over stages), sup_dyn and their sum "sup".
    """
    has_gt = gt.flatten(1).amax(1) > 0
    if not bool(has_gt.all()):     # items without GT (real clips) add nothing to silog: left out before any work
        idx = has_gt.nonzero().flatten()
        depths, stage_depths = [d[idx] for d in depths], [d[idx] for d in stage_depths]
        dyn_depth = dyn_depth[idx] if dyn_depth is not None else None
        gt, mask, has_gt = gt[idx], mask[idx], has_gt[idx]
    if cfg.sky_depth > 0:          # only on images that have GT at all (real clips carry zeros)
        sky = (gt <= 0) & has_gt[:, None, None, None]
        gt = torch.where(sky, torch.full_like(gt, cfg.sky_depth), gt)
    valid = (gt > cfg.sup_min_depth) & (gt <= max(cfg.sup_max_depth, cfg.sky_depth))
    weight = None if cfg.sup_object_weight == 1.0 else 1.0 + (cfg.sup_object_weight - 1.0) * (mask > 0).to(gt.dtype)
    out = {"sup_static": sum(silog(d, gt, valid, cfg.silog_lambda, weight) for d in depths) / len(depths)}
    zero = depths[0].sum() * 0.0
    if stage_depths:
        n = len(stage_depths)
        w = [cfg.iebins_gamma ** (n - 1 - t) for t in range(n)]
        out["sup_iebins"] = sum(wt * silog(d, gt, valid, cfg.silog_lambda, weight)
                                for wt, d in zip(w, stage_depths)) / sum(w)
    else:
        out["sup_iebins"] = zero
    out["sup_dyn"] = zero
    if dyn_depth is not None:
        out["sup_dyn"] = silog(dyn_depth, gt, valid & (mask > 0), cfg.silog_lambda)
    out["sup"] = out["sup_static"] + cfg.iebins_weight * out["sup_iebins"] + cfg.sup_dyn_weight * out["sup_dyn"]
    return out
