"""A small, bounded transform tree (what ``/tf_static`` and ``/tf`` describe), ROS-free.

Each frame has at most one parent; an edge ``parent -> child`` holds the child's
pose in the parent (``parent_T_child``, as ``geometry_msgs/TransformStamped``
gives it: header.frame_id = parent, child_frame_id = child). The latest value of
an edge replaces the earlier one (enough for a rigid mount: no time history is
kept). :meth:`FrameTree.lookup` composes the chain between two frames through
their nearest common ancestor, whichever way round they hang.

Bounded, since anyone on the DDS domain may publish transforms: at most
``max_frames`` frames, frame names at most ``max_name_bytes`` bytes (UTF-8), and
an edge that is not a rigid transform (NaN/inf, a quaternion norm off by more
than ``quat_tolerance``), names itself as parent, or would close a cycle is
refused and counted by reason (:data:`REFUSALS`); the tree stays as it was.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import QUAT_TOLERANCE, InvalidPose, as_pose, pose_to_matrix

__all__ = ["MAX_FRAMES", "MAX_FRAME_NAME_BYTES", "REFUSALS", "Edge", "FrameLookupError", "FrameTree",
           "normalise_frame", "tf_edges"]

MAX_FRAMES = 256
MAX_FRAME_NAME_BYTES = 256

# Why an edge was refused (counted per reason).
REFUSALS = {
    "frame_empty": "a frame name is empty",
    "frame_name_too_long": f"a frame name is longer than the limit (default {MAX_FRAME_NAME_BYTES} bytes, UTF-8)",
    "self_transform": "parent and child are the same frame",
    "non_finite": "the transform contains NaN/inf",
    "bad_quaternion": "the rotation quaternion is zero or not of unit norm",
    "too_many_frames": f"the tree already holds its most frames (default {MAX_FRAMES})",
    "cycle": "the edge would make a frame its own ancestor",
}


class FrameLookupError(LookupError):
    """No transform between two frames; ``reason`` is ``unknown_frame`` or ``not_connected``."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class Edge:
    parent: str
    T: np.ndarray        # parent_T_child, 4x4
    static: bool         # from /tf_static (else /tf)


def normalise_frame(name: str) -> str:
    """A frame name as tf2 compares it: surrounding blanks and a leading ``/`` (ROS 1 style) dropped."""
    return str(name).strip().lstrip("/")


def tf_edges(msg) -> list[tuple[str, str, np.ndarray]]:
    """``(parent, child, child's pose7 in the parent)`` of each transform of a tf2_msgs/TFMessage (an rclpy
    message or a rosbags one: only its fields are read), for :meth:`FrameTree.set`, which validates them."""
    out = []
    for t in msg.transforms:
        tr, q = t.transform.translation, t.transform.rotation
        out.append((t.header.frame_id, t.child_frame_id,
                    np.array([tr.x, tr.y, tr.z, q.x, q.y, q.z, q.w], dtype=np.float64)))
    return out


class FrameTree:
    """Not thread-safe: the caller serialises :meth:`set` and :meth:`lookup`."""

    def __init__(self, max_frames: int = MAX_FRAMES, max_name_bytes: int = MAX_FRAME_NAME_BYTES,
                 quat_tolerance: float = QUAT_TOLERANCE):
        if max_frames < 2:
            raise ValueError(f"max_frames must be >= 2, got {max_frames}")
        self.max_frames = int(max_frames)
        self.max_name_bytes = int(max_name_bytes)
        self.quat_tolerance = float(quat_tolerance)
        self._edges: dict[str, Edge] = {}   # child -> its edge to its parent
        self._frames: set[str] = set()
        self.refused: dict[str, int] = {}

    def __len__(self) -> int:
        return len(self._frames)

    def __contains__(self, frame: str) -> bool:
        return normalise_frame(frame) in self._frames

    @property
    def frames(self) -> frozenset:
        return frozenset(self._frames)

    def parent(self, frame: str) -> str | None:
        e = self._edges.get(normalise_frame(frame))
        return None if e is None else e.parent

    def _refuse(self, reason: str) -> str:
        self.refused[reason] = self.refused.get(reason, 0) + 1
        return reason

    def set(self, parent: str, child: str, pose7, static: bool = True) -> str | None:
        """Add or replace the edge ``parent -> child`` (``pose7``: the child's pose in the parent,
        ``[x, y, z, qx, qy, qz, qw]``). None when taken, else the refusal reason (counted)."""
        parent, child = normalise_frame(parent), normalise_frame(child)
        if not parent or not child:
            return self._refuse("frame_empty")
        if max(len(parent.encode()), len(child.encode())) > self.max_name_bytes:
            return self._refuse("frame_name_too_long")
        if parent == child:
            return self._refuse("self_transform")
        try:
            pose = as_pose(pose7, "transform", quat_tolerance=self.quat_tolerance)
        except InvalidPose as exc:
            return self._refuse("non_finite" if exc.reason in ("pose_non_finite", "pose_shape") else "bad_quaternion")
        new = len({parent, child} - self._frames)
        if len(self._frames) + new > self.max_frames:
            return self._refuse("too_many_frames")
        # the parent must not hang below the child (its ancestors reach the child)
        f, steps = parent, 0
        while f is not None and steps <= len(self._frames):
            if f == child:
                return self._refuse("cycle")
            e = self._edges.get(f)
            f, steps = (None if e is None else e.parent), steps + 1
        self._edges[child] = Edge(parent, pose_to_matrix(pose), bool(static))
        self._frames.update((parent, child))
        return None

    def _up(self, frame: str) -> list[tuple[str, np.ndarray, bool]]:
        """``(ancestor, ancestor_T_frame, static so far)`` from the frame itself up to its root."""
        out = [(frame, np.eye(4), True)]
        T, static = np.eye(4), True
        e = self._edges.get(frame)
        while e is not None and len(out) <= len(self._frames):  # the bound guards a corrupted tree
            T, static = e.T @ T, static and e.static
            out.append((e.parent, T, static))
            e = self._edges.get(e.parent)
        return out

    def lookup(self, target: str, source: str) -> np.ndarray:
        """``target_T_source`` (4x4: a point in ``source`` -> ``target``); :class:`FrameLookupError` when a
        frame is unknown or the two are in different trees."""
        return self.lookup_with_source(target, source)[0]

    def lookup_with_source(self, target: str, source: str) -> tuple[np.ndarray, bool]:
        """(``target_T_source``, every edge on the chain static)."""
        target, source = normalise_frame(target), normalise_frame(source)
        for f in (target, source):
            if f not in self._frames:
                raise FrameLookupError("unknown_frame", f"frame {f!r} is not in the transform tree "
                                                        f"({len(self._frames)} frames)")
        if target == source:
            return np.eye(4), True
        up_target = {f: (T, s) for f, T, s in self._up(target)}
        for f, a_T_source, s_source in self._up(source):
            if f in up_target:
                a_T_target, s_target = up_target[f]
                return np.linalg.inv(a_T_target) @ a_T_source, s_source and s_target
        raise FrameLookupError("not_connected", f"frames {target!r} and {source!r} are not connected in the "
                                                "transform tree")
