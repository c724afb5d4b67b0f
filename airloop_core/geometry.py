"""Rigid-body geometry on the project's pose convention.

A pose is a float64 array of 7, ``[x, y, z, qx, qy, qz, qw]`` (ROS quaternion
order, scalar last), and maps body coordinates to world coordinates
(world <- body): ``p_world = R(q) @ p_body + t``.

Every function validates its input and raises ``ValueError`` naming the bad
argument; quaternion helpers are vectorised over leading ``(..., 4)`` axes.
:func:`as_pose` is the one pose validator: everything that accepts a pose from
outside (odometry, bag records, memory metadata, keyframes) goes through it.
"""

from __future__ import annotations

import math

import numpy as np

from .rejection import ReasonError

__all__ = [
    "QUAT_TOLERANCE",
    "InvalidPose",
    "as_pose",
    "as_rigid",
    "quat_normalize",
    "quat_multiply",
    "quat_conjugate",
    "quat_to_matrix",
    "matrix_to_quat",
    "yaw_from_quat",
    "wrap_angle_deg",
    "wrap_angle_rad",
    "slerp",
    "interpolate_pose",
    "relative_pose",
    "pose_to_matrix",
    "matrix_to_pose",
    "pose_error",
    "rotation_angle_deg",
    "matrix_rotation_angle_deg",
]

# A sender whose quaternions are more than 1 % off unit norm is broken: refused, not renormalised
# (the node's odometry default, the backend's poses and loops, the proximity map poses).
QUAT_TOLERANCE = 0.01
# Below this norm a quaternion carries no rotation information.
_MIN_QUAT_NORM = 1e-12
# as_pose keeps a quaternion this close to unit norm bit for bit, so validating a
# pose twice (e.g. on save and on load) never changes it.
_UNIT_NORM_TOL = 1e-9


def _as_quat(q, name: str = "q") -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.ndim == 0 or q.shape[-1] != 4:
        raise ValueError(f"{name} must have shape (..., 4) as (qx, qy, qz, qw), got {q.shape}")
    return q


POSE_REASONS = {
    "pose_shape": "not a 7-vector [x, y, z, qx, qy, qz, qw]",
    "pose_non_finite": "position or quaternion contains NaN/inf",
    "pose_bad_quaternion": "quaternion norm is zero, or differs from 1 by more than the tolerance",
}


class InvalidPose(ReasonError):
    """A pose refused by :func:`as_pose`; ``reason`` is a key of :data:`POSE_REASONS`."""

    REASONS = POSE_REASONS


def as_pose(pose, name: str = "pose", *, quat_tolerance: float | None = None) -> np.ndarray:
    """Validated float64 copy of a 7-vector pose with a unit quaternion.

    Raises :class:`InvalidPose` (a ValueError) naming ``name`` and the problem:
    wrong shape, NaN/inf, a zero quaternion, or (when ``quat_tolerance`` is
    given) a quaternion norm further than that from 1: a sender whose
    quaternions are that far off is broken, and renormalising would hide it.
    """
    p = np.asarray(pose, dtype=np.float64)
    if p.shape != (7,):
        raise InvalidPose("pose_shape", f"{name} must have shape (7,) as [x,y,z,qx,qy,qz,qw], got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise InvalidPose("pose_non_finite", f"{name} contains NaN/inf: {p.tolist()}")
    n = float(np.linalg.norm(p[3:]))
    if n < _MIN_QUAT_NORM:
        raise InvalidPose("pose_bad_quaternion", f"{name} quaternion has zero norm: {p[3:].tolist()}")
    if quat_tolerance is not None and abs(n - 1.0) > quat_tolerance:
        raise InvalidPose("pose_bad_quaternion",
                          f"{name} quaternion norm |q|={n:.6f} differs from 1 by more than {quat_tolerance}")
    out = p.copy()
    if abs(n - 1.0) > _UNIT_NORM_TOL:
        out[3:] /= n
    return out


def as_rigid(T, name: str = "transform") -> np.ndarray:
    """Validated float64 copy of a 4x4 rigid transform (ValueError naming ``name`` and what is wrong):
    finite, an orthonormal rotation (det +1) and a last row ``0 0 0 1``."""
    B = np.asarray(T, np.float64)
    if B.shape != (4, 4):
        raise ValueError(f"{name} must be 4x4, got shape {B.shape}")
    if not np.all(np.isfinite(B)):
        raise ValueError(f"{name} contains NaN/inf")
    R = B[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0.999 \
            or not np.allclose(B[3], [0, 0, 0, 1]):
        raise ValueError(f"{name} is not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")
    return B.copy()


def quat_normalize(q) -> np.ndarray:
    """Unit quaternion(s) ``q / |q|``; ValueError on zero-norm or non-finite input."""
    q = _as_quat(q)
    if not np.all(np.isfinite(q)):
        raise ValueError("quaternion contains NaN/inf")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < _MIN_QUAT_NORM):
        raise ValueError("quaternion has zero norm; cannot normalise")
    return q / n


def quat_multiply(q1, q2) -> np.ndarray:
    """Hamilton product ``q1 * q2`` (apply q2 first, then q1), scalar-last."""
    a = _as_quat(q1, "q1")
    b = _as_quat(q2, "q2")
    x1, y1, z1, w1 = np.moveaxis(a, -1, 0)
    x2, y2, z2, w2 = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ],
        axis=-1,
    )


