"""The camera's extrinsics: its optical frame's pose in the body frame the odometry describes.

Verification turns camera-frame relative poses into body-frame ones with
``body_T_camera`` (:mod:`airloop_core.verification.frames`). Where it comes from,
best first:

1. tf: the chain between the odometry's ``child_frame_id`` (the body) and the
   image's ``header.frame_id`` (the optical frame) in the transform tree that
   ``/tf_static`` (and ``/tf``) describe (:class:`airloop_core.frame_tree.FrameTree`),
   looked up again whenever a transform or one of the two names changes;
2. the parameter ``verification.body_T_camera``.

What the verifier uses is handed to ``apply`` (4x4) each time it changes. The
:meth:`Extrinsics.warning` (the verification diagnostics' WARN) says when tf and
an explicitly set parameter disagree by more than :data:`AGREE_M` or
:data:`AGREE_DEG` (tf is used), or when tf gives nothing, the parameter is its
default and the two frame names differ (the default, a camera at the body origin,
is then a guess); the latter only after :data:`GRACE_S` seconds, so a latched
``/tf_static`` that arrives a moment after the first frames does not flash a WARN.

ROS-free: the node feeds frame names and ``(parent, child, pose7)`` edges; every
method may be called from any thread.
"""

from __future__ import annotations

import threading
import time
from typing import Callable, Iterable

import numpy as np

from airloop_core.frame_tree import FrameLookupError, FrameTree, normalise_frame
from airloop_core.geometry import matrix_rotation_angle_deg, matrix_to_pose, pose_to_matrix
from airloop_ros.settings import VerificationConfig, defaults

__all__ = ["AGREE_DEG", "AGREE_M", "GRACE_S", "Extrinsics", "disagreement"]

AGREE_M = 0.01
AGREE_DEG = 1.0
GRACE_S = 2.0
_PARAM = "verification.body_T_camera"


def disagreement(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(translation difference m, rotation angle between them deg) of two 4x4 poses."""
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3])), matrix_rotation_angle_deg(a[:3, :3].T @ b[:3, :3])


def _fmt(T: np.ndarray) -> str:
    return "[" + " ".join(f"{v:.4g}" for v in matrix_to_pose(T)) + "]"


class Extrinsics:
    """See the module docstring. ``verification_cfg``: the node's ``verification`` section (its
    ``body_T_camera``, the fallback); ``tf``: whether tf is read at all."""

    def __init__(self, verification_cfg: VerificationConfig, apply: Callable[[np.ndarray], None] | None = None, tf: bool = True,
                 clock: Callable[[], float] = time.monotonic):
        self._lock = threading.Lock()
        self._apply = apply
        self._clock = clock
        self.tf = bool(tf)
        self.tree = FrameTree()
        value = [float(v) for v in verification_cfg.body_T_camera]
        self.parameter = pose_to_matrix(np.asarray(value, np.float64))
        self.parameter_explicit = value != [float(v) for v in defaults()[_PARAM]]
        self.body = ""       # the odometry's child_frame_id
        self.camera = ""     # the image's header.frame_id
        self._names_since: float | None = None
        self._from_tf: np.ndarray | None = None
        self._static = True
        self.transforms = 0  # edges taken
        self.changes = 0     # times the verifier's extrinsics changed

    # ---------------------------------------------------------------- inputs
    def set_body_frame(self, name: str) -> None:
        self._set_names(body=name)

    def set_camera_frame(self, name: str) -> None:
        self._set_names(camera=name)

    def _set_names(self, body: str | None = None, camera: str | None = None) -> None:
        # called per image / odometry message: the common case (nothing new) takes no lock
        b = self.body if body is None else normalise_frame(body)[:self.tree.max_name_bytes]
        c = self.camera if camera is None else normalise_frame(camera)[:self.tree.max_name_bytes]
        if b == self.body and c == self.camera:
            return
        with self._lock:
            self.body, self.camera = b, c
            self._names_since = self._clock() if b and c else None
            self._resolve()

    def add_transforms(self, edges: Iterable[tuple[str, str, object]], static: bool) -> None:
        """``(parent, child, child's pose7 in the parent)`` of one TFMessage; refusals are counted by the tree."""
        with self._lock:
            for parent, child, pose in edges:
                if self.tree.set(parent, child, pose, static) is None:
                    self.transforms += 1
            self._resolve()

    def _resolve(self) -> None:
        """Look the chain up again and hand the verifier what it should now use (under the lock)."""
        T = None
        # one name for both: tf cannot say where the optical axes are, the parameter does
        if self.body and self.camera and self.tf and self.body != self.camera:
            try:
                T, self._static = self.tree.lookup_with_source(self.body, self.camera)
            except FrameLookupError:
                T = None
        before, previous = self.current(), self._from_tf
        self._from_tf = T
        now = self.current()
        if self._apply is not None and not np.array_equal(before, now):
            try:
                self._apply(now)
            except ValueError:  # not rigid after all (the verifier's check): keep what it has
                self._from_tf = previous
                self.tree.refused["not_rigid"] = self.tree.refused.get("not_rigid", 0) + 1
                return
            self.changes += 1

    # ---------------------------------------------------------------- outputs
    def current(self) -> np.ndarray:
        return (self._from_tf if self._from_tf is not None else self.parameter).copy()

    @property
    def source(self) -> str:
        return "tf" if self._from_tf is not None else "parameter"

    def warning(self) -> str:
        """The WARN of the verification diagnostics (module docstring); empty when all is well."""
        with self._lock:
            T, body, camera, since = self._from_tf, self.body, self.camera, self._names_since
        if T is not None:
            if not self.parameter_explicit:
                return ""
            dt, dr = disagreement(T, self.parameter)
            if dt <= AGREE_M and dr <= AGREE_DEG:
                return ""
            return (f"camera extrinsics: tf {body} <- {camera} {_fmt(T)} and {_PARAM} {_fmt(self.parameter)} differ "
                    f"by {dt:.3f} m and {dr:.1f} deg; using tf")
        if self.parameter_explicit or not body or not camera or body == camera or since is None \
                or self._clock() - since < GRACE_S:
            return ""
        where = "on /tf_static or /tf" if self.tf else "(extrinsics.from_tf is false)"
        return (f"camera extrinsics unknown: no transform between the odometry's child frame {body!r} and the "
                f"image frame {camera!r} {where}, and {_PARAM} is its default (the optical rotation at the body "
                f"origin); publish the camera mount on /tf_static or set {_PARAM}")

    def view(self) -> dict:
        """The diagnostics' keys: where the extrinsics come from and what they are."""
        with self._lock:
            T, source = self.current(), self.source
            out = {"extrinsics_source": source,
                   "extrinsics_body_frame": self.body,
                   "extrinsics_camera_frame": self.camera,
                   "extrinsics_body_T_camera": _fmt(T),
                   "extrinsics_parameter_set": self.parameter_explicit,
                   "extrinsics_changes": self.changes,
                   "tf_frames": len(self.tree),
                   "tf_transforms": self.transforms}
            if source == "tf":
                out["extrinsics_tf_static"] = self._static
            out.update({f"tf_refused.{k}": n for k, n in sorted(self.tree.refused.items())})
        return out
