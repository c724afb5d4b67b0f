"""Procedural textures: wall faces, the ground of a place, and the sky panorama.

Everything is generated from seeded generators and integer hashes, so the same
seed always paints the same pixels. Colours are float RGB in [0, 1] while
painting and uint8 when returned.

Wall texture space: each exposed face has a (TEX_ROWS, PPM) texel image; column
j covers s in [s0 + j/PPM, s0 + (j+1)/PPM) along the face, row r covers the
height band just below h = TEX_TOP_M - r/PPM. Heights above TEX_TOP_M reuse the
band [TEX_TOP_M - TEX_WRAP_M, TEX_TOP_M) periodically (``texture_row``), so a
tall building costs no more texels than a low one; the patterns that can reach
that high have a vertical period dividing TEX_WRAP_M.
"""

from __future__ import annotations

import cv2
import numpy as np

from .places import MAT, SIDE_NORMAL_AZ, Place

PPM = 16  # wall texels per metre
TEX_TOP_M = 4.5
TEX_WRAP_M = 2.0
TEX_ROWS = int(round(TEX_TOP_M * PPM))
FLOOR_PPM = 16  # ground texels per metre (finest level)
SKY_H, SKY_W = 120, 720
SKY_EL_MAX = np.deg2rad(60.0)  # sky panorama covers elevations [0, 60] degrees

_U64 = np.uint64


def hash01(salt: int, *keys) -> np.ndarray:
    """Deterministic uniform [0, 1) from integer keys (splitmix64-style mixing)."""
    arrays = np.broadcast_arrays(*[np.asarray(k, dtype=np.int64) for k in keys])
    h = np.full(arrays[0].shape, (int(salt) * 0x9E3779B97F4A7C15) & 0xFFFFFFFFFFFFFFFF, dtype=_U64)
    for k in arrays:
        h = h ^ (k.astype(_U64) + _U64(0x9E3779B97F4A7C15) + (h << _U64(6)) + (h >> _U64(2)))
        h = (h ^ (h >> _U64(30))) * _U64(0xBF58476D1CE4E5B9)
        h = (h ^ (h >> _U64(27))) * _U64(0x94D049BB133111EB)
        h = h ^ (h >> _U64(31))
    return (h >> _U64(11)).astype(np.float64) / float(1 << 53)


def noise_field(rng: np.random.Generator, size: int = 256, beta: float = 2.0) -> np.ndarray:
    """Periodic 1/f^beta noise (size, size) float32 scaled to [0, 1]."""
    white = rng.standard_normal((size, size))
    f = np.fft.fftfreq(size)
    radius = np.hypot(f[:, None], f[None, :])
    radius[0, 0] = 1.0
    spectrum = np.fft.fft2(white) / radius ** (beta / 2)
    spectrum[0, 0] = 0.0
    out = np.real(np.fft.ifft2(spectrum))
    out -= out.min()
    out /= max(out.max(), 1e-12)
    return out.astype(np.float32)


def sample(field: np.ndarray, u, v, freq: float = 1.0, offset=0.0) -> np.ndarray:
    """Nearest lookup of a periodic field at (u, v) metres; ``freq`` field cells per metre / 16."""
    n = field.shape[0]
    r = np.floor((np.asarray(v) * freq + offset) * 16).astype(np.int64) % n
    c = np.floor((np.asarray(u) * freq + offset * 0.61) * 16).astype(np.int64) % n
    return field[r, c]


def texture_row(h: np.ndarray) -> np.ndarray:
    """Texel row of height h (metres above ground), with the periodic band above TEX_TOP_M."""
    h = np.asarray(h)
    base = TEX_TOP_M - TEX_WRAP_M
    wrapped = np.where(h >= TEX_TOP_M, base + np.mod(h - base, TEX_WRAP_M), h)
    return np.clip(((TEX_TOP_M - wrapped) * PPM).astype(np.int64), 0, TEX_ROWS - 1)


def _desaturate(rgb: np.ndarray, amount: float) -> np.ndarray:
    grey = rgb.mean(axis=-1, keepdims=True)
    return rgb * (1 - amount) + grey * amount


