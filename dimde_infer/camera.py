"""Pinhole intrinsics: one home for K (3x3, pixels) that the runtime, the trainer and the exporter call.

Convention: pixel centres sit at integer coordinates (OpenCV's), so resizing an image by s maps a
coordinate x to (x + 0.5) s - 0.5, and the exact centre of a W-pixel row is (W - 1) / 2.
A camera with no calibration gets square pixels (fx = fy) from a stated horizontal field of view and
the principal point at the image centre.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError

# Horizontal field of view (degrees) assumed for a video that comes without intrinsics: a typical
# dash-cam / phone main camera at 16:9 (KITTI's colour camera is about 81 degrees, DDAD's front one 48).
DEFAULT_FOV_DEG = 70.0


MAX_PIXELS = 1e6   # no camera has focal lengths or a principal point beyond a million pixels


def from_params(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """K float64 [3, 3] (pixels) from focal lengths and principal point (pixels)."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def from_fov(height: int, width: int, fov_deg: float = DEFAULT_FOV_DEG) -> np.ndarray:
    """K float64 [3, 3] for an image (height, width) in pixels: square pixels, horizontal FOV in degrees,
    principal point at the centre."""
    if not 1.0 <= fov_deg <= 179.0:
        raise InputError(f"field of view must be in 1..179 degrees, got {fov_deg}")
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2.0)
    return from_params(f, f, (width - 1) / 2.0, (height - 1) / 2.0)


def check(k: object, where: str) -> np.ndarray:
    """Validated K float64 [3, 3]: finite, positive focal lengths, last row (0, 0, 1); InputError naming `where`."""
    try:
        k = np.asarray(k, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}: intrinsics must be a 3x3 matrix of numbers") from None
    if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise InputError(f"{where}: intrinsics must be a finite 3x3 matrix with positive focal lengths")
    if not np.allclose(k[2], (0.0, 0.0, 1.0)):
        raise InputError(f"{where}: intrinsics' last row must be 0 0 1")
    if np.abs(k).max() > MAX_PIXELS:
        raise InputError(f"{where}: intrinsics beyond {MAX_PIXELS:.0e} pixels")
    return k


FOV_LIMITS_DEG = (1.0, 179.0)   # a pinhole camera's field of view across the image, either axis


def check_for_frame(k: np.ndarray, hw: tuple[int, int], where: str) -> np.ndarray:
    """K with its principal point within one image size of the image (height, width) (pixels) and focal
    lengths that give a field of view of FOV_LIMITS_DEG across it, both axes; InputError otherwise (a
    principal point far outside the frame is a typo, and sends back-projected rays to infinity; a focal
    length of a pixel or of 10^5 is a typo or another image's)."""
    h, w = hw
    if not (-w <= k[0, 2] <= 2 * w and -h <= k[1, 2] <= 2 * h):
        raise InputError(f"{where}: principal point ({k[0, 2]:g}, {k[1, 2]:g}) lies far outside the "
                         f"{w}x{h} frame (intrinsics for another image size? give them in this video's pixels)")
    lo, hi = FOV_LIMITS_DEG
    for axis, size, f in (("horizontal", w, k[0, 0]), ("vertical", h, k[1, 1])):
        fov = math.degrees(2.0 * math.atan(0.5 * size / f))
        if not lo <= fov <= hi:
            raise InputError(f"{where}: fx, fy = {k[0, 0]:g}, {k[1, 1]:g} give a {axis} field of view of {fov:.1f} "
                             f"degrees across the {w}x{h} frame ({lo:g} to {hi:g} accepted; intrinsics for another "
                             f"image size?)")
    return k


