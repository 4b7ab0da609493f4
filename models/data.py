"""Training data: clips from a video, a folder of frames, the KITTI raw layout or a ground-truth
sequence, and a torch Dataset of (I_{t-1}, I_t, I_{t+1}) triplets with intrinsics, motion channels
(from `dimde_infer.motion.estimate_motion`) and augmentation.

Frames are kept as BGR uint8 at the training size; intrinsics K are 3x3 in pixels of the frames they
belong to (Monodepth2 convention: normalised K has row 0 divided by W and row 1 by H).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from dimde_infer import camera, imaging
from dimde_infer.errors import InputError
from dimde_infer.motion import FlowEstimator, MotionConfig, MotionResult, estimate_motion, motion_channels
from dimde_infer.sources import (IMAGE_EXTENSIONS, ImageFolderSource, SourceOptions, StreamBrokenError,
                                 VideoSource, natural_key, read_image)

from .stream import StreamConfig, nominal_k, render_triplet, stream_seed

MIN_FRAMES = 3


@dataclass
class Clip:
    """One sequence of frames: BGR uint8 [F, H, W, 3] at the training size (or files read on demand).

    Source frames are cropped to the training aspect ratio (centred, `crop` = (y0, x0, h, w) in source
    pixels) and then resized, so pixels stay square; K follows both steps (dimde_infer.camera).
    """

    name: str
    k: np.ndarray                          # float64 [3, 3], pixels of the training size
    size: tuple[int, int]                  # (height, width) of the frames served
    frames: np.ndarray | None = None       # uint8 [F, H, W, 3] BGR when preloaded
    files: list[Path] = field(default_factory=list)  # image files when read on demand
    source_size: tuple[int, int] = (0, 0)  # (height, width) of the original frames
    crop: tuple[int, int, int, int] | None = None    # (y0, x0, h, w) of the source kept, None: all
    depth: np.ndarray | None = None        # float32 [F, H, W] ground-truth depth (metres, 0 invalid)
    gt_labels: np.ndarray | None = None    # uint8 [F, H, W] ground-truth moving-object ids (0 static)

    def __len__(self) -> int:
        return len(self.frames) if self.frames is not None else len(self.files)

    def frame(self, i: int) -> np.ndarray:
        """Frame i as BGR uint8 [H, W, 3] at the training size."""
        if self.frames is not None:
            return self.frames[i]
        image = read_image(self.files[i])
        if image is None:
            raise InputError(f"{self.files[i]}: cannot decode image")
        return fit_frame(image, self.size, self.crop)


def resize_frame(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize BGR uint8 [h, w, 3] to size (height, width) (dimde_infer.imaging.resize)."""
    return imaging.resize(image, size)


def fit_frame(image: np.ndarray, size: tuple[int, int], box: tuple[int, int, int, int] | None) -> np.ndarray:
    """Crop image [h, w, ...] to box (y0, x0, h, w; None: whole) and resize it to size (height, width)."""
    if box is not None:
        y0, x0, h, w = box
        image = image[y0:y0 + h, x0:x0 + w]
    return resize_frame(image, size)


def fit_k(k_src: np.ndarray, src: tuple[int, int], out: tuple[int, int]) -> tuple[np.ndarray, tuple | None]:
    """(K at the training size, crop box or None) for source size src and training size out (pixels)."""
    box = camera.aspect_crop(src, out)
    if box == (0, 0, src[0], src[1]):
        return camera.scale(k_src, src, out), None
    return camera.scale(camera.crop(k_src, box[1], box[0]), box[2:], out), box


