"""Per-frame output files: 16-bit KITTI depth PNG, float32 .npy, colour PNG, mask PNG, PLY, preview MP4.

Every file is written whole or not at all (temp file beside the target + rename, `dimde_infer.atomic`).
Depth arrays are float32 [H, W] metres at the source size with 0 = invalid.
"""
from __future__ import annotations

import contextlib

import io
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from .atomic import atomic_path, atomic_write_with
from .errors import DimdeError

KITTI_SCALE = 256.0
MAX_PNG_DEPTH_M = 65535.0 / KITTI_SCALE


def _write_bytes(target: Path, data: bytes) -> None:
    """Write bytes to target via temp file + rename (no fsync: the writer thread must keep up)."""
    atomic_write_with(target, lambda tmp: tmp.write_bytes(data))


# PNG row filter per content (OpenCV >= 4.10 exposes it; else libpng's adaptive choice): "up" suits smooth
# 16-bit depth (a 1280x720 depth map: 22 ms and 525 KiB against "sub"'s 25-27 ms and 640 KiB), "none"
# colour previews (both several times faster than the adaptive search at 1280x720, files about as small)
_PNG_FILTERS = {"up": "IMWRITE_PNG_FILTER_UP", "none": "IMWRITE_PNG_FILTER_NONE"}


def _encode_png(image: np.ndarray, compression: int = 1, png_filter: str | None = None) -> bytes:
    """PNG bytes of a uint8/uint16 image (grey [H, W] or BGR [H, W, 3]); png_filter "up" / "none" / None."""
    params = [cv2.IMWRITE_PNG_COMPRESSION, compression]
    flag = getattr(cv2, _PNG_FILTERS[png_filter], None) if png_filter else None
    if flag is not None and hasattr(cv2, "IMWRITE_PNG_FILTER"):
        params += [cv2.IMWRITE_PNG_FILTER, flag]
    ok, buf = cv2.imencode(".png", image, params)
    if not ok:
        raise OSError("PNG encoding failed")
    return buf.tobytes()


def valid_depth(depth: np.ndarray) -> np.ndarray:
    """Mask of valid depth pixels (finite and > 0): bool [H, W]."""
    return (depth > 0) & (depth < np.inf)          # NaN fails both


def depth_to_kitti_u16(depth: np.ndarray) -> np.ndarray:
    """Depth float32 [H, W] metres -> uint16 [H, W] = round(depth x 256), 0 = invalid, clipped at 65535."""
    good = valid_depth(depth)
    # in place on one float32 buffer (a 1280x720 frame: 1.3 ms against 9 ms through float64 temporaries);
    # depth x 256 is exact in float32, so the rounding is the same
    scaled = np.multiply(depth, np.float32(KITTI_SCALE), out=np.zeros(depth.shape, np.float32), where=good)
    np.clip(scaled, 0.0, 65535.0, out=scaled)
    out = np.rint(scaled, out=scaled).astype(np.uint16)
    out[good & (out == 0)] = 1  # a valid depth below 1/512 m must not read as invalid
    return out


def kitti_u16_to_depth(png: np.ndarray) -> np.ndarray:
    """uint16 [H, W] KITTI depth PNG values -> float32 [H, W] metres (0 stays 0 = invalid)."""
    return (png.astype(np.float32) / KITTI_SCALE).astype(np.float32)


def write_depth_png(path: Path, depth: np.ndarray) -> None:
    """Write depth float32 [H, W] metres as a 16-bit PNG, value = depth x 256 (KITTI), 0 = invalid."""
    _write_bytes(path, encode_depth_png(depth))


def encode_depth_png(depth: np.ndarray) -> bytes:
    """16-bit KITTI PNG bytes (depth x 256) of depth float32 [H, W] metres."""
    return _encode_png(depth_to_kitti_u16(depth), png_filter="up")


def encode_colour_png(image: np.ndarray) -> bytes:
    """PNG bytes of a BGR uint8 preview image."""
    return _encode_png(image, png_filter="none")


def read_depth_png(path: Path) -> np.ndarray | None:
    """Read a 16-bit KITTI depth PNG back to float32 [H, W] metres; None if missing or unreadable."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
    if img is None or img.dtype != np.uint16 or img.ndim != 2:
        return None
    return kitti_u16_to_depth(img)


def write_depth_npy(path: Path, depth: np.ndarray) -> None:
    """Write depth as float32 [H, W] metres in .npy format (0 = invalid)."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(depth, dtype=np.float32))
    _write_bytes(path, buf.getvalue())


