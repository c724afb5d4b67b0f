"""Similarity-aware memory: FIFO items, pairwise relations, labelers, triplet sampling."""

from .buffer import CROSS_ENV_POLICIES, SimilarityMemory
from .frame_meta import FrameMeta, StoredMeta
from .labelers import (
    CovisibilityLabeler,
    FrameOffsetLabeler,
    Labeler,
    PoseLabeler,
    ned_to_camera_pose,
    siou,
    siou_batch,
    stack_metas,
)
from .relations import NEGATIVE, POSITIVE, UNKNOWN
from .sampler import TripletSampler

__all__ = [
    "CROSS_ENV_POLICIES",
    "SimilarityMemory",
    "FrameMeta",
    "StoredMeta",
    "CovisibilityLabeler",
    "FrameOffsetLabeler",
    "Labeler",
    "PoseLabeler",
    "ned_to_camera_pose",
    "siou",
    "siou_batch",
    "stack_metas",
    "NEGATIVE",
    "POSITIVE",
    "UNKNOWN",
    "TripletSampler",
]
