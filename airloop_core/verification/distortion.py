"""Lens distortion of a CameraInfo: raw (distorted) pixels <-> ideal pinhole pixels of the same K.

The models are sensor_msgs/distortion_models.hpp's, D as in ``CameraInfo.d``. With (x, y) the
normalised coordinates of a ray (z = 1) and r^2 = x^2 + y^2, the raw pixel is K (x_d, y_d, 1):

- ``plumb_bob`` (Brown-Conrady), D = (k1, k2, p1, p2[, k3]):
  x_d = x f + 2 p1 x y + p2 (r^2 + 2 x^2),  y_d = y f + p1 (r^2 + 2 y^2) + 2 p2 x y,
  f = 1 + k1 r^2 + k2 r^4 + k3 r^6;
- ``rational_polynomial``, D = (k1, k2, p1, p2, k3, k4, k5, k6): the same with
  f = (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6); OpenCV's thin-prism
  (s1..s4) and tilt (tau_x, tau_y) terms may follow (12 or 14 values);
- ``equidistant`` (Kannala-Brandt, OpenCV's fisheye), D = (k1, k2, k3, k4):
  theta = atan(r), theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8),
  (x_d, y_d) = (theta_d / r) (x, y).

:func:`undistort_pixels` inverts the model (OpenCV's undistortPoints / fisheye.undistortPoints,
iterated to convergence instead of OpenCV's default five steps, which leave pixels of error
towards the corners) and re-projects with the same K (P = K): ideal pixels, on which PnP, the
essential matrix and back-projection keep their pinhole formulas. :func:`distort_pixels` is the
forward model (cv2.projectPoints / fisheye.distortPoints). Both are pure, and an identity
distortion (an empty or all-zero D, whatever the model) returns the input itself, unconverted.

Distortion acts on normalised coordinates, so one D holds for K scaled to any image size. A
radial polynomial turns back on itself beyond some radius (``Distortion.max_radius``): rays
beyond it are not in the model's image, so :func:`distort_pixels` gives NaN for them, and
:func:`check_distortion_in_image` refuses a D that turns back inside the image itself. K's skew
is not modelled (OpenCV's distortion functions ignore it; CameraInfo cameras have none).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

__all__ = ["MODELS", "Distortion", "NO_DISTORTION", "UnsupportedDistortion", "check_distortion",
           "check_distortion_in_image", "distort_pixels", "undistort_pixels"]

# distortion_model -> the numbers of coefficients accepted
MODELS = {"plumb_bob": (4, 5), "rational_polynomial": (8, 12, 14), "equidistant": (4,)}

# undistortPoints until the step is below 1e-9 (pixels; fisheye: radians), at most 50 steps
_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-9)
_RADIUS_GRID = 4000  # samples of the radial function when looking for its turning point


class UnsupportedDistortion(ValueError):
    """A non-zero D of a distortion_model this module does not implement."""


def _radial(model: str, coeffs: tuple, r: np.ndarray) -> np.ndarray:
    """Distorted normalised radius of undistorted radius r (the radial part of the model)."""
    if model == "equidistant":
        k1, k2, k3, k4 = coeffs
        t = np.arctan(r)
        t2 = t * t
        return t * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
    k = (tuple(coeffs) + (0.0,) * 8)[:8]
    r2 = r * r
    num = 1 + r2 * (k[0] + r2 * (k[1] + r2 * k[4]))
    den = 1 + r2 * (k[5] + r2 * (k[6] + r2 * k[7]))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, r * num / np.where(den > 0, den, 1.0), np.nan)


def _turning_point(model: str, coeffs: tuple) -> tuple[float, float]:
    """(undistorted, distorted) normalised radius where the radial model stops increasing (inf, inf: never)."""
    if model == "equidistant":  # theta up to 90 degrees
        r = np.tan(np.linspace(0.0, math.pi / 2, _RADIUS_GRID + 1)[1:-1])
    else:  # up to 84 degrees off axis: a polynomial lens model is no fit beyond
        r = np.linspace(0.0, 10.0, _RADIUS_GRID + 1)[1:]
    rd = _radial(model, coeffs, r)
    bad = ~np.isfinite(rd) | (rd <= 0) | (np.diff(np.r_[0.0, rd]) <= 0)
    if not bad.any():
        return math.inf, math.inf
    i = int(np.argmax(bad))
    if i == 0:
        return 0.0, 0.0
    return float(r[i - 1]), float(rd[i - 1])


@dataclass(frozen=True)
class Distortion:
    """A validated distortion (use :func:`check_distortion`). ``coeffs`` is empty for no distortion.

    ``max_radius``: the undistorted normalised radius up to which the radial model increases;
    ``max_distorted_radius``: its image, the largest normalised radius of a raw pixel the model reaches.
    """

    model: str = ""
    coeffs: tuple = ()
    max_radius: float = field(default=math.inf, compare=False)
    max_distorted_radius: float = field(default=math.inf, compare=False)

    @property
    def identity(self) -> bool:
        return not self.coeffs

    @property
    def D(self) -> np.ndarray:
        return np.asarray(self.coeffs, np.float64)


NO_DISTORTION = Distortion()


def check_distortion(model, D) -> Distortion:
    """The :class:`Distortion` of a CameraInfo's ``distortion_model`` and ``d``.

    An empty or all-zero D is no distortion whatever the model. ValueError naming what is wrong for
    NaN/inf or a number of coefficients the model does not have; :class:`UnsupportedDistortion` (a
    ValueError) for a non-zero D of a model not in :data:`MODELS`.
    """
    try:
        d = np.asarray(D if D is not None else (), np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"D is not numeric: {D!r}") from None
    if not np.all(np.isfinite(d)):
        raise ValueError(f"D contains NaN/inf: {d.tolist()}")
    if d.size == 0 or not d.any():
        return NO_DISTORTION
    name = str(model).strip()
    if name not in MODELS:
        raise UnsupportedDistortion(f"distortion_model {name!r} with non-zero D {d.tolist()} "
                                    f"(supported: {', '.join(MODELS)})")
    if d.size not in MODELS[name]:
        raise ValueError(f"{name} takes {' or '.join(map(str, MODELS[name]))} coefficients, D has {d.size}")
    coeffs = tuple(float(v) for v in d)
    r_max, rd_max = _turning_point(name, coeffs)
    if r_max == 0.0:
        raise ValueError(f"{name} D {list(coeffs)} does not increase with the radius at the image centre")
    return Distortion(name, coeffs, r_max, rd_max)


def check_distortion_in_image(distortion: Distortion, K, image_size) -> str | None:
    """None when every pixel of an ``image_size`` (height, width) image lies where the model is invertible.

    A D whose radial function turns back inside the image (a calibration extrapolated past its data)
    maps two rays onto one pixel there: its undistortion is not defined.
    """
    if distortion.identity or not math.isfinite(distortion.max_distorted_radius):
        return None
    h, w = image_size
    k = np.asarray(K, np.float64)
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])
    x = _normalized(corners, k)
    reach = float(np.hypot(x[:, 0], x[:, 1]).max())
    if reach >= distortion.max_distorted_radius:
        return (f"{distortion.model} D {list(distortion.coeffs)} turns back at normalised radius "
                f"{distortion.max_distorted_radius:.3f}, inside the {w}x{h} image (corners reach {reach:.3f})")
    return None


def _points(pts) -> np.ndarray:
    p = np.asarray(pts, np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"pixels must be (N, 2), got shape {p.shape}")
    return p


def _normalized(p: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) as normalised image coordinates ``((u - cx) / fx, (v - cy) / fy)``."""
    return (p - k[:2, 2]) / [k[0, 0], k[1, 1]]


