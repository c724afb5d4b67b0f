"""Deterministic place images and a looping route, for node tests and benches.

Not a renderer (bags_tools.synth is the project's world generator): each place
gets its own image, a smooth random colour field plus a stripe texture whose
colours, orientation and frequency are drawn from the place id; every visit
adds independent pixel noise, so revisits are similar but never identical and
different places differ in colour and texture.

The route is a circle of ``n_places`` places driven for ``laps`` laps, the
camera looking along the direction of travel, so the place of frame i is
``i mod n_places`` and ground truth follows from the index alone.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

__all__ = ["place_image", "circle_route"]


def place_image(place: int, visit: int, size_hw: tuple[int, int] = (120, 160), noise: float = 6.0,
                seed: int = 0) -> np.ndarray:
    """RGB uint8 image of ``place`` on its ``visit``-th visit (see module docstring).

    Two place colours: a smooth 2x3 colour field and a flat colour, interleaved
    by stripes of place-specific orientation and frequency; per visit, Gaussian
    pixel noise of std ``noise``. (No per-visit shift: stride-2 random networks
    alias under pixel shifts, which would make revisits of an untrained test
    model look like new places.)
    """
    h, w = int(size_hw[0]), int(size_hw[1])
    rng = np.random.default_rng([seed, 1000 + int(place)])
    grid = rng.integers(0, 256, (2, 3, 3)).astype(np.uint8)
    field = cv2.resize(grid, (w, h), interpolation=cv2.INTER_LINEAR).astype(np.float64)
    yy, xx = np.mgrid[0:h, 0:w]
    ang = rng.uniform(0, np.pi)
    freq = rng.uniform(0.1, 0.8) * 80.0 / w  # same look at any resolution
    stripes = (np.sin((xx * math.cos(ang) + yy * math.sin(ang)) * freq) > 0)[..., None]
    img = np.where(stripes, field, rng.integers(0, 256, 3).astype(np.float64))
    vrng = np.random.default_rng([seed, 1000 + int(place), 7 + int(visit)])
    img = img + vrng.normal(0.0, noise, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def circle_route(n_places: int = 16, laps: float = 1.5, step_m: float = 1.0, dt_s: float = 1.0,
                 t0_s: float = 100.0) -> list[tuple[float, np.ndarray, int, int]]:
    """Frames ``(stamp_s, pose7, place, visit)`` along a circle of ``n_places`` places.

    Place k sits at angle ``2 pi k / n`` on a circle of circumference
    ``n * step_m``; the yaw is the tangent (travel direction).
    """
    if n_places < 3:
        raise ValueError(f"n_places must be >= 3, got {n_places}")
    radius = n_places * step_m / (2 * math.pi)
    out = []
    for i in range(int(round(n_places * laps))):
        k = i % n_places
        th = 2 * math.pi * k / n_places
        yaw = th + math.pi / 2
        pose = np.array([radius * math.cos(th), radius * math.sin(th), 0.0,
                         0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])
        out.append((t0_s + i * dt_s, pose, k, i // n_places))
    return out