PALETTES = {
    "brick": [(0.55, 0.25, 0.18), (0.66, 0.38, 0.24), (0.72, 0.58, 0.38), (0.45, 0.2, 0.16), (0.52, 0.47, 0.44)],
    "facade": [(0.86, 0.8, 0.68), (0.66, 0.74, 0.82), (0.9, 0.66, 0.55), (0.6, 0.72, 0.58), (0.82, 0.82, 0.8),
               (0.95, 0.84, 0.5), (0.75, 0.55, 0.75)],
    "wood": [(0.45, 0.3, 0.18), (0.56, 0.4, 0.24), (0.35, 0.22, 0.14), (0.62, 0.22, 0.18), (0.3, 0.42, 0.55)],
    "hedge": [(0.2, 0.42, 0.15), (0.15, 0.35, 0.18), (0.3, 0.45, 0.12)],
    "stone": [(0.52, 0.52, 0.5), (0.62, 0.59, 0.52), (0.42, 0.44, 0.47), (0.58, 0.5, 0.44)],
    "bark": [(0.36, 0.26, 0.18), (0.42, 0.34, 0.25), (0.3, 0.24, 0.2), (0.82, 0.82, 0.78)],
    "concrete": [(0.56, 0.56, 0.54), (0.66, 0.64, 0.6), (0.5, 0.53, 0.56)],
}
MORTAR = np.array([0.72, 0.7, 0.64], np.float32)
SNOW = np.array([0.93, 0.95, 0.98], np.float32)
WARM_LIGHT = np.array([1.0, 0.82, 0.52], np.float32)