def scale(k: np.ndarray, src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> np.ndarray:
    """K of an image src_hw (height, width) resized to dst_hw: f times s, c -> (c + 0.5) s - 0.5."""
    sy, sx = dst_hw[0] / src_hw[0], dst_hw[1] / src_hw[1]
    out = np.array(k, dtype=np.float64)
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[1, 1] *= sy
    out[0, 2] = (out[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (out[1, 2] + 0.5) * sy - 0.5
    return out


def crop(k: np.ndarray, x0: int, y0: int) -> np.ndarray:
    """K of the crop whose top-left pixel is (x0, y0) of the original image."""
    out = np.array(k, dtype=np.float64)
    out[0, 2] -= x0
    out[1, 2] -= y0
    return out


def aspect_crop(src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> tuple[int, int, int, int]:
    """The centred crop (y0, x0, h, w) of an image src_hw with the aspect ratio of dst_hw (pixels)."""
    return ratio_crop(src_hw, dst_hw[1] / dst_hw[0])


def ratio_crop(src_hw: tuple[int, int], target: float) -> tuple[int, int, int, int]:
    """The centred crop (y0, x0, h, w) of an image src_hw (pixels) with aspect ratio target = width / height."""
    h, w = src_hw
    if w / h > target:                       # too wide: trim the sides
        cw = max(1, int(round(h * target)))
        return 0, (w - cw) // 2, h, cw
    ch = max(1, int(round(w / target)))      # too tall: trim top and bottom
    return (h - ch) // 2, 0, ch, w


def normalised(k: np.ndarray, height: int, width: int) -> list[list[float]]:
    """K (pixels of an image height x width) as normalised K (row 0 / W, row 1 / H), nested lists."""
    kn = np.array(k, dtype=np.float64)
    kn[0] /= width
    kn[1] /= height
    return kn.tolist()


@dataclass(frozen=True)
class UserIntrinsics:
    """Intrinsics a user gave: (fx, fy, cx, cy) in pixels of an image_size (width, height) image, when the
    JSON file states one (None: the video's own size), and where they came from."""

    values: tuple[float, float, float, float]
    source: str
    image_size: tuple[int, int] | None = None


def read_intrinsics(text: str) -> UserIntrinsics:
    """`fx,fy,cx,cy` (pixels), a JSON file or KITTI's calib_cam_to_cam.txt -> UserIntrinsics; InputError if bad.

    JSON: {"fx", "fy", "cx", "cy"} or {"K": 3x3}, or Open3D's {"intrinsic_matrix": 9 values
    column-major}; optional "width" and "height" (pixels) name the image the values are for
    (`for_image` then rescales them to the video's size, or refuses another aspect ratio). A `.txt` file
    is read as KITTI raw's calib_cam_to_cam.txt: P_rect_02 and its image size S_rect_02.
    """
    path = Path(text)
    if path.suffix.lower() == ".txt":                        # KITTI raw: calib_cam_to_cam.txt, camera 02
        if not path.is_file():
            raise InputError(f"--intrinsics file {path} does not exist")
        k, size = kitti_rect_intrinsics(path)
        return UserIntrinsics((k[0, 0], k[1, 1], k[0, 2], k[1, 2]), f"file {path} (P_rect_02)", size)
    if text.lower().endswith(".json") or path.is_file():
        vals, size = _intrinsics_from_json(path)
        return UserIntrinsics(vals, f"file {path}", size)
    parts = text.split(",")
    try:
        vals = tuple(float(v) for v in parts)
    except ValueError:
        raise InputError(f"bad --intrinsics {text!r}: expected fx,fy,cx,cy (pixels), a JSON file or a "
                         "KITTI calib_cam_to_cam.txt") from None
    if len(vals) != 4:
        raise InputError(f"bad --intrinsics {text!r}: expected 4 numbers fx,fy,cx,cy (pixels)")
    _check_focal(vals, text)
    return UserIntrinsics((vals[0], vals[1], vals[2], vals[3]), "command line")


def kitti_rect_intrinsics(path: Path, cam_id: str = "02") -> tuple[np.ndarray, tuple[int, int] | None]:
    """K 3x3 (pixels of the rectified image) from P_rect_<cam_id> of a KITTI calib_cam_to_cam.txt, and that
    image's (width, height) from S_rect_<cam_id> (None without the line); InputError if unreadable."""
    try:
        lines = Path(path).read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        raise InputError(f"{path}: cannot read KITTI calibration") from None
    rows = {line.split(":", 1)[0]: line.split(":", 1)[1] for line in lines if ":" in line}

    def numbers(key: str, count: int) -> np.ndarray | None:
        """The count numbers of line `key`, None if absent."""
        if key not in rows:
            return None
        try:
            values = np.array([float(v) for v in rows[key].split()], dtype=np.float64)
        except ValueError:
            raise InputError(f"{path}: bad numbers in {key}") from None
        if values.size != count:
            raise InputError(f"{path}: {key} must hold {count} numbers, found {values.size}")
        return values

    p = numbers(f"P_rect_{cam_id}", 12)
    if p is None:
        raise InputError(f"{path}: no P_rect_{cam_id} line (intrinsics missing)")
    size = numbers(f"S_rect_{cam_id}", 2)
    return check(p.reshape(3, 4)[:, :3], str(path)), None if size is None else (int(size[0]), int(size[1]))


def parse_intrinsics(text: str) -> tuple[tuple[float, float, float, float], str]:
    """`fx,fy,cx,cy` or a JSON file -> ((fx, fy, cx, cy), description), the values as given: a JSON's
    width / height are not applied here (`read_intrinsics` + `for_image` rescale or refuse by them)."""
    user = read_intrinsics(text)
    return user.values, user.source


RESIZE_ROUNDING_PX = 1.0    # a resize of the calibrated image: both sides one scale's image, within this (px)


def for_image(user: UserIntrinsics, hw: tuple[int, int]) -> tuple[np.ndarray, str]:
    """K 3x3 (pixels of an image hw = (height, width)) from user intrinsics and its description: rescaled
    when the video is a resize of the image they are for (each side the other's scale, up to rounding);
    InputError otherwise (another aspect ratio: a crop, padding or another camera)."""
    k = from_params(*user.values)
    if user.image_size is None or tuple(user.image_size) == (hw[1], hw[0]):
        return k, user.source
    iw, ih = user.image_size
    h, w = hw
    # one scale must give both sides up to rounding: the scales each side allows overlap
    r = RESIZE_ROUNDING_PX
    if max((w - r) / iw, (h - r) / ih) > min((w + r) / iw, (h + r) / ih):
        raise InputError(f"--intrinsics {user.source.removeprefix('file ')}: calibrated for a {iw}x{ih} image, "
                         f"the video is {hw[1]}x{hw[0]} (another aspect ratio: a crop or another camera; "
                         f"give them in this video's pixels)")
    return scale(k, (ih, iw), hw), f"{user.source} (scaled from {iw}x{ih})"


def _check_focal(vals: tuple[float, ...], what: str) -> None:
    """InputError unless fx, fy > 0 and all four values finite."""
    if not all(math.isfinite(v) for v in vals) or vals[0] <= 0 or vals[1] <= 0:
        raise InputError(f"bad intrinsics {what}: fx, fy must be positive and all values finite")


def _intrinsics_from_json(path: Path) -> tuple[tuple[float, float, float, float], tuple[int, int] | None]:
    """Read (fx, fy, cx, cy) and the optional (width, height) from a JSON intrinsics file (see read_intrinsics)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"--intrinsics file {path} does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"--intrinsics file {path}: cannot read it as JSON ({type(exc).__name__}; a KITTI "
                         f"calibration must be named *.txt)") from None
    try:
        if all(k in data for k in ("fx", "fy", "cx", "cy")):
            vals = tuple(float(data[k]) for k in ("fx", "fy", "cx", "cy"))
        elif "K" in data:
            K = np.asarray(data["K"], dtype=np.float64).reshape(3, 3)
            vals = (K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        elif "intrinsic_matrix" in data:
            K = np.asarray(data["intrinsic_matrix"], dtype=np.float64).reshape(3, 3).T  # column-major
            vals = (K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        else:
            raise KeyError("fx/fy/cx/cy, K or intrinsic_matrix")
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"--intrinsics file {path}: expected fx, fy, cx, cy, K or intrinsic_matrix ({exc})") from None
    vals = tuple(float(v) for v in vals)
    _check_focal(vals, str(path))
    return (vals[0], vals[1], vals[2], vals[3]), _image_size(data, path)


def _image_size(data: dict, path: Path) -> tuple[int, int] | None:
    """(width, height) pixels from an intrinsics JSON's "width" / "height", None when it has neither."""
    w, h = data.get("width"), data.get("height")
    if w is None and h is None:
        return None

    def whole(v: Any) -> bool:
        """A positive whole pixel count (an int or an integral float, not a bool)."""
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0 \
            and float(v).is_integer()

    if not (whole(w) and whole(h)):
        raise InputError(f"--intrinsics file {path}: \"width\" and \"height\" must both be positive whole pixel "
                         f"counts, got {w!r} x {h!r}")
    return int(w), int(h)
