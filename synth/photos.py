"""Real-photo detail textures: zero-mean log-luminance tiles cut from photos, sampled by world texture
coordinates with mip levels, that modulate a surface's procedural colour.

The procedural octaves give every surface the statistics of value noise; real asphalt, foliage, plaster and
paint have other ones. A bank of tiles cut from real frames (the lower rows of a driving frame for the
ground, the upper rows for everything upright) carries those statistics into the generator, while colour,
layout and ground truth stay the generator's. A surface samples its tile at (u + off_u, v + off_v) / texel
metres, mirrored at the tile's edges (seamless), so a static point keeps its colour from frame to frame.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from dimde_infer.errors import DimdeError

from .textures import remap_points

TILE = 128                      # texels per tile side at mip level 0
MIP_LEVELS = 6                  # 128 .. 4 texels; detail fades out past the coarsest level
TILES_PER_SET = 48              # tiles in each of the ground and upright sets
MAX_IMAGES_PER_SOURCE = 24      # frames read from one folder or video (evenly spaced)
_IMAGE_EXT = {".png", ".jpg", ".jpeg", ".ppm", ".bmp", ".tif", ".tiff"}
_VIDEO_EXT = {".mp4", ".avi", ".mov", ".mkv", ".gif", ".webm"}
_MIN_STD = 0.03                 # log-luminance std below which a crop is blank (sky, a bonnet): not a tile


@dataclass(frozen=True)
class PhotoBank:
    """Detail tiles cut from photos, as mip atlases: ground[k] / upright[k] are float32 [n * s_k, s_k] with
    s_k = TILE >> k, tile i in rows i * s_k .. (i + 1) * s_k; zero mean, unit std at level 0 (log luminance)."""

    ground: tuple[np.ndarray, ...]
    upright: tuple[np.ndarray, ...]
    n_ground: int
    n_upright: int


def _source_images(path: Path) -> list[np.ndarray]:
    """BGR uint8 images of one source: an image file, a video (evenly spaced frames) or a folder of images."""
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in _IMAGE_EXT)
        if len(files) > MAX_IMAGES_PER_SOURCE:
            files = [files[int(i)] for i in np.linspace(0, len(files) - 1, MAX_IMAGES_PER_SOURCE)]
        images = [cv2.imread(str(f), cv2.IMREAD_COLOR) for f in files]
    elif path.suffix.lower() in _VIDEO_EXT:
        images = _video_frames(path)
    else:
        images = [cv2.imread(str(path), cv2.IMREAD_COLOR)]
    return [im for im in images if im is not None and min(im.shape[:2]) >= TILE]


def _video_frames(path: Path) -> list[np.ndarray]:
    """Up to MAX_IMAGES_PER_SOURCE evenly spaced frames of a video (BGR uint8); the others are only grabbed.
    Without a frame count, the first MAX_IMAGES_PER_SOURCE frames 10 apart."""
    cap = cv2.VideoCapture(str(path))
    frames: list[np.ndarray] = []
    try:
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        wanted = (set(np.linspace(0, count - 1, MAX_IMAGES_PER_SOURCE).astype(int).tolist()) if count > 0
                  else set(range(0, 10 * MAX_IMAGES_PER_SOURCE, 10)))
        i = 0
        while len(frames) < MAX_IMAGES_PER_SOURCE and i <= max(wanted) and cap.grab():
            if i in wanted:
                ok, frame = cap.retrieve()
                if ok:
                    frames.append(frame)
            i += 1
    finally:
        cap.release()
    return frames


def _detail(image: np.ndarray) -> np.ndarray:
    """High-pass log luminance of a BGR uint8 image: float32 [H, W], the local mean (sigma TILE / 6 px) removed."""
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32) * np.float32(1 / 255)
    logl = np.log(grey + np.float32(0.03))
    return logl - cv2.GaussianBlur(logl, (0, 0), TILE / 6.0)


def _cut_tiles(details: list[np.ndarray], rows: tuple[float, float], rng: np.random.Generator) -> list[np.ndarray]:
    """TILES_PER_SET tiles (float32 [TILE, TILE], zero mean, unit std) cut at random from the row band
    rows (fractions of the height) of the detail images, taken in turn; blank crops are skipped."""
    tiles: list[np.ndarray] = []
    for attempt in range(TILES_PER_SET * 8):
        if len(tiles) == TILES_PER_SET:
            break
        d = details[attempt % len(details)]
        h, w = d.shape
        y0, y1 = int(rows[0] * h), int(rows[1] * h) - TILE
        if y1 < y0:                     # a band lower than a tile: the tile-high window ending at its bottom
            y0 = y1 = min(max(y1, 0), h - TILE)
        y = int(rng.integers(y0, y1 + 1))
        x = int(rng.integers(0, w - TILE + 1))
        tile = d[y:y + TILE, x:x + TILE]
        tile = tile - tile.mean()
        std = float(tile.std())
        if std < _MIN_STD:
            continue
        tile = np.clip(tile / np.float32(std), -3.0, 3.0)           # lane marks and glints: heavy tails
        tiles.append(((tile - tile.mean()) / tile.std()).astype(np.float32))
    return tiles


def _atlas(tiles: list[np.ndarray]) -> tuple[np.ndarray, ...]:
    """Mip atlases of tiles: level k is float32 [n * (TILE >> k), TILE >> k] (tiles stacked by rows); each
    level averages 2 x 2 texels of the one before (texel j of level k+1 covers texels 2j, 2j+1 of level k)."""
    levels = []
    current = tiles
    for _ in range(MIP_LEVELS):
        levels.append(np.ascontiguousarray(np.concatenate(current, axis=0)))
        current = [cv2.resize(t, (t.shape[1] // 2, t.shape[0] // 2), interpolation=cv2.INTER_AREA) for t in current]
    return tuple(levels)


@functools.lru_cache(maxsize=4)
def load_photo_bank(sources: tuple[str, ...]) -> PhotoBank:
    """The detail bank of photo sources (image files, videos, folders of images), deterministic for the
    sources' contents; read once per process (cached). DimdeError when no source gives a tile."""
    images: list[np.ndarray] = []
    for s in sources:
        p = Path(s)
        if not p.exists():
            raise DimdeError(f"photo texture source {s}: no such file or folder")
        found = _source_images(p)
        if not found:
            raise DimdeError(f"photo texture source {s}: no readable image or video frame of >= {TILE} px a side")
        images += found
    details = [_detail(im) for im in images]
    rng = np.random.default_rng(0x9407)
    ground = _cut_tiles(details, (0.6, 1.0), rng)
    upright = _cut_tiles(details, (0.1, 0.65), rng)
    if not ground or not upright:
        raise DimdeError(f"photo texture sources {', '.join(sources)}: every crop is blank (no detail)")
    return PhotoBank(ground=_atlas(ground), upright=_atlas(upright), n_ground=len(ground), n_upright=len(upright))


