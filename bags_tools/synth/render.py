"""2.5-D ray caster: what a level pinhole camera sees of a place, as texel indices + depth.

Camera: body frame x forward, y left, z up, at (x, y, z) with heading ``yaw``
and no roll or pitch. The optical frame is the usual x right, y down, z
forward, so a body point (bx, by, bz) projects to
``u = cx - fx·by/bx``, ``v = cy - fy·bz/bx`` (pixel centres at integers).
Horizontal field of view is 90°: ``fx = fy = W/2``, ``cx = (W-1)/2``, ``cy = (H-1)/2``.

Per image column the ray (forward component 1, so its parameter t is the
forward depth) is intersected with every grid line it crosses; crossings that
enter a block are sorted by t. A block is visible in a column when its top
elevation tan e = (h - z)/t rises above every nearer block's (painter's
horizon), so taller blocks show above nearer low ones. Per pixel the nearest
block whose vertical extent covers the pixel's height ``z - t·(v - cy)/fy``
wins; below the horizon with no block it is the ground at depth
``z·fy/(v - cy)``; above, the sky (depth ``SKY_DEPTH``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .places import Place
from .textures import PPM, SKY_EL_MAX, SKY_H, SKY_W, TEX_ROWS, TEX_TOP_M, TEX_WRAP_M

SKY_DEPTH = 1000.0  # metres written for sky pixels (a far, finite plane, as TartanAir does)
MAX_LAYERS = 8  # visible blocks kept per column (farther ones are hidden in practice)
FLOOR_LEVEL_M = (5.0, 16.0)  # ground mip level switches (metres)


def intrinsics(size) -> np.ndarray:
    """3x3 K of an (H, W) image with a 90° horizontal field of view."""
    h, w = check_size(size)
    f = w / 2.0
    return np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])


def check_size(size) -> tuple[int, int]:
    """Validated (height, width) in 8..2048 pixels (ValueError naming the bad size)."""
    try:
        h, w = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ValueError(f"size must be (height, width), got {size!r}") from None
    if h < 8 or w < 8 or h > 2048 or w > 2048:
        raise ValueError(f"size (height, width) must be within 8..2048 pixels, got {(h, w)}")
    return h, w


@dataclass(frozen=True)
class TexelLayout:
    """Where each texture lives in the flat texel buffer: faces, ground levels, sky."""

    n_faces: int
    ground: tuple  # ((side_px, ppm), ...) per level

    @property
    def face_texels(self) -> int:
        return TEX_ROWS * PPM

    @property
    def ground_offsets(self) -> list[int]:
        off, out = self.n_faces * self.face_texels, []
        for n, _ in self.ground:
            out.append(off)
            off += n * n
        return out

    @property
    def sky_offset(self) -> int:
        n, _ = self.ground[-1]
        return self.ground_offsets[-1] + n * n

    @property
    def total(self) -> int:
        return self.sky_offset + SKY_H * SKY_W


def _grid_crossings(k, a0, a, b, da, db, sides):
    """Crossings of each column's ray (origin (a, b), direction (da, db)) with the grid lines
    a = const in front of it (``a0`` = floor(a), ``k`` the line numbers): (ray parameter t, cell
    along a, cell along b, entered side: ``sides[0]`` moving towards +a, else ``sides[1]``)."""
    pos = (da > 0)[:, None]
    line = np.where(pos, a0 + 1 + k, a0 - k)
    t = (line - a) / da[:, None]
    cell_a = np.where(pos, line, line - 1)
    cell_b = np.floor(b + t * db[:, None])
    side = np.where(pos, *sides)
    return t, cell_a, cell_b, side


class Raycaster:
    """Renders texel-index images and depth of one place at one image size."""

    def __init__(self, place: Place, size, layout: TexelLayout):
        self.place, self.layout = place, layout
        self.H, self.W = check_size(size)
        self.K = intrinsics(size)
        fx, cx, cy = self.K[0, 0], self.K[0, 2], self.K[1, 2]
        self.fy = self.K[1, 1]
        self.left = (-(np.arange(self.W) - cx) / fx)  # body y / x of each column's ray
        self.dv = ((np.arange(self.H) - cy) / self.fy)[:, None]  # (H, 1): -(body z)/x per row
        self.e_top = cy / self.fy
        self.lower = self.dv[:, 0] > 0
        el = np.arctan2(-self.dv, np.sqrt(1.0 + self.left[None, :] ** 2))
        self.sky_row = np.clip(((1.0 - el / SKY_EL_MAX) * SKY_H).astype(np.int64), 0, SKY_H - 1) * SKY_W
        self.sky_az = np.arctan(self.left)
        self.k = np.arange(place.size, dtype=np.float64)[None, :]
        self.cols = np.arange(self.W)
        self.rows = np.arange(self.W)[:, None]
        self.occ = place.occ
        # Tables indexed by (cell * 4 + side); unexposed faces draw face 0 (never visible in practice).
        self.occ4 = np.repeat(place.occ.reshape(-1), 4)
        self.height4 = np.repeat(place.height.reshape(-1).astype(np.float64), 4)
        self.face4 = np.maximum(place.face_index, 0).reshape(-1).astype(np.int64)
        self.dv32 = self.dv.astype(np.float32)
        # Rows below the horizon are the last ones (dv > 0); ground depth there is z / dv.
        self.low_rows = int(np.argmax(self.lower)) if self.lower.any() else self.H
        self.ground_d = (1.0 / self.dv[self.low_rows:]).astype(np.float32)
        self.g_offs = np.asarray(layout.ground_offsets, np.int64)
        self.g_sides = np.asarray([g[0] for g in layout.ground], np.int64)
        self.g_ppm = np.asarray([g[1] for g in layout.ground], np.float32)

    def render(self, x: float, y: float, z: float, yaw: float):
        """(texel index (H, W) int64, depth (H, W) float32 metres along the optical axis)."""
        S = self.place.size
        if not (0 < x < S and 0 < y < S) or self.occ[int(y), int(x)]:
            raise ValueError(f"camera position ({x:.2f}, {y:.2f}) is outside the free space of {self.place.spec.name!r}")
        c, s = np.cos(yaw), np.sin(yaw)
        dx = c - s * self.left
        dy = s + c * self.left
        t, face, u, h = self._cast(x, y, z, dx, dy)
        return self._compose(x, y, z, yaw, dx, dy, t, face, u, h)

    def _cast(self, x, y, z, dx, dy):
        S = self.place.size
        fx0, fy0 = np.floor(x), np.floor(y)
        # Only as many grid lines as lie between the camera and the far map edge.
        k = self.k[:, : int(max(S - fx0, fx0 + 1, S - fy0, fy0 + 1))]
        with np.errstate(divide="ignore", invalid="ignore"):
            tx, ixx, iyx, sx = _grid_crossings(k, fx0, x, y, dx, dy, (0, 1))  # vertical lines x = const
            ty, iyy, ixy, sy = _grid_crossings(k, fy0, y, x, dy, dx, (2, 3))  # horizontal lines y = const
        T = np.concatenate([tx, ty], 1)
        IX = np.concatenate([ixx, ixy], 1)
        IY = np.concatenate([iyx, iyy], 1)
        inside = (IX >= 0) & (IX < S) & (IY >= 0) & (IY < S) & (T > 0) & np.isfinite(T)
        # One integer code per crossing: (cell, entered side) -> index of the per-face tables.
        code = (np.where(inside, IY * S + IX, 0).astype(np.int64) * 4
                + np.concatenate([np.broadcast_to(sx, tx.shape), np.broadcast_to(sy, ty.shape)], 1))
        hit = inside & self.occ4[code]
        # Compact the few hits of each column (np.nonzero keeps row order), then sort only them.
        r, c = np.nonzero(hit)
        counts = np.bincount(r, minlength=self.W)
        m = int(counts.max())
        rank = np.arange(len(r)) - (np.cumsum(counts) - counts)[r]
        Tm = np.full((self.W, m), np.inf)
        Tm[r, rank] = T[r, c]
        Cm = np.zeros((self.W, m), np.int64)
        Cm[r, rank] = code[r, c]
        rows = self.rows
        order = np.argsort(Tm, axis=1)
        T = Tm[rows, order]
        code = Cm[rows, order]
        valid = np.isfinite(T)
        H = np.where(valid, self.height4[code], 0.0)
        with np.errstate(invalid="ignore"):
            e = np.where(valid, np.minimum((H - z) / T, self.e_top + 1e-3), -np.inf)
        prev = np.maximum.accumulate(np.concatenate([np.full((e.shape[0], 1), -np.inf), e[:, :-1]], 1), axis=1)
        visible = valid & (e > prev)
        kk = max(1, min(MAX_LAYERS, int(visible.sum(1).max())))
        pick = np.argsort(~visible, axis=1, kind="stable")[:, :kk]  # first kk visible, in order
        ok = visible[rows, pick]
        t = np.where(ok, T[rows, pick], 1e9)
        code = code[rows, pick]
        h = np.where(ok, H[rows, pick], -1.0)
        face = self.face4[code]
        sd = code & 3
        hx = x + t * dx[:, None]
        hy = y + t * dy[:, None]
        fx_, fy_ = hx - np.floor(hx), hy - np.floor(hy)
        u = np.where(sd < 2, np.where(sd == 0, 1.0 - fy_, fy_), np.where(sd == 2, fx_, 1.0 - fx_))
        f32 = np.float32
        return t.T.astype(f32), face.T, u.T.astype(f32), h.T.astype(f32)  # (layers, W)

    def _compose(self, x, y, z, yaw, dx, dy, t, face, u, h):
        H, W = self.H, self.W
        dv = self.dv32
        z32 = np.float32(z)
        sel = np.full((H, W), -1, np.int64)
        for layer in range(t.shape[0] - 1, -1, -1):
            hz = z32 - dv * t[layer][None, :]
            sel = np.where((hz >= 0) & (hz < h[layer][None, :]), layer, sel)
        wall = sel >= 0
        flat = np.maximum(sel, 0) * W + self.cols[None, :]
        t_px = t.reshape(-1)[flat]
        # Texel row of the pixel's height, wrapping heights above TEX_TOP_M (see textures.texture_row).
        hz_px = z32 - dv * t_px
        n_wrap = np.maximum(np.floor((hz_px - np.float32(TEX_TOP_M - TEX_WRAP_M)) * np.float32(1 / TEX_WRAP_M)), 0)
        row = ((np.float32(TEX_TOP_M) - hz_px + np.float32(TEX_WRAP_M) * n_wrap) * np.float32(PPM)).astype(np.int64)
        np.clip(row, 0, TEX_ROWS - 1, out=row)
        col = np.minimum((u.reshape(-1)[flat] * PPM).astype(np.int64), PPM - 1)
        idx = face.reshape(-1)[flat] * (TEX_ROWS * PPM) + row * PPM + col

        # Sky everywhere first, then the ground below the horizon, then walls on top.
        az = np.floor((yaw + self.sky_az) * (SKY_W / (2 * np.pi))).astype(np.int64) % SKY_W
        out = self.sky_row + (self.layout.sky_offset + az)[None, :]
        depth = np.full((H, W), SKY_DEPTH, np.float32)
        low = self.low_rows
        d = self.ground_d * np.float32(z)  # (L, 1) ground depth per row
        X = np.float32(x) + d * dx.astype(np.float32)[None, :]
        Y = np.float32(y) + d * dy.astype(np.float32)[None, :]
        lvl = np.searchsorted(np.asarray(FLOOR_LEVEL_M), d[:, 0])
        sides = self.g_sides[lvl][:, None]
        ppm = self.g_ppm[lvl][:, None]
        gx = np.clip((X * ppm).astype(np.int64), 0, sides - 1)
        gy = np.clip((Y * ppm).astype(np.int64), 0, sides - 1)
        out[low:] = self.g_offs[lvl][:, None] + gy * sides + gx
        depth[low:] = d
        out = np.where(wall, idx, out)
        depth = np.where(wall, t_px, depth)
        return out, depth