class WallPainter:
    """Paints the exposed faces of a place for one season (see module docstring)."""

    def __init__(self, place: Place, season: str):
        if season not in ("summer", "winter", "autumn"):
            raise ValueError(f"unknown season {season!r}; expected summer, winter or autumn")
        self.place, self.season = place, season
        rng = np.random.default_rng([place.seed, 77])
        self.fields = [noise_field(rng, beta=b) for b in (2.4, 1.6, 3.0)]
        self.salt = place.seed * 1000 + 17

    def paint(self) -> tuple[np.ndarray, np.ndarray]:
        """Returns (albedo, emission): uint8 (F, TEX_ROWS, PPM, 3) each."""
        f = self.place.faces
        n = len(f["iy"])
        albedo = np.zeros((n, TEX_ROWS, PPM, 3), np.float32)
        emission = np.zeros((n, TEX_ROWS, PPM, 3), np.float32)
        row_h = TEX_TOP_M - (np.arange(TEX_ROWS) + 0.5) / PPM
        h = row_h[None, :, None].astype(np.float32)
        for mat_name, mat in MAT.items():
            sel = np.nonzero(f["material"] == mat)[0]
            if len(sel) == 0:
                continue
            s = (f["s0"][sel, None, None] + (np.arange(PPM)[None, None, :] + 0.5) / PPM).astype(np.float32)
            lot = f["lot"][sel]
            pal = np.array(PALETTES[mat_name], np.float32)
            base = pal[(hash01(self.salt, lot, 1) * len(pal)).astype(np.int64)]
            base *= (0.88 + 0.24 * hash01(self.salt, lot, 2)).astype(np.float32)[:, None]
            rgb, emis = getattr(self, "_" + mat_name)(s, h, lot, base[:, None, None, :])
            albedo[sel] = rgb
            if emis is not None:
                emission[sel] = emis
        heights = f["height"][:, None, None]
        if self.season == "winter":
            albedo = _desaturate(albedo, 0.3) * np.array([0.94, 0.97, 1.02], np.float32)
            # Snow on top of blocks that end inside the texture, and a bank at their foot.
            cap = (h > heights - 0.14) & (heights < TEX_TOP_M)  # (F, R, 1)
            wobble = sample(self.fields[1], np.arange(PPM) * 0.07, 0.0)[None, None, :]
            bank = h < 0.15 + 0.1 * wobble  # (1, R, W)
            albedo = np.where((cap | bank)[..., None], SNOW, albedo)
        albedo8 = np.clip(albedo * 255 + 0.5, 0, 255).astype(np.uint8)
        emission8 = np.clip(emission * 255 + 0.5, 0, 255).astype(np.uint8)
        self._decals(albedo8, emission8)
        return albedo8, emission8

    # -- materials: s (F,1,W) metres along, h (1,R,1) metres up, base (F,1,1,3) ------------
    def _n(self, k, u, v, freq, lot):
        return sample(self.fields[k], u, v, freq, (hash01(self.salt, lot, 9) * 16).astype(np.float32)[:, None, None])

    def _brick(self, s, h, lot, base):
        bh, bw = 0.2, 0.45
        row = np.floor(h / bh)
        off = (row % 2) * bw / 2
        col = np.floor((s + off) / bw)
        mortar = (np.mod(h / bh, 1.0) < 0.15) | (np.mod((s + off) / bw, 1.0) < 0.07)
        jitter = (0.78 + 0.44 * hash01(self.salt, lot[:, None, None], row, col)).astype(np.float32)
        grain = 0.9 + 0.2 * self._n(1, s, h, 3.0, lot)
        rgb = base * (jitter * grain)[..., None]
        return np.where(mortar[..., None], MORTAR * grain[..., None], rgb), None

    def _facade(self, s, h, lot, base):
        floor_i = np.floor(h / 2.0)
        y = h - 2.0 * floor_i
        wx = np.mod(s, 1.0)
        cell = np.floor(s)
        grain = 0.92 + 0.16 * self._n(0, s, h, 2.0, lot)
        rgb = base * grain[..., None]
        upper = (floor_i >= 1) & (wx > 0.22) & (wx < 0.78) & (y > 0.7) & (y < 1.6)
        shop = hash01(self.salt, lot[:, None, None], cell, 5) < 0.5
        ground = (floor_i == 0) & (wx > 0.1) & (wx < 0.9) & (y > 0.35) & (y < 1.55) & shop
        door = (floor_i == 0) & ~shop & (wx > 0.3) & (wx < 0.7) & (y < 1.5)
        window = upper | ground
        frame = (floor_i >= 1) & (wx > 0.17) & (wx < 0.83) & (y > 0.62) & (y < 1.68) & ~window
        cornice = (y > 1.88) & (y < 2.0)
        glass = np.array([0.2, 0.27, 0.36], np.float32) + 0.3 * np.clip((y - 0.7) / 0.9, 0, 1)[..., None] * np.array(
            [0.5, 0.55, 0.6], np.float32)
        rgb = np.where(cornice[..., None], rgb * 0.7, rgb)
        rgb = np.where(frame[..., None], rgb * 0.45, rgb)
        rgb = np.where(door[..., None], np.array([0.3, 0.2, 0.14], np.float32) * grain[..., None], rgb)
        rgb = np.where(window[..., None], glass, rgb)
        lit = window & (hash01(self.salt, lot[:, None, None], cell, floor_i, 7) < 0.4)
        emis = np.where(lit[..., None], WARM_LIGHT * (0.7 + 0.3 * grain)[..., None], 0.0).astype(np.float32)
        return rgb, emis

    def _wood(self, s, h, lot, base):
        pw = 0.15
        plank = np.floor(s / pw)
        gap = np.mod(s / pw, 1.0) < 0.12
        tone = (0.8 + 0.35 * hash01(self.salt, lot[:, None, None], plank)).astype(np.float32)
        grain = 0.82 + 0.3 * self._n(2, s * 6.0, h * 0.5, 1.0, lot)
        rgb = base * (tone * grain)[..., None]
        return np.where(gap[..., None], base * 0.3, rgb), None

    def _hedge(self, s, h, lot, base):
        n1 = self._n(0, s, h, 1.5, lot)
        n2 = self._n(1, s, h, 5.0, lot)
        t = np.clip(0.6 * n1 + 0.6 * n2 - 0.1, 0, 1)[..., None]
        if self.season == "winter":
            twig = np.array([0.28, 0.24, 0.2], np.float32)
            back = np.array([0.52, 0.5, 0.47], np.float32)
            rgb = np.where(n2[..., None] > 0.6, twig, back * (0.85 + 0.3 * t))
            snow = self._n(0, s, h, 4.0, lot) > 0.62  # snow clumps caught in the branches
            return np.where(snow[..., None], SNOW * (0.92 + 0.08 * t), rgb), None
        if self.season == "autumn":
            dark, light = np.array([0.4, 0.18, 0.06], np.float32), np.array([0.85, 0.55, 0.12], np.float32)
        else:
            dark, light = base * 0.55, base * 1.6
        rgb = dark * (1 - t) + light * t
        flower = hash01(self.salt, lot[:, None, None], np.floor(s * 16), np.floor(h * 16), 3) < 0.025
        fcol = np.array([[0.95, 0.95, 0.9], [0.95, 0.5, 0.65], [0.95, 0.85, 0.25]], np.float32)[
            (hash01(self.salt, lot, 4) * 3).astype(np.int64)][:, None, None, :]
        return np.where(flower[..., None] & (self.season == "summer"), fcol, rgb), None

    def _stone(self, s, h, lot, base):
        row = np.floor(h / 0.5)
        col = np.floor((s + 0.37 * row) / 0.7)
        joint = (np.mod(h / 0.5, 1.0) < 0.08) | (np.mod((s + 0.37 * row) / 0.7, 1.0) < 0.05)
        tone = (0.8 + 0.3 * hash01(self.salt, lot[:, None, None], row, col)).astype(np.float32)
        grain = 0.85 + 0.3 * self._n(1, s, h, 2.0, lot)
        rgb = base * (tone * grain)[..., None]
        rgb = np.where(joint[..., None], rgb * 0.55, rgb)
        if self.season != "winter":
            moss = (h < 0.35 + 0.3 * self._n(0, s, h * 0, 1.0, lot)) & (self._n(2, s, h, 3.0, lot) > 0.45)
            rgb = np.where(moss[..., None], np.array([0.25, 0.38, 0.15], np.float32) * grain[..., None], rgb)
        return rgb, None

    def _bark(self, s, h, lot, base):
        streak = self._n(0, s * 8.0, h * 0.7, 1.0, lot)
        birch = (hash01(self.salt, lot, 6) < 0.22)[:, None, None]
        rgb = base * (0.55 + 0.65 * streak)[..., None]
        dash = self._n(1, s * 3.0, h * 4.0, 1.0, lot) > 0.72
        birch_rgb = np.where(dash[..., None], np.array([0.08, 0.08, 0.08], np.float32),
                             np.array([0.86, 0.86, 0.82], np.float32) * (0.9 + 0.1 * streak)[..., None])
        rgb = np.where(birch[..., None], birch_rgb, rgb)
        moss = (h < 1.2 * self._n(2, s, h * 0, 1.0, lot) + 0.2) & (self._n(1, s, h, 2.0, lot) > 0.5)
        moss_col = {"summer": (0.22, 0.4, 0.12), "autumn": (0.45, 0.42, 0.12), "winter": (0.93, 0.95, 0.98)}
        return np.where(moss[..., None] & ~birch[..., None], np.array(moss_col[self.season], np.float32), rgb), None

    def _concrete(self, s, h, lot, base):
        grain = 0.85 + 0.25 * self._n(0, s, h, 1.5, lot)
        stain = self._n(2, s * 6.0, h * 0.3, 1.0, lot)
        rgb = base * (grain * (1.0 - 0.25 * np.clip(stain - 0.5, 0, 1) * 2))[..., None]
        joint = (np.mod(h, 1.0) < 0.04) | (np.mod(s, 2.0) < 0.04)
        return np.where(joint[..., None], rgb * 0.6, rgb), None

    # -- decals: signs, posters, blazes, graffiti (the same in every season) -------------
    def _decals(self, albedo: np.ndarray, emission: np.ndarray) -> None:
        f = self.place.faces
        prob = {MAT["brick"]: 0.3, MAT["facade"]: 0.25, MAT["wood"]: 0.2, MAT["stone"]: 0.25,
                MAT["bark"]: 0.12, MAT["concrete"]: 0.5, MAT["hedge"]: 0.0}
        rng = np.random.default_rng([self.place.seed, 91])
        n = len(f["iy"])
        draws = rng.random((n, 12))  # fixed draws per face keep decals seed-stable
        chars = "ABCDEFGHJKLMNPRSTUVWXYZ0123456789"
        for i in range(n):
            d = draws[i]
            if d[0] >= prob[int(f["material"][i])] or f["height"][i] < 1.9:
                continue
            img = albedo[i].copy()
            em = emission[i].copy()
            c1 = tuple(int(v) for v in (40 + 215 * hash01(self.salt, i, np.arange(3), 11)))
            c2 = tuple(255 - v for v in c1)
            top = int(texture_row(1.95 + 0.3 * d[1]))
            bottom = int(texture_row(1.0 + 0.3 * d[2]))
            kind = int(d[3] * 4) if f["material"][i] != MAT["bark"] else 4
            if kind == 0:  # sign with two letters
                cv2.rectangle(img, (0, top), (PPM - 1, bottom), c1, -1)
                text = chars[int(d[4] * len(chars))] + chars[int(d[5] * len(chars))]
                cv2.putText(img, text, (1, bottom - 2), cv2.FONT_HERSHEY_PLAIN, 0.55, c2, 1, cv2.LINE_8)
            elif kind == 1:  # poster with a disc
                cv2.rectangle(img, (1, top), (PPM - 2, bottom), c1, -1)
                cv2.circle(img, (int(3 + d[6] * 10), (top + bottom) // 2), int(2 + d[7] * 3), c2, -1)
            elif kind == 2:  # poster with a triangle
                cv2.rectangle(img, (1, top), (PPM - 2, bottom), c1, -1)
                pts = np.array([[2, bottom - 1], [PPM - 3, bottom - 1], [int(2 + d[6] * 11), top + 1]], np.int32)
                cv2.fillPoly(img, [pts], c2)
            elif kind == 3:  # graffiti stroke
                pts = np.stack([np.linspace(0, PPM - 1, 5), top + (bottom - top) * d[6:11]], 1).astype(np.int32)
                cv2.polylines(img, [pts], False, c1, 2)
            else:  # trail blaze on a trunk
                w0 = int(d[6] * (PPM - 6))
                cv2.rectangle(img, (w0, top), (w0 + 4, top + 8), c1, -1)
            if kind in (0, 1, 2) and d[11] < 0.5:  # lit sign
                mask = np.any(img != albedo[i], axis=-1)
                em[mask] = img[mask]
            albedo[i], emission[i] = img, em


def face_shading(place: Place, light: str, sun_az: float) -> np.ndarray:
    """Per-face brightness: sun: 0.62 + 0.38·max(0, cos(normal_az - sun_az)); overcast 0.82 + 0.08·cos."""
    az = SIDE_NORMAL_AZ[place.faces["side"]]
    if light == "sun":
        return (0.62 + 0.38 * np.maximum(0.0, np.cos(az - sun_az))).astype(np.float32)
    return (0.82 + 0.08 * np.cos(az - sun_az)).astype(np.float32)


# -- ground ---------------------------------------------------------------------------------
def paint_ground(place: Place, season: str) -> np.ndarray:
    """World-aligned ground texture (S*FLOOR_PPM, S*FLOOR_PPM, 3) uint8; row = y·PPM, col = x·PPM."""
    rng = np.random.default_rng([place.seed, 55])
    S, P = place.size, FLOOR_PPM
    n = S * P
    fields = [noise_field(rng, 256, b) for b in (2.6, 1.4)]
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float32) / P
    coarse = sample(fields[0], xx, yy, 0.3)
    fine = sample(fields[1], xx, yy, 2.0)
    style = place.spec.ground
    winter = season == "winter"
    if winter:
        base = SNOW * (0.9 + 0.1 * fine)[..., None] * (0.96 + 0.04 * coarse)[..., None]
    elif style == "grass":
        dark, light = np.array([0.16, 0.36, 0.1]), np.array([0.42, 0.6, 0.2])
        t = np.clip(0.7 * coarse + 0.5 * fine - 0.1, 0, 1)[..., None]
        base = dark * (1 - t) + light * t
    elif style == "asphalt":
        base = np.array([0.3, 0.3, 0.32]) * (0.8 + 0.3 * fine + 0.2 * coarse)[..., None]
    else:  # leaves
        pal = np.array([[0.45, 0.28, 0.1], [0.7, 0.45, 0.12], [0.35, 0.22, 0.12], [0.55, 0.2, 0.08]])
        idx = (hash01(place.seed, np.floor(xx * 8), np.floor(yy * 8)) * 4).astype(np.int64)
        base = pal[idx] * (0.75 + 0.4 * coarse)[..., None]
    img = np.clip(base * 255, 0, 255).astype(np.uint8)

    # Patches (flower beds, puddles, moss) then paths along every road.
    for _ in range(40):
        cx, cy = rng.uniform(2, S - 2, 2) * P
        ax, ay = rng.uniform(0.4, 1.6, 2) * P
        if winter:
            col = (205, 212, 225)
        elif style == "grass":
            col = [(200, 60, 90), (230, 200, 60), (120, 90, 60), (235, 235, 225)][rng.integers(4)]
        elif style == "asphalt":
            col = (45, 48, 55)
        else:
            col = [(60, 85, 35), (95, 70, 45), (150, 120, 40)][rng.integers(3)]
        cv2.ellipse(img, (int(cx), int(cy)), (int(ax), int(ay)), float(rng.uniform(0, 180)), 0, 360, col, -1)
    for road in place.roads.values():
        pts = np.round(road.points * P).astype(np.int32).reshape(-1, 1, 2)
        if style == "asphalt":
            if not winter:
                # Dashed centre line: 1.5 m on, 1.5 m off.
                arc = np.arange(len(road.points)) * 0.1
                on = np.mod(arc, 3.0) < 1.5
                for k in np.nonzero(np.diff(np.r_[0, on.astype(np.int8), 0]) == 1)[0]:
                    j = min(k + 15, len(pts))
                    cv2.polylines(img, [pts[k:j]], False, (235, 235, 225), 2)
        else:
            col = (190, 195, 200) if winter else ((180, 165, 135) if style == "grass" else (115, 90, 65))
            cv2.polylines(img, [pts], road.closed, col, int(1.3 * P))
    # Kerb / base band where blocks meet the ground.
    occ_px = cv2.resize(place.occ.astype(np.uint8), (n, n), interpolation=cv2.INTER_NEAREST)
    near = cv2.distanceTransform((1 - occ_px).astype(np.uint8), cv2.DIST_L2, 3) < 0.45 * P
    band = {"grass": (95, 80, 60), "asphalt": (150, 146, 140), "leaves": (70, 55, 40)}[style]
    if winter:
        band = (225, 230, 238)
    img[near & (occ_px == 0)] = band
    if style == "asphalt" and not winter:
        for _ in range(14):  # manholes
            road = list(place.roads.values())[rng.integers(len(place.roads))]
            p = road.points[rng.integers(len(road.points))] * P
            cv2.circle(img, (int(p[0]), int(p[1])), int(0.35 * P), (60, 60, 62), -1)
            cv2.circle(img, (int(p[0]), int(p[1])), int(0.35 * P), (120, 120, 118), 1)
    return img


def ground_levels(img: np.ndarray) -> list[tuple[np.ndarray, int]]:
    """Ground mip levels (texture, texels per metre): full, 1/4 and 1/16 resolution."""
    n = img.shape[0]
    l1 = cv2.resize(img, (n // 4, n // 4), interpolation=cv2.INTER_AREA)
    l2 = cv2.resize(img, (n // 16, n // 16), interpolation=cv2.INTER_AREA)
    return [(img, FLOOR_PPM), (l1, FLOOR_PPM // 4), (l2, FLOOR_PPM // 16)]


# -- sky ------------------------------------------------------------------------------------
def paint_sky(place: Place, light: str, season: str, sun_az: float, fog_rgb=None) -> np.ndarray:
    """Sky panorama (SKY_H, SKY_W, 3) uint8: row r at elevation SKY_EL_MAX·(1-(r+.5)/SKY_H), col c at azimuth 2πc/SKY_W."""
    if fog_rgb is not None:
        return np.broadcast_to(np.clip(np.asarray(fog_rgb) * 255, 0, 255).astype(np.uint8),
                               (SKY_H, SKY_W, 3)).copy()
    rng = np.random.default_rng([place.seed, 33])
    el = (SKY_EL_MAX * (1 - (np.arange(SKY_H) + 0.5) / SKY_H))[:, None]
    az = (2 * np.pi * np.arange(SKY_W) / SKY_W)[None, :]
    t = np.sqrt(np.clip(el / SKY_EL_MAX, 0, 1))[..., None]
    clouds = noise_field(rng, 256, 2.2)
    cl = clouds[(np.arange(SKY_H) * 256 // SKY_H)[:, None] % 256, (np.arange(SKY_W) * 256 // SKY_W)[None, :]]
    if light == "night":
        zen, hor = np.array([0.01, 0.012, 0.035]), np.array([0.04, 0.05, 0.09])
    elif light == "overcast" or season == "winter":
        zen, hor = np.array([0.6, 0.62, 0.66]), np.array([0.76, 0.78, 0.8])
    else:
        zen, hor = np.array([0.22, 0.42, 0.85]), np.array([0.7, 0.8, 0.92])
    sky = hor * (1 - t) + zen * t
    if light == "night":
        stars = hash01(place.seed, np.arange(SKY_H)[:, None], np.arange(SKY_W)[None, :]) < 0.004
        sky = np.where(stars[..., None], 0.85, sky)
    elif light == "overcast" or season == "winter":
        sky = sky * (0.92 + 0.12 * cl[..., None])
    else:
        cloud = np.clip((cl - 0.55) * 3, 0, 1)[..., None]
        sky = sky * (1 - cloud) + 0.95 * cloud
        d_sun = np.arccos(np.clip(np.cos(el) * np.cos(np.deg2rad(35)) * np.cos(az - sun_az)
                                  + np.sin(el) * np.sin(np.deg2rad(35)), -1, 1))
        sky = np.where((d_sun < np.deg2rad(3.0))[..., None], 1.0, sky + 0.25 * np.exp(-d_sun / 0.12)[..., None])
    # Distant skyline: periodic in azimuth (a sum of sines) so it wraps seamlessly.
    k = np.arange(1, 16)
    amp, ph = rng.uniform(0, 1, 15) / k, rng.uniform(0, 2 * np.pi, 15)
    prof = (amp[:, None] * np.sin(k[:, None] * az + ph[:, None])).sum(0)
    prof = (prof - prof.min()) / max(np.ptp(prof), 1e-9)
    style = place.spec.ground
    if style == "asphalt":  # city: block silhouettes
        step = np.floor(az * 40 / (2 * np.pi))
        prof = hash01(place.seed, step.astype(np.int64), 3)
        top = np.deg2rad(2 + 12 * prof)
        col = np.array([0.4, 0.44, 0.52])
    elif style == "leaves":  # forest: jagged tree line
        top = np.deg2rad(6 + 8 * prof + 3 * hash01(place.seed, np.arange(SKY_W)[None, :], 4))
        col = np.array([0.16, 0.24, 0.16])
    else:  # meadow: rolling hills
        top = np.deg2rad(1.5 + 6 * prof)
        col = np.array([0.38, 0.48, 0.55]) if season != "winter" else np.array([0.82, 0.84, 0.88])
    if light == "night":
        col = col * 0.08
    sky = np.where((el < top)[..., None], col, sky)
    return np.clip(sky * 255, 0, 255).astype(np.uint8)
