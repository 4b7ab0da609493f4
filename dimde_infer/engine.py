"""DepthEngine: one frame in, depth (metres), uncertainty, motion mask and object scales out.

Data flow per frame (docs/ARCHITECTURE.md):
`prepare`: resize to the net and motion sizes, normalise, flow and ego-motion (the t - 1 pair and,
road-bounded, the t - mask_gap pair) -> `infer_nets`: static net -> the depth gate (does its depth
explain the flow? then the depth-aware test, as with `EngineConfig.motion_depth`) or the flow-only
test, bounded by the static depth's road plane -> screening, bonnet, persistence -> dynamic net on
M * I + motion channels (only when objects exist) -> T IEBins steps with DSA between steps at 1/r ->
D_final = depth * up(D_T / depth_lr) -> final DSA compositing at the net size -> temporal fusion with
the last frames (temporal.py) -> road-plane scale -> `finish.finish`: upsample to the source size, the
objects' mask along the frame's edges and cut to each object's colours (source_mask.py).

The engine is stateful: the previous frame (flow), the last frames' depths (temporal), mask evidence.
Sessions are created once. This module never imports torch.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from typing import Any, Mapping

import cv2
import numpy as np

from .bundle import Bundle, create_sessions, load_bundle, session_providers
from .clock import StageClock
from . import camera
from .net_size import FITS, FOCAL_MAX_ROWS, fit_net_size
from .imaging import MOTION_FITS, deblock, motion_size, resize as _resize
from .dsa import DSA_REFERENCE_WIDTH, DSAConfig, align_objects, check_hole_tol, keep_unless_hole
from .ground import GroundConfig, GroundFit, GroundScale
from .horizon import RoadDirection, road_direction
from .errors import BundleError, DimdeError
from .iebins import IEBinsConfig, elastic_update, initial_bins
from .motion import (FlowEstimator, MotionConfig, MotionFront, MotionResult, estimate_motion, motion_channels,
                     motion_front, resize_motion)
from .motion.flow import to_gray
from .motion.ground_bound import RoadHint, bound_hint
from .motion.config import DepthGateConfig
from .motion.residual import depth_agreement, depth_gate
from .motion.chain import FrameChain
from .motion.segment import joined_motion, labels_at, resize_flow
from .motion.bonnet import BonnetConfig, EgoVehicle, cut_out, not_static
from .motion.persist import PersistConfig, Persistence
from .motion.screen import ScreenConfig, grow_motion, grows, road_horizon, road_snapped, screen_motion
from .finish import FrameResult, NetFrame, finish
from .source_mask import SourceMaskConfig
from .sources import as_frame
from .temporal import TemporalConfig, TemporalFusion

MAX_ITERATIONS = 8
GAP_FLOWS = ("composed", "estimated")   # EngineConfig.gap_flow


@dataclass(frozen=True)
class EngineConfig:
    """Run-time settings; iterations None = the bundle's default T (0..8; 0 = static depth only)."""

    iterations: int | None = None
    use_dsa: bool = True
    use_dynamic: bool = True
    # per-pixel fusion with the last frames' depths carried along the flow and ego-motion (temporal.py)
    temporal: TemporalConfig = field(default_factory=TemporalConfig)
    provider: str = "auto"
    threads: int | None = None
    motion: MotionConfig = field(default_factory=MotionConfig)
    dsa: DSAConfig = field(default_factory=DSAConfig)
    # an object's aligned depth replaces the static only where the static lies behind it by more than this
    # share (a hole, `dsa.keep_unless_hole`; None: always, the paper's rule; README, "DSA only on holes")
    dsa_hole_tol: float | None = 0.25
    # True: the static net first, its depth to estimate_motion (depth-aware path: objects along epipolar
    # lines); False (default): flow alone (the depth path's false objects cover more of real frames)
    motion_depth: bool = False
    # flow-only masks: a frame whose static depth explains its flow on the static scene (the depth test's
    # relative parallax error within its tolerance cap, half a constant depth's or less) is masked by the
    # depth-aware test ("depth_aware" in frames.jsonl): generator streets 0.05-0.11, real clips 0.34-3.4
    depth_gate: DepthGateConfig = field(default_factory=DepthGateConfig)
    # True: the dynamic net on the moving pixels' box (grown by dynamic_margin net pixels, to multiples of
    # 32; a dynamic-size bundle, else the whole frame); its input is M * I, zero outside the objects
    dynamic_crop: bool = True
    dynamic_margin: int = 32
    # motion masks at motion_scale x the net size when the source is that large (then resized to the net
    # size): small and slow objects need the pixels (held-out streets, 320x96 net: mask IoU 0.093 at 2x,
    # 0.049 at 1x; dimde-eval --ablation --size 640x192 [--motion-scale 1])
    motion_scale: int = 2
    # the motion image's aspect: the source's ("aspect": square pixels at motion_scale x the net's width) or
    # the net's ("squash": a 16:9 clip's mostly vertical road parallax squashed 1.9x; Udacity: 3 of 30 cars)
    motion_fit: str = "aspect"
    # the road-bounded flow-only mask from frames t and t - mask_gap (in order; the t - 1 flow still feeds
    # persistence, fusion, bonnet, dynamic net), its flow composed from the pair flows (gap_flow) or a DIS
    # pass of its own ("estimated", a second flow a frame): 2 doubles the parallax and finds more of the
    # cars moving with the camera; the colour trim (`source_mask.trim`) cuts the halo that grows with it
    # (README, "Masks from frames two apart")
    mask_gap: int = 2
    gap_flow: str = "composed"
    # net input size for a source whose camera differs from the bundle's (dynamic-size bundles; `fit_net_size`):
    # "squash": the bundle's size whatever the aspect; "aspect": the source's aspect at about the bundle's
    # pixel count (multiples of 32, nearly square pixels); "focal": the source's focal length in net pixels
    # the training camera's, square pixels, at most FOCAL_MAX_ROWS x the training rows, and a camera of the
    # bundle's shape at the bundle's size whatever its lens (`net_size`; README, "Aspect ratio")
    fit: str = "focal"
    # a fixed net input size (H, W pixels, multiples of 32) instead of `fit` (dynamic-size bundles; bench --size)
    net_size: tuple[int, int] | None = None
    # road-plane scale (dimde_infer.ground): metric depth from a camera height, a steady scale without one
    ground: GroundConfig = field(default_factory=lambda: GroundConfig(enabled=False))
    # [1, 2, 1] / 4 smoothing of the net-size log depth before upsampling: removes the 2-pixel grid of the
    # decoder's 2x2 sub-pixel output (fine streaks at the source size); wider structures are unchanged
    deblock: bool = True
    # DSA between IEBins steps (the paper's placement). Off: the head runs on the static depth alone and
    # DSA composites the aligned objects once, at the end, at the source size: static pixels are then
    # exactly what they are without DSA (between steps, the aligned cells feed the GRU and the ratio
    # upsampling, a head never trained so, and moved 7-19% of static pixels by over 1%)
    dsa_between_steps: bool = False
    screen: ScreenConfig = field(default_factory=ScreenConfig)   # objects screened on the road plane (motion.screen)
    # an object is declared only where the previous frame also saw motion (motion.persist)
    persist: PersistConfig = field(default_factory=PersistConfig)
    # the ego vehicle's bonnet (still at the image bottom while the scene flows) is never a mover
    bonnet: BonnetConfig = field(default_factory=BonnetConfig)
    # the mask at the source size: along the frame's edges, each object cut to its own colours (source_mask)
    source_mask: SourceMaskConfig = field(default_factory=SourceMaskConfig)


