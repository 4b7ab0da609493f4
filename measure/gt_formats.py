"""Readers for real RGB + ground-truth depth frames: TUM / NYU / SUN RGB-D pairs and KITTI object + Velodyne.

Decoding (the data sets' own conventions; all depths returned in metres, 0 = invalid):
  * TUM RGB-D: uint16 PNG / 5000;
  * NYU Depth v2 raw: 16-bit PGM whose samples are LITTLE-endian despite the format, raw Kinect
    disparity: depth = 351.3 / (1092.5 - raw), raw = 2047 invalid;
  * SUN3D: uint16 PNG with bits rotated right by 3: mm = ((v >> 3) | (v << 13)) & 0xFFFF, / 1000;
  * KITTI object: Velodyne (x, y, z, reflectance) float32 points projected with
    P2 . R0_rect . Tr_velo_to_cam; depth = z of the rectified camera coordinates; the nearest point
    wins when several land on one pixel (about 5 % of pixels are valid).
  * TRI DGP (DDAD's format): LIDAR points (npz key `data`, X Y Z INTENSITY in the sensor frame)
    projected into CAMERA_01 with the per-datum world poses of the scene JSON,
    p_cam = inv(T_cam_world) . T_lidar_world . p_lidar, then the calibration's K.
  * stereo (pseudo-GT, `dimde_measure.stereo`): a rectified pair with calib.json (K, stereo_bf_px_m),
    depth = bf / SGBM disparity where the left-right and right-left matches agree.
Folder layouts: RGB-D pairs `<prefix>color.<ext>` + `<prefix>depth.<ext>` in one folder (the prefix
names the dataset, e.g. `TUM_color.png`), or `rgb|color/` + `depth/` sub-folders with equal file
stems; KITTI `[training/]{image_2,velodyne,calib}/<id>.*`. Intrinsics of RGB-D frames come from a
`camera_primesense.json` beside them (Open3D, column-major) or default to the PrimeSense
fx = fy = 525, cx = 319.5, cy = 239.5 scaled to the image size.
"""
from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from dimde_infer import camera
from dimde_infer.errors import InputError
from dimde_measure.metrics import MetricsConfig, crop_mask
from dimde_measure.stereo import find_stereo, looks_like_stereo, read_stereo_calib, stereo_depth

RGBD_FORMATS = ("tum", "nyu", "sun")
REAL_FORMATS = RGBD_FORMATS + ("kitti", "dgp", "stereo")
_IMAGE_EXT = (".png", ".jpg", ".jpeg", ".ppm", ".bmp")
_DEPTH_EXT = (".png", ".pgm")


@dataclass(frozen=True)
class GTSource:
    """Where one real frame lives: dataset name, frame name, colour path and depth (or Velodyne) path."""

    dataset: str
    name: str
    color: Path
    depth: Path
    calib: Path | None = None
    extra: tuple = ()                 # format-specific (DGP: lidar pose, camera pose, K as nested tuples)


@dataclass(frozen=True)
class GTFrame:
    """One real frame: image uint8 [H, W, 3] BGR, depth float32 [H, W] metres (0 invalid), K float64 3x3 pixels."""

    dataset: str
    name: str
    image_bgr: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    protocol: MetricsConfig


def protocol_for(dataset: str) -> MetricsConfig:
    """Evaluation protocol per dataset: KITTI cap 80 m + Garg crop; NYU cap 10 m + Eigen NYU crop; TUM / SUN cap 10 m."""
    if dataset == "kitti":
        return MetricsConfig.kitti()
    if dataset == "dgp":   # DDAD's protocol: cap 200 m, no crop
        return MetricsConfig(min_depth=1e-3, max_depth=200.0, crop="none")
    if dataset == "stereo":   # KITTI's crop; cap 50 m, where a KITTI-baseline disparity is still >= 7.6 px
        return MetricsConfig(min_depth=1e-3, max_depth=50.0, crop="garg")
    if dataset == "nyu":
        return MetricsConfig.nyu()
    return MetricsConfig(min_depth=1e-3, max_depth=10.0, crop="none")


def decode_tum(raw: np.ndarray) -> np.ndarray:
    """TUM uint16 [H, W] -> metres float32 (raw / 5000; 0 invalid)."""
    return (raw.astype(np.float32) / 5000.0).astype(np.float32)


