"""Ground-truth labelers for the similarity-aware memory."""

from .base import Labeler, stack_metas
from .covisibility import CovisibilityLabeler
from .depth_camera import TARTANAIR_K, downsample_depth, intrinsics_matrix, ned_to_camera_pose
from .frame_offset import FrameOffsetLabeler
from .pose import PoseLabeler
from .surface_iou import probe_grid, siou, siou_batch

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