@dataclass(frozen=True)
class PhotoParams:
    """Per-surface photo detail (arrays indexed by surface id): tile index, texel size (m) and strength (std
    of the log gain; 0: no detail, as for the sky and the surfaces drawn without)."""

    tile: np.ndarray       # int32 [S]
    texel: np.ndarray      # float32 [S] metres per texel
    strength: np.ndarray   # float32 [S]


# metres per texel (uniform range) by material code (1 ground, 2 backdrop, 3 facade, 4 vehicle, 5 pedestrian,
# 6 animal, 7 pole): a 128-texel tile spans 1.9-6.4 m of road, 38-128 m of hills, 2.6-10 m of wall
_TEXEL_RANGE = {1: (0.015, 0.05), 2: (0.3, 1.0), 3: (0.02, 0.08), 4: (0.008, 0.03), 5: (0.005, 0.02),
                6: (0.005, 0.02), 7: (0.005, 0.02)}
_STRENGTH = (0.08, 0.35)
_USE_PROB = 0.85               # share of surfaces with photo detail


def photo_params(bank: PhotoBank, materials: np.ndarray, salts: np.ndarray) -> PhotoParams:
    """Draw each surface's tile, texel size and strength from its salt (deterministic; sky gets none).

    materials: int [S] material codes (0 sky); salts: int64 [S] per-surface salts.
    """
    n = materials.size
    tile = np.zeros(n, np.int32)
    texel = np.ones(n, np.float32)
    strength = np.zeros(n, np.float32)
    for i in range(n):
        m = int(materials[i])
        if m == 0:
            continue
        rng = np.random.default_rng([int(salts[i]) & 0x7FFFFFFFFFFFFFFF, 0x9407])
        if rng.random() >= _USE_PROB:
            continue
        tile[i] = int(rng.integers(bank.n_ground if m == 1 else bank.n_upright))
        lo, hi = _TEXEL_RANGE[m]
        texel[i] = math.exp(rng.uniform(math.log(lo), math.log(hi)))
        strength[i] = rng.uniform(*_STRENGTH)
    return PhotoParams(tile=tile, texel=texel, strength=strength)


def _mirror(x: np.ndarray, size: int) -> np.ndarray:
    """Texel coordinate x (float32 [N], texel centres at integers) of a tile mirrored at its edges (period
    2 x size: texels 0..size-1, then size-1..0), folded into [0, size - 1]; continuous, and the same point
    at every mip level (the levels' edges coincide)."""
    period = np.float32(2 * size)
    y = x + np.float32(0.5)
    y = y - period * np.floor(y * (np.float32(1.0) / period))
    y = np.where(y > size, period - y, y)
    return np.clip(y - np.float32(0.5), 0.0, np.float32(size - 1))


def detail_gain(atlas: tuple[np.ndarray, ...], tile: np.ndarray, u: np.ndarray, v: np.ndarray, fp: np.ndarray,
                texel: np.ndarray, strength: np.ndarray) -> np.ndarray:
    """Multiplicative colour gain exp(strength x detail) of N surface pixels: tile int [N], texture
    coords u, v and footprint fp (metres, float32 [N]), texel size (m) and strength float32 [N] -> float32 [N].

    Trilinear mip sampling: level = log2(footprint / texel), a tent weight over the two nearest levels, so
    texture finer than a pixel is averaged away (detail fades out past the coarsest level).
    """
    level = np.log2(np.maximum(fp / texel, np.float32(1.0)))      # >= 0
    x0, y0 = u / texel, v / texel
    detail = np.zeros_like(u)
    for k in range(MIP_LEVELS):
        w = np.float32(1.0) - np.abs(level - np.float32(k))
        sel = np.flatnonzero(w > 0)
        if sel.size == 0:
            continue
        size = TILE >> k
        scale = np.float32(1.0 / (1 << k))
        half = np.float32(0.5)
        # level-k texel centre j lies at level-0 coordinate (j + 0.5) 2^k - 0.5
        xs = _mirror((np.take(x0, sel) + half) * scale - half, size)
        ys = _mirror((np.take(y0, sel) + half) * scale - half, size) + np.take(tile, sel).astype(np.float32) * np.float32(size)
        detail[sel] += np.take(w, sel) * remap_points(atlas[k], xs, ys, cv2.BORDER_REPLICATE)
    return np.exp(strength * detail).astype(np.float32)
