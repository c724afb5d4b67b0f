"""Point-to-plane ICP between two camera-frame clouds: projective data association and Gauss-Newton steps.

The machinery of :func:`.depth_registration.register`: a point's partner is the target sample
nearest, in the image, to the pixel it projects to (:class:`ProjectiveAssociation`); pairs are
gated by distance and normal angle (:func:`associate`); each step minimises the plane distances
``n_i . (T p_i - q_i)`` for a left update of T (:func:`point_to_plane_step`).
"""

from __future__ import annotations

import cv2
import numpy as np

from .distortion import NO_DISTORTION, Distortion, distort_pixels

__all__ = ["ProjectiveAssociation", "project_points", "associate", "point_to_plane_step", "icp"]


class ProjectiveAssociation:
    """Projective data association (as KinectFusion): a point's partner is the sample nearest, in the
    image, to the pixel it projects to. One label image per cloud (a distance transform over its
    sample pixels) makes a lookup O(1) per point."""

    def __init__(self, samples: np.ndarray, cloud: np.ndarray, K: np.ndarray, image_size,
                 distortion: Distortion = NO_DISTORTION):
        h, w = image_size
        self.cloud, self.K, self.h, self.w, self.distortion = cloud, K, h, w, distortion
        u = np.clip(np.rint(samples[:, 0]).astype(np.int64), 0, w - 1)
        v = np.clip(np.rint(samples[:, 1]).astype(np.int64), 0, h - 1)
        mask = np.ones((h, w), np.uint8)
        mask[v, u] = 0
        gap, labels = cv2.distanceTransformWithLabels(mask, cv2.DIST_L2, 3, labelType=cv2.DIST_LABEL_PIXEL)
        self.gap = gap  # pixels from each pixel to its nearest sample
        self.spacing = float(np.sqrt(h * w / max(len(samples), 1)))  # their typical spacing if spread evenly
        # labels number the zero pixels in row-major order; a pixel holding two samples keeps one
        flat = v * w + u
        order = np.unique(flat, return_index=True)[1]
        self.labels = order[labels.astype(np.int64) - 1]

    def nearest(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(partner index, 3-D distance; inf where p projects outside the image or lies behind)."""
        j, d, _ = self.lookup(p)
        return j, d

    def lookup(self, p: np.ndarray):
        """``nearest`` and the pixel gap from the projection to the partner (inf outside)."""
        u, v, front = project_points(p, self.K, self.distortion)
        u, v = np.rint(u), np.rint(v)
        ok = front & (u >= 0) & (u <= self.w - 1) & (v >= 0) & (v <= self.h - 1)  # False for NaN
        j = np.zeros(len(p), np.int64)
        j[ok] = self.labels[v[ok].astype(np.int64), u[ok].astype(np.int64)]
        d = np.full(len(p), np.inf)
        d[ok] = np.linalg.norm(p[ok] - self.cloud[j[ok], :3], axis=1)
        g = np.full(len(p), np.inf)
        g[ok] = self.gap[v[ok].astype(np.int64), u[ok].astype(np.int64)]
        return j, d, g


def project_points(p: np.ndarray, K: np.ndarray, distortion: Distortion):
    """(u, v, in front) raw pixels of camera-frame points (NaN beyond the distortion model's reach)."""
    z = p[:, 2]
    front = z > 0.1
    zs = np.where(front, z, 1.0)
    u, v = K[0, 0] * p[:, 0] / zs + K[0, 2], K[1, 1] * p[:, 1] / zs + K[1, 2]
    if distortion.identity:
        return u, v, front
    uv = distort_pixels(np.stack([u, v], 1), K, distortion)
    return uv[:, 0], uv[:, 1], front


def associate(T, src, tgt, tree, gate, cos_normal):
    """(source index, target index, signed plane distance) of the gated correspondences under T."""
    p = src[:, :3] @ T[:3, :3].T + T[:3, 3]
    j, d = tree.nearest(p)
    keep = (d < gate) & (np.sum((src[:, 3:] @ T[:3, :3].T) * tgt[j, 3:], 1) > cos_normal)
    i, j = np.nonzero(keep)[0], j[keep]
    return i, j, np.sum((p[i] - tgt[j, :3]) * tgt[j, 3:], 1)


def point_to_plane_step(T, p_s, q_t, n_t):
    """One Gauss-Newton step (left update Exp(omega, t) T); (new T, largest step component)."""
    p = p_s @ T[:3, :3].T + T[:3, 3]
    r = np.sum((p - q_t) * n_t, 1)
    J = np.concatenate([np.cross(p, n_t), n_t], 1)
    try:
        x = -np.linalg.solve(J.T @ J + 1e-9 * np.eye(6), J.T @ r)
    except np.linalg.LinAlgError:
        return T, 0.0
    D = np.eye(4)
    D[:3, :3] = cv2.Rodrigues(x[:3].reshape(3, 1))[0]
    D[:3, 3] = x[3:]
    return D @ T, float(np.abs(x).max())


def icp(T, src, tgt, tree, gates, iterations, cos_normal):
    """T refined by Gauss-Newton steps on the gated correspondences, one stage per gate (coarse to
    fine); a stage ends after ``iterations`` steps or once a step is below 1e-4, and all end
    where fewer than 6 pairs are left."""
    for gate in gates:
        for _ in range(iterations):
            i, j, _ = associate(T, src, tgt, tree, gate, cos_normal)
            if len(i) < 6:
                return T
            T, dx = point_to_plane_step(T, src[i, :3], tgt[j, :3], tgt[j, 3:])
            if dx < 1e-4:
                break
    return T