def quat_conjugate(q) -> np.ndarray:
    """Conjugate ``(-x, -y, -z, w)``: the inverse of a unit quaternion."""
    q = _as_quat(q).copy()
    q[..., :3] *= -1.0
    return q


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of (normalised) quaternions (..., 4)."""
    x, y, z, w = np.moveaxis(quat_normalize(q), -1, 0)
    r = np.empty(x.shape + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - z * w)
    r[..., 0, 2] = 2 * (x * z + y * w)
    r[..., 1, 0] = 2 * (x * y + z * w)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - x * w)
    r[..., 2, 0] = 2 * (x * z - y * w)
    r[..., 2, 1] = 2 * (y * z + x * w)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def matrix_to_quat(r) -> np.ndarray:
    """Unit quaternion (4,) with ``qw >= 0`` of a 3x3 rotation matrix.

    Shepperd's method: pick the largest of (trace, R00, R11, R22) as the pivot so
    the square root never acts on a near-zero value.
    """
    r = np.asarray(r, dtype=np.float64)
    if r.shape != (3, 3):
        raise ValueError(f"rotation matrix must be 3x3, got {r.shape}")
    if not np.all(np.isfinite(r)):
        raise ValueError("rotation matrix contains NaN/inf")
    tr = np.trace(r)
    pivots = [tr, r[0, 0], r[1, 1], r[2, 2]]
    k = int(np.argmax(pivots))
    if k == 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s]
    elif k == 1:
        s = 2.0 * np.sqrt(max(1.0 + r[0, 0] - r[1, 1] - r[2, 2], 0.0))
        q = [0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
    elif k == 2:
        s = 2.0 * np.sqrt(max(1.0 + r[1, 1] - r[0, 0] - r[2, 2], 0.0))
        q = [(r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(max(1.0 + r[2, 2] - r[0, 0] - r[1, 1], 0.0))
        q = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s, (r[1, 0] - r[0, 1]) / s]
    q = quat_normalize(np.array(q))
    return -q if q[3] < 0 else q


def yaw_from_quat(q):
    """Yaw (radians, rotation about world z, in (-pi, pi]) of quaternion(s) (..., 4).

    ``yaw = atan2(2 (w z + x y), 1 - 2 (y^2 + z^2))`` (ZYX Euler convention).
    Returns a float for a single quaternion, else an array of shape ``q.shape[:-1]``.
    """
    x, y, z, w = np.moveaxis(quat_normalize(q), -1, 0)
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return float(yaw) if np.ndim(yaw) == 0 else yaw


def wrap_angle_deg(d):
    """Wrap angle(s) in degrees to ``[-180, 180)``: ``((d + 180) mod 360) - 180``."""
    a = np.asarray(d, dtype=np.float64)
    out = np.mod(a + 180.0, 360.0) - 180.0
    # mod of values just below a multiple of 360 can round up to 360 exactly.
    out = np.where(out >= 180.0, out - 360.0, out)
    return float(out) if out.ndim == 0 else out


def wrap_angle_rad(a):
    """Wrap angle(s) in radians to ``[-pi, pi)``: ``((a + pi) mod 2 pi) - pi``."""
    x = np.asarray(a, dtype=np.float64)
    out = np.mod(x + np.pi, 2.0 * np.pi) - np.pi
    out = np.where(out >= np.pi, out - 2.0 * np.pi, out)  # same rounding guard as wrap_angle_deg
    return float(out) if out.ndim == 0 else out


def slerp(q0, q1, t):
    """Spherical linear interpolation between unit quaternions along the short arc.

    ``slerp(q0, q1, t) = sin((1-t) th)/sin(th) q0 + sin(t th)/sin(th) q1`` with
    ``cos th = |q0 . q1|`` (q1 negated when the dot is negative, since q and -q
    are the same rotation). Falls back to normalised lerp when th ~ 0.
    ``t`` may be a scalar (returns (4,)) or an array (returns (..., 4)).
    """
    a = quat_normalize(q0)
    b = quat_normalize(q1)
    if a.shape != (4,) or b.shape != (4,):
        raise ValueError(f"slerp needs two (4,) quaternions, got {a.shape} and {b.shape}")
    t_arr = np.asarray(t, dtype=np.float64)
    if not np.all(np.isfinite(t_arr)):
        raise ValueError("slerp t contains NaN/inf")
    dot = float(np.dot(a, b))
    if dot < 0.0:
        b, dot = -b, -dot
    tt = t_arr[..., None]
    if dot > 0.9995:
        out = a + tt * (b - a)
    else:
        th = np.arccos(min(dot, 1.0))
        s = np.sin(th)
        out = (np.sin((1.0 - tt) * th) / s) * a + (np.sin(tt * th) / s) * b
    return quat_normalize(out)


def interpolate_pose(t: float, times, poses) -> np.ndarray:
    """Pose at time ``t`` from a strictly increasing track ``times (N,)``, ``poses (N, 7)``.

    Position is linear and orientation is slerped between the two bracketing
    samples. ``t`` outside ``[times[0], times[-1]]`` raises ValueError (no
    extrapolation: a pose guessed outside the track would silently mislabel).
    """
    ts = np.asarray(times, dtype=np.float64)
    ps = np.asarray(poses, dtype=np.float64)
    if ts.ndim != 1 or ts.size == 0:
        raise ValueError(f"times must be a non-empty 1-D array, got shape {ts.shape}")
    if ps.shape != (ts.size, 7):
        raise ValueError(f"poses must have shape ({ts.size}, 7), got {ps.shape}")
    if not (np.all(np.isfinite(ts)) and np.all(np.isfinite(ps))):
        raise ValueError("times/poses contain NaN/inf")
    if ts.size > 1 and np.any(np.diff(ts) <= 0):
        raise ValueError("times must be strictly increasing")
    t = float(t)
    if not np.isfinite(t) or t < ts[0] or t > ts[-1]:
        raise ValueError(f"t={t} outside the pose track [{ts[0]}, {ts[-1]}]")
    i = int(np.searchsorted(ts, t, side="right")) - 1
    if i >= ts.size - 1:
        return as_pose(ps[-1])
    u = (t - ts[i]) / (ts[i + 1] - ts[i])
    out = np.empty(7)
    out[:3] = (1.0 - u) * ps[i, :3] + u * ps[i + 1, :3]
    out[3:] = slerp(ps[i, 3:], ps[i + 1, 3:], u)
    return out


def pose_to_matrix(pose7) -> np.ndarray:
    """4x4 homogeneous transform ``[[R(q), t], [0, 1]]`` of a pose 7-vector."""
    p = as_pose(pose7)
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(p[3:])
    T[:3, 3] = p[:3]
    return T


def matrix_to_pose(T) -> np.ndarray:
    """Pose 7-vector (``qw >= 0``) of a 4x4 rigid transform."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"transform must be 4x4, got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError("transform contains NaN/inf")
    out = np.empty(7)
    out[:3] = T[:3, 3]
    out[3:] = matrix_to_quat(T[:3, :3])
    return out


