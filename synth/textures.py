"""Procedural textures: value-noise octaves, stripes, bricks, windows; a colour function per material."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from .scene import CURB, LANE_WIDTH, ROAD_HALF, SIDEWALK_OUTER, _KIND_ANIMAL, _KIND_BUILDING, _KIND_PEDESTRIAN, _KIND_POLE, _KIND_VEHICLE


_LATTICE = 128                                # lattice cells per noise-table period


_TEXELS = 4                                   # table texels per lattice cell (bicubic pre-upsampling)


_CELLS = tuple(4.0 / 3 ** k for k in range(5))   # octave lattice spacings (m): 4, 1.33, 0.44, 0.15, 0.05


_NOISE_PERIOD = _LATTICE * _CELLS[0]          # 512 m: a whole number of periods of every octave


def _noise_table(seed: int) -> np.ndarray:
    """Tileable smooth value-noise table, float32 [512, 512], zero mean (a bicubically upsampled lattice)."""
    lattice = np.random.default_rng(seed).random((_LATTICE, _LATTICE), dtype=np.float32) - 0.5
    n = _LATTICE * _TEXELS
    up = cv2.resize(np.tile(lattice, (3, 3)), (3 * n, 3 * n), interpolation=cv2.INTER_CUBIC)
    return np.ascontiguousarray(up[n:2 * n, n:2 * n])


def remap_points(table: np.ndarray, x: np.ndarray, y: np.ndarray, border: int = cv2.BORDER_WRAP) -> np.ndarray:
    """Bilinear samples of table (float32 [H, W]) at texel coords x, y (float32 [N], inside the table) -> [N];
    `border` (OpenCV's) for the samples' neighbours at the edges (wrap: a tileable table)."""
    n = x.size
    cols = 4096
    rows = -(-n // cols)
    xy = np.zeros((2, rows * cols), np.float32)      # remap wants 2-D maps under 32767 per side
    xy[0, :n], xy[1, :n] = x, y
    out = cv2.remap(table, xy[0].reshape(rows, cols), xy[1].reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=border)
    return out.ravel()[:n]


def _octaves(table: np.ndarray, u: np.ndarray, v: np.ndarray, fp: np.ndarray) -> list[np.ndarray]:
    """Value-noise octaves at texture coords u, v (metres), float32 [N] each, zero mean, ~0.2 std.

    Octave k has lattice spacing _CELLS[k]; it fades out where the pixel footprint fp (metres) exceeds half a
    cell (none left at one cell), which anti-aliases distant texture without mipmaps. Octaves that only a few
    near pixels need are evaluated on those pixels alone.
    """
    # wrap once in metres: every octave's period divides _NOISE_PERIOD, so the texture is unchanged
    inv_period = np.float32(1.0 / _NOISE_PERIOD)
    u = u - np.float32(_NOISE_PERIOD) * np.floor(u * inv_period)
    v = v - np.float32(_NOISE_PERIOD) * np.floor(v * inv_period)
    size = np.float32(table.shape[0])
    out = []
    for k, cell in enumerate(_CELLS):
        w = np.clip(np.float32(2.0) - fp * np.float32(2.0 / cell), 0.0, 1.0)
        sel = np.flatnonzero(w) if k >= 2 else None
        if sel is not None and sel.size > 0.6 * w.size:
            sel = None
        uk, vk = (u, v) if sel is None else (np.take(u, sel), np.take(v, sel))
        noise = np.zeros_like(u)
        if uk.size:
            scale = np.float32(_TEXELS / cell)
            x = uk * scale + np.float32(151.3 * k)
            y = vk * scale + np.float32(89.9 * k)
            if _NOISE_PERIOD / cell * _TEXELS + 151.3 * k > size:   # wrap into the table: remap is much
                x -= size * np.floor(x * (1 / size))               # slower on out-of-range coordinates
                y -= size * np.floor(y * (1 / size))
            if sel is None:
                noise = remap_points(table, x, y) * w
            else:
                noise[sel] = remap_points(table, x, y) * np.take(w, sel)
        out.append(noise)
    return out


def _fbm(octaves: list[np.ndarray], weights: tuple[float, ...]) -> np.ndarray:
    """Weighted sum of octaves (one weight per _CELLS entry), scaled to about unit standard deviation."""
    out = np.zeros_like(octaves[0])
    for o, w in zip(octaves, weights):
        if w:
            out += np.float32(w) * o
    return out * np.float32(4.0 / math.sqrt(sum(w * w for w in weights)))


def _pulse(x: np.ndarray, duty: float, width: np.ndarray) -> np.ndarray:
    """Box-filtered pulse train (period 1, 'on' for x mod 1 < duty) over filter width (periods), in [0,1]."""
    w = np.maximum(width, np.float32(1e-3))
    y = x - np.floor(x)

    def integral(z: np.ndarray) -> np.ndarray:
        fz = np.floor(z)
        return fz * np.float32(duty) + np.minimum(z - fz, np.float32(duty))

    return np.clip((integral(y + 0.5 * w) - integral(y - 0.5 * w)) / w, 0.0, 1.0)


def _band(x: np.ndarray, lo: float | np.ndarray, hi: float | np.ndarray, width: np.ndarray) -> np.ndarray:
    """Box-filtered indicator of lo <= x < hi (same units as x) over filter width, in [0,1]."""
    w = np.maximum(width, np.float32(1e-4))
    return np.clip((np.minimum(x + 0.5 * w, hi) - np.maximum(x - 0.5 * w, lo)) / w, 0.0, 1.0)


@dataclass(frozen=True)
class _Texel:
    """The pixels of one material: face coords u (along, m), v (m), footprint fp (m), face axis and sign
    (local box frame), noise octaves, and a per-pixel parameter lookup `p(name)`."""

    u: np.ndarray
    v: np.ndarray
    fp: np.ndarray
    axis: np.ndarray
    sign: np.ndarray
    octaves: list
    p: Callable[[str], np.ndarray]


def _compose(layers: list[tuple[np.ndarray | None, np.ndarray | float, tuple | np.ndarray]], n: int
             ) -> np.ndarray:
    """Stack colour layers bottom-up into planar BGR [3,n]; a layer is (coverage alpha [n] (None: the base),
    gain [n] or scalar, colour: a BGR triple or planar [3,n]); layer k weighs alpha_k prod_{j>k} (1 - alpha_j).

    Planar arrays: NumPy is several times faster on [3,n] than on [n,3].
    """
    rest = np.ones(n, np.float32)
    out = np.zeros((3, n), np.float32)
    for alpha, gain, colour in reversed(layers):
        if alpha is None:
            w = rest
        else:
            if not alpha.any():
                continue
            w = rest * alpha
            rest = rest - w
        wg = w * gain
        if isinstance(colour, np.ndarray):
            out += wg * colour
        else:
            for ch in range(3):
                out[ch] += wg * np.float32(colour[ch])
    return out


def _ground_colour(s: _Texel) -> np.ndarray:
    """Road, lane markings, curbs, sidewalk and verge (BGR [N,3]); u = world X, v = world Z (m)."""
    ax, z, fp = np.abs(s.u), s.v, s.fp
    grain = _fbm(s.octaves, (0.3, 0.5, 0.7, 0.9, 1.0))
    walk = _band(ax, ROAD_HALF + CURB, SIDEWALK_OUTER, fp)
    seams = 0.0
    if walk.any():
        seams = np.maximum(_pulse(s.u * np.float32(1 / 1.2), 0.04, fp / 1.2),
                           _pulse(z * np.float32(1 / 1.2), 0.04, fp / 1.2))
    dashes = _band(ax, 0.5 * LANE_WIDTH - 0.075, 0.5 * LANE_WIDTH + 0.075, fp)
    if dashes.any():
        dashes *= _pulse(z * np.float32(1 / 9.0), 1 / 3, fp / 9.0)
    marks = np.maximum(_band(ax, ROAD_HALF - 0.35, ROAD_HALF - 0.2, fp), dashes)
    grass = _band(ax, SIDEWALK_OUTER, 1e9, fp)
    grass_gain = 1.0 + 0.35 * _fbm(s.octaves, (0.9, 1.0, 1.0, 1.0, 0.8)) if grass.any() else 1.0
    return _compose([(None, 1.0 + 0.22 * grain, (0.33, 0.33, 0.34)),
                     (walk, (1.0 + 0.14 * grain) * (1.0 - 0.35 * seams), (0.62, 0.66, 0.68)),
                     (_band(ax, ROAD_HALF, ROAD_HALF + CURB, fp), 1.0, (0.75, 0.75, 0.75)),
                     (grass, grass_gain, (0.18, 0.45, 0.32)),
                     (marks, 1.0, (0.88, 0.88, 0.88))], ax.size)


def _backdrop_colour(s: _Texel) -> np.ndarray:
    """Distant hills (BGR [N,3]) hazier towards the top; u = world X, v = height above the ground (m)."""
    gain = 1.0 + 0.3 * _fbm(s.octaves, (1.0, 1.0, 0.8, 0.5, 0.3))
    haze = 0.3 + 0.4 * np.clip(s.v / s.p("height"), 0.0, 1.0)
    return _compose([(None, gain, (0.35, 0.50, 0.40)), (haze, 1.0, (0.80, 0.75, 0.70))], gain.size)


def _facade_colour(s: _Texel) -> np.ndarray:
    """Building walls: plaster, bricks or panels with a window grid (BGR [N,3]); v = height above ground (m)."""
    u, v, fp = s.u, s.v, s.fp
    variant = s.p("variant")
    pattern = np.zeros_like(u)
    bricks, panels = variant == 1, variant == 2
    if bricks.any():
        rows = v * np.float32(1 / 0.3)
        half_rows = rows * np.float32(0.5)
        odd = (half_rows - np.floor(half_rows) >= 0.5) * np.float32(0.5)      # alternate rows shift half a brick
        mortar = np.maximum(_pulse(rows, 0.12, fp / 0.3), _pulse(u * np.float32(1 / 0.6) + odd, 0.06, fp / 0.6))
        pattern += mortar * bricks
    if panels.any():
        seams = np.maximum(_pulse(u * np.float32(1 / 1.5), 0.03, fp / 1.5),
                           _pulse(v * np.float32(1 / 3.0), 0.02, fp / 3.0))
        pattern += seams * panels
    grain = _fbm(s.octaves, (0.25, 0.4, 0.5, 0.6, 0.5))
    period = s.p("period")
    win = _pulse(u / period, 0.45, fp / period) * _pulse((v - 0.9) * np.float32(1 / 3.0), 0.55, fp / 3.0)
    win *= _band(v, 0.9, s.p("height") - 0.8, fp)
    glass_gain = 1.0 + 0.35 * _fbm(s.octaves, (0.0, 0.8, 1.0, 0.6, 0.0))
    return _compose([(None, (1.0 + 0.15 * grain) * (1.0 - 0.3 * pattern), s.p("colour")),
                     (win, glass_gain, s.p("colour2"))], u.size)


def _vehicle_colour(s: _Texel) -> np.ndarray:
    """Car body, windows, wheels, lamps and bumpers (BGR [N,3]); v = height above the ground (m)."""
    u, v, fp, axis = s.u, s.v, s.fp, s.axis
    grain = _fbm(s.octaves, (0.0, 0.3, 0.4, 0.5, 0.5))
    vertical = axis != 1
    h, length, width = s.p("height"), s.p("length"), s.p("width")
    wheels = (_band(u, 0.35, 1.05, fp) + _band(u, length - 1.05, length - 0.35, fp)) * _band(v, 0.0, 0.6, fp)
    lights = (_band(u, 0.1, 0.4, fp) + _band(u, width - 0.4, width - 0.1, fp)) * _band(v, 0.55, 0.75, fp)
    lights *= axis == 2
    front = s.sign > 0                   # the front face (local +Z, the heading): white lamps; the back: red
    return _compose([(None, 1.0 + 0.12 * grain, s.p("colour")),
                     (_band(v, 0.6 * h, 0.9 * h, fp) * vertical, 1.0 + 0.25 * grain, (0.12, 0.10, 0.10)),
                     (wheels * (axis == 0), 1.0, (0.06, 0.06, 0.06)),
                     (lights * front, 1.0, (0.85, 0.9, 0.95)),
                     (lights * ~front, 1.0, (0.1, 0.1, 0.8)),
                     (0.8 * _band(v, 0.0, 0.25, fp) * vertical, 1.0, (0.1, 0.1, 0.1))], u.size)


def _pedestrian_colour(s: _Texel) -> np.ndarray:
    """Head, shirt (plain or striped) and trousers by height v above the ground (BGR [N,3])."""
    v, fp = s.v, s.fp
    grain = 1.0 + 0.15 * _fbm(s.octaves, (0.0, 0.0, 0.5, 0.8, 1.0))
    h, period = s.p("height"), s.p("period")
    stripes = _pulse(v / period, 0.3, fp / period) * (s.p("variant") == 1)
    return _compose([(None, grain * (1.0 - 0.3 * stripes), s.p("colour")),
                     (_band(v, -1.0, 0.47 * h, fp), grain, s.p("colour2")),
                     (_band(v, 0.87 * h, 10.0, fp), grain, (0.45, 0.6, 0.8))], v.size)


def _animal_colour(s: _Texel) -> np.ndarray:
    """Fur with patches or stripes (BGR [N,3])."""
    grain = 1.0 + 0.2 * _fbm(s.octaves, (0.0, 0.3, 0.8, 1.0, 1.0))
    variant, period = s.p("variant"), s.p("period")
    spots = np.clip(_fbm(s.octaves, (0.0, 0.0, 1.0, 0.4, 0.0)) * 3.0 - 1.0, 0.0, 1.0) * (variant != 2)
    stripes = _pulse(s.u / period, 0.35, s.fp / period) * (variant == 2)
    return _compose([(None, grain * (1.0 - 0.6 * np.maximum(spots, stripes)), s.p("colour"))], grain.size)


def _pole_colour(s: _Texel) -> np.ndarray:
    """Painted metal pole with a dark base (BGR [N,3])."""
    gain = 1.0 + 0.15 * _fbm(s.octaves, (0.0, 0.0, 0.3, 0.5, 0.5))
    return _compose([(None, gain, s.p("colour")), (_band(s.v, 0.0, 0.4, s.fp), 1.0, (0.12, 0.12, 0.12))],
                    gain.size)


_KIND_GROUND, _KIND_BACKDROP, _KIND_SKY = 10, 11, -1


# material code (1-based; 0 = sky) -> colour function; surfaces map their kind to a code
_MATERIALS = (_ground_colour, _backdrop_colour, _facade_colour, _vehicle_colour, _pedestrian_colour,
              _animal_colour, _pole_colour)


_MATERIAL_CODE = {_KIND_SKY: 0, _KIND_GROUND: 1, _KIND_BACKDROP: 2, _KIND_BUILDING: 3, _KIND_VEHICLE: 4,
                  _KIND_PEDESTRIAN: 5, _KIND_ANIMAL: 6, _KIND_POLE: 7}
