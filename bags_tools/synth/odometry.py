"""Drifting odometry for the synthetic world: noisy planar motion integrated from the ground truth.

Model (per frame step k-1 -> k, in the body frame of frame k-1). The ground
truth moves by forward ``dx``, lateral ``dy``, height ``dz`` and yaw ``dpsi``
over a planar distance ``d = hypot(dx, dy)``; odometry measures

    dx'   = dx (1 + scale_bias)        + N(0, (forward_sigma  * sqrt(d))^2)
    dy'   = dy                         + N(0, (lateral_sigma  * sqrt(d))^2)
    dpsi' = dpsi + yaw_bias_per_m * d  + N(0, yaw_sigma_per_m^2 d + yaw_sigma_per_rad^2 |dpsi|)
    dz'   = dz,   roll = pitch = 0     (the world is planar; the camera neither rolls nor pitches)

and integrates the measured steps from the environment's first ground-truth
pose (odometry restarts at every environment: each is its own run). Noise
grows with sqrt(distance) per step, so the random walk does not depend on the
frame rate; the two biases (a wheel-radius error and a gyro bias) make the
drift systematic, as in wheel or visual odometry. Every parameter is
multiplied by ``noise`` (0 = perfect odometry, equal to the ground truth).

The covariance that goes with it propagates the random part of the model
(not the biases: like a real odometry, it does not know its own bias) with the
planar EKF Jacobians, about the odometry frame's axes, in ROS order
(x y z rot_x rot_y rot_z); z, roll and pitch are exact and carry a small
constant variance so that the matrix stays positive definite. The twist is the
measured step divided by the frame interval, in the body frame, with its
covariance from the same per-step noise.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from airloop_core.geometry import wrap_angle_rad

__all__ = ["EXACT_AXIS_VARIANCE", "OdometryDrift", "OdometryTrack", "drift_odometry"]

EXACT_AXIS_VARIANCE = 1e-8  # z (m^2), roll and pitch (rad^2): exact in the model, kept PD


@dataclass(frozen=True)
class OdometryDrift:
    """Parameters of the drift model (units: m/sqrt(m), rad/sqrt(m), rad/sqrt(rad), 1, rad/m)."""

    forward_sigma: float = 0.03
    lateral_sigma: float = 0.015
    yaw_sigma_per_m: float = float(np.deg2rad(0.2))
    yaw_sigma_per_rad: float = 0.02
    scale_bias: float = 0.02
    yaw_bias_per_m: float = float(np.deg2rad(0.05))

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if not np.isfinite(v):
                raise ValueError(f"OdometryDrift.{f.name} must be finite, got {v!r}")
            if f.name.endswith("sigma") or "sigma_" in f.name:
                if v < 0:
                    raise ValueError(f"OdometryDrift.{f.name} must be >= 0, got {v!r}")

    def scaled(self, noise: float) -> "OdometryDrift":
        """The model with every term multiplied by ``noise`` (>= 0)."""
        noise = float(noise)
        if not (np.isfinite(noise) and noise >= 0):
            raise ValueError(f"odometry noise scale must be finite and >= 0, got {noise!r}")
        return OdometryDrift(**{f.name: float(getattr(self, f.name)) * noise for f in fields(self)})

    @property
    def is_exact(self) -> bool:
        return all(getattr(self, f.name) == 0 for f in fields(self))


@dataclass
class OdometryTrack:
    """Odometry of one environment: ``poses`` (n, 7), ``pose_covariance`` (n, 6, 6),
    ``twist`` (n, 6) body velocity (vx vy vz wx wy wz), ``twist_covariance`` (n, 6, 6)."""

    poses: np.ndarray
    pose_covariance: np.ndarray
    twist: np.ndarray
    twist_covariance: np.ndarray


def _yaw_quat(yaw: np.ndarray) -> np.ndarray:
    z = np.zeros_like(yaw)
    return np.stack([z, z, np.sin(yaw / 2), np.cos(yaw / 2)], axis=-1)


def drift_odometry(xyz, yaw, dt: float, model: OdometryDrift, rng: np.random.Generator) -> OdometryTrack:
    """Integrate the model along a planar ground truth (``xyz`` (n, 3), ``yaw`` (n,) radians).

    Frame 0 of the odometry equals the ground truth (zero covariance); with an
    exact model every pose equals the ground truth.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    yaw = np.asarray(yaw, dtype=np.float64)
    n = len(yaw)
    if xyz.shape != (n, 3) or n < 1:
        raise ValueError(f"xyz must be (n, 3) for n = len(yaw) >= 1, got {xyz.shape} and {yaw.shape}")
    if not (np.all(np.isfinite(xyz)) and np.all(np.isfinite(yaw))):
        raise ValueError("ground truth contains NaN/inf")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be > 0 s, got {dt!r}")
    gt_q = _yaw_quat(yaw)
    gt_poses = np.concatenate([xyz, gt_q], axis=1)
    pose_cov = np.zeros((n, 6, 6))
    twist = np.zeros((n, 6))
    twist_cov = np.zeros((n, 6, 6))
    # Ground-truth steps in the previous body frame.
    dxy = np.diff(xyz[:, :2], axis=0)
    c, s = np.cos(yaw[:-1]), np.sin(yaw[:-1])
    fwd = c * dxy[:, 0] + s * dxy[:, 1]
    lat = -s * dxy[:, 0] + c * dxy[:, 1]
    dz = np.diff(xyz[:, 2])
    dpsi = wrap_angle_rad(np.diff(yaw))
    dist = np.hypot(fwd, lat)
    if model.is_exact:
        twist[1:, 0], twist[1:, 1], twist[1:, 2], twist[1:, 5] = fwd / dt, lat / dt, dz / dt, dpsi / dt
        return OdometryTrack(gt_poses, pose_cov, twist, twist_cov)
    sf = model.forward_sigma * np.sqrt(dist)
    sl = model.lateral_sigma * np.sqrt(dist)
    sy = np.sqrt(model.yaw_sigma_per_m ** 2 * dist + model.yaw_sigma_per_rad ** 2 * np.abs(dpsi))
    # One draw per step and axis, in a fixed order: reproducible from the generator's seed.
    noise = rng.standard_normal((n - 1, 3))
    m_fwd = fwd * (1.0 + model.scale_bias) + sf * noise[:, 0]
    m_lat = lat + sl * noise[:, 1]
    m_yaw = dpsi + model.yaw_bias_per_m * dist + sy * noise[:, 2]
    x = np.empty(n)
    y = np.empty(n)
    th = np.empty(n)
    x[0], y[0], th[0] = xyz[0, 0], xyz[0, 1], yaw[0]
    P = np.zeros((3, 3))  # planar (x, y, yaw) covariance about the odometry axes
    exact = np.diag([0.0, 0.0, EXACT_AXIS_VARIANCE, EXACT_AXIS_VARIANCE, EXACT_AXIS_VARIANCE, 0.0])
    for k in range(1, n):
        ck, sk = np.cos(th[k - 1]), np.sin(th[k - 1])
        a, b = m_fwd[k - 1], m_lat[k - 1]
        x[k] = x[k - 1] + ck * a - sk * b
        y[k] = y[k - 1] + sk * a + ck * b
        th[k] = th[k - 1] + m_yaw[k - 1]
        F = np.array([[1.0, 0.0, -sk * a - ck * b], [0.0, 1.0, ck * a - sk * b], [0.0, 0.0, 1.0]])
        G = np.array([[ck, -sk, 0.0], [sk, ck, 0.0], [0.0, 0.0, 1.0]])
        Q = np.diag([sf[k - 1] ** 2, sl[k - 1] ** 2, sy[k - 1] ** 2])
        P = F @ P @ F.T + G @ Q @ G.T
        C = exact.copy()
        idx = np.array([0, 1, 5])
        C[np.ix_(idx, idx)] = P
        pose_cov[k] = C
        twist[k] = [a / dt, b / dt, dz[k - 1] / dt, 0.0, 0.0, m_yaw[k - 1] / dt]
        tc = exact.copy()
        tc[0, 0], tc[1, 1], tc[5, 5] = sf[k - 1] ** 2 / dt ** 2, sl[k - 1] ** 2 / dt ** 2, sy[k - 1] ** 2 / dt ** 2
        twist_cov[k] = tc
    # Height is exact: the odometry starts at the ground truth's height and follows its steps.
    z = xyz[:, 2].copy()
    th_wrapped = wrap_angle_rad(th)
    poses = np.concatenate([np.stack([x, y, z], axis=1), _yaw_quat(th_wrapped)], axis=1)
    return OdometryTrack(poses, pose_cov, twist, twist_cov)
