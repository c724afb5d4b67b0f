"""Places: a 2.5-D grid of wall blocks around the roads the camera drives.

A place is a square grid of 1 m cells (world x east = column, y north = row,
cell (iy, ix) covers [ix, ix+1) x [iy, iy+1)). Occupied cells are vertical
blocks of a given height and material standing on the ground plane z = 0; a
ring of boundary blocks closes the world so every ray hits something. Cells
near any camera path of the place are kept free (``clearance`` metres from the
path to the nearest wall), so the camera never enters a wall.

Faces: side 0 = west (x-), 1 = east (x+), 2 = south (y-), 3 = north (y+). A face
is exposed (and gets a texture) when the neighbour on that side is free or
lower. Along an exposed face the texture coordinate s (metres) increases to the
right of a viewer looking at it: W: s = -y, E: s = y, S: s = x, N: s = -x.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np

from .trajectory import ellipse_road, eight_road, line_road, rounded_rect_road

MATERIALS = ("brick", "facade", "wood", "hedge", "stone", "bark", "concrete")
MAT = {name: i for i, name in enumerate(MATERIALS)}
SIDE_NORMAL_AZ = np.array([np.pi, 0.0, -np.pi / 2, np.pi / 2])  # outward normal azimuth per side


@dataclass(frozen=True)
class PlaceSpec:
    """How a place is laid out (see module docstring)."""

    name: str
    roads: Callable[[np.random.Generator, int], dict]
    size: int = 48
    lot: int = 4  # blocks are drawn per lot x lot cells
    lot_prob: float = 0.6  # chance a lot holds blocks
    cell_prob: float = 0.85  # chance a cell of a built lot is a block
    height: tuple = (2.0, 3.5)  # metres, per lot
    height_per_cell: bool = False
    materials: dict = field(default_factory=dict)  # name -> weight
    boundary_height: float = 3.0
    boundary_material: str = "stone"
    clearance: float = 1.0  # metres from any camera path to the nearest wall
    ground: str = "grass"  # floor style


def _jitter(rng, v, rel):
    return v * (1.0 + rel * (2 * rng.random() - 1))


def meadow_roads(rng: np.random.Generator, size: int) -> dict:
    c = np.array([size / 2, size / 2]) + rng.uniform(-1.0, 1.0, 2)
    return {
        "eight": eight_road("eight", c, _jitter(rng, 14.0, 0.06), _jitter(rng, 14.0, 0.06), rng.uniform(-0.25, 0.25)),
        "ring": ellipse_road("ring", c, _jitter(rng, 19.0, 0.04), _jitter(rng, 16.0, 0.04), rng.uniform(-0.1, 0.1),
                             wobble=(0.04, 3, rng.uniform(0, 2 * np.pi))),
        "lane": line_road("lane", (c[0] - 14, c[1] + 11.5 + rng.uniform(-1, 1)),
                          (c[0] + 14, c[1] + 11.5 + rng.uniform(-1, 1))),
    }


def city_roads(rng: np.random.Generator, size: int) -> dict:
    o = rng.uniform(-1.5, 1.5, 2)
    a = np.array([9.0, 9.0, 29.0, 27.0]) + np.r_[o, o] + rng.uniform(-1, 1, 4)
    b = np.array([20.0, 20.0, 39.0, 39.0]) + np.r_[o, o] + rng.uniform(-1, 1, 4)
    return {
        "block_a": rounded_rect_road("block_a", *a, radius=2.0),
        "block_b": rounded_rect_road("block_b", *b, radius=2.0),
        "avenue": line_road("avenue", (5.5 + o[0], 7.0), (5.5 + o[0], 41.0 + o[1])),
    }


def forest_roads(rng: np.random.Generator, size: int) -> dict:
    c = np.array([size / 2, size / 2]) + rng.uniform(-1.0, 1.0, 2)
    return {
        "trail": ellipse_road("trail", c, _jitter(rng, 18.0, 0.05), _jitter(rng, 17.0, 0.05), 0.0,
                              wobble=(0.12, 3, rng.uniform(0, 2 * np.pi))),
        "eight": eight_road("eight", c, _jitter(rng, 10.0, 0.08), _jitter(rng, 12.0, 0.08), rng.uniform(0.3, 1.2)),
        "spur": line_road("spur", (c[0] + 4.0, c[1] - 6.0), (c[0] + 9.0, c[1] - 11.0), (c[0] + 11.0, c[1] - 16.5)),
    }


PLACES = {
    "meadow": PlaceSpec("meadow", meadow_roads, lot=3, lot_prob=0.55, cell_prob=0.8, height=(1.8, 3.4),
                        materials={"hedge": 0.45, "wood": 0.2, "stone": 0.2, "brick": 0.15},
                        boundary_height=2.6, boundary_material="stone", ground="grass"),
    "city": PlaceSpec("city", city_roads, lot=4, lot_prob=1.0, cell_prob=1.0, height=(3.0, 9.0),
                      materials={"facade": 0.5, "brick": 0.3, "concrete": 0.2},
                      boundary_height=12.0, boundary_material="concrete", ground="asphalt"),
    "forest": PlaceSpec("forest", forest_roads, lot=1, lot_prob=0.3, cell_prob=1.0, height=(5.0, 9.0),
                        height_per_cell=True, materials={"bark": 0.88, "stone": 0.12},
                        boundary_height=9.0, boundary_material="bark", ground="leaves"),
}


@dataclass
class Place:
    """A built place (arrays indexed [iy, ix])."""

    spec: PlaceSpec
    seed: int
    roads: dict
    occ: np.ndarray  # (S, S) bool
    height: np.ndarray  # (S, S) float32, 0 where free
    material: np.ndarray  # (S, S) int8, -1 where free
    lot: np.ndarray  # (S, S) int32 lot id (boundary: -1)
    face_index: np.ndarray  # (S, S, 4) int32 index into the face arrays, -1 unexposed
    faces: dict  # per exposed face: iy, ix, side, material, lot, height, s0 (s = s0 + u)
    path_distance: np.ndarray  # (S, S) metres from cell centre to the nearest camera path

    @property
    def size(self) -> int:
        return int(self.occ.shape[0])


def path_distance_field(paths, size: int, px_per_m: int = 8) -> np.ndarray:
    """Distance (m) from every cell centre to the nearest point of any path."""
    canvas = np.full((size * px_per_m, size * px_per_m), 255, np.uint8)
    for path in paths:
        pts = np.round(np.asarray(path) * px_per_m).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(canvas, [pts], False, 0, 1)
    dist = cv2.distanceTransform(canvas, cv2.DIST_L2, 5) / px_per_m
    centres = (np.arange(size) * px_per_m + px_per_m // 2).astype(np.int64)
    return dist[np.ix_(centres, centres)].astype(np.float32)


def build_place(spec: PlaceSpec, seed: int, roads: dict, paths) -> Place:
    """Lay out blocks of ``spec`` around ``paths`` (all camera paths of the place)."""
    rng = np.random.default_rng([int(seed), _crc(spec.name), 2])
    S = spec.size
    for path in paths:
        p = np.asarray(path)
        if p.min() < 2.0 or p.max() > S - 2.0:
            raise ValueError(f"a camera path of place {spec.name!r} leaves the map interior [2, {S - 2}] m")
    dist = path_distance_field(paths, S)
    # A block may stand only where its whole cell is >= clearance from every path.
    buildable = dist >= spec.clearance + np.sqrt(0.5)
    nl = -(-S // spec.lot)
    lot_id = (np.arange(S)[:, None] // spec.lot) * nl + (np.arange(S)[None, :] // spec.lot)
    lot_built = rng.random(nl * nl) < spec.lot_prob
    cell_on = rng.random((S, S)) < spec.cell_prob
    occ = buildable & lot_built[lot_id] & cell_on
    names = list(spec.materials)
    w = np.array([spec.materials[n] for n in names], dtype=np.float64)
    lot_mat = np.array([MAT[n] for n in names])[rng.choice(len(names), size=nl * nl, p=w / w.sum())]
    lo, hi = spec.height
    if spec.height_per_cell:
        height = rng.uniform(lo, hi, (S, S))
    else:
        height = rng.uniform(lo, hi, nl * nl)[lot_id]
    material = lot_mat[lot_id].astype(np.int8)
    # Stones are boulders: lower than the trees / buildings around them.
    stone = material == MAT["stone"]
    height = np.where(stone, np.minimum(height, rng.uniform(1.8, 2.6, (S, S))), height)
    ring = np.zeros((S, S), bool)
    ring[0, :] = ring[-1, :] = ring[:, 0] = ring[:, -1] = True
    occ |= ring
    height = np.where(ring, spec.boundary_height, height)
    material = np.where(ring, MAT[spec.boundary_material], material).astype(np.int8)
    lot = np.where(ring, -1, lot_id).astype(np.int32)
    height = np.where(occ, height, 0.0).astype(np.float32)
    material = np.where(occ, material, -1).astype(np.int8)
    face_index, faces = _faces(occ, height, material, lot)
    return Place(spec, int(seed), roads, occ, height, material, lot, face_index, faces, dist)


def _faces(occ, height, material, lot):
    S = occ.shape[0]
    pad_occ = np.pad(occ, 1, constant_values=True)
    pad_h = np.pad(height, 1, constant_values=np.inf)
    # neighbour (dy, dx) of each side
    offsets = [(0, -1), (0, 1), (-1, 0), (1, 0)]
    exposed = np.zeros((S, S, 4), bool)
    for side, (dy, dx) in enumerate(offsets):
        n_occ = pad_occ[1 + dy:S + 1 + dy, 1 + dx:S + 1 + dx]
        n_h = pad_h[1 + dy:S + 1 + dy, 1 + dx:S + 1 + dx]
        exposed[:, :, side] = occ & (~n_occ | (n_h < height))
    iy, ix, side = np.nonzero(exposed)
    face_index = np.full((S, S, 4), -1, np.int32)
    face_index[iy, ix, side] = np.arange(len(iy), dtype=np.int32)
    s0 = np.select([side == 0, side == 1, side == 2], [-iy - 1.0, iy * 1.0, ix * 1.0], -ix - 1.0)
    faces = {"iy": iy, "ix": ix, "side": side, "material": material[iy, ix].astype(np.int64),
             "lot": lot[iy, ix].astype(np.int64), "height": height[iy, ix], "s0": s0}
    return face_index, faces


def _crc(name: str) -> int:
    return zlib.crc32(name.encode())
