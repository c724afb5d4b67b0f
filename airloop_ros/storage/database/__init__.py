"""The node's keyframe database: descriptors for retrieval, the rest on disk.

The parts
---------
* :mod:`.keyframe_database`: :class:`KeyframeDatabase` (one row of numpy columns per keyframe, the
  per-environment descriptor indexes, add and query) and :class:`KeyframeRecord`.
* :mod:`.blobs`: thumbnails and verification features in the keyframe store
  (:mod:`airloop_ros.storage.keyframe_store`, the file itself).
* :mod:`.feature_blobs`: verification features as bytes, and back.
* :mod:`.versions`: the model version of each descriptor; re-embedding's lag and order.
* :mod:`.persistence`: the saved form (state arrays, ``.npz``, older formats) and the load checks.
* :mod:`.names`: the limits on environment names and frame ids.
"""

from airloop_ros.storage.database.feature_blobs import pack_features, unpack_features
from airloop_ros.storage.database.keyframe_database import KeyframeDatabase, KeyframeRecord
from airloop_ros.storage.database.names import MAX_ENVIRONMENT_BYTES, MAX_FRAME_ID_BYTES, check_name, text_too_long

__all__ = ["KeyframeRecord", "KeyframeDatabase", "MAX_ENVIRONMENT_BYTES", "MAX_FRAME_ID_BYTES", "check_name",
           "pack_features", "text_too_long", "unpack_features"]
