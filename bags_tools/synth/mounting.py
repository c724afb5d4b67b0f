"""Where the synthetic robot carries its camera: the frames and the rigid mount between them.

The route gives the pose of ``base_link`` (REP-103 body axes: x forward, y left,
z up; on the ground). The camera is bolted on it, offset and turned about z
(the ray caster renders level cameras only: no roll or pitch), in two frames as
ROS drivers name them: ``camera_link`` (body axes, at the lens) and
``camera_optical_frame`` (x right, y down, z forward), the frame the images,
depth and CameraInfo are stamped with. Odometry describes ``base_link`` in
``odom``; the two static edges are what the bag's ``/tf_static`` carries, so a
node finds the camera's pose in the body frame by looking it up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from airloop_core.geometry import matrix_to_pose, pose_to_matrix, wrap_angle_rad
from airloop_core.verification.frames import OPTICAL_BODY_T_CAMERA

__all__ = ["AT_BASE", "BASE_FRAME", "CAMERA_FRAME", "MOUNT", "Mount", "ODOM_FRAME", "OPTICAL_FRAME"]

ODOM_FRAME = "odom"
BASE_FRAME = "base_link"
CAMERA_FRAME = "camera_link"
OPTICAL_FRAME = "camera_optical_frame"


@dataclass(frozen=True)
class Mount:
    """``camera_link`` in ``base_link``: offset (metres) and a turn about z (degrees, left positive)."""

    x: float
    y: float
    z: float
    yaw_deg: float

    def __post_init__(self):
        for name in ("x", "y", "z", "yaw_deg"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"Mount.{name} must be finite, got {getattr(self, name)!r}")

    @property
    def base_T_link(self) -> np.ndarray:
        """``base_link <- camera_link`` (4x4)."""
        h = np.deg2rad(self.yaw_deg) / 2
        return pose_to_matrix([self.x, self.y, self.z, 0.0, 0.0, np.sin(h), np.cos(h)])

    @property
    def body_T_camera(self) -> np.ndarray:
        """``base_link <- camera_optical_frame`` (4x4): what the verifier's ``body_T_camera`` must be."""
        return self.base_T_link @ OPTICAL_BODY_T_CAMERA

    @property
    def body_T_camera_pose7(self) -> list[float]:
        """The same as the node parameter ``verification.body_T_camera`` writes it, [x y z qx qy qz qw]."""
        return [float(v) for v in matrix_to_pose(self.body_T_camera)]

    def static_transforms(self) -> list[tuple[str, str, np.ndarray]]:
        """``(parent, child, child's pose in the parent)`` of the two static edges, as tf2 publishes them."""
        return [(BASE_FRAME, CAMERA_FRAME, matrix_to_pose(self.base_T_link)),
                (CAMERA_FRAME, OPTICAL_FRAME, matrix_to_pose(OPTICAL_BODY_T_CAMERA))]

    def camera_pose(self, base_pose7) -> np.ndarray:
        """world <- camera_link (7,) of a world <- base_link pose: the camera's own pose, which the
        verifier's default mounting (optical rotation, zero offset) describes."""
        return matrix_to_pose(pose_to_matrix(base_pose7) @ self.base_T_link)

    def camera_poses(self, xyz: np.ndarray, yaw: np.ndarray):
        """The camera (``camera_link``) where the base is at ``xyz`` (n, 3) heading ``yaw`` (n,): (xyz, yaw,
        poses (n, 7)); level like the base, so the ray caster renders it."""
        xyz, yaw = np.asarray(xyz, np.float64).reshape(-1, 3), np.asarray(yaw, np.float64).reshape(-1)
        c, s = np.cos(yaw), np.sin(yaw)
        cam = np.stack([xyz[:, 0] + c * self.x - s * self.y, xyz[:, 1] + s * self.x + c * self.y,
                        xyz[:, 2] + self.z], axis=1)
        cyaw = yaw.copy() if self.yaw_deg == 0 else wrap_angle_rad(yaw + np.deg2rad(self.yaw_deg))
        poses = np.concatenate([cam, np.zeros((len(yaw), 2)), np.sin(cyaw / 2)[:, None], np.cos(cyaw / 2)[:, None]],
                               axis=1)
        return cam, cyaw, poses


# A camera on a mast 0.3 m ahead of the base's centre, 0.1 m left, at 1.2 m (the height the world
# was designed to be seen from), turned 10 degrees to the left: the extrinsics a node must know.
MOUNT = Mount(x=0.30, y=0.10, z=1.20, yaw_deg=10.0)
# The camera at the base's centre, looking along its x: for tests of what the images alone show
# (features, matching), where the mount only conjugates the result.
AT_BASE = Mount(x=0.0, y=0.0, z=1.20, yaw_deg=0.0)