def k_from_params(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """K 3x3 (pixels) from focal lengths and principal point (pixels)."""
    return camera.from_params(fx, fy, cx, cy)


def _make_clip(name: str, frames: list[np.ndarray], k_src: np.ndarray, size: tuple[int, int] | None,
               depth: np.ndarray | None = None, labels: np.ndarray | None = None) -> Clip:
    """Clip from decoded source frames (BGR uint8) and K at the source size, fitted to size; GT depth
    float32 [F, h, w] and labels uint8 [F, h, w] at the source size are fitted with nearest neighbours."""
    if len(frames) < MIN_FRAMES:
        raise InputError(f"{name}: needs at least {MIN_FRAMES} frames, found {len(frames)}")
    src = frames[0].shape[:2]
    out = size or src
    k, box = fit_k(k_src, src, out)
    data = np.stack([fit_frame(f, out, box) for f in frames])

    def nearest(stack: np.ndarray | None) -> np.ndarray | None:
        if stack is None:
            return None
        y0, x0, h, w = box or (0, 0, src[0], src[1])
        return np.stack([cv2.resize(np.ascontiguousarray(a[y0:y0 + h, x0:x0 + w]), (out[1], out[0]),
                                    interpolation=cv2.INTER_NEAREST) for a in stack])

    return Clip(name=name, k=k, size=out, frames=data, source_size=src, crop=box, depth=nearest(depth),
                gt_labels=nearest(labels))


def _default_k(src: tuple[int, int], intrinsics: tuple[float, ...] | None) -> np.ndarray:
    """User intrinsics (fx, fy, cx, cy in source pixels) or square pixels at the default horizontal FOV."""
    if intrinsics is not None:
        return camera.check(k_from_params(*intrinsics), "--intrinsics")
    return camera.from_fov(src[0], src[1], camera.DEFAULT_FOV_DEG)


def read_video(path: str | Path, size: tuple[int, int] | None = None,
               intrinsics: tuple[float, ...] | None = None) -> Clip:
    """All frames of a video file (cv2/FFmpeg) resized to size (height, width); K from intrinsics or default."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such video file")
    try:
        frames = [f.image for f in VideoSource(path, SourceOptions())]
    except StreamBrokenError as exc:
        raise InputError(f"{path}: cannot read video ({exc})") from None
    if not frames:
        raise InputError(f"{path}: cannot read video (no frames)")
    return _make_clip(path.name, frames, _default_k(frames[0].shape[:2], intrinsics), size)


def image_files(folder: Path) -> list[Path]:
    """Image files of a folder in natural order ('2.png' before '10.png')."""
    return sorted((p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")
                   and p.suffix.lower() in IMAGE_EXTENSIONS), key=lambda p: natural_key(p.name))


def _folder_clip(folder: Path, name: str, k_src: np.ndarray | None, size: tuple[int, int] | None,
                 intrinsics: tuple[float, ...] | None, preload_limit: int) -> Clip:
    """Clip from an image folder; K at source size (None: intrinsics or default); lazy past preload_limit."""
    source = ImageFolderSource(folder, SourceOptions())
    src = source.size
    if len(source.files) < MIN_FRAMES:
        raise InputError(f"{name}: needs at least {MIN_FRAMES} frames, found {len(source.files)}")
    k_src = _default_k(src, intrinsics) if k_src is None else k_src
    if len(source.files) > preload_limit:
        out = size or src
        k, box = fit_k(k_src, src, out)
        return Clip(name=name, k=k, size=out, files=list(source.files), source_size=src, crop=box)
    try:
        frames = [f.image for f in source]
    except StreamBrokenError as exc:
        raise InputError(str(exc)) from None
    return _make_clip(name, frames, k_src, size)


def read_folder(path: str | Path, size: tuple[int, int] | None = None,
                intrinsics: tuple[float, ...] | None = None, preload_limit: int = 5000) -> Clip:
    """A folder of frames in natural order, resized to size (height, width); K from intrinsics or default."""
    path = Path(path)
    if not path.is_dir():
        raise InputError(f"{path}: no such folder")
    return _folder_clip(path, path.name, None, size, intrinsics, preload_limit)


def kitti_drives(path: Path) -> list[Path]:
    """Drive folders (holding image_02/data) at, or up to two levels below, path."""
    if (path / "image_02" / "data").is_dir():
        return [path]
    found = [p.parent.parent for p in sorted(path.glob("*/image_02/data")) + sorted(path.glob("*/*/image_02/data"))
             if p.is_dir()]
    return sorted(set(found), key=lambda p: natural_key(str(p)))


def read_kitti(path: str | Path, size: tuple[int, int] | None = None, preload_limit: int = 5000) -> list[Clip]:
    """Every drive of a KITTI raw layout (date/drive/image_02/data/*.png, date/calib_cam_to_cam.txt)."""
    path = Path(path)
    if not path.is_dir():
        raise InputError(f"{path}: no such folder")
    drives = kitti_drives(path)
    if not drives:
        raise InputError(f"{path}: no KITTI drive (image_02/data) found")
    clips = []
    for drive in drives:
        calib = next((c / "calib_cam_to_cam.txt" for c in (drive, drive.parent)
                      if (c / "calib_cam_to_cam.txt").is_file()), None)
        if calib is None:
            raise InputError(f"{drive}: calib_cam_to_cam.txt not found beside or above the drive "
                             f"(intrinsics missing)")
        clips.append(_folder_clip(drive / "image_02" / "data", drive.name, camera.kitti_rect_intrinsics(calib)[0],
                                  size, None, preload_limit))
    return clips


def read_gt_sequence(path: str | Path, size: tuple[int, int] | None = None) -> Clip:
    """A ground-truth sequence folder (dimde-synth output): its frames/ and the K of gt.npz."""
    path = Path(path)
    gt = path / "gt.npz"
    if not gt.is_file() or not (path / "frames").is_dir():
        raise InputError(f"{path}: not a ground-truth sequence (needs frames/ and gt.npz)")
    try:
        with np.load(gt) as data:
            k = data["K"] if "K" in data.files else None
    except (OSError, ValueError) as exc:
        raise InputError(f"{gt}: cannot read ({exc})") from None
    k = camera.check(k, f"{gt} (key K)")
    source = ImageFolderSource(path / "frames", SourceOptions())
    try:
        frames = [f.image for f in source]
        with np.load(gt) as data:
            depth = data["depth"].astype(np.float32) if "depth" in data.files else None
            labels = data["dynamic"].astype(np.uint8) if "dynamic" in data.files else None
    except StreamBrokenError as exc:
        raise InputError(str(exc)) from None
    for name, a in (("depth", depth), ("dynamic", labels)):
        if a is not None and a.shape != (len(frames),) + frames[0].shape[:2]:
            raise InputError(f"{gt}: {name} has shape {a.shape}, frames are {len(frames)} x {frames[0].shape[:2]}")
    return _make_clip(path.name, frames, k, size, depth, labels)


def open_clips(path: str | Path, size: tuple[int, int] | None = None,
               intrinsics: tuple[float, ...] | None = None) -> list[Clip]:
    """Clips from one data path: a video file, a GT sequence, a KITTI raw layout or a folder of frames.

    intrinsics (fx, fy, cx, cy in pixels of the source frames) apply to videos and plain folders;
    KITTI and GT sequences carry their own.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: data path not found")
    if path.is_file():
        return [read_video(path, size, intrinsics)]
    if (path / "gt.npz").is_file():
        return [read_gt_sequence(path, size)]
    if kitti_drives(path):
        return read_kitti(path, size)
    if not image_files(path):
        raise InputError(f"{path}: no video, frames, ground-truth sequence or KITTI drive found")
    return [read_folder(path, size, intrinsics)]


@dataclass(frozen=True)
class AugmentConfig:
    """Training augmentation (Paper Sec. 4.1: flips, colour jitter, random crops); probabilities in [0, 1]."""

    flip_prob: float = 0.5
    jitter_prob: float = 0.8
    brightness: float = 0.2       # factor in [1 - b, 1 + b]
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.05             # shift in turns of the colour wheel, [-h, h]
    crop_prob: float = 0.5
    max_rescale: float = 1.15     # zoom in by up to this factor, then crop back to the training size
    # widen by a log-uniform factor in [1, max_stretch] (pixels become non-square, fx / fy = factor), then
    # crop back: the squash the runtime's `--fit squash` gives a taller source (16:9 into a 10:3 net: 1.9,
    # 4:3: 2.5), which square-pixel training frames never show
    stretch_prob: float = 0.0
    max_stretch: float = 2.5
    # camera-like degradations of the nets' inputs (rendered frames are sharper and cleaner than video)
    blur_prob: float = 0.0
    max_blur_sigma: float = 1.2   # pixels of the training size
    noise_prob: float = 0.0
    max_noise: float = 0.03       # Gaussian noise sigma, in [0, 1] intensity units
    # camera exposure and tone curve: a gain log-uniform in [1 / max_exposure, max_exposure], clipped at
    # white, then a gamma log-uniform in [1 / max_gamma, max_gamma]. Real driving frames clip the sky and
    # sunlit road (6-15% of the KITTI pixels at white, 0.3% of the generator's), and a net that never saw
    # a clipped road calls it sky: the shipped model's KITTI / DGP / stereo frames all scored better when
    # darkened by 0.7 before the net (Abs Rel 0.23 -> 0.18 on KITTI 000002)
    exposure_prob: float = 0.0
    max_exposure: float = 2.0
    max_gamma: float = 1.5

    def __post_init__(self) -> None:
        """One-line errors for ranges that cannot be drawn from."""
        if self.max_exposure < 1.0 or self.max_gamma < 1.0:
            raise InputError(f"augment: max_exposure ({self.max_exposure}) and max_gamma ({self.max_gamma}) must be >= 1")

    @classmethod
    def off(cls) -> "AugmentConfig":
        """No augmentation (evaluation and tests)."""
        return cls(flip_prob=0.0, jitter_prob=0.0, crop_prob=0.0, blur_prob=0.0, noise_prob=0.0, exposure_prob=0.0)


def exposure(images: list[np.ndarray], rng: np.random.Generator, cfg: AugmentConfig) -> list[np.ndarray]:
    """Random exposure gain (clipped at white) and gamma, the same draw for the triplet, on RGB float32
    [H, W, 3] in [0, 1]; the images unchanged when not drawn."""
    if cfg.exposure_prob <= 0 or rng.random() >= cfg.exposure_prob:   # off: no draw, so older recipes'
        return images                                                  # later random draws are unchanged
    gain = float(np.exp(rng.uniform(-np.log(cfg.max_exposure), np.log(cfg.max_exposure))))
    gamma = float(np.exp(rng.uniform(-np.log(cfg.max_gamma), np.log(cfg.max_gamma))))
    return [np.power(np.clip(im * gain, 0.0, 1.0), gamma).astype(np.float32) for im in images]


def degrade(images: list[np.ndarray], rng: np.random.Generator, cfg: AugmentConfig) -> list[np.ndarray]:
    """Random Gaussian blur and noise (the same draw for the triplet) on RGB float32 [H, W, 3] in [0, 1]."""
    sigma = rng.uniform(0.3, cfg.max_blur_sigma) if rng.random() < cfg.blur_prob else 0.0
    noise = rng.uniform(0.0, cfg.max_noise) if rng.random() < cfg.noise_prob else 0.0
    if sigma == 0.0 and noise == 0.0:
        return images
    out = []
    for im in images:
        x = cv2.GaussianBlur(im, (0, 0), sigma) if sigma > 0 else im
        if noise > 0:
            x = np.clip(x + rng.normal(0.0, noise, x.shape).astype(np.float32), 0.0, 1.0)
        out.append(x.astype(np.float32))
    return out


@dataclass(frozen=True)
class AspectConfig:
    """Optimiser steps at other aspect ratios, square pixels: a `share` of the steps (drawn per step, so a
    batch is one size) trains at one of `sizes` (height, width pixels, multiples of 32) instead of the
    training size. Real clips are then cropped to that aspect about their centre and generator items
    rendered at it (the template's horizontal field of view), for a net that is to run on taller cameras
    at their own aspect (the runtime's `--fit aspect`). With `squash` those items are then resized to the
    training size (sizes at least that, any multiple): the runtime's `--fit squash` of such a camera. Rounds
    trained either way (runs V, AA, AB, docs/figures/snapshots.md) scored worse on the real frames; the
    shipped recipe leaves it off."""

    sizes: tuple[tuple[int, int], ...] = ()
    share: float = 0.0
    # serve those steps' items squashed to the training size instead (square pixels at the size's aspect,
    # then resized to the net's shape, K's fx and fy apart): the view the runtime's `--fit squash`
    # gives the net of a 16:9 or 4:3 camera; the sizes need not be multiples of 32 then
    squash: bool = False

    def __post_init__(self) -> None:
        """Sizes as (height, width) tuples (multiples of 32 unless squashed); one-line errors for values
        that cannot work."""
        if not isinstance(self.squash, bool):
            raise InputError(f"aspects.squash must be true or false, got {self.squash!r}")
        if isinstance(self.share, bool) or not isinstance(self.share, (int, float)):
            raise InputError(f"aspects.share must be a number in [0, 1], got {self.share!r}")

        def whole(v: object) -> int:
            """A size entry as whole pixels: ints only (no bools, floats or strings)."""
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise TypeError(v)
            return int(v)

        try:
            sizes = tuple((whole(h), whole(w)) for h, w in self.sizes)
        except (TypeError, ValueError):
            raise InputError(f"aspects.sizes must be [height, width] pairs of whole pixels, got "
                             f"{[list(s) if isinstance(s, (list, tuple)) else s for s in self.sizes]}") from None
        if any(h <= 0 or w <= 0 for h, w in sizes):
            raise InputError(f"aspects.sizes must be positive, got {list(map(list, sizes))}")
        if not self.squash and any(h % 32 or w % 32 for h, w in sizes):
            raise InputError(f"aspects.sizes must be multiples of 32 (or aspects.squash true), got "
                             f"{list(map(list, sizes))}")
        if not 0.0 <= self.share <= 1.0:
            raise InputError(f"aspects.share must be in [0, 1], got {self.share}")
        object.__setattr__(self, "sizes", sizes)

    @property
    def active_sizes(self) -> tuple[tuple[int, int], ...]:
        """The sizes steps are drawn at: `sizes`, or none when `share` is 0."""
        return self.sizes if self.share > 0.0 else ()

    def size_at(self, seed: int, step: int, base: tuple[int, int]) -> tuple[int, int]:
        """(height, width) pixels that optimiser step `step` trains at: base, or one of `sizes` for a
        `share` of the steps (deterministic in seed and step, so a resumed run draws the same)."""
        if not self.active_sizes:
            return base
        rng = np.random.default_rng([seed, step, 0xA5])
        if rng.random() >= self.share:
            return base
        return self.sizes[int(rng.integers(len(self.sizes)))]


@dataclass(frozen=True)
class DataConfig:
    """Dataset settings: training size (pixels), augmentation, motion masks, flow scale."""

    height: int = 96
    width: int = 320
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    flow_scale: float = 10.0
    cache_motion: bool = True
    # clips with ground-truth moving-object ids (generator sequences) use them as M_dyn: the dynamic net
    # learns an object's depth from a correct mask (at run time its mask comes from the flow)
    gt_masks: bool = True
    stream: StreamConfig = field(default_factory=StreamConfig)   # generator items rendered on the fly
    aspects: AspectConfig = field(default_factory=AspectConfig)  # steps at other aspect ratios


@dataclass
class MotionSample:
    """Motion of frame t against t-1 at the training size: flow float32 [H, W, 2] (px), labels int32 [H, W]."""

    flow: np.ndarray
    labels: np.ndarray


def jitter_params(rng: np.random.Generator, cfg: AugmentConfig) -> tuple[float, float, float, float] | None:
    """Random (brightness, contrast, saturation, hue) for one triplet, or None (no jitter)."""
    if rng.random() >= cfg.jitter_prob:
        return None
    return (rng.uniform(1 - cfg.brightness, 1 + cfg.brightness), rng.uniform(1 - cfg.contrast, 1 + cfg.contrast),
            rng.uniform(1 - cfg.saturation, 1 + cfg.saturation), rng.uniform(-cfg.hue, cfg.hue))


def colour_jitter(rgb: np.ndarray, params: tuple[float, float, float, float]) -> np.ndarray:
    """Brightness, contrast, saturation, hue on RGB float32 [H, W, 3] in [0, 1]; same layout back."""
    b, c, s, h = params
    x = rgb * b
    grey = (x @ np.array([0.299, 0.587, 0.114], dtype=np.float32))[..., None]
    x = (x - grey.mean()) * c + grey.mean()
    grey = (x @ np.array([0.299, 0.587, 0.114], dtype=np.float32))[..., None]
    x = np.clip(grey + (x - grey) * s, 0.0, 1.0).astype(np.float32)
    if h != 0.0:
        hsv = cv2.cvtColor(x, cv2.COLOR_RGB2HSV)
        hsv[..., 0] = np.mod(hsv[..., 0] + 360.0 * h, 360.0)
        x = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    return np.clip(x, 0.0, 1.0).astype(np.float32)


def zoomed_size(hw: tuple[int, int], scale: tuple[float, float]) -> tuple[int, int]:
    """(H, W) pixels of an image hw zoomed by scale = (x, y) factors >= 1 (never smaller than hw)."""
    h, w = hw
    return max(h, int(round(h * scale[1]))), max(w, int(round(w * scale[0])))


def rescale_crop(images: list[np.ndarray], flow: np.ndarray, labels: np.ndarray, k: np.ndarray,
                 scale: tuple[float, float], x0: int, y0: int, depth: np.ndarray
                 ) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Zoom images [H, W, 3], flow [H, W, 2] (px), labels [H, W], GT depth float32 [H, W] (metres, nearest
    neighbour: a zoom changes the focal lengths, not the depth) by scale = (x, y) factors, crop back at
    (x0, y0); adjust K (fx and fy apart: unequal factors make the pixels non-square)."""
    h, w = labels.shape
    nh, nw = zoomed_size((h, w), scale)
    sx, sy = nw / w, nh / h

    def crop(a: np.ndarray) -> np.ndarray:
        return a[y0:y0 + h, x0:x0 + w]

    out = [crop(cv2.resize(im, (nw, nh), interpolation=cv2.INTER_LINEAR)) for im in images]
    fl = crop(cv2.resize(flow, (nw, nh), interpolation=cv2.INTER_LINEAR)) * np.array([sx, sy], np.float32)
    lab = crop(cv2.resize(labels, (nw, nh), interpolation=cv2.INTER_NEAREST))
    dep = crop(cv2.resize(depth, (nw, nh), interpolation=cv2.INTER_NEAREST))
    k2 = camera.crop(camera.scale(k, (h, w), (nh, nw)), x0, y0)
    return out, np.ascontiguousarray(fl), np.ascontiguousarray(lab), k2, np.ascontiguousarray(dep)


def squash(images: list[np.ndarray], flow: np.ndarray, labels: np.ndarray, k: np.ndarray, depth: np.ndarray,
           size: tuple[int, int]) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Resize images [h, w, 3], flow [h, w, 2] (px), labels [h, w] and GT depth float32 [h, w] (metres,
    nearest neighbour) to size (height, width) whatever its aspect, as the runtime's squash fit resizes a
    frame (area filter: the squashed sizes are at least the training size); K's fx and fy scale apart
    (non-square pixels)."""
    h, w = labels.shape
    hh, ww = size
    out = [imaging.resize(im, size, area_unless_growing=True) for im in images]
    fl = cv2.resize(flow, (ww, hh), interpolation=cv2.INTER_LINEAR) * np.array([ww / w, hh / h], np.float32)
    lab = cv2.resize(labels, (ww, hh), interpolation=cv2.INTER_NEAREST)
    dep = cv2.resize(depth, (ww, hh), interpolation=cv2.INTER_NEAREST)
    return out, np.ascontiguousarray(fl), lab, camera.scale(k, (h, w), size), dep


def hflip(images: list[np.ndarray], flow: np.ndarray, labels: np.ndarray, k: np.ndarray, depth: np.ndarray
          ) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mirror images, flow (u negated), labels and GT depth left-right; K's cx becomes (W - 1) - cx."""
    w = labels.shape[1]
    out = [np.ascontiguousarray(im[:, ::-1]) for im in images]
    fl = np.ascontiguousarray(flow[:, ::-1]) * np.array([-1.0, 1.0], np.float32)
    k2 = np.array(k, dtype=np.float64)
    k2[0, 2] = (w - 1) - k[0, 2]
    return out, fl, np.ascontiguousarray(labels[:, ::-1]), k2, np.ascontiguousarray(depth[:, ::-1])


def _to_chw(rgb: np.ndarray) -> torch.Tensor:
    """RGB float32 [H, W, 3] -> tensor [3, H, W]."""
    return torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1)))


class TripletDataset(Dataset):
    """Samples (I_{t-1}, I_t, I_{t+1}) from clips, with K, motion channels and labels for I_t.

    Items: every clip's frames 1..F-2, then `cfg.stream.slots` streamed generator items (models.stream).
    Item keys: index, or (index, step): the step seeds the augmentation and picks a streamed item's
    sequence. Sample dict: prev, target, next [3, H, W] RGB in
    [0, 1] (for the losses), prev_aug, target_aug, next_aug (colour-jittered, for the nets), K, K_inv
    [3, 3] (pixels), motion [3, H, W] (u / flow_scale, v / flow_scale, mask), mask [1, H, W],
    labels int64 [H, W], index, depth_gt float32 [1, H, W] (metres; 0 where unknown or no GT).
    """

    def __init__(self, clips: list[Clip], cfg: DataConfig, seed: int = 0,
                 sized: Mapping[tuple[int, int], list[Clip]] | None = None) -> None:
        """clips at the training size; sized: the same clips opened at each of cfg.aspects.sizes."""
        if not clips and not cfg.stream.slots:
            raise InputError("no training clips")
        self.clips, self.cfg, self.seed = clips, cfg, seed
        self.sized = {(cfg.height, cfg.width): clips, **(sized or {})}
        for size in cfg.aspects.active_sizes:
            if cfg.aspects.squash and (size[0] < cfg.height or size[1] < cfg.width):
                raise InputError(f"aspect size {size[1]}x{size[0]}: squashed sizes must be at least the training "
                                 f"size {cfg.width}x{cfg.height} (the runtime only ever shrinks a frame to the net)")
            if [len(c) for c in self.sized.get(size, [])] != [len(c) for c in clips]:
                raise InputError(f"aspect size {size[1]}x{size[0]}: the clips opened at it differ from the "
                                 "training size's")
        self.items = [(c, t) for c, clip in enumerate(clips) for t in range(1, len(clip) - 1)]
        if not self.items and not cfg.stream.slots:
            raise InputError(f"no clip has at least {MIN_FRAMES} frames")
        # items with ground-truth depth (the supervised prior trains on these): generator clips, then the
        # streamed generator's slots (indices after the clips' items)
        self.gt_items = [i for i, (c, _) in enumerate(self.items) if clips[c].depth is not None]
        self.gt_items += list(range(len(self.items), len(self.items) + cfg.stream.slots))
        self._motion: dict[tuple[int, tuple[int, int]], MotionSample] = {}   # (item, size)
        self._flow: FlowEstimator | None = None  # created on first use (cv2 objects do not pickle to workers)

    def __len__(self) -> int:
        return len(self.items) + self.cfg.stream.slots

    def __getstate__(self) -> dict:
        """Pickle state for DataLoader workers, without the OpenCV flow object."""
        return {**self.__dict__, "_flow": None}

    def reference_k(self) -> np.ndarray:
        """K (pixels of the training size, float64 [3, 3]) of the camera the run trains for, which the
        runtime's focal fit shows every camera at: the element-wise median of the clips' K with, when the run
        streams or has no clip, the generator's nominal camera (the centre of its random cameras), each entry
        on its own (fx and fy may come from different clips where their pixel shapes differ). Not the first
        clip's: a run listing a random-camera sequence first recorded that camera."""
        ks = [c.k for c in self.clips]
        if self.cfg.stream.slots > 0 or not ks:
            ks.append(nominal_k((self.cfg.height, self.cfg.width)))
        return np.median(np.stack(ks), axis=0)

    def _clip_at(self, index: int, step: int) -> tuple[Clip, int]:
        """The clip of an item and its target frame: a clip's frame t, or the triplet the stream renders for
        this slot at optimiser step `step` (models.stream)."""
        size = self.size_at(step)
        if index < len(self.items):
            c, t = self.items[index]
            return self.sized[size][c], t
        seed = stream_seed(self.cfg.stream, self.seed, step, index - len(self.items))
        seq = render_triplet(self.cfg.stream, seed, self._render_size(size))
        return _make_clip(f"stream_{seed}", list(seq.frames), seq.K, size, seq.depth, seq.dynamic), 1

    def size_at(self, step: int) -> tuple[int, int]:
        """(height, width) pixels of optimiser step `step`'s items (cfg.aspects)."""
        return self.cfg.aspects.size_at(self.seed, step, (self.cfg.height, self.cfg.width))

    def _render_size(self, size: tuple[int, int]) -> tuple[int, int] | None:
        """Render size (height, width) of a streamed item served at `size`: the template's own at the
        training size (None), else `size` at the template's scale over the training size."""
        if size == (self.cfg.height, self.cfg.width):
            return None
        scale = self.cfg.stream.synth.width / self.cfg.width
        return int(round(size[0] * scale)), int(round(size[1] * scale))

    def motion(self, index: int, clip: Clip | None = None, t: int = 0) -> MotionSample:
        """Flow and object labels of I_t against I_{t-1} at the clip's size (the training size unless a
        clip is passed; a clip item's cached per size if configured; a streamed item passes its clip and t
        and is never cached)."""
        if clip is None and index < len(self.items):
            c, t = self.items[index]
            clip = self.clips[c]
        elif clip is None:
            clip, t = self._clip_at(index, 0)
        if (index, clip.size) in self._motion:
            return self._motion[(index, clip.size)]
        if self._flow is None:
            self._flow = FlowEstimator.for_config(self.cfg.motion)
        res = estimate_motion(clip.frame(t - 1), clip.frame(t), clip.k, self.cfg.motion, self._flow)
        sample = MotionSample(flow=res.flow.astype(np.float32), labels=res.labels.astype(np.int32))
        if self.cfg.cache_motion and index < len(self.items):
            self._motion[(index, clip.size)] = sample
        return sample

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, torch.Tensor]:
        index, aug_seed = (key, 0) if isinstance(key, (int, np.integer)) else key
        clip, t = self._clip_at(int(index), int(aug_seed))
        rng = np.random.default_rng([self.seed, int(index), int(aug_seed)])
        images = [cv2.cvtColor(clip.frame(i), cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
                  for i in (t - 1, t, t + 1)]
        mot = self.motion(int(index), clip, t)
        flow, labels, k = mot.flow, mot.labels, clip.k
        if clip.gt_labels is not None and self.cfg.gt_masks:
            labels = clip.gt_labels[t].astype(np.int32)
        h, w = labels.shape
        depth = clip.depth[t] if clip.depth is not None else np.zeros((h, w), np.float32)
        if self.cfg.aspects.squash and (h, w) != (self.cfg.height, self.cfg.width):
            images, flow, labels, k, depth = squash(images, flow, labels, k, depth, (self.cfg.height, self.cfg.width))
        images, flow, labels, k, depth = self._geometric(rng, images, flow, labels, k, depth)
        params = jitter_params(rng, self.cfg.augment)
        jittered = images if params is None else [colour_jitter(im, params) for im in images]
        jittered = degrade(exposure(jittered, rng, self.cfg.augment), rng, self.cfg.augment)
        mask = (labels > 0).astype(np.float32)
        augmented = MotionResult(flow=flow, residual=np.zeros_like(mask), mask=mask.astype(np.uint8),
                                 labels=labels, objects=[])
        motion = motion_channels(augmented, self.cfg.flow_scale)
        out = {name: _to_chw(im) for name, im in zip(("prev", "target", "next"), images)}
        out.update({f"{name}_aug": _to_chw(im) for name, im in zip(("prev", "target", "next"), jittered)})
        out.update(K=torch.from_numpy(k.astype(np.float32)),
                   K_inv=torch.from_numpy(np.linalg.inv(k).astype(np.float32)),
                   motion=torch.from_numpy(motion), mask=torch.from_numpy(mask[None]),
                   labels=torch.from_numpy(labels.astype(np.int64)), index=torch.tensor(int(index)),
                   depth_gt=torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32)[None]))
        return out

    def _geometric(self, rng: np.random.Generator, images: list[np.ndarray], flow: np.ndarray, labels: np.ndarray,
                   k: np.ndarray, depth: np.ndarray
                   ) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Random rescale and stretch + crop, then random horizontal flip (same for the triplet, flow, labels
        and K)."""
        aug = self.cfg.augment
        h, w = labels.shape
        zoom = rng.uniform(1.0, aug.max_rescale) if aug.max_rescale > 1.0 and rng.random() < aug.crop_prob else 1.0
        stretch = 1.0
        if aug.stretch_prob > 0.0 and aug.max_stretch > 1.0 and rng.random() < aug.stretch_prob:
            stretch = float(np.exp(rng.uniform(0.0, np.log(aug.max_stretch))))
        if zoom > 1.0 or stretch > 1.0:
            nh, nw = zoomed_size((h, w), (zoom * stretch, zoom))
            x0, y0 = int(rng.integers(0, nw - w + 1)), int(rng.integers(0, nh - h + 1))
            images, flow, labels, k, depth = rescale_crop(images, flow, labels, k, (zoom * stretch, zoom), x0, y0,
                                                          depth)
        if rng.random() < aug.flip_prob:
            images, flow, labels, k, depth = hflip(images, flow, labels, k, depth)
        return images, flow, labels, k, depth