def decode_sun(raw: np.ndarray) -> np.ndarray:
    """SUN3D uint16 [H, W] (bits rotated right by 3) -> metres float32 (0 invalid)."""
    v = raw.astype(np.uint32)
    mm = ((v >> 3) | (v << 13)) & 0xFFFF
    return (mm.astype(np.float32) / 1000.0).astype(np.float32)


def decode_nyu(raw: np.ndarray) -> np.ndarray:
    """NYU raw Kinect disparity uint16 [H, W] -> metres float32: 351.3 / (1092.5 - raw); 2047 and out-of-range -> 0."""
    r = raw.astype(np.float64)
    ok = (raw < 2047) & (r < 1092.5)
    depth = np.zeros(raw.shape, np.float32)
    depth[ok] = (351.3 / (1092.5 - r[ok])).astype(np.float32)
    return depth


def read_pgm16_le(path: Path) -> np.ndarray:
    """A binary 16-bit PGM whose samples are little-endian (NYU raw): uint16 [H, W]."""
    data = path.read_bytes()
    tokens: list[bytes] = []
    pos = 0
    while len(tokens) < 4:
        m = re.compile(rb"\s*(#[^\n]*\n\s*)*(\S+)").match(data, pos)
        if m is None:
            raise InputError(f"{path}: not a PGM file")
        tokens.append(m.group(2))
        pos = m.end()
    if tokens[0] != b"P5":
        raise InputError(f"{path}: not a binary PGM (magic {tokens[0]!r})")
    w, h, maxval = int(tokens[1]), int(tokens[2]), int(tokens[3])
    if maxval < 256:
        raise InputError(f"{path}: 8-bit PGM, expected 16-bit depth")
    body = data[pos + 1:pos + 1 + 2 * w * h]
    if len(body) != 2 * w * h:
        raise InputError(f"{path}: truncated PGM ({len(body)} of {2 * w * h} bytes)")
    return np.frombuffer(body, "<u2").reshape(h, w).copy()


def read_png16(path: Path) -> np.ndarray:
    """A 16-bit single-channel PNG as uint16 [H, W]."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"cannot read depth image {path}")
    if img.dtype != np.uint16 or img.ndim != 2:
        raise InputError(f"{path}: expected a 16-bit single-channel depth PNG, got {img.dtype} {img.shape}")
    return img


def read_color(path: Path) -> np.ndarray:
    """A colour image as uint8 [H, W, 3] BGR."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"cannot read image {path}")
    return img


def primesense_K(folder: Path, height: int, width: int) -> np.ndarray:
    """Intrinsics float64 3x3 (pixels) from folder/camera_primesense.json (column-major), else PrimeSense defaults."""
    path = folder / "camera_primesense.json"
    if path.is_file():
        cam = json.loads(path.read_text())
        K = np.asarray(cam["intrinsic_matrix"], dtype=np.float64).reshape(3, 3).T
        sx, sy = width / cam.get("width", width), height / cam.get("height", height)
    else:
        K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
        sx, sy = width / 640.0, height / 480.0
    K = K.copy()
    K[0] *= sx
    K[1] *= sy
    K[2] = [0, 0, 1]
    return K


def read_kitti_calib(path: Path) -> dict[str, np.ndarray]:
    """KITTI object calib file -> {'P2': 3x4, 'R0_rect': 3x3, 'Tr_velo_to_cam': 3x4, ...} (float64)."""
    out: dict[str, np.ndarray] = {}
    for line in path.read_text().splitlines():
        if ":" not in line:
            continue
        key, vals = line.split(":", 1)
        nums = np.array([float(v) for v in vals.split()], dtype=np.float64)
        if nums.size == 12:
            out[key.strip()] = nums.reshape(3, 4)
        elif nums.size == 9:
            out[key.strip()] = nums.reshape(3, 3)
    for need in ("P2", "R0_rect", "Tr_velo_to_cam"):
        if need not in out:
            raise InputError(f"{path}: no {need} in the calibration")
    return out


