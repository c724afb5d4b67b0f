"""What the node keeps of its keyframes: the keyframe database (``database/``: descriptors for
retrieval, model versions, thumbnails, the saved form) and the append-only keyframe store of
per-keyframe blobs (``keyframe_store``). The state file that holds them is
:mod:`airloop_ros.pipeline.training.state_file`.
"""
