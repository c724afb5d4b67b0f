"""The one in-memory record every converter yields and every bag writer consumes."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Default topic names of the bags this project writes (and the node reads).
TOPIC_IMAGE = "/camera/image_raw"
TOPIC_IMAGE_COMPRESSED = "/camera/image_raw/compressed"
TOPIC_CAMERA_INFO = "/camera/camera_info"
TOPIC_DEPTH = "/camera/depth/image_raw"
TOPIC_ODOM = "/odom"
TOPIC_GROUND_TRUTH = "/ground_truth/pose"
TOPIC_ENVIRONMENT = "/airloop/environment"
TOPIC_TF_STATIC = "/tf_static"


@dataclass
class FrameRecord:
    """One camera frame of a data set with what is known about it.

    pose is ``[x, y, z, qx, qy, qz, qw]`` (world <- body, ROS axes:
    x forward, y left, z up for the body); depth is metres, float32 (H, W);
    K is the 3x3 intrinsic matrix of ``image``'s resolution. The body is the
    camera (``frame_id``) unless ``extra['body_frame']`` names another frame
    (a robot's ``base_link``), whose mount ``extra['tf_static']`` may give:
    ``(parent, child, pose7)`` edges, the child's pose in the parent.
    """

    stamp: float
    env: str
    image: np.ndarray
    index: int
    pose: np.ndarray | None = None
    depth: np.ndarray | None = None
    K: np.ndarray | None = None
    frame_id: str = "camera"
    extra: dict = field(default_factory=dict)
