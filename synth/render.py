"""Vectorised ray casting of a scene into colour, depth (z, metres) and moving-object ids."""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .photos import detail_gain, load_photo_bank, photo_params
from .scene import _BACKDROP, _Box, _FIRST_BOX, _GROUND, _SKY, _Scene
from .textures import _KIND_BACKDROP, _KIND_GROUND, _KIND_SKY, _MATERIALS, _MATERIAL_CODE, _NOISE_PERIOD, _Texel, _compose, _noise_table, _octaves


def _surface_tables(scene: _Scene) -> dict[str, np.ndarray]:
    """Per-surface parameters indexed by surface id (0 sky, 1 ground, 2 backdrop, 3+ boxes)."""
    boxes = scene.boxes
    n = len(boxes) + _FIRST_BOX
    f32 = np.float32
    kinds = [_KIND_SKY, _KIND_GROUND, _KIND_BACKDROP] + [b.kind for b in boxes]
    tab = {"material": np.array([_MATERIAL_CODE[k] for k in kinds], np.int8),
           "dyn": np.array([0, 0, 0] + [b.dyn_id for b in boxes], np.uint8),
           "half_x": np.array([1, 1, 1] + [b.half[0] for b in boxes], f32),
           "half_y": np.array([1, 1, 1] + [b.half[1] for b in boxes], f32),
           "half_z": np.array([1, 1, 1] + [b.half[2] for b in boxes], f32),
           "cos": np.array([1, 1, 1] + [math.cos(b.yaw) for b in boxes], f32),
           "sin": np.array([0, 0, 0] + [math.sin(b.yaw) for b in boxes], f32),
           "colour": np.array([(0, 0, 0)] * 3 + [b.colour for b in boxes], f32).reshape(n, 3).T.copy(),
           "colour2": np.array([(0, 0, 0)] * 3 + [b.colour2 for b in boxes], f32).reshape(n, 3).T.copy(),
           "variant": np.array([0, 0, 0] + [b.variant for b in boxes], np.int32),
           "period": np.array([1, 1, 1] + [b.period for b in boxes], f32),
           "height": np.array([1, 1, scene.skyline_base + 6.0] + [2 * b.half[1] for b in boxes], f32),
           "length": np.array([1, 1, 1] + [2 * b.half[2] for b in boxes], f32),
           "width": np.array([1, 1, 1] + [2 * b.half[0] for b in boxes], f32)}
    salts = np.array([1, scene.ground_salt, scene.ground_salt ^ 0x2545F491] + [b.salt for b in boxes], np.int64)
    # a random texture offset per surface (m), so that no two surfaces share a pattern
    tab["off_u"] = ((salts & 0xFFFF) / 65536.0 * _NOISE_PERIOD).astype(f32)
    tab["off_v"] = (((salts >> 16) & 0x7FFF) / 32768.0 * _NOISE_PERIOD).astype(f32)
    tab["salt"] = salts
    return tab


_CORNER_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)


# the 12 edges of a box as pairs of corner indices (corners differing in one sign)
_EDGES = np.array([(i, j) for i in range(8) for j in range(i + 1, 8)
                   if np.sum(_CORNER_SIGNS[i] != _CORNER_SIGNS[j]) == 1])


_NEAR = 0.05                                   # metres: the near plane used for screen-rectangle culling


def _corner_offsets(boxes: tuple[_Box, ...]) -> np.ndarray:
    """Corners relative to the centre (m, float64 [B,8,3]) of every box (yaw rotation applied)."""
    out = np.zeros((len(boxes), 8, 3))
    for b, box in enumerate(boxes):
        c, s = math.cos(box.yaw), math.sin(box.yaw)
        rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        out[b] = (_CORNER_SIGNS * np.array(box.half)) @ rot.T
    return out


