"""The procedural multi-environment world: named environments -> FrameRecords.

Environments differ in place (meadow, city, forest) and in appearance
(season, light, fog, noise). The four meadow environments share one layout, so
places recur across conditions; every route revisits its own roads (loops
driven twice, figure-eights, lanes driven there and back), so loop closures
exist inside each environment.

Everything is deterministic from ``seed``: the same seed gives byte-identical
frames, and an environment's frames do not depend on which other
environments are generated with it (only the stamps do).

Frames (:mod:`.mounting`): the route drives ``base_link`` (x forward, y left,
z up, on the ground; roll = pitch = 0); the camera rides on it at the rigid
:data:`~.mounting.MOUNT` (offset and turned), and the images are rendered from
there, stamped ``camera_optical_frame``.

Ground truth per frame: ``pose`` = [x, y, z, qx, qy, qz, qw] world <- base_link,
``depth`` = metres along the optical axis (float32; sky = ``render.SKY_DEPTH``),
``K`` = intrinsics of the image (90° horizontal field of view; see ``render``).

Odometry per frame (``extra['odom_pose']``, ``extra['odom_pose_covariance']``,
``extra['odom_twist']``, ``extra['odom_twist_covariance']``): the drifting
estimate of :mod:`.odometry` of base_link, restarted at each environment's first
pose and reproducible from ``seed``; ``odom_noise=0`` makes it equal the ground
truth. ``extra['body_frame']`` names the frame odometry describes (``base_link``);
each environment's first frame carries ``extra['tf_static']``, the mount's static
edges ``(parent, child, pose7)`` that a bag writes on ``/tf_static``.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from ..records import FrameRecord
from .appearance import Appearance, Condition
from .mounting import BASE_FRAME, MOUNT, OPTICAL_FRAME, Mount
from .odometry import OdometryDrift, OdometryTrack, drift_odometry
from .places import PLACES, Place, build_place
from .render import Raycaster, check_size, intrinsics
from .trajectory import Leg, route_path, sample_route

DEFAULT_FRAMES_PER_ENV = 500
DEFAULT_RATE_HZ = 10.0
DEFAULT_START_STAMP = 1_700_000_000.0  # bag time of the first frame (s); non-zero so sim time is "set"
DEFAULT_SIZE = (120, 160)


@dataclass(frozen=True)
class EnvironmentSpec:
    """One environment: a place, how it looks, and the route the camera drives."""

    name: str
    place: str
    condition: Condition
    route: tuple
    sway_deg: float = 10.0


_ENVS = [
    EnvironmentSpec("meadow_summer", "meadow", Condition("summer", "sun", noise_sigma=2.0, sun_az=0.8), (
        Leg("eight", 1, 0.0, 1.0, 0.0), Leg("ring", 1, 0.0, 1.0, 0.3), Leg("eight", 1, 0.0, 1.0, -0.4),
        Leg("lane", 1), Leg("lane", -1, offset=0.3))),
    EnvironmentSpec("meadow_winter", "meadow", Condition("winter", "overcast", noise_sigma=2.5, sun_az=2.0,
                                                         tint=(0.97, 0.99, 1.04)), (
        Leg("ring", -1, 0.25, 1.0, 0.0), Leg("eight", 1, 0.5, 1.0, 0.3), Leg("ring", -1, 0.25, 0.6, -0.3),
        Leg("lane", -1), Leg("lane", 1))),
    EnvironmentSpec("meadow_night", "meadow", Condition("summer", "night", noise_sigma=6.0), (
        Leg("eight", -1, 0.0, 1.0, 0.0), Leg("ring", 1, 0.5, 1.0, 0.0), Leg("eight", -1, 0.0, 1.0, 0.4))),
    EnvironmentSpec("meadow_fog", "meadow", Condition("summer", "overcast", fog_m=7.0, noise_sigma=3.0), (
        Leg("ring", 1, 0.75, 1.0, 0.0), Leg("lane", 1), Leg("lane", -1), Leg("ring", 1, 0.75, 1.0, 0.4),
        Leg("eight", 1, 0.25, 1.0, 0.0))),
    EnvironmentSpec("city", "city", Condition("summer", "sun", noise_sigma=2.0, sun_az=-0.6), (
        Leg("block_a", 1, 0.0, 1.0, 0.0), Leg("block_b", -1, 0.0, 1.0, 0.0), Leg("block_a", 1, 0.0, 1.0, 0.35),
        Leg("avenue", 1), Leg("avenue", -1))),
    EnvironmentSpec("forest", "forest", Condition("autumn", "overcast", noise_sigma=3.0, tint=(1.0, 0.95, 0.86)), (
        Leg("trail", 1, 0.0, 1.0, 0.0), Leg("eight", 1, 0.0, 1.0, 0.0), Leg("trail", 1, 0.0, 1.0, 0.3),
        Leg("spur", 1), Leg("spur", -1))),
]

# Night and dense fog in each of the three places (the adverse lifelong benchmark).
# Each drives the route of its place's day environment exactly, so it adds no road and every
# layout (cleared around the routes of its place) stays what it was.
_ROUTE = {e.name: e.route for e in _ENVS}
_ADVERSE = [
    EnvironmentSpec("meadow_dense_fog", "meadow", Condition("summer", "overcast", fog_m=3.0, noise_sigma=3.0),
                    _ROUTE["meadow_summer"]),
    EnvironmentSpec("city_night", "city", Condition("summer", "night", noise_sigma=6.0), _ROUTE["city"]),
    EnvironmentSpec("city_fog", "city", Condition("summer", "overcast", fog_m=3.0, noise_sigma=3.0), _ROUTE["city"]),
    EnvironmentSpec("forest_night", "forest", Condition("autumn", "night", noise_sigma=6.0), _ROUTE["forest"]),
    EnvironmentSpec("forest_fog", "forest", Condition("autumn", "overcast", fog_m=3.0, noise_sigma=3.0,
                                                      tint=(1.0, 0.95, 0.86)), _ROUTE["forest"]),
]
# The six of the demo and the first benchmarks; the adverse ones are generated when named.
DEFAULT_ENVIRONMENTS = tuple(e.name for e in _ENVS)
ENVIRONMENTS: dict[str, EnvironmentSpec] = {e.name: e for e in _ENVS + _ADVERSE}


def _crc(name: str) -> int:
    return zlib.crc32(name.encode())


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def resolve_environments(environments) -> list[str]:
    """Validated environment names (None: all, in the default order)."""
    if environments is None:
        return list(DEFAULT_ENVIRONMENTS)
    if isinstance(environments, str):
        environments = [environments]
    names = list(environments)
    if not names:
        raise ValueError("no environments selected")
    for n in names:
        if n not in ENVIRONMENTS:
            raise KeyError(f"unknown synthetic environment {n!r}; available: {', '.join(ENVIRONMENTS)}")
    if len(set(names)) != len(names):
        raise ValueError(f"environments listed twice: {names}")
    return names


def build_place_for(seed: int, place_name: str) -> Place:
    """The layout of ``place_name`` for ``seed``, cleared around every route driven there."""
    seed = _check_seed(seed)
    if place_name not in PLACES:
        raise KeyError(f"unknown place {place_name!r}; available: {', '.join(PLACES)}")
    spec = PLACES[place_name]
    roads = spec.roads(np.random.default_rng([seed, _crc(place_name), 1]), spec.size)
    paths = [route_path(roads, e.route) for e in _ENVS if e.place == place_name]
    return build_place(spec, seed, roads, paths)


def route_poses(seed: int, name: str, frames: int, place: Place | None = None):
    """Ground truth (base_link) of an environment without rendering: (xyz (n, 3), yaw (n,), poses (n, 7))."""
    seed = _check_seed(seed)
    (name,) = resolve_environments([name])
    spec = ENVIRONMENTS[name]
    place = place if place is not None else build_place_for(seed, spec.place)
    path = route_path(place.roads, spec.route)
    phase = np.random.default_rng([seed, _crc(name), 3]).random() * 2 * np.pi
    # the base on the ground: its camera (MOUNT.z above it) sees the world from the height it was designed for
    xyz, yaw = sample_route(path, frames, sway_deg=spec.sway_deg, sway_phase=phase, z0=0.0)
    poses = np.concatenate([xyz, np.zeros((len(yaw), 2)), np.sin(yaw / 2)[:, None], np.cos(yaw / 2)[:, None]], 1)
    return xyz, yaw, poses


def route_odometry(seed: int, name: str, frames: int, rate_hz: float = DEFAULT_RATE_HZ, noise: float = 1.0,
                   model: OdometryDrift | None = None, place: Place | None = None):
    """(ground-truth poses (n, 7), :class:`OdometryTrack`) of an environment, without rendering.

    The odometry's random draws come from ``[seed, crc(name), 5]``: the same for
    an environment whatever others are generated with it.
    """
    seed = _check_seed(seed)
    xyz, yaw, poses = route_poses(seed, name, frames, place)
    drift = (model or OdometryDrift()).scaled(noise)
    track = drift_odometry(xyz, yaw, 1.0 / float(rate_hz), drift, np.random.default_rng([seed, _crc(name), 5]))
    return poses, track


class SynthEnvironment:
    """One environment ready to render: its place, ground-truth poses and camera.

    ``xyz``, ``yaw``, ``poses``: base_link (the route); ``camera_xyz``, ``camera_yaw``, ``camera_poses``:
    camera_link (body axes at the lens), where the images are rendered from; ``body_T_camera``:
    base_link <- camera_optical_frame (4x4) of ``mount``.
    """

    def __init__(self, seed: int, name: str, frames: int = DEFAULT_FRAMES_PER_ENV, size=DEFAULT_SIZE,
                 place: Place | None = None, paint_cache: dict | None = None, mount: Mount = MOUNT):
        seed = _check_seed(seed)
        (name,) = resolve_environments([name])
        self.spec = ENVIRONMENTS[name]
        self.size = check_size(size)
        self.place = place if place is not None else build_place_for(seed, self.spec.place)
        if self.place.spec.name != self.spec.place or self.place.seed != seed:
            raise ValueError(f"place {self.place.spec.name!r} (seed {self.place.seed}) does not belong to {name!r}")
        self.K = intrinsics(self.size)
        self.xyz, self.yaw, self.poses = route_poses(seed, name, frames, self.place)
        self.mount = mount
        self.camera_xyz, self.camera_yaw, self.camera_poses = mount.camera_poses(self.xyz, self.yaw)
        self.body_T_camera = mount.body_T_camera
        self.appearance = Appearance(self.place, self.spec.condition, self.size, [seed, _crc(name)], paint_cache)
        self.caster = Raycaster(self.place, self.size, self.appearance.layout)

    def __len__(self) -> int:
        return len(self.yaw)

    def render(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(image uint8 (H, W, 3), depth float32 (H, W)) of frame i. Call in order for reproducible noise."""
        x, y, z = self.camera_xyz[i]
        idx, depth = self.caster.render(x, y, z, self.camera_yaw[i])
        return self.appearance.finish(idx, depth), depth


