"""What the node keeps: the keyframe database (``database/``: descriptors for retrieval, model
versions, the saved form), the append-only keyframe store of per-keyframe blobs
(``keyframe_store``), and the node's state file (``state_file``: where states may live, what one
holds).
"""