def _box_rects(cam: np.ndarray, K: np.ndarray, size: tuple[int, int]) -> list[tuple[int, int, int, int] | None]:
    """Image rectangles (y0, y1, x0, x1) holding each box's projection, from camera-frame corners
    cam [B,8,3] (m); None where a box is behind the camera or off the image. Boxes crossing the near plane
    are clipped to it (edge intersections), so a building beside the camera covers only its side."""
    h, w = size
    z = cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * cam[..., 0] / z + K[0, 2]
        v = K[1, 1] * cam[..., 1] / z + K[1, 2]
    front = z > _NEAR
    rects: list[tuple[int, int, int, int] | None] = []
    for b in range(cam.shape[0]):
        if not front[b].any():
            rects.append(None)
            continue
        ub, vb = u[b][front[b]], v[b][front[b]]
        if not front[b].all():
            p, q = cam[b, _EDGES[:, 0]], cam[b, _EDGES[:, 1]]
            cross = (p[:, 2] > _NEAR) != (q[:, 2] > _NEAR)
            p, q = p[cross], q[cross]
            a = ((_NEAR - p[:, 2]) / (q[:, 2] - p[:, 2]))[:, None]
            x = p + a * (q - p)                                # edge points on the near plane
            ub = np.concatenate([ub, K[0, 0] * x[:, 0] / _NEAR + K[0, 2]])
            vb = np.concatenate([vb, K[1, 1] * x[:, 1] / _NEAR + K[1, 2]])
        x0, x1 = max(math.floor(max(ub.min(), -1e6)) - 1, 0), min(math.ceil(min(ub.max(), 1e6)) + 2, w)
        y0, y1 = max(math.floor(max(vb.min(), -1e6)) - 1, 0), min(math.ceil(min(vb.max(), 1e6)) + 2, h)
        rects.append((y0, y1, x0, x1) if x0 < x1 and y0 < y1 else None)
    return rects


def _points_rect(cam: np.ndarray, K: np.ndarray, size: tuple[int, int]) -> tuple[int, int, int, int] | None:
    """Image rectangle (y0, y1, x0, x1) holding the projections of camera-frame points cam [N,3] (m); the
    whole image where a point is behind the camera (its projection is unbounded), None when off the image."""
    h, w = size
    z = cam[:, 2]
    if (z <= _NEAR).any():
        return (0, h, 0, w)
    u = K[0, 0] * cam[:, 0] / z + K[0, 2]
    v = K[1, 1] * cam[:, 1] / z + K[1, 2]
    x0, x1 = max(math.floor(u.min()) - 1, 0), min(math.ceil(u.max()) + 2, w)
    y0, y1 = max(math.floor(v.min()) - 1, 0), min(math.ceil(v.max()) + 2, h)
    return (y0, y1, x0, x1) if x0 < x1 and y0 < y1 else None


