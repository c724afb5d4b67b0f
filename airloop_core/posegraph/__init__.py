"""Pose-graph backend maths (ROS-free, on GTSAM): keyframe graph, robust loop edges, iSAM2.

- :mod:`.covariance`: 6x6 covariance checks and the ROS <-> GTSAM tangent order.
- :mod:`.graph`: :class:`PoseGraph`, one node per keyframe, odometry and loop edges; its parts:
  :mod:`.keyframes` (odometry chain, :class:`OdometryNoise`), :mod:`.segments`, :mod:`.loops`,
  :mod:`.gate` (consistency gate), :mod:`.sessions` (load, write), :mod:`.optimizer` (iSAM2).
- :mod:`.reasons`: :data:`REASONS` and :class:`Rejected`; :mod:`.pose3`: pose7 <-> ``gtsam.Pose3``.
- :mod:`.io`: TUM trajectories, g2o graphs and session folders, written atomically.
"""

from .covariance import InvalidCovariance, check_covariance, gtsam_to_ros, ros_to_gtsam
from .graph import REASONS, OdometryNoise, PoseGraph, Rejected
from .io import read_g2o, read_session, read_tum, write_g2o, write_session, write_tum

__all__ = [
    "REASONS",
    "InvalidCovariance",
    "OdometryNoise",
    "PoseGraph",
    "Rejected",
    "check_covariance",
    "gtsam_to_ros",
    "read_g2o",
    "read_session",
    "read_tum",
    "ros_to_gtsam",
    "write_g2o",
    "write_session",
    "write_tum",
]
