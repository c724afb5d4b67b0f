"""Ground-truth labelers for the similarity-aware memory."""

from .base import Labeler, stack_metas
from .covisibility import (
    TARTANAIR_K,
    CovisibilityLabeler,
    downsample_depth,
    intrinsics_matrix,
    ned_to_camera_pose,
    probe_grid,
    siou,
    siou_batch,
)
from .frame_offset import FrameOffsetLabeler
from .pose import PoseLabeler

__all__ = [
    "Labeler",
    "stack_metas",
    "TARTANAIR_K",
    "CovisibilityLabeler",
    "downsample_depth",
    "intrinsics_matrix",
    "ned_to_camera_pose",
    "probe_grid",
    "siou",
    "siou_batch",
    "FrameOffsetLabeler",
    "PoseLabeler",
]