class _Renderer:
    """Casts one ray per pixel into a scene; holds the per-scene constants (camera rays, tables, noise)."""

    def __init__(self, scene: _Scene) -> None:
        """Precompute camera-frame ray directions (z = 1), surface tables and the noise table."""
        self.scene = scene
        h, w = scene.height, scene.width
        K = scene.K
        self.rx = ((np.arange(w, dtype=np.float64) - K[0, 2]) / K[0, 0]).astype(np.float32)[None, :]
        self.ry = ((np.arange(h, dtype=np.float64) - K[1, 2]) / K[1, 1]).astype(np.float32)[:, None]
        self.ray_norm = np.sqrt(self.rx ** 2 + self.ry ** 2 + 1.0).astype(np.float32).ravel()   # [H*W]
        self.tables = _surface_tables(scene)
        self.centre0 = np.array([b.centre0 for b in scene.boxes], np.float64).reshape(-1, 3)
        self.velocity = np.array([b.velocity for b in scene.boxes], np.float64).reshape(-1, 3)
        self.corners = _corner_offsets(scene.boxes)
        self.ride = np.array([b.ride and bool(scene.road.grade) for b in scene.boxes], bool)
        self.half_y = np.array([b.half[1] for b in scene.boxes], np.float64)
        self.noise = _noise_table(scene.noise_seed)
        self.bank = load_photo_bank(scene.photos) if scene.photos else None
        self.photo = photo_params(self.bank, self.tables["material"], self.tables["salt"]) if self.bank else None
        self.focal = float(0.5 * (K[0, 0] + K[1, 1]))

    def centres(self, t: int) -> np.ndarray:
        """Box centres (m, float64 [B, 3]) at frame t: straight tracks, the movers that ride the road held on
        its profile (their bottom on the ground under their centre)."""
        c = self.centre0 + t * self.velocity
        if self.ride.any():
            c[self.ride, 1] = -self.half_y[self.ride] - self.scene.road.rise(c[self.ride, 2])
        return c

    def render(self, t: int, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Frame t: (BGR uint8 [H,W,3], depth float32 [H,W] m, dynamic uint8 [H,W])."""
        sc = self.scene
        R = pose[:3, :3].astype(np.float32)
        C = pose[:3, 3]
        d = [R[i, 0] * self.rx + R[i, 1] * self.ry + R[i, 2] for i in range(3)]     # world rays [H,W]
        for di in d:
            di[di == 0] = 1e-12
        with np.errstate(over="ignore"):
            inv = [np.float32(1.0) / di for di in d]
        tbest, sid = self._intersect(t, pose, C, d, inv)
        # depth = z in camera coordinates = the ray parameter, since camera rays have z = 1
        depth = np.minimum(tbest, np.float32(1e9)) * ((sid != _SKY) & (tbest <= sc.max_depth))
        dyn = np.take(self.tables["dyn"], sid)
        image = self._shade(t, C, d, tbest, sid)
        if sc.shadows and sc.boxes:
            shadow = self._shadowed(t, pose, d, tbest, sid)
            # Lambertian ground: lit = albedo (ambient + (1 - ambient) n . sun), shadowed = albedo ambient
            image[shadow] = np.clip(image[shadow].astype(np.float32) * (sc.ambient / self._ground_lit(
                pose, d, tbest, shadow))[:, None] + 0.5, 0, 255).astype(np.uint8)
        return image, depth, dyn

    def _ground_lit(self, pose: np.ndarray, d: list, tbest: np.ndarray, where: np.ndarray) -> np.ndarray:
        """The sun-lit light factor (ambient + direct, unitless, float32 [N]) of the ground at pixels `where`
        (bool [H, W]): the flat ground's normal up, or the grade's profile normal at each pixel's Z."""
        sc = self.scene
        n = int(where.sum())
        if not sc.road.grade:
            return np.full(n, sc.ambient + (1.0 - sc.ambient) * max(-sc.sun[1], 0.0), np.float32)
        z = np.float32(pose[2, 3]) + tbest[where] * d[2][where]
        ny, nz = sc.road.up_normal(z)
        return (sc.ambient + (1.0 - sc.ambient) * np.maximum(ny * sc.sun[1] + nz * sc.sun[2], 0.0)
                ).astype(np.float32)

    def _shadowed(self, t: int, pose: np.ndarray, d: list, tbest: np.ndarray, sid: np.ndarray) -> np.ndarray:
        """Ground pixels in a box's sun shadow at frame t (bool [H,W]): the ray from the ground point towards
        the sun enters a box. Each box is tested only inside the image rectangle of its shadow's footprint."""
        sc = self.scene
        h, w = sc.height, sc.width
        out = np.zeros((h, w), bool)
        ground = sid == _GROUND
        if not ground.any():
            return out
        sun = np.asarray(sc.sun, np.float64)
        if sun[1] >= -1e-6:                                     # sun at or below the horizon: no cast shadows
            return out
        C = pose[:3, 3]
        # the plane the culling rectangles cast shadows onto: Y = 0, or below it where the road descends
        low = max(0.0, -sc.road.rise(C[2] + sc.max_depth), -sc.road.rise(C[2] - sc.max_depth))
        centres = self.centres(t)
        for b, box in enumerate(sc.boxes):
            corners = centres[b] + self.corners[b]                                     # [8,3] world
            feet = corners - ((corners[:, 1:2] - low) / sun[1]) * sun                  # onto the lowest ground
            rect = _points_rect((np.concatenate([corners, feet]) - C) @ pose[:3, :3], sc.K, (h, w))
            if rect is None:
                continue
            y0, y1, x0, x1 = rect
            g = ground[y0:y1, x0:x1]
            if not g.any():
                continue
            tt = tbest[y0:y1, x0:x1][g]
            p = [np.float32(C[k]) + tt * d[k][y0:y1, x0:x1][g] - np.float32(centres[b][k]) for k in range(3)]
            c, s = math.cos(box.yaw), math.sin(box.yaw)
            o = [c * p[0] - s * p[2], p[1], s * p[0] + c * p[2]]                       # box frame (R_y^T)
            ld = (c * sun[0] - s * sun[2], sun[1], s * sun[0] + c * sun[2])
            tnear = np.full(tt.shape, -np.inf, np.float32)
            tfar = np.full(tt.shape, np.inf, np.float32)
            for k in range(3):
                if abs(ld[k]) < 1e-9:                           # parallel to this slab: inside it or never
                    inside = np.abs(o[k]) <= box.half[k]
                    tfar = np.where(inside, tfar, -np.inf).astype(np.float32)
                    continue
                t1 = (np.float32(-box.half[k]) - o[k]) / np.float32(ld[k])
                t2 = (np.float32(box.half[k]) - o[k]) / np.float32(ld[k])
                tnear = np.maximum(tnear, np.minimum(t1, t2))
                tfar = np.minimum(tfar, np.maximum(t1, t2))
            hit = (tfar >= np.maximum(tnear, np.float32(1e-3)))
            view = out[y0:y1, x0:x1]
            view[g] |= hit
        return out

    def _intersect(self, t: int, pose: np.ndarray, C: np.ndarray, d: list, inv: list
                   ) -> tuple[np.ndarray, np.ndarray]:
        """Nearest hit per pixel: (ray parameter float32 [H,W] (inf = sky), surface id intp [H,W])."""
        sc = self.scene
        tbest = np.full((sc.height, sc.width), np.inf, np.float32)
        sid = np.zeros((sc.height, sc.width), np.intp)
        if sc.road.grade:                                       # the road's profile (synth/road.py)
            hit = sc.road.ground_hits(C, d)
            self._keep_nearest(tbest, sid, hit.astype(np.float32), np.isfinite(hit), _GROUND)
        else:       # ground plane Y = 0 (camera above it at C_y < 0): t = -C_y / d_y for rays going down
            self._keep_nearest(tbest, sid, np.float32(-C[1]) * inv[1], d[1] > 0, _GROUND)
        if sc.backdrop_z is not None:
            self._backdrop(C, d, inv, tbest, sid)
        if sc.boxes:
            centres = self.centres(t)                                                   # [B,3] m
            corners = centres[:, None, :] + self.corners                                # [B,8,3] m
            rects = _box_rects((corners - C) @ pose[:3, :3], sc.K, (sc.height, sc.width))
            for b, box in enumerate(sc.boxes):
                if rects[b] is not None:
                    self._box(b, box, centres[b], rects[b], C, d, inv, tbest, sid)
        return tbest, sid

    def _backdrop(self, C: np.ndarray, d: list, inv: list, tbest: np.ndarray, sid: np.ndarray) -> None:
        """Hills: the vertical plane Z = backdrop_z below a smooth skyline (m)."""
        sc = self.scene
        tb = np.float32(sc.backdrop_z - C[2]) * inv[2]
        x = np.float32(C[0]) + tb * d[0]
        y = np.float32(C[1]) + tb * d[1]
        top = np.full(x.shape, -sc.skyline_base - sc.road.rise(sc.backdrop_z), np.float32)   # above the road there
        for a, f, ph in sc.skyline:
            top -= np.float32(a) * np.sin(np.float32(f) * x + np.float32(ph))
        self._keep_nearest(tbest, sid, tb, (d[2] > 0) & (y >= top), _BACKDROP)

    def _box(self, b: int, box: _Box, centre: np.ndarray, rect: tuple[int, int, int, int], C: np.ndarray,
             d: list, inv: list, tbest: np.ndarray, sid: np.ndarray) -> None:
        """Slab test of one box (centre [3] m) against the rays of its image rectangle; keeps the nearest hits."""
        y0, y1, x0, x1 = rect
        o = C - centre
        c, s = math.cos(box.yaw), math.sin(box.yaw)
        if abs(s) < 1e-12 and c > 0:
            ol = o
            il = [iv[y0:y1, x0:x1] for iv in inv]
        else:                                                   # rotate rays into the box frame (R_y^T)
            ol = np.array([c * o[0] - s * o[2], o[1], s * o[0] + c * o[2]])
            dx, dz = d[0][y0:y1, x0:x1], d[2][y0:y1, x0:x1]
            lx = np.float32(c) * dx - np.float32(s) * dz
            lz = np.float32(s) * dx + np.float32(c) * dz
            lx[lx == 0] = 1e-12
            lz[lz == 0] = 1e-12
            with np.errstate(over="ignore"):
                il = [np.float32(1.0) / lx, inv[1][y0:y1, x0:x1], np.float32(1.0) / lz]
        # slab test: entry = max over axes of the near plane, exit = min of the far plane
        tnear = tfar = None
        for k in range(3):
            t1 = np.float32(-box.half[k] - ol[k]) * il[k]
            t2 = np.float32(box.half[k] - ol[k]) * il[k]
            lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
            tnear = lo if tnear is None else np.maximum(tnear, lo, out=tnear)
            tfar = hi if tfar is None else np.minimum(tfar, hi, out=tfar)
        valid = (tnear <= tfar) & (tnear > 1e-3)              # the ray enters the box in front of the camera
        self._keep_nearest(tbest[y0:y1, x0:x1], sid[y0:y1, x0:x1], tnear, valid, _FIRST_BOX + b)

    @staticmethod
    def _keep_nearest(tbest: np.ndarray, sid: np.ndarray, tcand: np.ndarray, valid: np.ndarray, surface: int
                      ) -> None:
        """Where valid and nearer, write ray parameter tcand and surface id into tbest, sid (views, in place)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            tc = np.maximum(tcand, np.float32(1e-3)) / valid      # inf where not valid (arithmetic, no branches)
        hit = tc < tbest
        np.fmin(tbest, tc, out=tbest)                           # fmin: a NaN candidate never wins
        sid += (surface - sid) * hit

    def _shade(self, t: int, C: np.ndarray, d: list, tbest: np.ndarray, sid: np.ndarray) -> np.ndarray:
        """Colour every pixel: sky gradient, textured surfaces, Lambertian sun light (BGR uint8 [H,W,3]).

        Pixels are sorted by material once (a radix sort of small ints), so that each material works on a
        contiguous slice and sky pixels skip the surface geometry.
        """
        sc, tab = self.scene, self.tables
        f32 = np.float32
        codes = np.take(tab["material"], sid.ravel())
        order = np.argsort(codes, kind="stable")
        bounds = np.concatenate([[0], np.cumsum(np.bincount(codes, minlength=len(_MATERIALS) + 1))])
        n_sky = int(bounds[1])
        out = np.empty((3, order.size), f32)
        if n_sky:
            # sky: horizon haze to zenith blue by ray elevation (depends on the direction only)
            sky = order[:n_sky]
            elev = np.sqrt(np.clip(-np.take(d[1].ravel(), sky) / np.take(self.ray_norm, sky), 0.0, 1.0))
            out[:, :n_sky] = _compose([(None, 1.0, (0.92, 0.86, 0.80)), (elev, 1.0, (0.85, 0.55, 0.30))], n_sky)
        pix = order[n_sky:]
        if pix.size:
            out[:, n_sky:] = self._surfaces(t, C, d, tbest, sid, pix, bounds - n_sky)
        planes = []
        for ch in range(3):
            plane = np.empty(order.size, f32)
            plane[order] = out[ch]
            planes.append(np.clip(plane * f32(255.0) + f32(0.5), 0, 255).astype(np.uint8).reshape(sc.height, sc.width))
        return cv2.merge(planes)

    def _surfaces(self, t: int, C: np.ndarray, d: list, tbest: np.ndarray, sid: np.ndarray, pix: np.ndarray,
                  bounds: np.ndarray) -> np.ndarray:
        """Texture and light surface pixels pix [N] (flat indices sorted by material; material m occupies
        bounds[m]..bounds[m+1]; ground and backdrop first) -> planar BGR float [3,N]."""
        tab = self.tables
        f32 = np.float32
        n = pix.size
        ids = np.take(sid.ravel(), pix)
        geo = _Geometry(u=np.empty(n, f32), v=np.empty(n, f32), fp=np.empty(n, f32), shade=np.empty(n, f32),
                        sign=np.empty(n, f32), axis=np.empty(n, np.int8))
        rays = (d[0].ravel(), d[1].ravel(), d[2].ravel(), self.ray_norm, tbest.ravel())
        ground, back = _MATERIAL_CODE[_KIND_GROUND], _MATERIAL_CODE[_KIND_BACKDROP]
        self._plane_geometry(C, rays, pix, int(bounds[ground]), int(bounds[ground + 1]), 1, geo)
        self._plane_geometry(C, rays, pix, int(bounds[back]), int(bounds[back + 1]), 2, geo)
        self._box_geometry(t, C, rays, pix, ids, int(bounds[back + 1]), n, geo)
        u_off, v_off = geo.u + np.take(tab["off_u"], ids), geo.v + np.take(tab["off_v"], ids)
        octaves = _octaves(self.noise, u_off, v_off, geo.fp)
        out = np.empty((3, n), f32)
        for m, material in enumerate(_MATERIALS, start=1):
            a, b = int(bounds[m]), int(bounds[m + 1])
            if a == b:
                continue
            ids_m = ids[a:b]
            texel = _Texel(u=geo.u[a:b], v=geo.v[a:b], fp=geo.fp[a:b], axis=geo.axis[a:b], sign=geo.sign[a:b],
                           octaves=[o[a:b] for o in octaves],
                           p=lambda name, ids_m=ids_m: np.take(tab[name], ids_m, axis=-1))
            out[:, a:b] = material(texel)
            if self.photo is not None:
                self._photo_detail(m, ids_m, u_off[a:b], v_off[a:b], geo.fp[a:b], out[:, a:b])
        out *= geo.shade
        return out

    def _photo_detail(self, m: int, ids: np.ndarray, u: np.ndarray, v: np.ndarray, fp: np.ndarray,
                      colour: np.ndarray) -> None:
        """Modulate material m's colour (planar BGR float32 [3, N], in place) by each surface's photo tile at
        texture coords u, v (m, offset per surface) with footprint fp (m); a surface without a tile has
        strength 0 (gain 1)."""
        assert self.photo is not None and self.bank is not None
        atlas = self.bank.ground if m == _MATERIAL_CODE[_KIND_GROUND] else self.bank.upright
        colour *= detail_gain(atlas, np.take(self.photo.tile, ids), u, v, fp, np.take(self.photo.texel, ids),
                              np.take(self.photo.strength, ids))

    def _light(self, nx: np.ndarray | float, ny: np.ndarray | float, nz: np.ndarray | float) -> np.ndarray | float:
        """Lambertian sun plus ambient light, times the scene gain, for world normals (unitless)."""
        sc = self.scene
        sun = sc.sun
        return (sc.ambient + (1.0 - sc.ambient) * np.maximum(nx * sun[0] + ny * sun[1] + nz * sun[2], 0.0)) \
            * np.float32(sc.gain)

    def _footprint(self, dist: np.ndarray, cos_inc: np.ndarray) -> np.ndarray:
        """Pixel footprint on a surface (m): distance / focal, stretched at grazing incidence (cos_inc)."""
        f32 = np.float32
        return (dist * f32(1.0 / self.focal)) / np.sqrt(np.maximum(cos_inc, f32(0.03)))

    def _plane_geometry(self, C: np.ndarray, rays: tuple, pix: np.ndarray, a: int, b: int, axis: int,
                        geo: "_Geometry") -> None:
        """Face coords of the ground (axis 1: u = offset across the road, v = Z) or backdrop (axis 2: u = X,
        v = height) for pix[a:b]; both face the camera (normal up, on a grade the profile's, resp. -Z)."""
        if a == b:
            return
        f32 = np.float32
        p = pix[a:b]
        dx, dy, dz, norm, tb = (np.take(r, p) for r in rays)
        geo.u[a:b] = f32(C[0]) + tb * dx
        if axis == 1:
            geo.v[a:b] = f32(C[2]) + tb * dz
            road = self.scene.road
            if road.curvature:                      # lanes and sidewalks follow the centreline
                z = geo.v[a:b]
                geo.u[a:b] = (geo.u[a:b] - f32(0.5 * road.curvature) * z * z) \
                    / np.sqrt(f32(1.0) + (f32(road.curvature) * z) ** 2)
            if road.grade:                          # the profile's up normal
                ny, nz = road.up_normal(geo.v[a:b])
                cos_inc = np.abs(ny * dy + nz * dz) / norm
                geo.shade[a:b] = self._light(0.0, ny, nz)
            else:
                cos_inc = np.abs(dy) / norm
                geo.shade[a:b] = self._light(0.0, -1.0, 0.0)
        else:
            geo.v[a:b] = -(f32(C[1]) + tb * dy)
            cos_inc = np.abs(dz) / norm
            geo.shade[a:b] = self._light(0.0, 0.0, -1.0)
        geo.fp[a:b] = self._footprint(tb * norm, cos_inc)
        geo.sign[a:b] = -1.0
        geo.axis[a:b] = axis

    def _box_geometry(self, t: int, C: np.ndarray, rays: tuple, pix: np.ndarray, ids: np.ndarray, a: int,
                      b: int, geo: "_Geometry") -> None:
        """Entry face, face coords (u along the face from an edge, v height above the bottom; top face: depth),
        footprint and light of the box pixels pix[a:b] (m)."""
        if a == b:
            return
        sc, tab = self.scene, self.tables
        f32 = np.float32
        p, ib = pix[a:b], ids[a:b]
        take = lambda name: np.take(tab[name], ib)  # noqa: E731  (per-pixel lookup of a surface table)
        dx, dy, dz, norm, tt = (np.take(r, p) for r in rays)
        # hit point relative to the box centre (float32 is enough because it is local), then into the
        # box frame (R_y^T)
        origin = np.zeros((len(sc.boxes) + _FIRST_BOX, 3), np.float64)
        origin[_FIRST_BOX:] = self.centres(t)
        oc = (C[None] - origin).astype(f32)
        rx, ry, rz = (np.take(oc[:, k], ib) + tt * dk for k, dk in enumerate((dx, dy, dz)))
        c, s = take("cos"), take("sin")
        lx, ly, lz = c * rx - s * rz, ry, s * rx + c * rz
        hx, hy, hz = take("half_x"), take("half_y"), take("half_z")
        # entry face: the local coordinate closest to its half extent; one-hot masks, no branches
        qx, qy, qz = np.abs(lx) / hx, np.abs(ly) / hy, np.abs(lz) / hz
        ex = (qx >= qy) & (qx >= qz)
        ey = (qy >= qz) & ~ex
        ez = ~(ex | ey)
        sign = np.sign(ex * lx + ey * ly + ez * lz)
        geo.sign[a:b] = sign
        geo.u[a:b] = lx + hx + ex * (lz + hz - lx - hx)
        geo.v[a:b] = hy - ly + ey * (lz + hz - hy + ly)
        geo.axis[a:b] = ey + f32(2) * ez
        nlx, nly, nlz = sign * ex, sign * ey, sign * ez
        nx, ny, nz = c * nlx + s * nlz, nly, c * nlz - s * nlx
        geo.fp[a:b] = self._footprint(tt * norm, np.abs(nx * dx + ny * dy + nz * dz) / norm)
        geo.shade[a:b] = self._light(nx, ny, nz)


@dataclass(frozen=True)
class _Geometry:
    """Per-pixel surface geometry, float32 [N] unless noted: face coords u, v (m), footprint fp (m), light
    shade, face sign (+-1 along the face axis) and face axis (int8, 0/1/2 = local X/Y/Z)."""

    u: np.ndarray
    v: np.ndarray
    fp: np.ndarray
    shade: np.ndarray
    sign: np.ndarray
    axis: np.ndarray