def relative_pose(pose_a, pose_b) -> np.ndarray:
    """Pose of b expressed in a's frame: ``T_a^-1 T_b``.

    ``t = R_a^T (t_b - t_a)``, ``q = conj(q_a) * q_b``; so
    ``pose_to_matrix(pose_b) == pose_to_matrix(pose_a) @ pose_to_matrix(relative_pose(pose_a, pose_b))``.
    """
    a = as_pose(pose_a, "pose_a")
    b = as_pose(pose_b, "pose_b")
    ra = quat_to_matrix(a[3:])
    out = np.empty(7)
    out[:3] = ra.T @ (b[:3] - a[:3])
    q = quat_normalize(quat_multiply(quat_conjugate(a[3:]), b[3:]))
    out[3:] = -q if q[3] < 0 else q
    return out


def rotation_angle_deg(q0, q1) -> float:
    """Angle of the rotation between unit quaternions ``q0`` and ``q1``: ``2 acos(|q0 . q1|)`` in degrees."""
    d = abs(float(np.dot(np.asarray(q0, dtype=np.float64), np.asarray(q1, dtype=np.float64))))
    return math.degrees(2.0 * math.acos(min(1.0, d)))


def matrix_rotation_angle_deg(R) -> float:
    """Angle of the rotation matrix ``R`` (3x3) in degrees: ``acos((trace R - 1) / 2)``."""
    c = (float(np.trace(np.asarray(R, dtype=np.float64)[:3, :3])) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def pose_error(estimate, truth) -> tuple[float, float]:
    """(metres, degrees) between two poses (7,): translation and rotation angle of ``truth^-1 estimate``."""
    e = relative_pose(truth, estimate)
    return float(np.linalg.norm(e[:3])), float(np.degrees(2.0 * np.arctan2(np.linalg.norm(e[3:6]), abs(e[6]))))