def velodyne_depth(points: np.ndarray, calib: dict[str, np.ndarray], height: int, width: int) -> np.ndarray:
    """Sparse depth float32 [H, W] metres from Velodyne points float32 [N, 4]; nearest point per pixel, 0 elsewhere."""
    xyz1 = np.concatenate([points[:, :3].astype(np.float64), np.ones((points.shape[0], 1))], axis=1)
    R0 = np.eye(4)
    R0[:3, :3] = calib["R0_rect"]
    Tr = np.eye(4)
    Tr[:3, :] = calib["Tr_velo_to_cam"]
    cam = (R0 @ Tr @ xyz1.T).T                  # rectified camera coordinates, metres
    front = cam[:, 2] > 0
    cam = cam[front]
    uvw = (calib["P2"] @ cam.T).T
    u = np.round(uvw[:, 0] / uvw[:, 2]).astype(np.int64)
    v = np.round(uvw[:, 1] / uvw[:, 2]).astype(np.int64)
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    depth = np.full((height, width), np.inf)
    np.minimum.at(depth, (v[inside], u[inside]), cam[inside, 2])
    depth[~np.isfinite(depth)] = 0.0
    return depth.astype(np.float32)


def read_kitti_velodyne(path: Path) -> np.ndarray:
    """Velodyne scan float32 [N, 4] (x, y, z, reflectance; metres)."""
    data = np.fromfile(str(path), dtype=np.float32)
    if data.size % 4:
        raise InputError(f"{path}: size is not a multiple of 4 float32 values")
    return data.reshape(-1, 4)


def load(src: GTSource) -> GTFrame:
    """Read and decode one frame described by src."""
    image = read_color(src.color)
    h, w = image.shape[:2]
    if src.dataset == "kitti":
        calib = read_kitti_calib(src.calib)  # type: ignore[arg-type]
        depth = velodyne_depth(read_kitti_velodyne(src.depth), calib, h, w)
        K = calib["P2"][:, :3].copy()
    elif src.dataset == "dgp":
        T_lidar, T_cam, K = (np.asarray(a, dtype=np.float64) for a in src.extra)
        depth = dgp_depth(read_dgp_points(src.depth), np.linalg.inv(T_cam) @ T_lidar, K, h, w)
    elif src.dataset == "stereo":
        K, bf = read_stereo_calib(src.color.parent)
        right = read_color(src.depth)
        if right.shape != image.shape:
            raise InputError(f"{src.depth}: right image is {right.shape[1]}x{right.shape[0]}, left is {w}x{h}")
        depth = stereo_depth(image, right, bf)
    else:
        if src.dataset == "nyu":
            raw = read_pgm16_le(src.depth) if src.depth.suffix.lower() == ".pgm" else read_png16(src.depth)
            depth = decode_nyu(raw)
        elif src.dataset == "sun":
            depth = decode_sun(read_png16(src.depth))
        elif src.dataset == "tum":
            depth = decode_tum(read_png16(src.depth))
        else:
            raise InputError(f"unknown dataset {src.dataset!r}")
        K = primesense_K(src.color.parent, h, w)
    if depth.shape != (h, w):
        raise InputError(f"{src.depth}: depth is {depth.shape[1]}x{depth.shape[0]}, image is {w}x{h}")
    return GTFrame(dataset=src.dataset, name=src.name, image_bgr=image, depth=depth, K=K,
                   protocol=protocol_for(src.dataset))


MIN_CROP_SIDE = 32   # pixels: a centre crop thinner than this is refused


def crop_to_aspect(frame: GTFrame, aspect: float) -> GTFrame:
    """The frame's centred crop at aspect ratio `aspect` (width / height), as a camera of that shape at the
    same focal length sees the scene: image uint8 [h, w, 3], depth float32 [h, w] (metres) and K (principal
    point shifted). The dataset's evaluation crop (KITTI's Garg band) is applied on the full frame first
    and the cut frame's protocol has none, so the scored pixels are the full frame's inside the cut.
    InputError when the crop would be thinner than MIN_CROP_SIDE pixels."""
    h, w = frame.depth.shape
    y0, x0, ch, cw = camera.ratio_crop((h, w), aspect)
    if min(ch, cw) < MIN_CROP_SIDE:
        raise InputError(f"{frame.name}: an aspect of {aspect:.3g} leaves a {cw}x{ch} crop of the {w}x{h} frame "
                         f"(at least {MIN_CROP_SIDE} pixels a side)")
    depth = np.where(crop_mask(h, w, frame.protocol.crop), frame.depth, 0.0).astype(np.float32)
    return replace(frame, image_bgr=np.ascontiguousarray(frame.image_bgr[y0:y0 + ch, x0:x0 + cw]),
                   depth=np.ascontiguousarray(depth[y0:y0 + ch, x0:x0 + cw]), K=camera.crop(frame.K, x0, y0),
                   protocol=replace(frame.protocol, crop="none"))