def generate(seed: int = 0, environments=None, frames_per_env: int = DEFAULT_FRAMES_PER_ENV,
             size=DEFAULT_SIZE, rate_hz: float = DEFAULT_RATE_HZ,
             start_stamp: float = DEFAULT_START_STAMP, odom_noise: float = 1.0,
             odom_model: OdometryDrift | None = None) -> Iterator[FrameRecord]:
    """Frames of each environment in turn, stamped at ``rate_hz`` without gaps.

    stamp_k = start_stamp + k / rate_hz over all frames k of the run; ``index``
    is the frame's index within its environment; ``extra`` carries ``place``
    and the odometry (module docstring): ``odom_model`` (default
    :class:`OdometryDrift`) scaled by ``odom_noise`` (0: perfect odometry).
    """
    seed = _check_seed(seed)
    names = resolve_environments(environments)
    if isinstance(frames_per_env, bool) or not isinstance(frames_per_env, (int, np.integer)) or frames_per_env < 2:
        raise ValueError(f"frames_per_env must be an integer >= 2, got {frames_per_env!r}")
    size = check_size(size)
    rate_hz = float(rate_hz)
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
    if not np.isfinite(float(start_stamp)) or start_stamp < 0:
        raise ValueError(f"start_stamp must be a finite time >= 0 s, got {start_stamp!r}")
    drift = (odom_model or OdometryDrift()).scaled(odom_noise)
    places: dict[str, Place] = {}
    paint_cache: dict = {}  # environments of one place and season share their paint
    k = 0
    for name in names:
        pname = ENVIRONMENTS[name].place
        if pname not in places:
            places[pname] = build_place_for(seed, pname)
        env = SynthEnvironment(seed, name, frames_per_env, size, place=places[pname], paint_cache=paint_cache)
        odom = drift_odometry(env.xyz, env.yaw, 1.0 / rate_hz, drift, np.random.default_rng([seed, _crc(name), 5]))
        for i in range(len(env)):
            image, depth = env.render(i)
            extra = {"place": pname, "body_frame": BASE_FRAME, **_odom_extra(odom, i)}
            if i == 0:
                extra["tf_static"] = env.mount.static_transforms()
            yield FrameRecord(stamp=float(start_stamp) + k / rate_hz, env=name, image=image, index=i,
                              pose=env.poses[i].copy(), depth=depth, K=env.K.copy(), frame_id=OPTICAL_FRAME,
                              extra=extra)
            k += 1


def _odom_extra(track: OdometryTrack, i: int) -> dict:
    return {"odom_pose": track.poses[i].copy(), "odom_pose_covariance": track.pose_covariance[i].copy(),
            "odom_twist": track.twist[i].copy(), "odom_twist_covariance": track.twist_covariance[i].copy()}