@dataclass(frozen=True)
class NetGeometry:
    """Net input size (H, W pixels), IEBins grid (h, w) and the stride r between them."""

    height: int
    width: int
    stride: int

    @property
    def low(self) -> tuple[int, int]:
        """IEBins grid size (h, w) = (H / r, W / r)."""
        return self.height // self.stride, self.width // self.stride


def scale_intrinsics(K: np.ndarray, src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> np.ndarray:
    """K 3x3 (pixels of an image src_hw) -> K for the same camera resized to dst_hw (dimde_infer.camera.scale)."""
    return camera.scale(K, src_hw, dst_hw)


def crop_box(mask: np.ndarray, margin: int, multiple: int = 32) -> tuple[int, int, int, int] | None:
    """Box (y0, y1, x0, x1) in pixels around the nonzero pixels of mask [H, W], grown by margin and
    to multiples of `multiple` (inside the image); None when the mask is empty or the box is the image."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return None
    H, W = mask.shape
    span = []
    for lo, hi, size in ((int(rows[0]), int(rows[-1]) + 1, H), (int(cols[0]), int(cols[-1]) + 1, W)):
        lo, hi = max(0, lo - margin), min(size, hi + margin)
        n = min(size, -(-(hi - lo) // multiple) * multiple)  # round the side up to the multiple
        lo = min(max(0, (lo + hi - n) // 2), size - n)       # centre it, keep it inside
        span.append((lo, lo + n))
    (y0, y1), (x0, x1) = span
    if (y1 - y0) * (x1 - x0) >= H * W or (y1 - y0) % multiple or (x1 - x0) % multiple:
        return None
    return y0, y1, x0, x1


def _finite(*arrays: np.ndarray) -> bool:
    """True if every array is all finite."""
    return all(bool(np.isfinite(a).all()) for a in arrays)


@dataclass(frozen=True)
class PreparedFrame:
    """A frame after `DepthEngine.prepare`: source frame BGR uint8 [H, W, 3], K (source pixels and
    motion-image pixels), the net-size BGR frame, the motion-size BGR frames (this and previous), net
    input float32 [1, 3, H, W], motion at the net size (None without a previous frame or with
    motion_depth), with motion_depth the pair's flow and ego-motion (`motion_front`, else None), flags
    so far, and the frame's clock."""

    frame: np.ndarray
    K_src: np.ndarray
    K_motion: np.ndarray
    small: np.ndarray
    motion_image: np.ndarray
    prev_motion_image: np.ndarray | None
    x: np.ndarray
    motion: MotionResult | None
    front: MotionFront | None
    flags: list[str]
    clock: StageClock
    road: RoadDirection | None = None    # the road's vanishing point, when the road-plane scale is on
    # the road-bounded flow-only mask's pair (EngineConfig.mask_gap): frame t - gap's image and its flow
    gap_motion_image: np.ndarray | None = None
    gap_front: MotionFront | None = None
    # the net geometry this frame was prepared for: `infer` uses it, never the engine's current one, which
    # the prepare thread may already have moved on to the next frame's (a folder of mixed-size images)
    geometry: NetGeometry | None = None


class DepthEngine:
    """Runs the three graphs of a bundle with motion masks, IEBins and DSA; sessions built once."""

    def __init__(self, bundle_or_path: Bundle | str | os.PathLike | None = None,
                 cfg: EngineConfig | None = None) -> None:
        self.cfg = cfg or EngineConfig()
        self.bundle = bundle_or_path if isinstance(bundle_or_path, Bundle) else load_bundle(bundle_or_path)
        m = self.bundle.manifest
        self.iterations = m.iebins.default_iterations if self.cfg.iterations is None else int(self.cfg.iterations)
        if not 0 <= self.iterations <= MAX_ITERATIONS:
            raise DimdeError(f"iterations must be in 0..{MAX_ITERATIONS} (got {self.iterations})")
        self.geometry = NetGeometry(m.input_size.height, m.input_size.width, m.iebins.stride)
        check_hole_tol(self.cfg.dsa_hole_tol, self.cfg.dsa_between_steps)
        for name, value, allowed in (("fit", self.cfg.fit, FITS), ("motion fit", self.cfg.motion_fit, MOTION_FITS),
                                     ("gap flow", self.cfg.gap_flow, GAP_FLOWS)):
            if value not in allowed:
                raise DimdeError(f"unknown {name} {value!r} (choose from {', '.join(allowed)})")
        if self.cfg.net_size is not None:
            nh, nw = self.cfg.net_size
            if not m.dynamic_size and (nh, nw) != (m.input_size.height, m.input_size.width):
                raise DimdeError(f"net size {nw}x{nh} needs a bundle exported with --dynamic-size")
            if nh % 32 or nw % 32 or nh <= 0 or nw <= 0:
                raise DimdeError(f"net size {nw}x{nh}: width and height must be positive multiples of 32")
            self.geometry = NetGeometry(nh, nw, m.iebins.stride)
        self.ieb_cfg: IEBinsConfig = self.bundle.iebins_config()
        mean = np.array(m.normalize.mean, dtype=np.float64)
        std = np.array(m.normalize.std, dtype=np.float64)
        # (x / 255 - mean) / std = x * gain - offset, constants in BGR order to match the frame
        self._gain = (1.0 / (255.0 * std))[::-1].astype(np.float32)
        self._offset = (mean / std)[::-1].astype(np.float32)
        self.flow_scale = float(m.flow_scale)
        self.sessions = create_sessions(self.bundle, self.cfg.provider, self.cfg.threads)
        self.providers = session_providers(self.sessions)
        self._flow = FlowEstimator.for_config(self.cfg.motion)
        self._prev_motion: np.ndarray | None = None
        self._chain = FrameChain()               # prepare-thread state, like the previous frame
        self._fusion = TemporalFusion(self.cfg.temporal)
        self._last_image: np.ndarray | None = None   # motion image of the frame seen last (jump test)
        self._ground = GroundScale(self.cfg.ground)
        self._persist = Persistence(self.cfg.persist)
        self._ego_vehicle = EgoVehicle(self.cfg.bonnet)

    # ------------------------------------------------------------------ state

    @property
    def history_frames(self) -> int:
        """Earlier frames that decide this frame's result: the ego-vehicle window before mask persistence
        (2 + coast_frames) before each of the temporal fusion's frames; the road-plane scale, when on, is
        restored from the record of the frame before instead (`restore_clip`)."""
        bonnet = self.cfg.bonnet.window - 1 if self.cfg.bonnet.enabled else 0
        persist = 2 + self.cfg.persist.coast_frames if self.cfg.persist.enabled else 0
        fused = self.cfg.temporal.frames if self.cfg.temporal.enabled else 0
        return bonnet + persist + fused + self._mask_gap() - 1     # each mask sees mask_gap frames back

    def _mask_gap(self) -> int:
        """Frames between the road-bounded flow-only mask's pair (1 on the other motion paths)."""
        bounded = self.cfg.motion.ground_bound.enabled and not self.cfg.motion_depth
        return max(1, int(self.cfg.mask_gap)) if bounded else 1

    def reset(self) -> None:
        """Forget the previous frame and the running scale (start of a new video)."""
        self._prev_motion = self._last_image = None
        for state in (self._chain, self._fusion, self._ground, self._persist, self._ego_vehicle):
            state.reset()

    def default_intrinsics(self, height: int, width: int) -> np.ndarray:
        """K float64 3x3 assumed for an image of height x width pixels without calibration: square pixels,
        dimde_infer.camera.DEFAULT_FOV_DEG horizontally, principal point at the centre."""
        return camera.from_fov(height, width, camera.DEFAULT_FOV_DEG)

    @property
    def training_rows(self) -> int:
        """Rows of the training images (the manifest's training config; else the export height)."""
        m = self.bundle.manifest
        return int((m.training.get("config") or {}).get("height") or m.input_size.height)

    @property
    def training_focal(self) -> float:
        """The focal length (pixels of the training images) of the camera the bundle was trained for: its
        normalised fy x `training_rows`."""
        return float(self.bundle.manifest.intrinsics_norm[1][1]) * float(self.training_rows)

    def geometry_for(self, src_hw: tuple[int, int], K: np.ndarray | None = None) -> NetGeometry:
        """Net geometry for a source of src_hw pixels with intrinsics K (3x3, source pixels; None: the
        default camera) per EngineConfig.fit; the bundle's size when fixed-size."""
        m = self.bundle.manifest
        base = (m.input_size.height, m.input_size.width)
        if not m.dynamic_size:
            hw = base
        elif self.cfg.net_size is not None:
            hw = tuple(self.cfg.net_size)
        else:
            K = self.default_intrinsics(*src_hw) if K is None else K
            hw = fit_net_size(src_hw, base, self.cfg.fit, 32, K, self.training_focal,
                              FOCAL_MAX_ROWS * self.training_rows)
        return NetGeometry(hw[0], hw[1], m.iebins.stride)

    # ------------------------------------------------------------------ stages

    def preprocess(self, small_bgr: np.ndarray) -> np.ndarray:
        """Net-size BGR uint8 [H, W, 3] -> float32 [1, 3, H, W] RGB, (x / 255 - mean) / std (manifest)."""
        h, w = small_bgr.shape[:2]
        out = np.empty((1, 3, h, w), np.float32)
        planes = cv2.split(small_bgr)                 # B, G, R planes, no float HWC copy
        for c in range(3):                            # output channel c (RGB) is BGR plane 2 - c
            b = 2 - c
            np.multiply(planes[b], self._gain[b], out=out[0, c])
            np.subtract(out[0, c], self._offset[b], out=out[0, c])
        return out

    def _run(self, name: str, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        """Run one graph; outputs in contract order."""
        return self.sessions[name].run(None, feeds)

    def motion_size(self, src_hw: tuple[int, int]) -> tuple[int, int]:
        """Size (h, w) the motion masks are computed at for a source of src_hw pixels (imaging.motion_size),
        from the bundle's size or a fixed `net_size`, not the fit's: the focal fit's smaller net for a 16:9
        clip (224x128) had cut the flow to 448 px wide and the Udacity cars its raw masks cover 11 -> 5."""
        m = self.bundle.manifest
        ref = tuple(self.cfg.net_size) if self.cfg.net_size is not None else (m.input_size.height, m.input_size.width)
        return motion_size(src_hw, ref, self.cfg.motion_scale, self.cfg.motion_fit, self.cfg.motion.residual_step)

    def _motion(self, prev_img: np.ndarray | None, img: np.ndarray, K_motion: np.ndarray, clock: StageClock,
                depth: np.ndarray | None = None, front: MotionFront | None = None,
                road: RoadHint | None = None, net: NetGeometry | None = None) -> MotionResult | None:
        """Flow and moving objects from motion-size BGR frames, returned at the net size (None without
        a previous frame); depth float32 [H, W] (net size, metres, any global scale) turns on the
        depth-aware motion path; front: the pair's flow and ego-motion, timed where they were computed;
        road: the static depth's road plane for the half-line test's road bound; net: the geometry the
        frame was prepared for (default: the engine's current one, right in `prepare`)."""
        if prev_img is None:
            return None
        hw = img.shape[:2]
        if depth is not None and depth.shape != hw:
            depth = cv2.resize(depth, (hw[1], hw[0]), interpolation=cv2.INTER_LINEAR)
        res = estimate_motion(prev_img, img, K_motion, self.cfg.motion, self._flow, depth=depth, front=front,
                              road=road)
        g = self.geometry if net is None else net
        res = resize_motion(res, (g.height, g.width))
        front_ms = res.timings.get("flow", 0.0) + (res.timings.get("ego", 0.0) if front is not None else 0.0)
        if front is None:
            clock.add("flow", front_ms)
        clock.add("mask", res.timings.get("total", 0.0) - front_ms)
        clock.lap("_motion")
        return res

    def _dynamic(self, x: np.ndarray, motion: MotionResult, fill: np.ndarray) -> np.ndarray:
        """Dynamic net depth float32 [H, W] (metres) on M * I plus (u, v, mask) motion channels; with
        `dynamic_crop` only inside the objects' box, `fill` [H, W] (the static depth) elsewhere."""
        mask = motion.mask.astype(np.float32)[None, None]
        channels = motion_channels(motion, self.flow_scale)[None]
        # CPU only: on CUDA / TensorRT every new input shape costs an algorithm search / engine build
        crop = self.cfg.dynamic_crop and self.bundle.manifest.dynamic_size and \
            self.providers.get("dynamic_net") == "CPUExecutionProvider"
        box = crop_box(motion.mask, self.cfg.dynamic_margin) if crop else None
        if box is None:
            # Paper Sec. 3.1.1: D_dyn = Theta_dyn(M_dyn * I_r), flow cues as extra input channels
            feeds = {"image": np.ascontiguousarray(x * mask), "motion": channels}
            return self._run("dynamic_net", feeds)[1][0, 0]
        y0, y1, x0, x1 = box
        feeds = {"image": np.ascontiguousarray(x[..., y0:y1, x0:x1] * mask[..., y0:y1, x0:x1]),
                 "motion": np.ascontiguousarray(channels[..., y0:y1, x0:x1])}
        out = np.array(fill, dtype=np.float32, copy=True)
        out[y0:y1, x0:x1] = self._run("dynamic_net", feeds)[1][0, 0]
        return out

    def _foot_horizon(self, depth: np.ndarray, labels: np.ndarray, K_net: np.ndarray,
                      plane: GroundFit | None) -> np.ndarray | None:
        """Row (net pixels) of the road plane's vanishing line per column, float64 [W], for DSA's contact
        samples: the screening's plane, else one fitted in depth [H, W] (metres) without the objects;
        None without a plane or with `dsa.foot_horizon` off."""
        if not (self.cfg.use_dsa and self.cfg.dsa.foot_horizon):
            return None
        return road_horizon(depth, K_net, labels > 0, self.cfg.screen.ground, plane)

    def _composite(self, depth: np.ndarray, dyn: np.ndarray, labels: np.ndarray,
                   horizon: np.ndarray | None = None) -> tuple[np.ndarray, list[Any]]:
        """Objects' depth into `depth` [h, w]: DSA-aligned (beta D_dyn) or, with DSA off, D_dyn as is;
        horizon float [w]: the road's vanishing line (`_foot_horizon`) or None."""
        if self.cfg.use_dsa:
            # Paper Sec. 3.4: D_aligned(o) = beta_o D_dyn(o) replaces the static depth inside o
            # widths are pixels of a 640-wide image, scaled to this net width as in training (L_scale)
            out, scales = align_objects(depth, dyn, labels, self.cfg.dsa.scaled(depth.shape[1] / DSA_REFERENCE_WIDTH),
                                        horizon)
            if self.cfg.dsa_hole_tol is not None:      # only where the static depth dug a hole (dsa.keep_unless_hole)
                out, scales = keep_unless_hole(depth, out, labels, scales, self.cfg.dsa_hole_tol)
            return out.astype(np.float32), list(scales)
        inside = labels > 0
        return np.where(inside, dyn, depth).astype(np.float32), []

    def _iebins(self, context: np.ndarray, hidden: np.ndarray, depth_lr: np.ndarray,
                dyn_lr: np.ndarray | None, labels_lr: np.ndarray | None,
                clock: StageClock, flags: list[str]) -> tuple[np.ndarray, np.ndarray] | None:
        """T refinement steps at 1/r with DSA between steps: (D_T, sigma_T) float32 [1, 1, h, w], or None on NaN."""
        centres, width = initial_bins(depth_lr, self.ieb_cfg)
        depth_t = sigma_t = None
        for t in range(1, self.iterations + 1):
            _prob, depth_t, sigma_t, hidden = self._run(
                "iebins_step", {"context": context, "hidden": hidden, "centres": centres})
            clock.lap(f"iebins_{t}")
            if not _finite(depth_t, sigma_t, hidden):
                flags.append(f"nonfinite:iebins_step:{t}")
                return None
            if dyn_lr is not None and labels_lr is not None and self.cfg.use_dsa and self.cfg.dsa_between_steps:
                low = self.cfg.dsa.scaled(depth_t.shape[-1] / DSA_REFERENCE_WIDTH)
                aligned, _ = align_objects(depth_t[0, 0], dyn_lr, labels_lr, low)
                depth_t = aligned.astype(np.float32)[None, None]
                clock.lap("dsa")
            # IEBins rule 2: next bins centred on D_t, w' = min(w, max(kappa sigma, r_min D))
            centres, width = elastic_update(depth_t, sigma_t, width, self.ieb_cfg)
        return depth_t, sigma_t

    # ------------------------------------------------------------------ public

    def warmup(self, src_hw: tuple[int, int] | None = None, K: np.ndarray | None = None) -> None:
        """Run every graph once on zeros at the net size for a source of src_hw with intrinsics K (source
        pixels; None: the default camera) (first-call allocations out of the timed frames, and a smoke test
        of the bundle: BundleError if a graph fails); keeps no state."""
        g = self.geometry if src_hw is None else self.geometry_for(src_hw, K)
        x = np.zeros((1, 3, g.height, g.width), np.float32)
        try:
            outs = self._run("static_net", {"image": x})
            if len(outs) != 5:
                raise ValueError(f"static_net gave {len(outs)} outputs, the contract has 5")
            _disp, _depth, depth_lr, context, hidden = outs
            if self.iterations:
                centres, _ = initial_bins(np.clip(depth_lr, self.ieb_cfg.d_min, self.ieb_cfg.d_max), self.ieb_cfg)
                self._run("iebins_step", {"context": context, "hidden": hidden, "centres": centres})
            if self.cfg.use_dynamic:
                self._run("dynamic_net", {"image": x, "motion": np.zeros_like(x)})
        except Exception as exc:  # onnxruntime raises its own types for a graph that does not fit the contract
            raise BundleError(f"bundle {self.bundle.path}: smoke test failed ({type(exc).__name__}: "
                              f"{' '.join(str(exc).split())[:200]})") from None

    def run(self, frame_bgr: np.ndarray, prev_bgr: np.ndarray | None = None,
            K: np.ndarray | None = None) -> FrameResult:
        """Depth of one frame BGR uint8 [H, W, 3]; prev_bgr overrides the remembered previous frame.

        K: 3x3 intrinsics in pixels of this frame's size (None: `default_intrinsics`, square pixels at
        camera.DEFAULT_FOV_DEG).
        Same as `infer(prepare(...))`.
        """
        return self.infer(self.prepare(frame_bgr, prev_bgr, K))

    def prepare(self, frame_bgr: np.ndarray, prev_bgr: np.ndarray | None = None,
                K: np.ndarray | None = None) -> "PreparedFrame":
        """The CPU front half of `run` (resize, normalise, flow, ego-motion and, flow-only, the motion
        masks; no graph runs): call it in frame order, e.g. in a thread ahead of `infer`. Arguments as
        for `run`."""
        clock = StageClock()
        frame = as_frame(frame_bgr, "frame")
        src_hw = frame.shape[:2]
        K_src = self.default_intrinsics(*src_hw) if K is None else camera.check(K, "K")
        g = self.geometry_for(src_hw, K_src)
        if g != self.geometry:           # a new source size or camera (frames of one video keep theirs)
            self.geometry = g
        m_hw = self.motion_size(src_hw)
        K_motion = scale_intrinsics(K_src, src_hw, m_hw)
        small = _resize(frame, (g.height, g.width))
        x = self.preprocess(small)
        motion_img = small if m_hw == small.shape[:2] else _resize(frame, m_hw)
        prev_img = _resize(as_frame(prev_bgr, "previous frame"), m_hw) if prev_bgr is not None \
            else None if self._prev_motion is None else _resize(self._prev_motion, m_hw)
        self._prev_motion = motion_img
        gap_img = self._chain.step(prev_img, motion_img, self._mask_gap())
        clock.lap("preprocess")
        flags: list[str] = []
        if prev_img is None:
            flags.append("no_previous_frame")
        # with motion_depth the motion test needs the static net's depth, so only the flow and the
        # ego-motion run here (in the pipeline's prepare thread) and the rest waits for `infer`
        # so does the flow-only test with the road's bound, whose plane comes from the static depth
        motion = front = None
        if not (self.cfg.motion_depth or self.cfg.motion.ground_bound.enabled):
            motion = self._motion(prev_img, motion_img, K_motion, clock)
        elif prev_img is not None:
            front = motion_front(prev_img, motion_img, K_motion, self.cfg.motion, self._flow)
            clock.add("flow", front.flow_ms + front.ego_ms)
            clock.lap("_motion")
        gap_front = None
        if front is not None:
            self._chain.add_flow(front.flow)
        if gap_img is not None and front is not None:      # only on the road-bounded flow-only path
            composed = self._chain.composed_flow() if self.cfg.gap_flow == "composed" else None
            clock.lap("flow")                               # the composition is the gap pair's flow
            gap_front = motion_front(gap_img, motion_img, K_motion, self.cfg.motion, self._flow, composed,
                                     front.corners)     # the same current frame: its corners once
            clock.add("flow", gap_front.flow_ms + gap_front.ego_ms)
            clock.lap("_motion")
        road = None
        if self.cfg.ground.enabled and self.cfg.ground.use_travel:
            road = road_direction(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY), K_src, self.cfg.ground.horizon)
            clock.lap("horizon")
        return PreparedFrame(frame, K_src, K_motion, small, motion_img, prev_img, x, motion, front, flags, clock,
                             road=road, gap_motion_image=None if gap_front is None else gap_img,
                             gap_front=gap_front, geometry=g)

    def _depth_agrees(self, p: "PreparedFrame", static: list[np.ndarray] | None,
                      motion: MotionResult | None, clock: StageClock) -> tuple[bool, float | None]:
        """The depth gate (EngineConfig.depth_gate) on a frame whose masks wait for the static net: does
        its depth explain the t - 1 pair's flow (`motion.residual.depth_gate`), and the error; with
        --motion-depth (every frame depth-aware) only the error. Timed as 'mask'. Frames masked in
        `prepare` (no road bound) are not gated."""
        m = self.cfg.motion
        if not self.cfg.depth_gate.enabled or static is None or motion is not None or p.front is None \
                or p.prev_motion_image is None:
            return False, None
        hw = p.motion_image.shape[:2]         # the net's own depth: the road snapping is the test's
        depth = cv2.resize(static[1][0, 0], (hw[1], hw[0]), interpolation=cv2.INTER_LINEAR)
        gray = to_gray(p.motion_image) if m.aperture else None
        if self.cfg.motion_depth:
            verdict = False, depth_agreement(p.front.flow, p.K_motion, p.front.ego, m, gray, depth)
        else:
            verdict = depth_gate(p.front.flow, p.K_motion, p.front.ego, m, gray, depth, self.cfg.depth_gate)
        clock.lap("mask")
        return verdict

    def infer(self, p: "PreparedFrame") -> FrameResult:
        """The graph half of `run` on a `prepare`d frame: nets, IEBins, DSA, then the source size."""
        return finish(self.infer_nets(p), self.cfg.source_mask)

    def infer_nets(self, p: "PreparedFrame") -> NetFrame:
        """Nets, IEBins, DSA, temporal fusion and road scale of a `prepare`d frame, all at the net size
        (`finish.finish` brings it to the source size; it reads no engine state, so it may run elsewhere)."""
        clock, flags, x, motion = p.clock, list(p.flags), p.x, p.motion
        net = self.geometry if p.geometry is None else p.geometry
        clock.resume()
        static = self._static(x, clock, flags)
        K_net = scale_intrinsics(p.K_src, p.frame.shape[:2], x.shape[2:])
        # the road plane of the static depth (its road, never its objects) bounds the half-line test
        m = self.cfg.motion
        gated, depth_flow = self._depth_agrees(p, static, motion, clock)
        depth_aware = self.cfg.motion_depth or gated
        if depth_aware and not self.cfg.motion_depth:
            flags.append("depth_aware")        # frames.jsonl: the depth gate chose the depth-aware test
        joined = depth_aware and p.prev_motion_image is not None and m.depth_union and m.photometric
        wanted = m.ground_bound.enabled and (joined or (p.front is not None and motion is None))
        hint = bound_hint(static[1][0, 0], K_net, m.ground_bound) if wanted and static is not None else None
        pair_ego = None      # the pose of the masks' own pair where it is not motion.ego (the gap pair): the sky test's
        if depth_aware:
            # static net first: its net-size depth drives the rigid (depth-aware) motion test
            depth_m = None if static is None else road_snapped(static[1][0, 0], K_net, self.cfg.screen)
            motion = self._motion(p.prev_motion_image, p.motion_image, p.K_motion, clock, depth_m, p.front,
                                  road=hint, net=net)
            if gated and self.cfg.depth_gate.join_flow and p.gap_front is not None and motion is not None:
                flow_only = self._motion(p.gap_motion_image, p.motion_image, p.K_motion, clock, front=p.gap_front,
                                         road=hint, net=net)
                motion = joined_motion(motion, flow_only)
        elif p.front is not None and motion is None:      # flow only (oracle labels already there are kept)
            if p.gap_front is None:
                motion = self._motion(p.prev_motion_image, p.motion_image, p.K_motion, clock, front=p.front,
                                      road=hint, net=net)
            else:       # the mask from the t - gap pair; the flow and ego-motion downstream stay t - 1's
                motion = self._motion(p.gap_motion_image, p.motion_image, p.K_motion, clock, front=p.gap_front,
                                      road=hint, net=net)
                pair_ego = p.gap_front.ego
                motion = replace(motion, flow=resize_flow(p.front.flow, (net.height, net.width)),
                                 ego=replace(p.front.ego))
        plane = None                     # the screening's road plane, for the growth below
        if motion is not None and static is not None and motion.objects and self.cfg.screen.enabled:
            motion, plane = screen_motion(motion, static[1][0, 0], K_net, self.cfg.screen, pair_ego)
            clock.lap("screen")
        if self._last_image is None or p.prev_motion_image is None or \
                not np.array_equal(p.prev_motion_image, self._last_image):
            self._persist.reset()        # a jump in the video (or its start): nothing carried over
            self._fusion.reset()
            self._ego_vehicle.reset()
        self._last_image = p.motion_image
        vehicle = None
        if motion is not None and self.cfg.bonnet.enabled:
            hw = motion.flow.shape[:2]             # both images resampled alike, from the motion size
            vehicle = self._ego_vehicle.update(motion.flow, *(_resize(im, hw)
                                                              for im in (p.prev_motion_image, p.motion_image)))
            if vehicle is not None:
                motion = cut_out(motion, vehicle)
                flags.append("ego_vehicle")      # frames.jsonl: a bonnet is in view and left out
            clock.lap("bonnet")
        if motion is not None and self.cfg.persist.enabled:
            motion = self._persist.update(motion)
            clock.lap("persist")
        # after persistence, which so judges the detections themselves; the bonnet stays cut out
        if motion is not None and static is not None and motion.objects and grows(self.cfg.screen, depth_aware):
            motion = grow_motion(motion, static[1][0, 0], K_net, self.cfg.screen, plane)
            motion = motion if vehicle is None else cut_out(motion, vehicle)
            clock.lap("grow")
        depth_net, background, sigma_lr, scales, labels_net = self._net_depth(x, static, motion, clock, flags, net,
                                                                             K_net, plane)
        scale, temporal = 1.0, None
        if depth_net is None:
            self._fusion.reset()         # the carried depths would skip this frame
        elif self.cfg.temporal.enabled:
            depth_net, background, temporal = self._fuse(depth_net, background, motion, K_net, vehicle)
            clock.lap("temporal")
        if self.cfg.deblock and depth_net is not None:
            depth_net = deblock(depth_net)
            background = None if background is None else deblock(background)
            clock.lap("deblock")
        ground = None
        if self.cfg.ground.enabled and depth_net is not None:
            K_ground = scale_intrinsics(p.K_src, p.frame.shape[:2], depth_net.shape)
            ground, g_scale = self._ground.step(depth_net * np.float32(scale), K_ground, not_static(motion, vehicle),
                                                p.road, None if motion is None else motion.ego)
            flags.extend([] if ground["found"] else ["no_ground_plane"])
            scale *= g_scale
            clock.lap("ground")
        if scale != 1.0 and depth_net is not None:
            depth_net = depth_net * np.float32(scale)
            background = None if background is None else background * np.float32(scale)
            sigma_lr = None if sigma_lr is None else sigma_lr * np.float32(scale)
        return NetFrame(p.frame, p.K_src, (net.height, net.width), depth_net, background, sigma_lr, motion,
                        labels_net, scales, scale, self.iterations, clock, flags, ground, temporal, depth_flow)

    def _fuse(self, depth: np.ndarray, background: np.ndarray | None, motion: MotionResult | None,
              K_net: np.ndarray, vehicle: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None, dict[str, Any]]:
        """Temporal fusion of net-size depth [H, W] (metres), the movers and the ego vehicle (bool [H, W]
        or None) left as they are: (fused depth, background moved alike, record)."""
        fused, record = self._fusion.update(depth, None if motion is None else motion.flow,
                                            not_static(motion, vehicle),
                                            None if motion is None else motion.ego, K_net)
        if background is not None:
            good = np.isfinite(depth) & (depth > 0)
            background = (background * np.where(good, fused / np.where(good, depth, 1), 1)).astype(np.float32)
        return fused, background, record

    def restore_clip(self, record: Mapping[str, Any]) -> None:
        """Continue a clip after the frame whose frames.jsonl record this is: the road-plane scale's
        running state (the one cross-frame state that the replayed frames cannot rebuild)."""
        state = (record.get("ground") or {}).get("state")
        if isinstance(state, Mapping):
            self._ground.restore(state)

    def _static(self, x: np.ndarray, clock: StageClock, flags: list[str]) -> list[np.ndarray] | None:
        """Static net outputs (disp, depth, depth_lr, context, hidden) for x [1, 3, H, W]; None (flagged) on NaN."""
        outs = self._run("static_net", {"image": x})
        clock.lap("static")
        _disp, depth, depth_lr, context, hidden = outs
        if not _finite(depth, depth_lr, context, hidden):
            flags.append("nonfinite:static_net")
            return None
        return outs

    def _net_depth(self, x: np.ndarray, static: list[np.ndarray] | None, motion: MotionResult | None,
                   clock: StageClock, flags: list[str], g: NetGeometry, K_net: np.ndarray,
                   plane: GroundFit | None,
                   ) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None, list[Any], np.ndarray | None]:
        """Depth [H, W], the depth before objects were composited (None without objects), sigma [h, w] at
        the net size (metres), object scales, labels used; None on NaN.

        static: this frame's static net outputs (`_static`), None when they were not finite; g: the
        geometry the frame was prepared for; K_net 3x3 (net pixels) and the screening's road plane (or
        None) give DSA the road's horizon (`_foot_horizon`).
        """
        if static is None:
            return None, None, None, [], None
        _disp, depth, depth_lr, context, hidden = static
        depth2 = depth[0, 0]
        dyn = labels = None
        if self.cfg.use_dynamic and motion is not None and motion.objects:
            dyn = self._dynamic(x, motion, depth2)
            clock.lap("dynamic")
            if _finite(dyn):
                labels = motion.labels
            else:
                flags.append("nonfinite:dynamic_net")
                dyn = None
        sigma_lr = None
        if self.iterations > 0:
            dyn_lr = None if dyn is None else _resize(dyn, g.low)
            labels_lr = None if labels is None else labels_at(labels, g.low)
            refined = self._iebins(context, hidden, depth_lr, dyn_lr, labels_lr, clock, flags)
            if refined is not None:
                depth_t, sigma_t = refined
                # IEBins rule 3: D_final = depth * upsample_bilinear(D_T / depth_lr)
                ratio = (depth_t[0, 0] / np.maximum(depth_lr[0, 0], 1e-6)).astype(np.float32)
                depth2 = depth2 * cv2.resize(ratio, (g.width, g.height), interpolation=cv2.INTER_LINEAR)
                sigma_lr = sigma_t[0, 0]
                clock.lap("upsample")
        scales: list[Any] = []
        background = None
        if dyn is not None and labels is not None:
            background = depth2.astype(np.float32)
            depth2, scales = self._composite(depth2, dyn, labels, self._foot_horizon(depth2, labels, K_net, plane))
            clock.lap("dsa")
        return depth2.astype(np.float32), background, sigma_lr, scales, labels