def _pose_matrix(pose: dict) -> np.ndarray:
    """DGP pose {rotation: {qw, qx, qy, qz}, translation: {x, y, z}} -> 4x4 float64 (metres)."""
    r, t = pose["rotation"], pose["translation"]
    w, x, y, z = (float(r[k]) for k in ("qw", "qx", "qy", "qz"))
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    m = np.eye(4)
    m[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                 [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                 [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    m[:3, 3] = [float(t["x"]), float(t["y"]), float(t["z"])]
    return m


def read_dgp_points(path: Path) -> np.ndarray:
    """DGP LIDAR points float64 [N, 3] (X, Y, Z metres, sensor frame) from an npz with key `data`."""
    try:
        with np.load(path) as f:
            data = np.asarray(f["data"], dtype=np.float64)
    except (OSError, KeyError, ValueError) as exc:
        raise InputError(f"{path}: cannot read DGP point cloud ({exc})") from None
    if data.ndim != 2 or data.shape[1] < 3:
        raise InputError(f"{path}: expected points [N, >= 3], got {data.shape}")
    return data[:, :3]


def dgp_depth(points: np.ndarray, lidar_to_cam: np.ndarray, K: np.ndarray, height: int, width: int) -> np.ndarray:
    """Sparse depth float32 [H, W] (metres, 0 invalid): points [N, 3] moved by lidar_to_cam (4x4) and
    projected with K; the nearest point wins on a pixel."""
    cam = points @ lidar_to_cam[:3, :3].T + lidar_to_cam[:3, 3]
    cam = cam[cam[:, 2] > 0.1]
    uvw = cam @ K.T
    u = np.round(uvw[:, 0] / uvw[:, 2]).astype(np.int64)
    v = np.round(uvw[:, 1] / uvw[:, 2]).astype(np.int64)
    ok = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    u, v, z = u[ok], v[ok], cam[ok, 2]
    depth = np.full((height, width), np.inf, dtype=np.float64)
    np.minimum.at(depth, (v, u), z)
    depth[~np.isfinite(depth)] = 0.0
    return depth.astype(np.float32)


def find_dgp(folder: Path, camera: str = "CAMERA_01") -> list[GTSource]:
    """DGP scenes under folder (scene_*.json + calibration/): one GTSource per sample with LIDAR and camera."""
    out = []
    for scene_json in sorted(folder.rglob("scene_*.json")):
        root = scene_json.parent
        try:
            scene = json.loads(scene_json.read_text())
            calibs = {p.stem: json.loads(p.read_text()) for p in (root / "calibration").glob("*.json")}
        except (OSError, ValueError) as exc:
            raise InputError(f"{scene_json}: cannot read DGP scene ({exc})") from None
        data = {d["key"]: d for d in scene.get("data", [])}
        for sample in scene.get("samples", []):
            calib = calibs.get(sample.get("calibration_key", ""))
            if calib is None or camera not in calib.get("names", []):
                continue
            ki = calib["intrinsics"][calib["names"].index(camera)]
            K = ((ki["fx"], ki.get("skew", 0.0), ki["cx"]), (0.0, ki["fy"], ki["cy"]), (0.0, 0.0, 1.0))
            by_name = {data[k]["id"]["name"]: data[k] for k in sample.get("datum_keys", []) if k in data}
            if camera not in by_name or "LIDAR" not in by_name:
                continue
            img, pc = by_name[camera]["datum"]["image"], by_name["LIDAR"]["datum"]["point_cloud"]
            color, depth = root / img["filename"], root / pc["filename"]
            if color.is_file() and depth.is_file():
                extra = (tuple(map(tuple, _pose_matrix(pc["pose"]))), tuple(map(tuple, _pose_matrix(img["pose"]))), K)
                out.append(GTSource("dgp", color.stem, color, depth, None, extra))
    return out


def _pairs_flat(folder: Path) -> list[tuple[str, Path, Path]]:
    """(prefix, colour, depth) for files `<prefix>color.*` + `<prefix>depth.*` in folder."""
    out = []
    for c in sorted(folder.iterdir()):
        stem = c.stem.lower()
        if not c.is_file() or c.suffix.lower() not in _IMAGE_EXT or not stem.endswith("color"):
            continue
        prefix = c.stem[: len(c.stem) - len("color")]
        for ext in _DEPTH_EXT:
            for d in (folder / f"{prefix}depth{ext}", folder / f"{prefix}Depth{ext}"):
                if d.is_file():
                    out.append((prefix, c, d))
                    break
            else:
                continue
            break
    return out


def _pairs_subdirs(folder: Path) -> list[tuple[str, Path, Path]]:
    """(stem, colour, depth) for rgb|color/<stem>.* + depth/<stem>.* sub-folders."""
    depth_dir = folder / "depth"
    color_dir = next((folder / n for n in ("rgb", "color", "image") if (folder / n).is_dir()), None)
    if color_dir is None or not depth_dir.is_dir():
        return []
    depths = {p.stem: p for p in depth_dir.iterdir() if p.suffix.lower() in _DEPTH_EXT}
    return [(c.stem, c, depths[c.stem]) for c in sorted(color_dir.iterdir())
            if c.suffix.lower() in _IMAGE_EXT and c.stem in depths]


def _kitti_root(folder: Path) -> Path | None:
    """The folder holding image_2/, velodyne/, calib/ (folder itself or folder/training), or None."""
    for root in (folder, folder / "training"):
        if all((root / n).is_dir() for n in ("image_2", "velodyne", "calib")):
            return root
    return None


def find_frames(folder: str | Path, fmt: str) -> list[GTSource]:
    """All frames of format fmt ("tum" | "nyu" | "sun" | "kitti" | "dgp" | "stereo") under folder; InputError if none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"data folder not found: {folder}")
    if fmt == "kitti":
        root = _kitti_root(folder)
        if root is None:
            raise InputError(f"{folder}: no KITTI image_2/, velodyne/ and calib/ folders")
        out = [GTSource("kitti", p.stem, p, root / "velodyne" / f"{p.stem}.bin", root / "calib" / f"{p.stem}.txt")
               for p in sorted((root / "image_2").glob("*.png"))
               if (root / "velodyne" / f"{p.stem}.bin").is_file() and (root / "calib" / f"{p.stem}.txt").is_file()]
    elif fmt == "dgp":
        out = find_dgp(folder)
    elif fmt == "stereo":
        out = [GTSource("stereo", left.stem, left, right) for left, right in find_stereo(folder)]
    elif fmt in RGBD_FORMATS:
        flat = _pairs_flat(folder)
        named = [t for t in flat if fmt in t[0].lower()]
        # a folder mixing datasets is filtered by prefix; an unprefixed folder is taken as fmt
        pairs = named if named or any(any(f in t[0].lower() for f in RGBD_FORMATS) for t in flat) else flat
        pairs = pairs or _pairs_subdirs(folder)
        out = [GTSource(fmt, (prefix.rstrip("_-") or c.stem), c, d) for prefix, c, d in pairs]
    else:
        raise InputError(f"unknown format {fmt!r}: expected one of {', '.join(REAL_FORMATS)}")
    if not out:
        raise InputError(f"{folder}: no {fmt} frames found")
    return out


def detect_formats(folder: str | Path) -> list[str]:
    """Real-data formats present in folder (KITTI layout, or RGB-D pairs named with tum/nyu/sun prefixes)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    if _kitti_root(folder) is not None:
        return ["kitti"]
    if next(folder.rglob("scene_*.json"), None) is not None:
        return ["dgp"]
    if looks_like_stereo(folder):
        return ["stereo"]
    prefixes = [t[0].lower() for t in _pairs_flat(folder)]
    return [f for f in RGBD_FORMATS if any(f in p for p in prefixes)]
