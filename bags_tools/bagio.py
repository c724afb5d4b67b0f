"""The bag I/O API in one import, for callers outside ``bags_tools``.

The code lives in three modules: :mod:`bags_tools.bag_writer` (atomic
rosbag2/MCAP writing), :mod:`bags_tools.bag_reader` (opening, CRC
verification, raw messages) and :mod:`bags_tools.frames` (FrameRecords to
topics and back). This module only re-exports their public names.
"""

from bags_tools.bag_reader import BagFormatError, BagReader, open_reader, verify_bag
from bags_tools.bag_writer import BagWriter, check_output, is_bag_dir
from bags_tools.frames import DEFAULT_TOPICS, pick_image_topic, read_frames, write_bag

__all__ = [
    "BagFormatError",
    "BagReader",
    "BagWriter",
    "DEFAULT_TOPICS",
    "check_output",
    "is_bag_dir",
    "open_reader",
    "pick_image_topic",
    "read_frames",
    "verify_bag",
    "write_bag",
]
