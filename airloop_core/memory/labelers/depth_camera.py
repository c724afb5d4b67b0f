"""Pinhole depth cameras for the covisibility labels: intrinsics, subsampled depth maps, TartanAir poses.

Camera convention expected by ``siou``: poses are world <- camera of the
OPTICAL frame (z forward, x right, y down), depth is z-depth in metres
(distance along the optical axis, TartanAir's ``depth_left``), pixel (u, v) =
(column, row) with the pixel centre at integer coordinates, and
``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` for the depth map's resolution.
Only relative poses matter, so the world frame may be anything (NED included).
TartanAir poses are the camera BODY in NED (x forward, y right, z down):
convert them with ``ned_to_camera_pose`` first.
"""

from __future__ import annotations

import numpy as np

from ...geometry import matrix_to_quat, quat_multiply, quat_normalize

__all__ = ["TARTANAIR_K", "intrinsics_matrix", "downsample_depth", "ned_to_camera_pose"]

# TartanAir's pinhole model at 640x480.
TARTANAIR_K = np.array([[320.0, 0.0, 320.0], [0.0, 320.0, 240.0], [0.0, 0.0, 1.0]])

# Rotation body(NED: x fwd, y right, z down) <- optical(z fwd, x right, y down):
# its columns are the optical axes written in body coordinates.
_R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
_Q_BODY_OPTICAL = matrix_to_quat(_R_BODY_OPTICAL)


def intrinsics_matrix(K) -> np.ndarray:
    """3x3 float64 intrinsics from a 3x3 matrix or ``(fx, fy, cx, cy)``."""
    k = np.asarray(K, dtype=np.float64)
    if k.shape == (4,):
        fx, fy, cx, cy = k
        k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    if k.shape != (3, 3):
        raise ValueError(f"intrinsics must be a 3x3 matrix or (fx, fy, cx, cy), got shape {k.shape}")
    if not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise ValueError(f"intrinsics must be finite with fx, fy > 0, got {k.tolist()}")
    return k


def downsample_depth(depth, K, stride: int):
    """Subsample a depth map by an integer ``stride`` -> ``(small float32, K_small)``.

    Keeps real samples (pixel ``o + stride*j`` with ``o = stride // 2``) instead of
    averaging, so depth edges do not create phantom surfaces. The matching
    intrinsics are ``fx/s, fy/s, (cx - o)/s, (cy - o)/s``.
    """
    d = np.asarray(depth)
    if d.ndim != 2:
        raise ValueError(f"depth must be 2-D (H, W), got shape {d.shape}")
    s = int(stride)
    if s < 1 or s != stride:
        raise ValueError(f"stride must be a positive integer, got {stride}")
    k = intrinsics_matrix(K)
    h, w = d.shape[0] // s, d.shape[1] // s
    if h == 0 or w == 0:
        raise ValueError(f"stride {s} is larger than the depth map {d.shape}")
    o = s // 2
    small = np.ascontiguousarray(d[o::s, o::s][:h, :w], dtype=np.float32)
    ks = k.copy()
    ks[0, 0] /= s
    ks[1, 1] /= s
    ks[0, 2] = (k[0, 2] - o) / s
    ks[1, 2] = (k[1, 2] - o) / s
    return small, ks


def ned_to_camera_pose(pose) -> np.ndarray:
    """TartanAir pose(s) (NED body: x fwd, y right, z down) -> optical camera pose(s).

    Accepts a pose-file line ``"tx ty tz qx qy qz qw"``, a (7,) or an (N, 7) array.
    Returns world(NED) <- optical camera poses: ``q = q_body * q_body<-optical``
    with optical z = body x, optical x = body y, optical y = body z; the position
    is unchanged.
    """
    if isinstance(pose, str):
        vals = pose.split()
        if len(vals) != 7:
            raise ValueError(f"TartanAir pose line must have 7 numbers, got {len(vals)}: {pose!r}")
        pose = [float(v) for v in vals]
    p = np.asarray(pose, dtype=np.float64)
    single = p.ndim == 1
    p = np.atleast_2d(p)
    if p.ndim != 2 or p.shape[1] != 7:
        raise ValueError(f"pose must have shape (7,) or (N, 7), got {np.shape(pose)}")
    if not np.all(np.isfinite(p)):
        raise ValueError("pose contains NaN/inf")
    out = p.copy()
    out[:, 3:] = quat_normalize(quat_multiply(quat_normalize(p[:, 3:]), _Q_BODY_OPTICAL[None]))
    return out[0] if single else out