@dataclass(frozen=True)
class ColourRange:
    """Fixed depth range (metres) of the colour map for a whole video: near = warm, far = cool."""

    near: float
    far: float

    def to_dict(self) -> dict[str, float]:
        """JSON-ready dict."""
        return {"near": self.near, "far": self.far}


def colour_range_from(depth: np.ndarray, low_pct: float = 2.0, high_pct: float = 98.0) -> ColourRange:
    """Colour range from the valid depth percentiles (metres) of one frame, to be kept for the video."""
    vals = depth[valid_depth(depth)]
    if vals.size == 0:
        return ColourRange(1.0, 100.0)
    near, far = np.percentile(vals, [low_pct, high_pct])
    near = float(max(near, 1e-3))
    far = float(max(far, near * 1.5))
    return ColourRange(near, far)


def colourise(depth: np.ndarray, rng: ColourRange, colormap: int = cv2.COLORMAP_TURBO) -> np.ndarray:
    """Depth float32 [H, W] metres -> BGR uint8 [H, W, 3]; inverse depth in the fixed range, near = warm.

    Invalid pixels are black. Inverse depth spreads the colours over the near field, where most detail is.
    """
    good = valid_depth(depth)
    lo, hi = 1.0 / rng.far, 1.0 / rng.near
    # in place on one float32 buffer: t = clip((1 / depth - lo) / (hi - lo), 0, 1) x 255, rounded
    t = np.divide(np.float32(1.0), depth, out=np.zeros(depth.shape, np.float32), where=good)
    t -= np.float32(lo)
    t *= np.float32(255.0 / (hi - lo))
    np.clip(t, 0.0, 255.0, out=t)
    t += np.float32(0.5)
    img = cv2.applyColorMap(t.astype(np.uint8), colormap)
    return cv2.bitwise_and(img, img, mask=good.view(np.uint8))          # invalid pixels black


def side_by_side(frame_bgr: np.ndarray, colour: np.ndarray) -> np.ndarray:
    """Input frame BGR uint8 [H, W, 3] and colour depth [H, W, 3] side by side: [H, 2W, 3]."""
    return np.concatenate([frame_bgr, colour], axis=1)


def write_colour_png(path: Path, image: np.ndarray) -> None:
    """Write a BGR uint8 image as PNG."""
    _write_bytes(path, encode_colour_png(image))


def write_bytes(path: Path, data: bytes) -> None:
    """Write encoded bytes to path whole or not at all (temp file + rename)."""
    _write_bytes(path, data)


MASK_LEVELS = 224   # distinct object values in a mask PNG (then they repeat)


def mask_value(label: int | np.ndarray) -> int | np.ndarray:
    """8-bit PNG value of object label k >= 1: 255 - ((k - 1) * 73 mod 224), so object 1 is white and
    neighbouring ids differ by 73 grey levels; 0 stays 0 (static)."""
    k = np.asarray(label, dtype=np.int64)
    v = np.where(k > 0, 255 - ((k - 1) * 73) % MASK_LEVELS, 0)
    return int(v) if v.ndim == 0 else v.astype(np.uint8)


def write_mask_png(path: Path, labels: np.ndarray) -> None:
    """Write object labels int [H, W] as a single-channel 8-bit PNG that a viewer shows: 0 (black) = static,
    mask_value(k) = moving object k."""
    _write_bytes(path, _encode_png(mask_value(labels)))


def overlay(frame_bgr: np.ndarray, labels: np.ndarray, alpha: float = 0.45) -> np.ndarray:
    """The frame BGR uint8 [H, W, 3] with each moving object (labels int [H, W], k > 0) tinted in its own
    colour and outlined: BGR uint8 [H, W, 3]."""
    out = frame_bgr.copy()
    ids = np.unique(labels[labels > 0])
    if ids.size == 0:
        return out
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_HSV)[:, 0]
    for k in ids:
        m = labels == k
        colour = lut[int(mask_value(int(k)))].astype(np.float32)
        out[m] = (out[m].astype(np.float32) * (1 - alpha) + colour * alpha + 0.5).astype(np.uint8)
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, contours, -1, tuple(int(c) for c in colour), 2)
    return out