def _map_pixels(pts, K, distortion: Distortion, mapping) -> np.ndarray:
    """``mapping(pixels (N, 2) float64, K float64, distortion)`` of ``pts``; ``pts`` itself for the
    identity, and no call for no pixels."""
    if distortion.identity:
        return pts
    p = _points(pts)
    if len(p) == 0:
        return p
    return mapping(p, np.ascontiguousarray(K, np.float64), distortion)


def undistort_pixels(pts, K, distortion: Distortion) -> np.ndarray:
    """Ideal pixels (N, 2), float64, of raw pixels ``pts`` (N, 2): the undistorted ray re-projected with K.

    The identity returns ``pts`` itself. A raw pixel beyond the model's reach
    (``max_distorted_radius``) has no ray: NaN.
    """
    return _map_pixels(pts, K, distortion, _undistort)


def distort_pixels(pts, K, distortion: Distortion) -> np.ndarray:
    """Raw pixels (N, 2), float64, of ideal pixels ``pts`` (N, 2): the forward model of :func:`undistort_pixels`.

    The identity returns ``pts`` itself. A ray beyond the model's turning point (``max_radius``) is
    not in its image: NaN.
    """
    return _map_pixels(pts, K, distortion, _distort)


def _undistort(p: np.ndarray, k: np.ndarray, distortion: Distortion) -> np.ndarray:
    src = np.ascontiguousarray(p).reshape(-1, 1, 2)
    if distortion.model == "equidistant":
        out = cv2.fisheye.undistortPoints(src, k, distortion.D, R=np.eye(3), P=k, criteria=_CRITERIA)
    else:
        out = cv2.undistortPoints(src, k, distortion.D, P=k, criteria=_CRITERIA)
    out = out.reshape(-1, 2).astype(np.float64)
    if math.isfinite(distortion.max_distorted_radius):
        x = _normalized(p, k)
        out[np.hypot(x[:, 0], x[:, 1]) >= distortion.max_distorted_radius] = np.nan
    return out


def _distort(p: np.ndarray, k: np.ndarray, distortion: Distortion) -> np.ndarray:
    x = _normalized(p, k)
    far = np.hypot(x[:, 0], x[:, 1]) >= distortion.max_radius
    x[far] = 0.0  # computed harmlessly, then masked
    if distortion.model == "equidistant":
        out = cv2.fisheye.distortPoints(np.ascontiguousarray(x).reshape(-1, 1, 2), k, distortion.D)
    else:
        rays = np.ascontiguousarray(np.c_[x, np.ones(len(x))])
        out, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), k, distortion.D)
    out = out.reshape(-1, 2).astype(np.float64)
    out[far] = np.nan
    return out
