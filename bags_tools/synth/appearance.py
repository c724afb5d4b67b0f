"""Appearance of an environment: season textures, lighting, fog, sensor noise.

The textures of a place are painted for a season, shaded per face for the
light, and packed into one flat texel buffer (``render.TexelLayout``) so a
frame is a single gather ``buffer[texel_index]``. Per frame, with d the
depth of each pixel (metres):

- fog:   rgb = rgb·(1 - f) + fog_rgb·f,  f = 1 - exp(-d / fog_m)
- night: rgb = albedo·(ambient + headlamp / (1 + (d / headlamp_m)²)) + emission
- every condition: rgb = gain·rgb + n,  gain ~ U(1 ± gain_jitter) per frame,
  n ~ N(0, noise_sigma²) per pixel and channel (8-bit levels), then clipped.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .places import Place
from .render import SKY_DEPTH, TexelLayout
from .textures import WallPainter, face_shading, ground_levels, paint_ground, paint_sky


@dataclass(frozen=True)
class Condition:
    """How an environment looks (see module docstring for the formulas)."""

    season: str = "summer"  # texture set: summer | winter | autumn
    light: str = "sun"  # sun | overcast | night
    fog_m: float | None = None
    fog_rgb: tuple = (0.8, 0.81, 0.83)
    noise_sigma: float = 2.0
    gain_jitter: float = 0.04
    tint: tuple = (1.0, 1.0, 1.0)
    sun_az: float = 0.8
    ambient: float = 0.04
    headlamp: float = 0.9
    headlamp_m: float = 2.5

    def __post_init__(self):
        if self.light not in ("sun", "overcast", "night"):
            raise ValueError(f"unknown light {self.light!r}; expected sun, overcast or night")
        if self.fog_m is not None and not self.fog_m > 0:
            raise ValueError(f"fog_m must be > 0 metres or None, got {self.fog_m!r}")


def paint(place: Place, season: str, cache: dict | None = None):
    """((albedo, emission) of the faces, ground levels) of a place in a season.

    ``cache`` (a dict owned by the caller) shares the paint between
    environments of one place and season, e.g. within one ``generate`` run.
    """
    key = (place.spec.name, place.seed, season)
    if cache is not None and key in cache and cache[key][0] is place:
        return cache[key][1], cache[key][2]
    walls = WallPainter(place, season).paint()
    ground = ground_levels(paint_ground(place, season))
    if cache is not None:
        cache[key] = (place, walls, ground)
    return walls, ground


class Appearance:
    """Texel buffers of one environment and its per-frame finishing."""

    def __init__(self, place: Place, cond: Condition, size, seed_words, paint_cache: dict | None = None):
        (albedo, emission), ground = paint(place, cond.season, paint_cache)
        self.cond = cond
        n_faces = int(albedo.shape[0])
        self.layout = TexelLayout(n_faces, tuple((g.shape[0], ppm) for g, ppm in ground))
        night = cond.light == "night"
        shade = np.ones(n_faces, np.float32) if night else face_shading(place, cond.light, cond.sun_az)
        fog = cond.fog_rgb if cond.fog_m is not None else None
        sky = paint_sky(place, cond.light, cond.season, cond.sun_az, fog)
        tint = np.asarray(cond.tint, np.float32)
        factor = shade[:, None, None] * tint[None, None, :]  # (F, 1, 3)
        walls = np.empty((n_faces, albedo[0].size // 3, 3), np.uint8)
        np.clip(albedo.reshape(n_faces, -1, 3) * factor + 0.5, 0, 255, out=walls, casting="unsafe")
        parts = [walls.reshape(-1, 3)]
        for img in [g for g, _ in ground] + [sky]:
            flat = img.reshape(-1, 3)
            if not np.all(tint == 1.0):
                flat = np.clip(flat * tint + 0.5, 0, 255).astype(np.uint8)
            parts.append(flat)
        buf = np.concatenate(parts, 0)
        if len(buf) != self.layout.total:
            raise AssertionError("texel buffer does not match its layout")
        self.buffer = _pack(buf)
        self.emission = None
        if night:
            em = np.zeros_like(buf)
            em[: n_faces * (albedo[0].size // 3)] = emission.reshape(-1, 3)
            # The night sky paint (stars, dark skyline) is its own light.
            em[self.layout.sky_offset:] = buf[self.layout.sky_offset:]
            self.emission = _pack(em)
        h, w = size
        self.rng = np.random.default_rng(list(seed_words) + [5])
        self.shape4 = (h, w, 4)
        self.n4 = h * w * 4
        # A bank of 8-bit noise centred on 128, read at a random offset per frame.
        noise = self.rng.standard_normal(self.n4 + _BANK_MARGIN) * cond.noise_sigma + 128.0
        self.noise = np.clip(np.round(noise), 0, 255).astype(np.uint8)
        self.fog = np.float32(255.0) * np.asarray(tuple(cond.fog_rgb) + (0.0,), np.float32)

    def finish(self, idx: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Final uint8 RGB image (H, W, 3) of texel indices ``idx`` seen at ``depth``."""
        c = self.cond
        img = self.buffer[idx].view(np.uint8).reshape(self.shape4)
        if self.emission is not None or c.fog_m is not None:
            rgb = img.astype(np.float32)
            if self.emission is not None:
                light = c.ambient + c.headlamp / (1.0 + (depth / c.headlamp_m) ** 2)
                light = np.where(depth >= SKY_DEPTH, 0.0, light).astype(np.float32)
                rgb = rgb * light[..., None] + self.emission[idx].view(np.uint8).reshape(self.shape4)
            if c.fog_m is not None:
                f = (1.0 - np.exp(-depth / np.float32(c.fog_m)))[..., None]
                rgb += (self.fog - rgb) * f
            img = np.clip(rgb + 0.5, 0, 255).astype(np.uint8)
        gain = 1.0 + c.gain_jitter * (2.0 * self.rng.random() - 1.0)
        off = int(self.rng.integers(0, _BANK_MARGIN))
        out = cv2.addWeighted(img, gain, self.noise[off:off + self.n4].reshape(self.shape4), 1.0, -128.0)
        return cv2.cvtColor(out, cv2.COLOR_RGBA2RGB)


_BANK_MARGIN = 16384


def _pack(rgb: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 -> (N,) uint32 holding RGBX bytes, so one gather fetches a whole texel."""
    out = np.zeros((len(rgb), 4), np.uint8)
    out[:, :3] = rgb
    return out.view(np.uint32)[:, 0].copy()
