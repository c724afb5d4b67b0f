"""Camera-frame relative poses -> body-frame relative poses (the frame odometry describes).

``T_match_query(body) = B * T_match_query(camera) * B^-1`` with ``B = body_T_camera``
(the camera's pose in the body frame), so that ``T_world_query = T_world_match *
T_match_query`` holds for world <- body poses. A right perturbation maps through
the adjoint of B, so the covariance becomes ``Ad_B cov Ad_B^T``.
"""

from __future__ import annotations

import numpy as np

from ..geometry import as_rigid
from .covariance import transform_covariance

__all__ = ["OPTICAL_BODY_T_CAMERA", "check_body_T_camera", "camera_to_body"]

# Standard optical mounting, zero offset: camera z forward, x right, y down in a
# body with x forward, y left, z up (the columns are the optical axes in body axes).
OPTICAL_BODY_T_CAMERA = np.array([[0.0, 0.0, 1.0, 0.0],
                                  [-1.0, 0.0, 0.0, 0.0],
                                  [0.0, -1.0, 0.0, 0.0],
                                  [0.0, 0.0, 0.0, 1.0]])
OPTICAL_BODY_T_CAMERA.setflags(write=False)


def check_body_T_camera(T) -> np.ndarray:
    """Validated float64 4x4 rigid transform (ValueError naming what is wrong)."""
    return as_rigid(T, "body_T_camera")


def camera_to_body(T_cam: np.ndarray, cov_cam: np.ndarray, body_T_camera=OPTICAL_BODY_T_CAMERA):
    """(T_body 4x4, cov_body 6x6) of a camera-frame relative pose and its right-perturbation covariance."""
    B = check_body_T_camera(body_T_camera)
    T_body = B @ np.asarray(T_cam, np.float64) @ np.linalg.inv(B)
    return T_body, transform_covariance(np.asarray(cov_cam, np.float64), B)