def backproject(depth: np.ndarray, K: np.ndarray, step: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Valid pixels to camera points: (xyz float32 [N, 3] metres, bool mask [H', W'] of the kept pixels).

    K is 3x3 in pixels; every `step`-th row and column is used (H' = ceil(H / step)).
    """
    z = np.ascontiguousarray(depth[::step, ::step], dtype=np.float32)
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    # Pinhole: X = (u - cx) z / fx, Y = (v - cy) z / fy (pixel centres at integer coordinates)
    rays_x = ((np.arange(0, depth.shape[1], step, dtype=np.float32) - cx) / fx)[None, :]
    rays_y = ((np.arange(0, depth.shape[0], step, dtype=np.float32) - cy) / fy)[:, None]
    good = valid_depth(z)
    zg = z[good]
    xyz = np.empty((zg.size, 3), np.float32)
    xyz[:, 0] = (rays_x * z)[good]
    xyz[:, 1] = (rays_y * z)[good]
    xyz[:, 2] = zg
    return xyz, good


def ply_bytes(xyz: np.ndarray, rgb: np.ndarray) -> bytes:
    """Binary little-endian PLY of points xyz float32 [N, 3] (metres) and colours rgb uint8 [N, 3]."""
    n = xyz.shape[0]
    header = ("ply\nformat binary_little_endian 1.0\ncomment dimde depth point cloud (camera frame, metres)\n"
              f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    rec = np.empty((n, 15), np.uint8)  # 3 x float32 little-endian + 3 x uint8 per vertex
    rec[:, :12] = np.ascontiguousarray(xyz, dtype="<f4").view(np.uint8).reshape(n, 12)
    rec[:, 12:] = rgb
    return header.encode("ascii") + rec.tobytes()


def write_ply(path: Path, depth: np.ndarray, frame_bgr: np.ndarray, K: np.ndarray, step: int = 1) -> int:
    """Write the frame's point cloud (camera frame, metres, xyz + rgb) as binary PLY; returns the point count."""
    xyz, good = backproject(depth, K, step)
    rgb = frame_bgr[::step, ::step][good][:, ::-1]
    _write_bytes(path, ply_bytes(xyz, rgb))
    return int(xyz.shape[0])


@contextlib.contextmanager
def _quiet_opencv() -> Iterator[None]:
    """OpenCV's own log silenced for the block (its error lines when an encoder is missing)."""
    log = getattr(getattr(cv2, "utils", None), "logging", None)
    if log is None:
        yield
        return
    old = log.getLogLevel()
    log.setLogLevel(log.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        log.setLogLevel(old)


PREVIEW_CODECS = ("avc1", "mp4v")   # H.264 first; MPEG-4 Part 2 when OpenCV's FFmpeg has no H.264 encoder
CODEC_NAMES = {"avc1": "H.264", "mp4v": "MPEG-4 Part 2"}


class PreviewVideoWriter:
    """Preview MP4 of colour frames, written to a temp file and renamed onto `path` by `close()`."""

    def __init__(self, path: Path, fps: float, size_wh: tuple[int, int]) -> None:
        self.path = Path(path)
        self.size_wh = size_wh
        self.frames = 0
        self._ctx = atomic_path(self.path, suffix=".tmp.mp4")
        self._open = True
        self._writer: cv2.VideoWriter | None = None
        tmp = self._ctx.__enter__()
        self.codec = ""
        for codec in PREVIEW_CODECS:      # H.264 where this OpenCV build has an encoder, else MPEG-4 Part 2
            with _quiet_opencv():         # a missing encoder is expected here, not an error to print
                self._writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*codec), float(fps), size_wh)
            if self._writer.isOpened():
                self.codec = codec
                break
            self._writer.release()
        if not self.codec:
            self.abort()
            raise DimdeError(f"{self.path}: cannot open an MP4 writer (OpenCV/FFmpeg {', '.join(PREVIEW_CODECS)})")

    def write(self, image: np.ndarray) -> None:
        """Append one BGR uint8 frame [H, W, 3], resized to the size given at open if needed."""
        if (image.shape[1], image.shape[0]) != self.size_wh:
            image = cv2.resize(image, self.size_wh, interpolation=cv2.INTER_AREA)
        assert self._writer is not None
        self._writer.write(image)
        self.frames += 1

    def close(self) -> None:
        """Finish the file and rename it onto the target (nothing is written if no frame came)."""
        if not self._open:
            return
        if self.frames == 0:
            self.abort()
            return
        assert self._writer is not None
        self._writer.release()
        self._open = False
        self._ctx.__exit__(None, None, None)

    def abort(self) -> None:
        """Drop the temp file; the target is left as it was."""
        if not self._open:
            return
        if self._writer is not None:
            self._writer.release()
        self._open = False
        reason = OSError(f"{self.path}: preview aborted")
        self._ctx.__exit__(OSError, reason, None)  # atomic_path removes the temp file
